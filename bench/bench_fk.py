"""Forward-kinematics figures: single-call latency and batched throughput, numpy and torch.

Targets (issue): single call under 20 us; batched arm7 at least 2 M poses/s on 2 cores.
Figures are medians over repeats in this one run; nothing here is asserted.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import numpy as np

from policies.kinematics import fk
from policies.robot import load_robot


def _median_seconds(fn: Callable[[], object], repeats: int, inner: int) -> tuple[float, float]:
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        samples.append((time.perf_counter() - t0) / inner)
    samples.sort()
    return statistics.median(samples), samples[min(len(samples) - 1, int(0.99 * len(samples)))]


def main() -> None:
    try:
        import torch

        from policies.kinematics_torch import TorchFK

        torch.set_num_threads(2)
    except ImportError:  # training extra not installed
        torch = None
    print(
        f"{'robot':<6} {'backend':<8} {'single median':>14} {'single p99':>11} "
        f"{'batch 1':>12} {'batch 64':>12} {'batch 4096':>12}   (poses/s)"
    )
    for name in ("arm4", "arm7"):
        model = load_robot(name)
        rng = np.random.default_rng(0)
        backends: list[tuple[str, Callable[[np.ndarray], object]]] = [
            ("numpy", lambda q, m=model: fk(m, q))
        ]
        if torch is not None:
            tfk = TorchFK(model)

            def run_torch(q: np.ndarray, f: TorchFK = tfk) -> object:
                with torch.no_grad():
                    return f(torch.from_numpy(q))

            backends.append(("torch", run_torch))
        for label, fn in backends:
            dtype = np.float32 if label == "torch" else np.float64
            q1 = rng.uniform(model.lower, model.upper).astype(dtype)
            single_med, single_p99 = _median_seconds(lambda fn=fn, q1=q1: fn(q1), 200, 20)
            rates = []
            for batch in (1, 64, 4096):
                qb = rng.uniform(model.lower, model.upper, size=(batch, model.n_joints)).astype(
                    dtype
                )
                inner = max(1, 20000 // batch)
                med, _ = _median_seconds(lambda fn=fn, qb=qb: fn(qb), 15, inner)
                rates.append(batch / med)
            print(
                f"{name:<6} {label:<8} {single_med * 1e6:>11.1f} us {single_p99 * 1e6:>8.1f} us "
                + " ".join(f"{r:>12,.0f}" for r in rates)
            )


if __name__ == "__main__":
    main()
