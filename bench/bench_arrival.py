"""The arrival model against worn PyBullet arms: how well it predicts where joints settle.

Run from the repository root::

    python bench/bench_arrival.py [--robots arm4,arm7] [--seeds 3]

On each ``worn`` arm (``policies.realism``), 300 random commands within 40 degrees of home
(poses whose links stay 2 cm above the table), each from where the last one settled: the
arrival model (``policies.arrival.fit_arrival``) is fitted to the first 150 settled readings
and tested on the other 150. Printed per joint: the median |command - settled reading| (deg)
without a model, and the median |predicted - settled reading| with it; and the largest
difference between the numpy and torch models. Nothing is asserted.
"""

from __future__ import annotations

import argparse
import math

import numpy as np
import torch

from policies.arrival import fit_arrival
from policies.envs.pybullet_env import PyBulletReachEnv
from policies.kinematics import body_clearances
from policies.robot import load_robot


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", default="arm4,arm7")
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    for name in args.robots.split(","):
        model = load_robot(name)
        for seed in range(args.seeds):
            env = PyBulletReachEnv(model, realism="worn", realism_seed=seed)
            env.reset(seed=0)
            rng = np.random.default_rng(seed)
            half = math.radians(40)
            lo = np.maximum(model.lower, model.home_q - half)
            hi = np.minimum(model.upper, model.home_q + half)
            C, Q, S = [], [], []
            prev = env._read_joints()
            while len(C) < 300:
                c = rng.uniform(lo, hi)
                if np.min(body_clearances(model, c)) < 0.02:
                    continue
                env._q_read = prev
                env._command(c)
                env._settle()
                q = env._read_joints()
                C.append(c)
                Q.append(q)
                S.append(prev)
                prev = q
            env.close()
            C_, Q_, S_ = map(np.array, (C, Q, S))
            m = fit_arrival(model, C_[:150], Q_[:150], S_[:150])
            raw = np.degrees(np.median(np.abs(C_[150:] - Q_[150:]), axis=0))
            fit = np.degrees(np.median(np.abs(m.arrive(model, C_[150:], S_[150:]) - Q_[150:]),
                                       axis=0))
            d_t = m.torch_delta(model)(torch.tensor(C_[150:], dtype=torch.float32),
                                       torch.tensor(S_[150:], dtype=torch.float32)).numpy()
            gap = np.abs(d_t - m.delta(model, C_[150:], S_[150:])).max()
            print(f"{name} worn {seed}: |command - reading| deg {np.round(raw, 2).tolist()}; "
                  f"model {np.round(fit, 2).tolist()}; torch vs numpy {gap:.1e} rad")


if __name__ == "__main__":
    main()
