"""Kinematic identification on worn arms: the corrected model's FK error to the true tool.

Run from the repository root::

    python bench/bench_worn_identification.py [--seeds 3] [--episodes 5,10,20,50]

For each built-in arm and each ``worn`` realism seed (``policies.realism``: zero offsets up to
a degree, D-H lengths up to a millimetre off, sag, backlash, deadband, quantised noisy
encoders), the shipped policy runs reach episodes in the PyBullet environment on that arm, as
the runner would on a real one. Every MDP step gives one sample: the joints as the encoders
report them, and the tool pose as a camera would observe it (the simulator's true tool pose
plus the observation noise ``--noise-mm`` per coordinate and ``--noise-deg`` per axis). From
the first N episodes :func:`calibration.kinematics_id.identify_kinematics` fits a corrected
model (observation frame known: the samples are in the base frame). Printed: over the steps of
50 fresh episodes (other targets, the same arm), the distance between the FK tool position of
the readings and the true tool position, with the robot file and with the corrected file,
median and 95th percentile (mm).

Sag and backlash are not kinematic errors: the encoders sit on the output shafts, so the
readings already hold them, and what is left between FK and the truth is the zero offsets and
the link lengths that the fit corrects. Nothing is asserted; wall-clock fit time is printed
for information.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from calibration.kinematics_id import IdentificationError, Prior, identify_kinematics
from policies.envs.pybullet_env import PyBulletReachEnv
from policies.evaluate import eval_episodes
from policies.kinematics import fk, matrix_from_rotation_vector
from policies.onnx_policy import OnnxPolicy, shipped_policy_path
from policies.robot import RobotModel, load_robot
from policies.task import ReachTask

HELD_OUT_SEED = 12345
RECORD_SEED = 777


def run_episodes(model: RobotModel, seed: int, episodes: int, target_seed: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per MDP step of ``episodes`` reach episodes on worn arm ``seed``: the readings
    ``(N, n)``, the true tool transforms ``(N, 4, 4)`` and the episode of each ``(N,)``."""
    pol = OnnxPolicy.load(shipped_policy_path(model.name), model)
    task = ReachTask(model, pol.task_config)
    starts, blocks, goals = eval_episodes(task, episodes, target_seed)
    env = PyBulletReachEnv(model, pol.task_config, step=pol.step, realism="worn",
                           realism_seed=seed)
    n = model.n_joints
    qs, Ts, es = [], [], []
    try:
        for i in range(episodes):
            opts = {"q0": starts[i], "block": tuple(blocks[i])} if np.all(
                np.isfinite(blocks[i])) else {"q0": starts[i], "target": goals[i]}
            obs, _ = env.reset(seed=i, options=opts)
            while True:
                q_cmd = pol.act_batch(obs[None, :].astype(np.float64))[0]
                obs, _, term, trunc, _ = env.step(task.action_from_joints(q_cmd))
                qs.append(obs[:n].copy())
                Ts.append(env.world.tool_transform())
                es.append(i)
                if term or trunc:
                    break
    finally:
        env.close()
    return np.array(qs), np.array(Ts), np.array(es)


def fk_errors(model: RobotModel, q: np.ndarray, T: np.ndarray) -> np.ndarray:
    return np.linalg.norm(fk(model, q)[:, :3, 3] - T[:, :3, 3], axis=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", default="arm4,arm7")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--episodes", default="5,10,20,50",
                    help="recorded episodes per fit (comma-separated)")
    ap.add_argument("--noise-mm", type=float, default=1.0)
    ap.add_argument("--noise-deg", type=float, default=0.5)
    ap.add_argument("--prior", default="1,1", metavar="DEG,MM",
                    help="MAP prior spread of the corrections ('none': least squares)")
    args = ap.parse_args()
    counts = [int(v) for v in args.episodes.split(",")]
    prior = None
    if args.prior != "none":
        deg, mm = (float(v) for v in args.prior.split(","))
        prior = Prior(math.radians(deg), mm * 1e-3)
    for name in args.robots.split(","):
        model = load_robot(name)
        print(f"== {name}: FK tool position error to the true tool over the steps of 50 fresh "
              f"episodes, mm (observation noise {args.noise_mm} mm, {args.noise_deg} deg)")
        print("seed  episodes  samples  nominal p50/p95     corrected p50/p95   fit s")
        for seed in range(args.seeds):
            q_rec, T_rec, e_rec = run_episodes(model, seed, max(counts), RECORD_SEED + seed)
            q_new, T_new, _ = run_episodes(model, seed, 50, HELD_OUT_SEED)
            nominal = fk_errors(model, q_new, T_new) * 1e3
            rng = np.random.default_rng(seed)
            p_obs = T_rec[:, :3, 3] + rng.normal(0.0, args.noise_mm * 1e-3, (len(T_rec), 3))
            R_obs = matrix_from_rotation_vector(
                rng.normal(0.0, math.radians(args.noise_deg), (len(T_rec), 3))) @ T_rec[:, :3, :3]
            for count in counts:
                k = int(np.sum(e_rec < count))
                t0 = time.perf_counter()
                try:
                    res = identify_kinematics(model, q_rec[:k], p_obs[:k], rotations=R_obs[:k],
                                              base="known", prior=prior)
                except IdentificationError as err:
                    print(f"{seed:4d}  {count:8d}  {k:7d}  {np.median(nominal):6.2f} / "
                          f"{np.percentile(nominal, 95):6.2f}    refused: "
                          f"{str(err).splitlines()[0][:80]}")
                    continue
                dt = time.perf_counter() - t0
                corrected = fk_errors(res.model, q_new, T_new) * 1e3
                print(f"{seed:4d}  {count:8d}  {k:7d}  {np.median(nominal):6.2f} / "
                      f"{np.percentile(nominal, 95):6.2f}     {np.median(corrected):6.2f} / "
                      f"{np.percentile(corrected, 95):6.2f}     {dt:5.2f}  held by the prior: "
                      f"{len(res.held_by_prior)} of {len(res.parameters)}")


if __name__ == "__main__":
    main()
