"""Evaluation of reach policies in the FK model or the PyBullet environment.

Figures follow the paper: *success rate* = episodes that reached ``d < eps`` within ``T1``
steps / episodes; *average reward* = total episode reward / episodes. Also reported: position
(mm) and orientation (deg) error percentiles at the end of each episode (at success or after
``T1`` steps) and the steps to success. Targets and start poses come from a seeded generator,
so a figure is reproducible from its command.

The PyBullet rollout may run on a simulated arm that is not its robot file (``realism``: a
profile name drawn with ``realism_seed``, or a :class:`~policies.realism.Realism`; see
:mod:`policies.realism`). Then the episode ends when the policy believes it succeeded (by
forward kinematics of the encoder readings, as on a real arm), and the report adds the
truth: ``true_success_rate`` and the position and orientation errors of the simulator's tool
pose (``true_pos_error_mm``, ``true_rot_error_deg``) at the end of each episode.

In the PyBullet environment the report also says how far the arm pushed the block
(``block_moved_mm``) and how often it knocked it more than :data:`BLOCK_KNOCKED` off its place
(``block_knocked_rate``); with block contact on, such an episode is no success, whatever the
pose at its end.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from policies.arrival import ArrivalModel
from policies.kinematics import FloatArray
from policies.realism import Realism
from policies.robot import RobotModel
from policies.targets import sample_blocks, target_pose_for_block
from policies.task import ReachTask, StepSemantics

PolicyFn = Callable[[FloatArray], FloatArray]
"""Batched policy: observations ``(B, n + 12)`` -> joint targets ``(B, n)`` rad."""


class EvalError(ValueError):
    """Evaluation could not run (bad run directory, mismatching robot...)."""


def eval_episodes(task: ReachTask, episodes: int, seed: int
                  ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Seeded evaluation set: start joints ``(E, n)``, block ``(E, 3)`` as ``(x, y, yaw)``
    (NaN for joint-space targets) and target poses ``(E, 6)``."""
    rng = np.random.default_rng(seed)
    starts = task.sample_start(rng, episodes)
    if task.config.targets == "blocks":
        xy, yaw = sample_blocks(task.model, rng, episodes)
        blocks = np.concatenate([xy, yaw[:, None]], axis=1)
        goals = target_pose_for_block(task.model, xy, yaw)
        # The arm starts clear of its block (drawn again where it would stand in it).
        starts = task.sample_start_clear_of(np.random.default_rng([seed, 2]), xy, yaw, starts)
    else:
        goals = task.sample_targets(rng, episodes)
        blocks = np.full((episodes, 3), np.nan)
    return starts, blocks, goals


def rollout_fk(task: ReachTask, policy: PolicyFn, starts: FloatArray, goals: FloatArray,
               arrival: ArrivalModel | None = None, offsets: FloatArray | None = None
               ) -> dict[str, FloatArray]:
    """Run all episodes at once in the FK model (with ``arrival``: the joints settle where
    the arrival model says; with ``offsets`` ``(E, n)`` rad: each episode's joints settle
    that much short of every command); per-episode arrays."""
    E = starts.shape[0]
    q = starts.copy()
    p_e = task.tool_pose(q)
    d_prev = task.distance(p_e, goals)
    active = np.ones(E, dtype=bool)
    ret = np.zeros(E)
    steps = np.full(E, task.config.max_steps)
    success = np.zeros(E, dtype=bool)
    final_pose = p_e.copy()
    for t in range(task.config.max_steps):
        obs = task.observation(q, goals, p_e=p_e)
        q_new = np.clip(policy(obs), task.lower, task.upper)
        if arrival is not None:
            q_new = np.clip(arrival.arrive(task.model, q_new, q), task.lower, task.upper)
        if offsets is not None:
            q_new = np.clip(q_new - offsets, task.lower, task.upper)
        p_new = task.tool_pose(q_new)
        d = task.distance(p_new, goals)
        r = task.reward(d, d_prev)
        ret[active] += r[active]
        final_pose[active] = p_new[active]
        hit = active & task.success(d)
        success |= hit
        steps[hit] = t + 1
        active &= ~hit
        q, p_e, d_prev = q_new, p_new, d
        if not active.any():
            break
    pos, rot = task.errors(final_pose, goals)
    return {"success": success, "return": ret, "steps": steps, "pos_error": pos, "rot_error": rot}


BLOCK_KNOCKED = 0.003
"""How far (m) the block may be pushed from where it was placed before the episode counts as
knocking it (and, with block contact on, as no success)."""


def rollout_pybullet(task: ReachTask, policy: PolicyFn, starts: FloatArray, blocks: FloatArray,
                     goals: FloatArray, step: StepSemantics | None = None,
                     block_collision: bool = True, realism: Realism | str | None = None,
                     realism_seed: int = 0) -> dict[str, FloatArray]:
    """Run the episodes one after another in the PyBullet environment (block on the table),
    on the arm ``realism`` describes (default: the robot file's)."""
    from policies.envs.pybullet_env import PyBulletReachEnv

    env = PyBulletReachEnv(task.model, task.config, step=step, block_collision=block_collision,
                           realism=realism, realism_seed=realism_seed)
    E = starts.shape[0]
    out = {k: np.zeros(E) for k in ("success", "return", "steps", "pos_error", "rot_error",
                                    "sim_time", "true_success", "true_pos_error",
                                    "true_rot_error", "block_moved")}
    try:
        for i in range(E):
            opts: dict[str, Any] = {"q0": starts[i]}
            if np.all(np.isfinite(blocks[i])):
                opts["block"] = tuple(blocks[i])
            else:
                opts["target"] = goals[i]
            obs, _ = env.reset(seed=i, options=opts)
            placed = env.world.block_pose()[0] if "block" in opts else None
            ret, t = 0.0, 0
            info: dict[str, Any] = {}
            sim_time = 0.0
            while True:
                q_cmd = policy(obs[None, :].astype(np.float64))[0]
                obs, r, term, trunc, info = env.step(task.action_from_joints(q_cmd))
                ret += r
                t += 1
                sim_time += info["step_time"]
                if term or trunc:
                    break
            moved = (0.0 if placed is None
                     else float(np.linalg.norm(env.world.block_pose()[0] - placed)))
            out["block_moved"][i] = moved
            # With the block solid, knocking it off its place is no reach: the block is gone.
            knocked = block_collision and moved > BLOCK_KNOCKED
            out["success"][i] = float(info["success"] and not knocked)
            out["return"][i] = ret
            out["steps"][i] = t
            out["pos_error"][i] = info["pos_error"]
            out["rot_error"][i] = info["rot_error"]
            out["sim_time"][i] = sim_time
            out["true_success"][i] = float(info["true_success"])
            out["true_pos_error"][i] = info["true_pos_error"]
            out["true_rot_error"][i] = info["true_rot_error"]
    finally:
        env.close()
    return out


def summarize(res: dict[str, FloatArray]) -> dict[str, Any]:
    """Success rate, average reward, error percentiles (mm, deg), steps to success."""
    succ = res["success"].astype(bool)
    pct = (50, 90, 99, 100)
    rep: dict[str, Any] = {
        "episodes": int(succ.size),
        "success_rate": float(succ.mean()),
        "average_reward": float(np.mean(res["return"])),
        "pos_error_mm": {f"p{p}": float(np.percentile(res["pos_error"], p) * 1e3) for p in pct},
        "rot_error_deg": {f"p{p}": float(np.degrees(np.percentile(res["rot_error"], p)))
                          for p in pct},
        "steps_to_success": ({"mean": float(res["steps"][succ].mean()),
                              "median": float(np.median(res["steps"][succ]))}
                             if succ.any() else None),
    }
    if "sim_time" in res:
        rep["sim_seconds_per_episode"] = float(np.mean(res["sim_time"]))
    if "block_moved" in res:
        rep["block_knocked_rate"] = float(np.mean(res["block_moved"] > BLOCK_KNOCKED))
        rep["block_moved_mm"] = {f"p{p}": float(np.percentile(res["block_moved"], p) * 1e3)
                                 for p in pct}
    if "true_success" in res:
        rep["true_success_rate"] = float(np.mean(res["true_success"]))
        rep["true_pos_error_mm"] = {f"p{p}": float(np.percentile(res["true_pos_error"], p) * 1e3)
                                    for p in pct}
        rep["true_rot_error_deg"] = {
            f"p{p}": float(np.degrees(np.percentile(res["true_rot_error"], p))) for p in pct}
    return rep


def episode_offsets(task: ReachTask, episodes: int, sigma: float, seed: int) -> FloatArray:
    """Joint offsets ``(episodes, n)`` rad of a randomised FK arm: normal with standard
    deviation ``sigma``, cut at three, as :class:`policies.envs.fk_env.FKReachVecEnv` draws
    them in training; seeded apart from the targets."""
    from policies.envs.fk_env import draw_joint_offsets

    return draw_joint_offsets(np.random.default_rng([seed, 1]), episodes, task.n, sigma)


def evaluate(task: ReachTask, policy: PolicyFn, episodes: int, env: str, seed: int,
             step: StepSemantics | None = None, block_collision: bool = True,
             realism: Realism | str | None = None, realism_seed: int = 0,
             arrival_noise: float = 0.0) -> dict[str, Any]:
    """Evaluate ``policy`` on the seeded episode set; ``realism`` (PyBullet only) names the
    simulated arm's departures from its robot file; ``arrival_noise`` (FK only, rad) makes
    each episode's joints settle short of every command by offsets of that spread."""
    starts, blocks, goals = eval_episodes(task, episodes, seed)
    if arrival_noise and env != "fk":
        raise EvalError("arrival noise randomises the FK model env's arm; the pybullet env's "
                        "departures are --realism")
    from policies.envs.fk_env import MAX_ARRIVAL_NOISE

    if not 0.0 <= arrival_noise <= MAX_ARRIVAL_NOISE:
        raise EvalError(f"arrival noise must be 0 to {MAX_ARRIVAL_NOISE} rad, got "
                        f"{arrival_noise!r}")
    if env == "fk":
        if realism not in (None, "ideal"):
            raise EvalError("the FK model env is the robot file itself: realism needs "
                            "env 'pybullet'")
        offsets = (episode_offsets(task, episodes, arrival_noise, seed) if arrival_noise
                   else None)
        res = rollout_fk(task, policy, starts, goals, offsets=offsets)
    elif env == "pybullet":
        res = rollout_pybullet(task, policy, starts, blocks, goals, step, block_collision,
                               realism, realism_seed)
    else:
        raise EvalError(f"unknown env {env!r}")
    rep = summarize(res)
    rep.update(env=env, seed=seed, robot=task.model.name, eps=task.config.eps,
               max_steps=task.config.max_steps)
    if arrival_noise:
        rep["arrival_noise_rad"] = arrival_noise
    if env == "pybullet":
        rep["block_collision"] = block_collision
        if realism is not None:
            profile = realism if isinstance(realism, str) else realism.profile
            rep["realism"] = {"profile": profile, "seed": realism_seed if isinstance(
                realism, str) else realism.seed}
    return rep


def evaluate_run(run_dir: Path, episodes: int, env: str, seed: int,
                 block_collision: bool = True, realism: Realism | str | None = None,
                 realism_seed: int = 0, arrival_noise: float = 0.0) -> dict[str, Any]:
    """Evaluate the best actor of a training run (``actor.pt``; ``realism``: see
    :func:`evaluate`)."""
    from policies.algos.run_dir import load_policy

    cfg, task, policy = load_policy(run_dir)
    rep = evaluate(task, policy, episodes, env, seed, cfg.step, block_collision, realism,
                   realism_seed, arrival_noise)
    rep.update(run=str(run_dir), algorithm=cfg.algo)
    return rep


def evaluate_onnx(path: Path, model: RobotModel, episodes: int, env: str, seed: int,
                  block_collision: bool = True, realism: Realism | str | None = None,
                  realism_seed: int = 0, arrival_noise: float = 0.0) -> dict[str, Any]:
    """Evaluate an exported ONNX policy with the task and step semantics of its metadata
    (``realism``: see :func:`evaluate`)."""
    from policies.onnx_policy import OnnxPolicy, PolicyLoadError

    try:
        pol = OnnxPolicy.load(path, model)
    except PolicyLoadError as err:
        raise EvalError(str(err)) from err
    task = ReachTask(model, pol.task_config)
    rep = evaluate(task, pol.act_batch, episodes, env, seed, pol.step, block_collision,
                   realism, realism_seed, arrival_noise)
    rep.update(policy=str(path), algorithm=pol.metadata.algorithm, run_id=pol.metadata.run_id)
    return rep


def format_report(rep: dict[str, Any]) -> str:
    pe, re_ = rep["pos_error_mm"], rep["rot_error_deg"]
    sts = rep["steps_to_success"]
    lines = [
        f"{rep['robot']} {rep.get('algorithm', '')} in {rep['env']} env, {rep['episodes']} "
        f"episodes (seed {rep['seed']}, eps {rep['eps']}, T1 {rep['max_steps']}"
        + (", block contact on" if rep.get("block_collision")
           else ", block contact off" if rep.get("env") == "pybullet" else "")
        + (f", realism {rep['realism']['profile']} seed {rep['realism']['seed']}"
           if rep.get("realism") else "")
        + (f", arrival noise {math.degrees(rep['arrival_noise_rad']):.2f} deg"
           if rep.get("arrival_noise_rad") else "") + ")",
        f"  success rate    {rep['success_rate'] * 100:.1f} %",
        f"  average reward  {rep['average_reward']:.3f}",
        f"  position error  p50 {pe['p50']:.2f}  p90 {pe['p90']:.2f}  p99 {pe['p99']:.2f}  "
        f"max {pe['p100']:.2f} mm",
        f"  rotation error  p50 {re_['p50']:.2f}  p90 {re_['p90']:.2f}  p99 {re_['p99']:.2f}  "
        f"max {re_['p100']:.2f} deg",
        "  steps to success " + (f"mean {sts['mean']:.2f}  median {sts['median']:.1f}"
                                 if sts else "n/a"),
    ]
    if "true_success_rate" in rep:
        tp, tr = rep["true_pos_error_mm"], rep["true_rot_error_deg"]
        lines += [
            f"  true success    {rep['true_success_rate'] * 100:.1f} % (simulator's tool pose)",
            f"  true position   p50 {tp['p50']:.2f}  p90 {tp['p90']:.2f}  p99 {tp['p99']:.2f}  "
            f"max {tp['p100']:.2f} mm",
            f"  true rotation   p50 {tr['p50']:.2f}  p90 {tr['p90']:.2f}  p99 {tr['p99']:.2f}  "
            f"max {tr['p100']:.2f} deg",
        ]
    return "\n".join(lines)


def write_json(path: Path, data: dict[str, Any]) -> None:
    path.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
