"""Policy-runner loop figures on the mock robot at 1 Mbaud with modelled byte timing.

Run from the repository root::

    python bench/bench_loop.py [--rates 50,100,200] [--repeats 3] [--episodes 3]

For each requested loop rate, ``--repeats`` runs of ``--episodes`` reach episodes (random
block placements over the workspace, target poses by the robot's rule, episodes from home,
recorded to a temporary directory as ``fkdrl run`` does) on the in-process mock robot in real
time, through the same :class:`hil.runner.PolicyRunner` as ``fkdrl run`` and ``fkdrl demo``.
Reported per rate, as medians over the repeats: achieved rate (Hz), tick-start jitter against
the deadlines (p50 and p99, ms), overruns, and the median duration of each loop phase (ms).
Then ONNX inference alone: p50 and p99 over single-observation calls.

The policy is the shipped one (``policies/shipped/<robot>.onnx``). Nothing is asserted; the
numbers depend on the machine and its load (the mock's physics thread shares the CPU).
"""

from __future__ import annotations

import argparse
import logging
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from hil.bus import BusConfig, open_bus
from hil.mock import MockRobot
from hil.recorder import RunRecorder
from hil.runner import PolicyRunner, RunnerConfig
from policies.onnx_policy import OnnxPolicy, shipped_policy_path
from policies.robot import load_robot
from policies.targets import sample_blocks, target_pose_for_block

BAUD = 1_000_000
PHASES = ("read", "fk", "inference", "filter", "write", "health")


def run_rate(policy: OnnxPolicy, rate: float, episodes: int, seed: int) -> dict[str, float]:
    model = policy.model
    mock = MockRobot(model, "feetech", realtime=True, timing=True, baud=BAUD, seed=seed)
    bus = open_bus(mock.url, "feetech", model, config=BusConfig(baudrate=BAUD))
    rng = np.random.default_rng(seed)
    try:
        with tempfile.TemporaryDirectory(prefix="bench-loop-") as tmp:
            rec = RunRecorder(Path(tmp) / "run", model.n_joints, {"bench": True})
            runner = PolicyRunner(bus, model, policy, config=RunnerConfig(rate_hz=rate),
                                  recorder=rec)
            runner.connect()
            runner.enable()
            successes = 0
            for i in range(episodes):
                xy, yaw = sample_blocks(model, rng)
                res = runner.run_episode(i, target_pose_for_block(model, xy, yaw))
                successes += int(res.success)
                runner.go_home()
            stats = runner.loop_stats()
    finally:
        bus.close()
        mock.close()
    out = {"achieved_hz": stats["achieved_hz"], "jitter_p50_ms": stats["jitter_p50_s"] * 1e3,
           "jitter_p99_ms": stats["jitter_p99_s"] * 1e3, "overruns": float(stats["overruns"]),
           "ticks": float(stats["ticks"]), "success": successes / episodes}
    for p in PHASES:
        ph = stats["phases_s"].get(p)
        out[f"{p}_ms"] = ph["median"] * 1e3 if ph else float("nan")
    return out


def inference_times(policy: OnnxPolicy, calls: int = 3000) -> tuple[float, float]:
    model = policy.model
    rng = np.random.default_rng(0)
    q = rng.uniform(model.lower, model.upper, size=(calls, model.n_joints))
    obs = np.concatenate([q, rng.normal(size=(calls, 12))], axis=1)
    for o in obs[:100]:
        policy.act(o)
    times = []
    for o in obs:
        t = time.perf_counter()
        policy.act(o)
        times.append(time.perf_counter() - t)
    return float(np.percentile(times, 50)), float(np.percentile(times, 99))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="arm4")
    ap.add_argument("--rates", default="50,100,200")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=3)
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    model = load_robot(args.robot)
    path = shipped_policy_path(model.name)
    policy = OnnxPolicy.load(path, model)
    print(f"policy runner loop: {model.name}, {path.name}, mock robot in real time, feetech "
          f"at {BAUD} baud with modelled byte timing; medians of {args.repeats} runs of "
          f"{args.episodes} episodes")
    header = (f"{'requested':>9s} {'achieved':>9s} {'jitter p50':>10s} {'p99':>7s} "
              f"{'overruns':>8s} {'ticks':>6s} " + " ".join(f"{p:>9s}" for p in PHASES))
    print(header)
    print(f"{'Hz':>9s} {'Hz':>9s} {'ms':>10s} {'ms':>7s} {'':>8s} {'':>6s} "
          + " ".join(f"{'ms':>9s}" for _ in PHASES))
    for rate in (float(r) for r in args.rates.split(",")):
        runs = [run_rate(policy, rate, args.episodes, seed) for seed in range(args.repeats)]
        med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
        print(f"{rate:9.0f} {med['achieved_hz']:9.1f} {med['jitter_p50_ms']:10.3f} "
              f"{med['jitter_p99_ms']:7.3f} {med['overruns']:8.0f} {med['ticks']:6.0f} "
              + " ".join(f"{med[f'{p}_ms']:9.3f}" for p in PHASES))
    p50, p99 = inference_times(policy)
    print(f"ONNX inference (onnxruntime CPU, 1 thread, one observation): p50 {p50 * 1e3:.3f} ms, "
          f"p99 {p99 * 1e3:.3f} ms")


if __name__ == "__main__":
    main()
