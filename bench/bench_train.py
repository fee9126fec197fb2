"""Training throughput of DDPG/TD3/SAC and their FK variants, against Stable-Baselines3's TD3.

Default (short, about two minutes): for each algorithm at batch 32 and 256, the environment
steps/s, gradient updates/s and samples/s (updates x batch) in the FK environment of arm4, one
environment and one update per step (the paper's loop), the median of ``--repeats`` windows of
``--seconds`` each; then SB3 TD3 on the same environment with the same network sizes
(256-256, one update per step) and the ratio of our TD3's updates/s to SB3's. The ``fast``
preset's throughput is printed for reference.

``--time-to-success``: wall-clock until the deterministic evaluation success reaches 95%
(``--target``) for fk-td3, td3 and fkg-td3 on arm4 and arm7 in the FK environment (fast
preset), within ``--max-minutes`` each. Long: run it on an idle machine.

Times are printed, never asserted.

    python bench/bench_train.py [--seconds 2] [--repeats 3] [--algos td3,fk-td3]
    python bench/bench_train.py --time-to-success --max-minutes 10
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from policies.algos.config import ALGOS, build_config
from policies.algos.trainer import Trainer
from policies.robot import load_robot


def _trainer(robot: str, algo: str, batch: int, preset: str, tmp: Path) -> Trainer:
    model = load_robot(robot)
    overrides = [f"batch_size={batch}", "eval_every=100000000", "eval_episodes=20",
                 "learning_starts=256", "checkpoint_minutes=1000"]
    if preset == "paper":
        overrides += ["buffer_size=100000"]
    cfg = build_config(robot=model, algo=algo, preset=preset, seed=0, overrides=overrides)
    d = tmp / f"{robot}-{algo}-{batch}-{preset}"
    d.mkdir(parents=True, exist_ok=True)
    return Trainer(cfg, d, model)


def measure_ours(robot: str, algo: str, batch: int, preset: str, seconds: float, repeats: int,
                 tmp: Path) -> dict[str, float]:
    tr = _trainer(robot, algo, batch, preset, tmp)
    # Warm-up: fill the buffer past learning_starts, then one round of updates (and planning).
    tr.run(steps=tr.cfg.learning_starts + tr.cfg.task.max_steps * tr.cfg.num_envs,
           episodes=None, minutes=None, progress=False, checkpoint=False)
    rates: dict[str, list[float]] = {"env_steps_s": [], "updates_s": [], "samples_s": []}
    for _ in range(repeats):
        s0, u0 = tr.env_steps, tr.updates
        t0 = time.perf_counter()
        tr.run(steps=None, episodes=None, minutes=seconds / 60, progress=False, checkpoint=False)
        dt = time.perf_counter() - t0
        rates["env_steps_s"].append((tr.env_steps - s0) / dt)
        rates["updates_s"].append((tr.updates - u0) / dt)
        rates["samples_s"].append((tr.updates - u0) * batch / dt)
    tr.env.close()
    return {k: statistics.median(v) for k, v in rates.items()}


def measure_sb3(robot: str, batch: int, seconds: float, repeats: int) -> dict[str, float]:
    import torch
    from stable_baselines3 import TD3

    from policies.envs import FKReachEnv

    torch.set_num_threads(1)
    model = TD3("MlpPolicy", FKReachEnv(load_robot(robot)), batch_size=batch,
                learning_starts=512, train_freq=1, gradient_steps=1, buffer_size=100_000,
                policy_kwargs={"net_arch": [256, 256]}, seed=0, verbose=0)
    model.learn(total_timesteps=1024)
    rates: dict[str, list[float]] = {"env_steps_s": [], "updates_s": [], "samples_s": []}
    for _ in range(repeats):
        # Calibrate a step count that lasts about `seconds`.
        n0, t0 = model.num_timesteps, time.perf_counter()
        model.learn(total_timesteps=200, reset_num_timesteps=False)
        per_step = (time.perf_counter() - t0) / max(model.num_timesteps - n0, 1)
        steps = max(int(seconds / per_step), 50)
        u0, n0, t0 = model._n_updates, model.num_timesteps, time.perf_counter()
        model.learn(total_timesteps=steps, reset_num_timesteps=False)
        dt = time.perf_counter() - t0
        rates["env_steps_s"].append((model.num_timesteps - n0) / dt)
        # TD3 counts one _n_updates per gradient step.
        rates["updates_s"].append((model._n_updates - u0) / dt)
        rates["samples_s"].append((model._n_updates - u0) * batch / dt)
    return {k: statistics.median(v) for k, v in rates.items()}


def throughput(args: argparse.Namespace) -> None:
    algos = args.algos.split(",") if args.algos else list(ALGOS)
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        print(f"throughput, {args.robot} FK env, paper loop (1 env, 1 update per env step, plus "
              f"planning updates for fk-*); median of {args.repeats} x {args.seconds:g} s")
        print(f"{'algorithm':<10} {'batch':>5} {'env steps/s':>12} {'updates/s':>10} "
              f"{'samples/s':>10}")
        ours_td3: dict[int, float] = {}
        for batch in (32, 256):
            for algo in algos:
                r = measure_ours(args.robot, algo, batch, "paper", args.seconds, args.repeats, tmp)
                if algo == "td3":
                    ours_td3[batch] = r["updates_s"]
                print(f"{algo:<10} {batch:>5} {r['env_steps_s']:>12.0f} {r['updates_s']:>10.0f} "
                      f"{r['samples_s']:>10.0f}", flush=True)
        if not args.no_sb3:
            for batch in (32, 256):
                r = measure_sb3(args.robot, batch, args.seconds, args.repeats)
                line = (f"{'sb3-td3':<10} {batch:>5} {r['env_steps_s']:>12.0f} "
                        f"{r['updates_s']:>10.0f} {r['samples_s']:>10.0f}")
                if batch in ours_td3:
                    line += f"   ours/sb3 updates/s = {ours_td3[batch] / r['updates_s']:.2f}"
                print(line, flush=True)
        r = measure_ours(args.robot, "fkg-td3", 256, "fast", args.seconds, args.repeats, tmp)
        print(f"fast preset fkg-td3 (32 envs, batch 256): {r['env_steps_s']:.0f} env steps/s, "
              f"{r['updates_s']:.0f} updates/s, {r['samples_s']:.0f} samples/s")


def time_to_success(args: argparse.Namespace) -> None:
    print(f"wall-clock to {args.target * 100:.0f}% eval success (fast preset, FK env, "
          f"max {args.max_minutes:g} min each)")
    with tempfile.TemporaryDirectory() as tmp_s:
        for robot in args.robots.split(","):
            for algo in args.algos.split(",") if args.algos else ("fkg-td3", "fk-td3", "td3"):
                model = load_robot(robot)
                cfg = build_config(robot=model, algo=algo, preset="fast", seed=0,
                                   overrides=["eval_episodes=200", "checkpoint_minutes=1000"])
                d = Path(tmp_s) / f"{robot}-{algo}"
                d.mkdir()
                tr = Trainer(cfg, d, model)
                start = time.perf_counter()
                reached = None
                best = 0.0
                while time.perf_counter() - start < args.max_minutes * 60:
                    tr.run(steps=None, episodes=None, minutes=0.25, progress=False,
                           checkpoint=False)
                    best = max(best, tr.last_eval.get("success_rate", 0.0))
                    if tr.last_eval.get("success_rate", 0.0) >= args.target:
                        reached = time.perf_counter() - start
                        break
                tr.env.close()
                got = f"{reached / 60:.1f} min" if reached else f"not within {args.max_minutes:g} min"
                print(f"{robot:<5} {algo:<8} {got:<22} best eval success {best * 100:.1f}%, "
                      f"{tr.env_steps:,} env steps, {tr.updates:,} updates", flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--robot", default="arm4")
    p.add_argument("--algos", help="comma-separated subset (default: all)")
    p.add_argument("--seconds", type=float, default=1.5, help="length of one timing window")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-sb3", action="store_true")
    p.add_argument("--time-to-success", action="store_true")
    p.add_argument("--robots", default="arm4,arm7")
    p.add_argument("--target", type=float, default=0.95)
    p.add_argument("--max-minutes", type=float, default=10.0)
    args = p.parse_args(argv)
    if args.time_to_success:
        time_to_success(args)
    else:
        throughput(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
