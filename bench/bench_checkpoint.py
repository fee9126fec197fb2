"""What a resumable checkpoint costs: its write and load time and its size on disk.

Run from the repository root::

    python bench/bench_checkpoint.py [--robot arm4] [--preset paper] [--algos ddpg,fk-td3,sac]

For each algorithm, a trainer of that preset with its replay buffer filled to capacity with
environment transitions (uniform random actions; the paper preset's buffer holds 10,000, full
after about 100 episodes of an FK run and 625 of a plain one, so a realistic fill for all but
the first minutes of a run), 50 updates made (so the optimisers hold their moments), then
``--saves`` checkpoints written (``Trainer._save``: ``checkpoint.pt`` and ``buffer.npz``
synced and renamed, ``state.json``) and 5 loaded. Printed per algorithm: the median, lowest
and highest wall-clock time of a save, the median CPU time of a save (the rest is waiting on
the disk's sync), the median load time, each file's size, and what ``numpy.savez_compressed``
would make of the buffer. Nothing is asserted; the run directories go to a temporary folder.
"""

from __future__ import annotations

import argparse
import io
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from policies.algos.config import build_config
from policies.algos.trainer import Trainer
from policies.robot import load_robot


def fill(trainer: Trainer) -> None:
    """The buffer to capacity with transitions of the environment, random actions."""
    obs, _ = trainer.env.reset(seed=0)
    n = trainer.cfg.num_envs
    while trainer.buffer.size < trainer.buffer.capacity:
        action = trainer.rng.uniform(-1, 1, size=(n, trainer.task.act_dim))
        nxt, reward, term, trunc, info = trainer.env.step(action)
        real = np.array(nxt, copy=True)
        done = term | trunc
        if done.any():
            real[done] = info["final_obs"][done]
        trainer.buffer.add(obs, action, reward, real, term, info.get("offset"))
        obs = nxt
        trainer.env_steps += n
    trainer._obs = obs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="arm4")
    ap.add_argument("--preset", default="paper", choices=("paper", "fast"))
    ap.add_argument("--algos", default="ddpg,fk-td3,sac")
    ap.add_argument("--saves", type=int, default=20)
    args = ap.parse_args()
    robot = load_robot(args.robot)
    with tempfile.TemporaryDirectory(prefix="fkdrl-bench-checkpoint-") as tmp:
        for algo in args.algos.split(","):
            run = Path(tmp) / algo
            run.mkdir()
            cfg = build_config(robot=robot, algo=algo, preset=args.preset)
            trainer = Trainer(cfg, run, robot)
            fill(trainer)
            for _ in range(50):
                trainer._update()
            walls, cpus = [], []
            for _ in range(args.saves):
                w0, c0 = time.perf_counter(), time.process_time()
                trainer._save()
                walls.append(time.perf_counter() - w0)
                cpus.append(time.process_time() - c0)
            loads = []
            for _ in range(5):
                again = Trainer(cfg, run, robot)
                w0 = time.perf_counter()
                again._load()
                loads.append(time.perf_counter() - w0)
                again.env.close()
            trainer.env.close()
            sizes = {n: (run / n).stat().st_size for n in ("checkpoint.pt", "buffer.npz",
                                                           "state.json")}
            packed = io.BytesIO()
            with np.load(run / "buffer.npz") as data:
                np.savez_compressed(packed, **{k: data[k] for k in data.files})
            print(f"{args.robot} {args.preset} {algo}: buffer {trainer.buffer.size:,} "
                  f"transitions; save {statistics.median(walls) * 1e3:.0f} ms median "
                  f"({min(walls) * 1e3:.0f}-{max(walls) * 1e3:.0f}), CPU "
                  f"{statistics.median(cpus) * 1e3:.1f} ms; load "
                  f"{statistics.median(loads) * 1e3:.0f} ms; checkpoint.pt "
                  f"{sizes['checkpoint.pt'] / 1e6:.2f} MB, buffer.npz "
                  f"{sizes['buffer.npz'] / 1e6:.2f} MB (compressed: "
                  f"{len(packed.getvalue()) / 1e6:.2f} MB), state.json "
                  f"{sizes['state.json'] / 1e3:.1f} kB, in all "
                  f"{sum(sizes.values()) / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
