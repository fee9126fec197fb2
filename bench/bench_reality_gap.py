"""The reality gap of the shipped policies: success on the arm of the robot file (``ideal``)
against success on worn arms (``worn``, one per realism seed), judged by the simulator's true
tool pose.

Run from the repository root::

    python bench/bench_reality_gap.py [--episodes 50] [--seeds 5] [--robots arm4,arm7]
                                      [--mock-episodes 10] [--no-ablation] [--json out.json]

Three tables, all seeded (the same numbers on every machine; only the wall-clock seconds
depend on the machine):

1. **PyBullet** (:func:`policies.evaluate.evaluate_onnx` with ``realism``): ``--episodes``
   episodes of the evaluation set (seed 12345, as the shipped ``*.eval.json``) per arm;
   ``ideal`` once, ``worn`` for realism seeds ``0 .. --seeds - 1``. ``believed``: the
   success the policy (and a runner) sees, forward kinematics of the encoder readings;
   ``true``: the simulator's tool pose within ``eps``. Errors are those of the true pose at
   the end of each episode.
2. **Each part alone** (``--no-ablation`` skips it): the worn arms with one part of their
   departures kept (:meth:`policies.realism.Realism.only`), true success averaged over the
   realism seeds.
3. **The byte path**: the mock robot (lock-stepped) behind the servo bus and the
   policy runner (:class:`hil.runner.PolicyRunner`, 100 Hz), ``--mock-episodes`` blocks
   per arm and realism seed; the target is the robot's target rule applied to the true
   block (no camera), the truth is the simulator's tool pose after the episode. Also: how
   many returns home arrived within the runner's timeout, and their mean simulated time. A
   runner's safe stop ends that arm's row, printed with its cause (the episodes before it
   are counted).

Nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from hil.bus import open_bus
from hil.mock import MockRobot
from hil.runner import PolicyRunner, RunnerConfig, SafeStop, TargetRefused
from policies.evaluate import evaluate_onnx
from policies.onnx_policy import OnnxPolicy, shipped_policy_path
from policies.realism import Realism
from policies.robot import RobotModel, load_robot
from policies.targets import sample_blocks, target_pose_for_block
from policies.task import ReachTask

EVAL_SEED = 12345
PROTOCOL = {"arm4": "feetech", "arm7": "dynamixel"}


def _pct(x: float) -> str:
    return f"{100 * x:5.1f} %"


def pybullet_rows(model: RobotModel, episodes: int, seeds: list[int]) -> list[dict[str, Any]]:
    path = shipped_policy_path(model.name)
    rows = []
    for profile, seed in [("ideal", None), *(("worn", s) for s in seeds)]:
        t0 = time.perf_counter()
        rep = evaluate_onnx(path, model, episodes, "pybullet", EVAL_SEED,
                            realism=profile, realism_seed=seed or 0)
        rows.append({"robot": model.name, "profile": profile, "realism_seed": seed,
                     "episodes": episodes, "believed": rep["success_rate"],
                     "true": rep["true_success_rate"],
                     "true_pos_mm": rep["true_pos_error_mm"], "true_rot_deg": rep["true_rot_error_deg"],
                     "fk_pos_mm": rep["pos_error_mm"],
                     "steps": rep["steps_to_success"]["mean"] if rep["steps_to_success"] else None,
                     "wall_s": time.perf_counter() - t0})
    return rows


def print_pybullet(rows: list[dict[str, Any]]) -> None:
    print("robot  profile  seed  episodes  believed   true     true pos p50/p90 mm  "
          "true rot p50 deg  FK pos p50 mm  steps  wall s")
    for r in rows:
        steps = f"{r['steps']:5.2f}" if r["steps"] is not None else "  n/a"
        seed = "-" if r["realism_seed"] is None else str(r["realism_seed"])
        print(f"{r['robot']:<6} {r['profile']:<8} {seed:>4}  {r['episodes']:>8}  "
              f"{_pct(r['believed'])}  {_pct(r['true'])}  "
              f"{r['true_pos_mm']['p50']:7.2f} / {r['true_pos_mm']['p90']:6.2f}    "
              f"{r['true_rot_deg']['p50']:10.2f}       {r['fk_pos_mm']['p50']:8.2f}    "
              f"{steps}  {r['wall_s']:6.1f}")
    worn = [r for r in rows if r["profile"] == "worn"]
    if worn:
        b = np.array([r["believed"] for r in worn])
        t = np.array([r["true"] for r in worn])
        print(f"{worn[0]['robot']:<6} worn     mean of {len(worn)} arms: believed "
              f"{_pct(float(b.mean()))} (min {_pct(float(b.min()))}, max {_pct(float(b.max()))}), "
              f"true {_pct(float(t.mean()))} (min {_pct(float(t.min()))}, "
              f"max {_pct(float(t.max()))})")


def ablation(model: RobotModel, episodes: int, seeds: list[int]) -> dict[str, dict[str, float]]:
    path = shipped_policy_path(model.name)
    out = {}
    for part in Realism.PARTS:
        true, pos = [], []
        for s in seeds:
            arm = Realism.draw(model, "worn", s).only(part)
            rep = evaluate_onnx(path, model, episodes, "pybullet", EVAL_SEED, realism=arm)
            true.append(rep["true_success_rate"])
            pos.append(rep["true_pos_error_mm"]["p50"])
        out[part] = {"true": float(np.mean(true)), "true_min": float(np.min(true)),
                     "true_pos_p50_mm": float(np.mean(pos))}
    return out


def print_ablation(name: str, parts: dict[str, dict[str, float]], seeds: int) -> None:
    print(f"{name}: worn arms with one part kept, mean over {seeds} realism seeds")
    for part, r in parts.items():
        print(f"  {part:<12} true success {_pct(r['true'])} (worst arm {_pct(r['true_min'])}),"
              f" true position error p50 {r['true_pos_p50_mm']:.2f} mm")


def mock_rows(model: RobotModel, episodes: int, seeds: list[int]) -> list[dict[str, Any]]:
    policy = OnnxPolicy.load(shipped_policy_path(model.name), model)
    task = ReachTask(model, policy.task_config)
    protocol = PROTOCOL.get(model.name, "feetech")
    rows = []
    for profile, seed in [("ideal", None), *(("worn", s) for s in seeds)]:
        t0 = time.perf_counter()
        res: dict[str, list[float]] = {k: [] for k in (
            "success", "true", "true_pos", "steps", "sim_s", "home_ok", "home_s")}
        refused = 0
        safe_stop = None
        with MockRobot(model, protocol, realtime=False, realism=profile,
                       realism_seed=seed or 0) as mock:
            bus = open_bus(mock.url, protocol, model)
            runner = PolicyRunner(bus, model, policy, config=RunnerConfig(), task=task,
                                  clock=mock.clock, sleep=mock.sleep)
            try:
                runner.connect()
                runner.enable()
                rng = np.random.default_rng(EVAL_SEED)
                for i in range(episodes):
                    xy, yaw = sample_blocks(model, rng)
                    goal = target_pose_for_block(model, xy, float(yaw))
                    try:
                        r = runner.run_episode(i, goal)
                    except TargetRefused:
                        refused += 1
                        continue
                    except SafeStop as err:
                        # The runner stopped the arm (it holds it, torque on): this arm's
                        # row ends here, with the cause, and the other arms still run.
                        safe_stop = str(err)
                        break
                    with mock.world_lock:
                        true_pose = mock.world.tool_pose()
                    d = float(task.distance(true_pose, goal))
                    pos, _ = task.errors(true_pose, goal)
                    th = mock.clock()
                    home = runner.go_home()
                    res["success"].append(float(r.success))
                    res["true"].append(float(task.success(d)))
                    res["true_pos"].append(float(pos))
                    res["steps"].append(float(r.steps))
                    res["sim_s"].append(r.duration_s)
                    res["home_ok"].append(float(home))
                    res["home_s"].append(mock.clock() - th)
            finally:
                bus.close()
        n = len(res["success"])

        def mean(key: str, r: dict[str, list[float]] = res) -> float:
            return float(np.mean(r[key])) if r[key] else math.nan

        rows.append({"robot": model.name, "protocol": protocol, "profile": profile,
                     "realism_seed": seed, "episodes": n, "refused": refused,
                     "safe_stop": safe_stop,
                     "believed": mean("success"), "true": mean("true"),
                     "true_pos_p50_mm": float(np.median(res["true_pos"]) * 1e3) if n else math.nan,
                     "steps": mean("steps"), "sim_s": mean("sim_s"),
                     "home_ok": int(sum(res["home_ok"])), "home_s": mean("home_s"),
                     "wall_s": time.perf_counter() - t0})
    return rows


def print_mock(rows: list[dict[str, Any]]) -> None:
    print("robot  bus        profile  seed  episodes  believed   true     true pos p50 mm  "
          "steps  sim s/episode  home ok  home s  wall s")
    for r in rows:
        seed = "-" if r["realism_seed"] is None else str(r["realism_seed"])
        print(f"{r['robot']:<6} {r['protocol']:<10} {r['profile']:<8} {seed:>4}  "
              f"{r['episodes']:>8}  {_pct(r['believed'])}  {_pct(r['true'])}  "
              f"{r['true_pos_p50_mm']:10.2f}       {r['steps']:5.2f}  {r['sim_s']:8.2f}"
              f"       {r['home_ok']:>2}/{r['episodes']:<3}  {r['home_s']:5.2f}  "
              f"{r['wall_s']:6.1f}" + (f"  ({r['refused']} refused)" if r["refused"] else "")
              + (f"\n    safe stop in episode {r['episodes']}, the arm's row ends there: "
                 f"{r['safe_stop']}" if r["safe_stop"] else ""))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=50, help="PyBullet episodes per arm")
    parser.add_argument("--seeds", type=int, default=5,
                        help="worn arms per robot: realism seeds 0 .. N-1")
    parser.add_argument("--robots", default="arm4,arm7")
    parser.add_argument("--mock-episodes", type=int, default=10,
                        help="episodes per arm on the mock's byte path (0: skip)")
    parser.add_argument("--no-ablation", action="store_true", help="skip the per-part table")
    parser.add_argument("--json", type=Path, help="also write every figure here")
    args = parser.parse_args()
    seeds = list(range(args.seeds))
    robots = [load_robot(name) for name in args.robots.split(",") if name]
    report: dict[str, Any] = {"episodes": args.episodes, "seeds": seeds,
                              "eval_seed": EVAL_SEED, "pybullet": [], "ablation": {},
                              "mock": []}
    print(f"== PyBullet: shipped policies, {args.episodes} episodes (evaluation seed "
          f"{EVAL_SEED}) per arm")
    for model in robots:
        rows = pybullet_rows(model, args.episodes, seeds)
        report["pybullet"] += rows
        print_pybullet(rows)
    if not args.no_ablation and seeds:
        print("\n== Each part of the worn arms alone (PyBullet)")
        for model in robots:
            report["ablation"][model.name] = ablation(model, args.episodes, seeds)
            print_ablation(model.name, report["ablation"][model.name], len(seeds))
    if args.mock_episodes > 0:
        print(f"\n== The byte path: mock robot, servo bus, policy runner, "
              f"{args.mock_episodes} episodes per arm")
        for model in robots:
            rows = mock_rows(model, args.mock_episodes, seeds)
            report["mock"] += rows
            print_mock(rows)
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
