"""Kinematic identification on synthetic arms: how much of the reality gap it closes.

Run from the repository root::

    python bench/bench_kinematics_id.py [--samples 300] [--seeds 20]

For each built-in arm, a "true" arm is the robot file with every joint zero 1-2 degrees off and
every D-H length (``a`` of rows 1.., every ``d``, the tool's ``a`` and ``d``) up to 3 mm off,
observed through a frame 1 degree / 4 mm (standard deviation per axis) off the base frame, with
1 mm (per coordinate) and 0.5 degree (per axis) marker noise. Printed per arm and observation
kind (positions only, or positions and orientations):

* held-out tool position error of the nominal and of the corrected model against the truth
  (500 poses not used by the fit), median and 95th percentile, mm;
* the fit's own residuals over the samples, condition number and sigma0;
* over ``--seeds`` independent arms: RMS of (estimate - truth) / reported standard uncertainty
  for every identifiable parameter (1 for honest uncertainties), and the share within 2;
* the same for recordings that keep every joint within 30 / 45 / 60 degrees of home, as a
  reach task would: accepted, or refused naming the parameters.

Wall-clock fit time is printed for information; nothing is asserted.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time

import numpy as np

from calibration.kinematics_id import (
    IdentificationError,
    IdentificationResult,
    expected_corrections,
    identify_kinematics,
)
from policies.kinematics import fk, matrix_from_rotation_vector
from policies.robot import DHRow, RobotModel, load_robot

NOISE_M = 1e-3
NOISE_RAD = math.radians(0.5)


def true_arm(model: RobotModel, rng: np.random.Generator) -> tuple[RobotModel, dict[str, float]]:
    """The robot file with zero offsets of 1-2 deg and length errors up to 3 mm."""
    rows = list(model.dh)
    delta: dict[str, float] = {}
    for i, r in enumerate(rows):
        dt = math.radians(rng.uniform(1.0, 2.0)) * rng.choice([-1.0, 1.0])
        da = rng.uniform(-3e-3, 3e-3) if i > 0 else 0.0
        dd = rng.uniform(-3e-3, 3e-3)
        rows[i] = DHRow(r.alpha, r.a + da, r.d + dd, r.theta + dt)
        delta |= {f"dh[{i}].theta": dt, f"dh[{i}].a": da, f"dh[{i}].d": dd}
    da, dd = rng.uniform(-3e-3, 3e-3, 2)
    tool = DHRow(model.tool.alpha, model.tool.a + da, model.tool.d + dd, model.tool.theta)
    delta |= {"tool.a": float(da), "tool.d": float(dd)}
    return dataclasses.replace(model, dh=tuple(rows), tool=tool), delta


def observation_frame(rng: np.random.Generator) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = matrix_from_rotation_vector(rng.normal(0.0, math.radians(1.0), 3))
    T[:3, 3] = rng.normal(0.0, 4e-3, 3)
    return T


def one_fit(model: RobotModel, seed: int, samples: int, rotations: bool,
            half_range_deg: float | None = None
            ) -> tuple[IdentificationResult, RobotModel, dict[str, float], np.ndarray, float]:
    rng = np.random.default_rng(seed)
    truth, delta = true_arm(model, rng)
    T_obs_base = observation_frame(rng)
    lo, hi = model.lower, model.upper
    if half_range_deg is not None:
        half = math.radians(half_range_deg)
        lo, hi = np.maximum(lo, model.home_q - half), np.minimum(hi, model.home_q + half)
    q = rng.uniform(lo, hi, size=(samples, model.n_joints))
    T = T_obs_base @ fk(truth, q)
    p = T[:, :3, 3] + rng.normal(0.0, NOISE_M, (samples, 3))
    R = (matrix_from_rotation_vector(rng.normal(0.0, NOISE_RAD, (samples, 3))) @ T[:, :3, :3]
         if rotations else None)
    t0 = time.perf_counter()
    result = identify_kinematics(model, q, p, rotations=R)
    return result, truth, delta, T_obs_base, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--seeds", type=int, default=20)
    args = ap.parse_args()
    for name in ("arm4", "arm7"):
        model = load_robot(name)
        for rotations in (False, True):
            kind = "positions+orientations" if rotations else "positions"
            result, truth, _, T_ob, secs = one_fit(model, 1, args.samples, rotations)
            q_held = np.random.default_rng(99).uniform(model.lower, model.upper,
                                                       (500, model.n_joints))
            true_p = (T_ob @ fk(truth, q_held))[:, :3, 3]
            before = np.linalg.norm(fk(model, q_held)[:, :3, 3] - true_p, axis=1) * 1e3
            after = np.linalg.norm(result.predict(q_held)[:, :3, 3] - true_p, axis=1) * 1e3
            zs = []
            for seed in range(args.seeds):
                r, _, d, T, _ = one_fit(model, 100 + seed, args.samples, rotations)
                e = expected_corrections(r, d, T)
                zs += [(p.correction - e.get(p.name, 0.0)) / p.std for p in r.parameters]
            z = np.array(zs)
            b, a = result.residual_before, result.residual_after
            print(f"{name} {kind}, {args.samples} samples, {len(result.parameters)} parameters "
                  f"(fit {secs * 1e3:.0f} ms):")
            print(f"  held-out error vs truth  median {np.median(before):6.2f} -> "
                  f"{np.median(after):5.3f} mm, p95 {np.percentile(before, 95):6.2f} -> "
                  f"{np.percentile(after, 95):5.3f} mm")
            print(f"  residual over samples    median {b.median_mm:6.2f} -> {a.median_mm:5.2f} mm, "
                  f"max {b.max_mm:6.2f} -> {a.max_mm:5.2f} mm; condition {result.condition_number:.1f},"
                  f" sigma0 {result.sigma0:.2f}")
            print(f"  uncertainty over {args.seeds} arms: {z.size} z-scores, RMS "
                  f"{np.sqrt(np.mean(z**2)):.3f}, {100 * np.mean(np.abs(z) < 2):.1f}% within 2, "
                  f"max |z| {np.abs(z).max():.2f}")
        for half in (30, 45, 60):
            for rotations in (False, True):
                kind = "positions+orientations" if rotations else "positions"
                try:
                    r, *_ = one_fit(model, 1, args.samples, rotations, half_range_deg=half)
                except IdentificationError as err:
                    print(f"  joints within {half} deg of home, {kind}: refused: "
                          f"{str(err).splitlines()[0]}")
                    continue
                worst = max(r.parameters, key=lambda p: p.std * (1e3 if p.unit == "m"
                                                                  else 180.0 / math.pi))
                print(f"  joints within {half} deg of home, {kind}: accepted, condition "
                      f"{r.condition_number:.1f}, residual median {r.residual_after.median_mm:.2f}"
                      f" mm, largest uncertainty {worst.name} ± "
                      f"{worst.std * (1e3 if worst.unit == 'm' else 180.0 / math.pi):.2f} "
                      f"{'mm' if worst.unit == 'm' else 'deg'}")


if __name__ == "__main__":
    main()
