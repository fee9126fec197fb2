"""The arrival model against worn PyBullet arms: how well it predicts where joints settle.

Run from the repository root::

    python bench/bench_arrival.py [--robots arm4,arm7] [--seeds 3]

On each ``worn`` arm (``policies.realism``), 300 commands, each from where the last one
settled: random ones within 40 degrees of home (poses whose links stay 2 cm above the table),
every other one followed by a small move within 2 degrees of it (a policy's correction, as a
probe session records them). The arrival model (``policies.arrival.fit_arrival``) is fitted to
the first 150 settled readings and tested on the other 150. Printed per joint: the median
|command - settled reading| (deg) without a model, the median |predicted - settled reading|
of the loaded model (``free_play=False``) and of the model with free play, on the large and
on the small moves; and the largest difference between the numpy and torch models. Nothing
is asserted.
"""

from __future__ import annotations

import argparse
import math

import numpy as np
import torch

from policies.arrival import fit_arrival
from policies.collision import CollisionModel
from policies.envs.pybullet_env import PyBulletReachEnv
from policies.robot import load_robot


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", default="arm4,arm7")
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    for name in args.robots.split(","):
        model = load_robot(name)
        bodies = CollisionModel(model)
        for seed in range(args.seeds):
            env = PyBulletReachEnv(model, realism="worn", realism_seed=seed)
            env.reset(seed=0)
            rng = np.random.default_rng(seed)
            half = math.radians(40)
            lo = np.maximum(model.lower, model.home_q - half)
            hi = np.minimum(model.upper, model.home_q + half)
            C, Q, S = [], [], []
            prev = env._read_joints()
            small: list[bool] = []
            while len(C) < 300:
                fine = bool(C) and not small[-1] and rng.random() < 0.5
                c = (np.clip(C[-1] + rng.uniform(-1, 1, model.n_joints) * math.radians(2),
                             lo, hi) if fine else rng.uniform(lo, hi))
                if np.min(bodies.table_clearances(c)) < 0.02:
                    continue
                small.append(fine)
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
            fine_ = np.array(small)[150:]
            m = fit_arrival(model, C_[:150], Q_[:150], S_[:150])
            loaded = fit_arrival(model, C_[:150], Q_[:150], S_[:150], free_play=False)

            def med(x: np.ndarray) -> list[float]:
                return np.round(np.degrees(np.median(np.abs(x), axis=0)), 2).tolist()

            held = (C_[150:], S_[150:])
            d_t = m.torch_delta(model)(*(torch.tensor(a, dtype=torch.float32)
                                         for a in held)).numpy()
            gap = np.abs(d_t - m.delta(model, *held)).max()
            print(f"{name} worn {seed}: torch vs numpy {gap:.1e} rad; median |error| deg")
            for label, sel in (("large moves", ~fine_), ("small moves", fine_)):
                c_, s_, q_ = C_[150:][sel], S_[150:][sel], Q_[150:][sel]
                print(f"  {label} ({sel.sum():3d}): no model {med(c_ - q_)}; loaded "
                      f"{med(loaded.arrive(model, c_, s_) - q_)}; with free play "
                      f"{med(m.arrive(model, c_, s_) - q_)}")


if __name__ == "__main__":
    main()
