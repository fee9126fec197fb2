"""Identify the servo model (:mod:`policies.servo_model`) from real STS3215 pendulum recordings.

Run from the repository root::

    python bench/fit_servo.py --data DIR [--sheet XLSX] [--out policies/servos/sts3215.json]
                              [--table bench/results/fit_servo.md]

``DIR`` holds the raw runs of kscalelabs/sysid (commit 6b78737)
``data/feetech/STS_3215_12V_20250317/raw/*.json``: one STS3215 at 12 V turning a pendulum
(zero = hanging down, gravity torque ``-D sin q``), P register 4-32 (D = I = 0), five 6 s
trajectories, four repetitions of each (trajectory, load, P), 10 ms samples. The load of each
run (``mass``, ``length`` in its JSON) is looked up on the bench's setup sheet
(``Sysid_Testbench_Setup.xlsx``, read with zipfile + xml): its gravity factor ``D`` (N m) and
inertia (kg m2); a run whose load the sheet does not list is refused.

Repetitions are numbered 1-4 in the order of the timestamps in the file names, per (trajectory,
load, P). The fit (Levenberg-Marquardt on the position residuals, finite differences; the
goal delay at P 32 on a grid of physics steps and its share that falls as 1 / P on a grid, by
the residuals; the loop's feedback delay on a grid by how the 90 deg steps overshoot; each
run's steady errors and overshoots beside its samples, weighted by ``--figure-weight``) uses
repetitions 1 and 2 of every load, P and trajectory; every figure printed is from repetitions
3 and 4, replayed through the fitted model: each run's goal trace and torque switches fed to
:class:`policies.servo_model.ServoModel` at the simulator's rate (240 Hz), the model's angle
compared with the real one at the real sample times (read failures, -179.9 deg, left out).

Figures (deg, ms), per P and load, the real and the model's, each a mean over the held-out
runs: RMS of real minus model per trajectory; steady error approaching against gravity
(``up_and_down``: goal peak minus the angle 0.15 s after it) and with gravity (``up_and_down``:
angle minus goal over its last 0.1 s); onset delay (``brutal``: from the sample where the 90
deg step, up or down, appears in the goal to the first sample 0.5 deg away from where the joint
stood; mean of both steps); overshoot on the 90 deg steps, up and down. The acceptance of
issue 25 is checked at P 32 and P 16. Nothing here is tuned to the held-out repetitions. The
cost of one model step for 6 servos is timed on the machine that runs the script.

The logs carry no licence: the script reads them where they are and writes only the fitted
parameters and the figures.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
import xml.etree.ElementTree as ET
import zipfile
from collections import defaultdict
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from policies.servo_model import ServoModel, ServoParams

DT = 1.0 / 240.0
"""The simulator's physics step (``policies.world.WorldConfig.time_step``)."""
READ_FAILURE_DEG = 170.0
"""A reading this far from zero is the log's read failure (-179.9 deg), not an angle."""
TRAJECTORIES = ("up_and_down", "brutal", "sin_sin", "sin_time_square", "lift_and_drop")
RMS_LIMIT = {"up_and_down": 1.0, "brutal": 2.0, "sin_sin": 2.0, "sin_time_square": 2.0}
STEADY_LIMIT_DEG, ONSET_LIMIT_MS, OVERSHOOT_LIMIT_DEG = 0.3, 10.0, 1.0
ACCEPT_P = (32, 16)
_NS = {"m": "http://schemas.openxmlformats.org/spreadsheetml/2006/main"}

FITTED = ("duty_per_p_tick", "stall_torque", "no_load_speed", "armature", "friction_on",
          "friction_load", "friction_limp", "viscous", "friction_moving", "brake", "duty_lag_s",
          "friction_braking", "torque_max", "torque_knee", "startup_duty", "duty_knee",
          "setpoint_speed", "torque_braking")
"""The parameters the least-squares fit moves (all positive: fitted as logarithms)."""

START = ServoParams(
    name="sts3215", ticks_per_rev=4096, duty_per_p_tick=1.0e-4, stall_torque=23.0,
    no_load_speed=5.65, armature=0.02, friction_on=0.19, friction_load=0.12,
    friction_limp=0.078, viscous=0.036, friction_moving=2.0, brake=0.28, duty_lag_s=6e-5,
    friction_braking=0.74, torque_max=3.2, torque_knee=2.2, startup_duty=0.0058,
    duty_knee=2.6, sense_delay_s=3 * DT, delay_s=0.02, deadband_ticks=1.0, delay_p_s=0.0,
    setpoint_speed=7.0, torque_braking=1.5, p_gain=32, supply_v=12.0)
"""Where the fit starts: round numbers near an earlier fit of the same repetitions 1-2, before
the set point's speed and the 1 / P share of the goal delay were in the model (from the
published figures alone, armature 0.028 kg m2 and 2.94 N m, Levenberg-Marquardt settles in a
poorer local minimum).
The armature ends below the published 0.025-0.028 kg m2 (0.021)."""
DELAY_P_GRID = tuple(0.025 * k for k in range(13))
"""Shares of the goal delay that fall as 1 / P (s x P) :func:`fit_delay` tries: 0-75 ms at
P 4, 0-9.4 ms at P 32."""
SENSE_STEPS = range(0, 5)
"""Feedback delays (whole physics steps) :func:`fit_sense_delay` tries."""


@dataclass(frozen=True)
class Load:
    """One pendulum configuration of the setup sheet."""

    name: str
    mass: float
    """Disc mass (kg) as the runs' JSON give it."""
    length: float
    """Arm length (m)."""
    d: float
    """Gravity factor (N m): gravity torque ``-d sin q``."""
    inertia: float
    """Pendulum inertia about the axis (kg m2)."""


def read_sheet(path: Path) -> list[Load]:
    """The test configurations of the bench's setup sheet (name, disc mass, gravity factor,
    inertia); the arm length is in the name (``Disc_BC_150mm``)."""
    z = zipfile.ZipFile(path)
    strings = []
    if "xl/sharedStrings.xml" in z.namelist():
        root = ET.fromstring(z.read("xl/sharedStrings.xml"))
        strings = ["".join(t.text or "" for t in si.iter(f"{{{_NS['m']}}}t"))
                   for si in root.findall("m:si", _NS)]
    cells: dict[str, str] = {}
    for c in ET.fromstring(z.read("xl/worksheets/sheet1.xml")).iter(f"{{{_NS['m']}}}c"):
        v = c.find("m:v", _NS)
        if v is None or v.text is None:
            continue
        cells[c.get("r", "")] = strings[int(v.text)] if c.get("t") == "s" else v.text
    loads = []
    for ref, text in cells.items():
        m = re.fullmatch(r"Disc_[A-Z]+_(\d+)mm", text)
        if m is None or not ref.startswith("B"):
            continue
        row = ref[1:]
        loads.append(Load(text, float(cells[f"E{row}"]), int(m.group(1)) / 1000.0,
                          abs(float(cells[f"D{row}"])), float(cells[f"C{row}"])))
    if not loads:
        raise SystemExit(f"{path}: no Disc_*_NNNmm test configurations found")
    return sorted(loads, key=lambda lo: lo.d)


@dataclass
class Runs:
    """Runs of one selection as arrays ``(runs, samples)``: times (s), goals and angles
    (rad), torque on; and per run its trajectory, P, load and repetition."""

    t: np.ndarray
    goal: np.ndarray
    q: np.ndarray
    valid: np.ndarray
    torque_on: np.ndarray
    trajectory: np.ndarray
    p: np.ndarray
    load: list[Load]
    rep: np.ndarray

    def select(self, mask: np.ndarray) -> Runs:
        idx = np.flatnonzero(mask)
        return Runs(self.t[idx], self.goal[idx], self.q[idx], self.valid[idx],
                    self.torque_on[idx], self.trajectory[idx], self.p[idx],
                    [self.load[i] for i in idx], self.rep[idx])

    @property
    def d(self) -> np.ndarray:
        return np.array([lo.d for lo in self.load])

    @property
    def inertia(self) -> np.ndarray:
        return np.array([lo.inertia for lo in self.load])


def read_runs(data: Path, loads: list[Load]) -> Runs:
    """Every ``*.json`` run under ``data``, checked against the setup sheet's loads."""
    files = sorted(data.glob("*.json"))
    if not files:
        raise SystemExit(f"{data}: no *.json runs")
    rows: list[dict[str, Any]] = []
    for f in files:
        run = json.loads(f.read_text(encoding="utf-8"))
        stamp = re.search(r"(\d{4}-\d{2}-\d{2}_\d{6})", f.name)
        if stamp is None:
            raise SystemExit(f"{f.name}: no timestamp in the file name")
        match = [lo for lo in loads
                 if abs(lo.mass - run["mass"]) < 2e-3 and abs(lo.length - run["length"]) < 1e-6]
        if len(match) != 1:
            raise SystemExit(f"{f.name}: mass {run['mass']} kg at {run['length']} m is not "
                             "one test configuration of the setup sheet")
        if run["kd"] or run["ki"]:
            raise SystemExit(f"{f.name}: D {run['kd']}, I {run['ki']}: the fit assumes D = I = 0")
        e = run["entries"]
        rows.append({"stamp": stamp.group(1), "traj": run["trajectory"], "p": int(run["kp"]),
                     "load": match[0],
                     "t": [x["timestamp"] for x in e], "goal": [x["goal_position"] for x in e],
                     "q": [x["position"] for x in e],
                     "on": [bool(x["torque_enable"]) for x in e]})
    n = min(len(r["t"]) for r in rows)
    groups: dict[tuple[str, str, int], list[int]] = defaultdict(list)
    for k, r in enumerate(rows):
        groups[(r["traj"], r["load"].name, r["p"])].append(k)
    rep = np.zeros(len(rows), dtype=np.int64)
    for key, ks in groups.items():
        if len(ks) != 4:
            print(f"note: {key} has {len(ks)} repetitions", file=sys.stderr)
        for i, k in enumerate(sorted(ks, key=lambda k: rows[k]["stamp"])):
            rep[k] = i + 1
    q = np.array([r["q"][:n] for r in rows])
    return Runs(t=np.array([r["t"][:n] for r in rows]), goal=np.array([r["goal"][:n] for r in rows]),
                q=q, valid=np.abs(q) < math.radians(READ_FAILURE_DEG),
                torque_on=np.array([r["on"][:n] for r in rows]),
                trajectory=np.array([r["traj"] for r in rows]),
                p=np.array([r["p"] for r in rows]), load=[r["load"] for r in rows], rep=rep)


def simulate(params: ServoParams, runs: Runs) -> np.ndarray:
    """Each run's goal trace and torque switches replayed through the model on its pendulum;
    the model's angles ``(runs, samples)`` (rad) at the real sample times."""
    t_end = float(runs.t[:, -1].max())
    steps = math.ceil(t_end / DT) + 1
    ts = np.arange(steps) * DT
    # The goal and torque state in force at each physics step (the last sample written).
    k = np.stack([np.clip(np.searchsorted(row, ts, side="right") - 1, 0, None) for row in runs.t])
    rows = np.arange(len(runs.t))[:, None]
    goal_at, on_at = runs.goal[rows, k], runs.torque_on[rows, k]
    q0 = np.where(runs.valid[:, 0], runs.q[:, 0], runs.goal[:, 0])
    model = ServoModel(params, q0, p_gain=runs.p)
    model.command(goal_at[:, 0], on_at[:, 0])
    d, inertia = runs.d, runs.inertia
    out = np.empty((len(q0), steps))
    out[:, 0] = model.q
    for s in range(1, steps):
        if s == 1 or np.any(k[:, s] != k[:, s - 1]):
            model.command(goal_at[:, s - 1], on_at[:, s - 1])
        model.step(DT, -d * np.sin(model.q), inertia)
        out[:, s] = model.q
    # Linear interpolation between physics steps at each run's sample times.
    pos = runs.t / DT
    i0 = np.clip(np.floor(pos).astype(np.int64), 0, steps - 2)
    f = pos - i0
    return out[rows, i0] * (1 - f) + out[rows, i0 + 1] * f  # type: ignore[no-any-return]


FIGURE_WEIGHT = 0.0
"""Weight of each training run's steady errors and overshoots beside its 600 samples in
:func:`residuals` (0: the samples alone, the shipped fit). The samples alone leave the
held-out steady errors, onsets and overshoots off at 14 of the 80 cells the acceptance
checks, a weight of 30 at 9, the RMS within 0.1 deg; ``docs/reality-gap.md`` says why the
latter is not shipped."""


def residuals(params: ServoParams, runs: Runs) -> np.ndarray:
    """Real minus model (deg) at every valid sample, one flat vector; with a
    :data:`FIGURE_WEIGHT`, the steady errors of each ``up_and_down`` run and the overshoots
    of each ``brutal`` run (real minus model, deg) follow, times that weight."""
    model_q = simulate(params, runs)
    r = np.degrees(runs.q - model_q)[runs.valid]
    if FIGURE_WEIGHT == 0.0:
        return r  # type: ignore[no-any-return]
    extra = []
    for i in range(len(runs.t)):
        traj = runs.trajectory[i]
        if traj not in ("up_and_down", "brutal"):
            continue
        figure = steady_errors if traj == "up_and_down" else (
            lambda t, g, q: step_figures(t, g, q)[1:])
        real = figure(runs.t[i], runs.goal[i], _clean(runs.q[i], runs.valid[i]))
        model = figure(runs.t[i], runs.goal[i], model_q[i])
        extra += [a - b for a, b in zip(real, model, strict=True)]
    return np.concatenate([r, FIGURE_WEIGHT * np.array(extra)])


def with_values(params: ServoParams, x: np.ndarray) -> ServoParams:
    return replace(params, **{name: float(v) for name, v in zip(FITTED, np.exp(x), strict=True)})


def levenberg_marquardt(params: ServoParams, runs: Runs, iterations: int) -> ServoParams:
    """Least squares over the log of the :data:`FITTED` parameters, finite-difference
    Jacobian (steps of 2 % so that the friction stops and the tick quantisation do not make
    it noise)."""
    x = np.log([getattr(params, name) for name in FITTED])
    r = residuals(params, runs)
    cost, lam, h = float(r @ r), 1e-2, 0.02
    for it in range(iterations):
        jac = np.empty((r.size, x.size))
        for i in range(x.size):
            xi = x.copy()
            xi[i] += h
            jac[:, i] = (residuals(with_values(params, xi), runs) - r) / h
        jtj, jtr = jac.T @ jac, jac.T @ r
        improved = False
        for _ in range(6):
            # Gauss-Newton on r(x): the step that cancels r to first order, damped.
            step = -np.linalg.solve(jtj + lam * np.diag(np.diag(jtj) + 1e-9), jtr)
            trial = x + np.clip(step, -0.7, 0.7)
            r_new = residuals(with_values(params, trial), runs)
            c_new = float(r_new @ r_new)
            if c_new < cost:
                x, r, cost, lam, improved = trial, r_new, c_new, lam / 3, True
                break
            lam *= 4
        rms = math.sqrt(cost / r.size)
        print(f"  iteration {it + 1}: RMS {rms:.3f} deg, lambda {lam:.2g}", flush=True)
        if not improved:
            break
    return with_values(params, x)


def fit_delay(params: ServoParams, runs: Runs, grid_steps: range) -> ServoParams:
    """The goal delay: at P 32 on a grid of whole physics steps (the model applies writes on
    steps), and its share that falls as 1 / P, ``delay_p_s``, on :data:`DELAY_P_GRID` with
    the delay at P 32 kept (the residuals trade the two against each other: a longer delay at
    low P and a shorter one at high P fit); one at a time, twice."""

    def at(d32: float, dp: float) -> ServoParams:
        return replace(params, delay_s=max(0.0, d32 - dp / 32.0), delay_p_s=dp)

    d32, dp = params.delay_s + params.delay_p_s / 32.0, params.delay_p_s
    r = residuals(params, runs)
    best, best_cost = (d32, dp), float(r @ r)
    for _ in range(2):
        for trial in [*((k * DT, best[1]) for k in grid_steps),
                      *((best[0], v) for v in DELAY_P_GRID if v / 32.0 <= best[0])]:
            r = residuals(at(*trial), runs)
            cost = float(r @ r)
            if cost < best_cost:
                best, best_cost = trial, cost
    return at(*best)


def overshoot_cost(params: ServoParams, runs: Runs) -> float:
    """Sum of squares (deg2) of real minus model overshoot, up and down, over the ``brutal``
    runs of ``runs``: what the loop's feedback delay shows most directly."""
    steps = runs.select(runs.trajectory == "brutal")
    model_q = simulate(params, steps)
    cost = 0.0
    for i in range(len(steps.t)):
        real = _clean(steps.q[i], steps.valid[i])
        _, up_r, down_r = step_figures(steps.t[i], steps.goal[i], real)
        _, up_m, down_m = step_figures(steps.t[i], steps.goal[i], model_q[i])
        cost += (up_r - up_m) ** 2 + (down_r - down_m) ** 2
    return cost


def fit_sense_delay(params: ServoParams, runs: Runs, grid_steps: range) -> ServoParams:
    """The feedback delay on :data:`SENSE_STEPS`, each with its best goal delay: the one
    whose 90 deg steps overshoot most as the real ones do (:func:`overshoot_cost`; the
    position residuals alone prefer a longer one that rings well past the real overshoot)."""
    best, best_cost = params, math.inf
    for k in SENSE_STEPS:
        trial = fit_delay(replace(params, sense_delay_s=k * DT), runs, grid_steps)
        cost = overshoot_cost(trial, runs)
        n = max(1, 2 * int(np.sum(runs.trajectory == "brutal")))
        print(f"  feedback delay {k * DT * 1e3:.1f} ms: goal delay {trial.delay_s * 1e3:.1f} "
              f"ms + {trial.delay_p_s * 1e3:.0f} ms / P, overshoot residual {math.sqrt(cost / n):.2f} deg RMS", flush=True)
        if cost < best_cost:
            best, best_cost = trial, cost
    return best


def fit(runs: Runs, iterations: int) -> ServoParams:
    params = START
    grid = range(0, 19)
    t0 = time.monotonic()
    params = fit_delay(params, runs, grid)
    print(f"delay (start): {params.delay_s * 1e3:.1f} ms + {params.delay_p_s * 1e3:.0f} ms / P",
          flush=True)
    params = levenberg_marquardt(params, runs, iterations)
    params = fit_sense_delay(params, runs, grid)
    print(f"delay: {params.delay_s * 1e3:.1f} ms + {params.delay_p_s * 1e3:.0f} ms / P, feedback delay "
          f"{params.sense_delay_s * 1e3:.1f} ms", flush=True)
    params = levenberg_marquardt(params, runs, iterations)
    print(f"fit: {time.monotonic() - t0:.0f} s", flush=True)
    return params


# -- the figures -------------------------------------------------------------------------

def step_cost_us(params: ServoParams, joints: int = 6, steps: int = 4000) -> float:
    """Wall-clock microseconds of one :meth:`ServoModel.step` for ``joints`` servos (the
    median of 5 runs of ``steps`` steps on a pendulum each; a figure of this machine)."""
    times = []
    for _ in range(5):
        model = ServoModel(params, np.zeros(joints))
        model.command(np.full(joints, 0.5))
        d = np.linspace(0.5, 1.5, joints)
        t0 = time.perf_counter()
        for _ in range(steps):
            model.step(DT, -d * np.sin(model.q), 0.012)
        times.append((time.perf_counter() - t0) / steps * 1e6)
    return float(np.median(times))


def steady_errors(t: np.ndarray, goal: np.ndarray, q: np.ndarray) -> tuple[float, float]:
    """``up_and_down``: error (deg) approaching against gravity (goal peak minus the angle
    0.15 s after it) and with gravity (angle minus goal over the last 0.1 s)."""
    k = int(np.argmax(goal))
    j = int(np.searchsorted(t, t[k] + 0.15))
    last = t >= t[-1] - 0.1
    return (math.degrees(goal[k] - q[min(j, len(q) - 1)]),
            math.degrees(float(np.mean(q[last] - goal[last]))))


def step_figures(t: np.ndarray, goal: np.ndarray, q: np.ndarray) -> tuple[float, float, float]:
    """``brutal``: onset delay (ms, mean of the step up and down), overshoot up and down
    (deg, >= 0)."""
    half = math.radians(45.0)
    up = int(np.argmax(goal > half))
    down = up + int(np.argmax(goal[up:] < half))
    onsets = []
    for k, sign in ((up, 1.0), (down, -1.0)):
        moved = sign * (q[k:] - q[k - 1]) > math.radians(0.5)
        onsets.append((t[k + int(np.argmax(moved))] - t[k]) * 1e3 if moved.any() else math.nan)
    over_up = max(0.0, math.degrees(float(q[up:down].max() - goal[up])))
    over_down = max(0.0, math.degrees(float(goal[down] - q[down:].min())))
    return float(np.mean(onsets)), over_up, over_down


def _clean(q: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Read failures replaced by the sample before (the figures look at single samples)."""
    out = q.copy()
    for k in np.flatnonzero(~valid):
        out[k] = out[k - 1] if k else out[np.argmax(valid)]
    return out


def figures(runs: Runs, model_q: np.ndarray) -> dict[str, Any]:
    """The held-out figures per (P, load): real and model (see the module docstring)."""
    cells: dict[tuple[int, str], dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    rms: dict[tuple[int, str], list[np.ndarray]] = defaultdict(list)
    for i in range(len(runs.t)):
        key = (int(runs.p[i]), runs.load[i].name)
        cell = cells[key]
        v = runs.valid[i]
        err = np.degrees(runs.q[i] - model_q[i])[v]
        traj = str(runs.trajectory[i])
        cell[f"rms_{traj}"].append(math.sqrt(float(np.mean(err ** 2))))
        rms[(int(runs.p[i]), traj)].append(err)
        real = _clean(runs.q[i], v)
        if traj == "up_and_down":
            for who, qq in (("real", real), ("model", model_q[i])):
                a, w = steady_errors(runs.t[i], runs.goal[i], qq)
                cell[f"against_{who}"].append(a)
                cell[f"with_{who}"].append(w)
        elif traj == "brutal":
            for who, qq in (("real", real), ("model", model_q[i])):
                onset, up, down = step_figures(runs.t[i], runs.goal[i], qq)
                cell[f"onset_{who}"].append(onset)
                cell[f"over_up_{who}"].append(up)
                cell[f"over_down_{who}"].append(down)
    per_cell = {key: {name: float(np.nanmean(vals)) for name, vals in c.items()}
                for key, c in cells.items()}
    pooled = {key: math.sqrt(float(np.mean(np.concatenate(errs) ** 2)))
              for key, errs in rms.items()}
    return {"cells": per_cell, "rms": pooled}


def table(fig: dict[str, Any], loads: list[Load], ps: list[int]) -> tuple[str, bool]:
    """The acceptance table (markdown) and whether every check passed."""
    ok = True
    lines = ["RMS of real minus model (deg), held-out repetitions 3 and 4, all loads pooled:", "",
             "| P | " + " | ".join(TRAJECTORIES) + " |",
             "|---|" + "---|" * len(TRAJECTORIES)]
    for p in ps:
        row = []
        for traj in TRAJECTORIES:
            v = fig["rms"].get((p, traj), math.nan)
            mark = ""
            if p in ACCEPT_P and traj in RMS_LIMIT:
                passed = v <= RMS_LIMIT[traj]
                ok &= passed
                mark = " ok" if passed else " FAIL"
            row.append(f"{v:.2f}{mark}")
        lines.append(f"| {p} | " + " | ".join(row) + " |")
    lines += ["", f"Per load at P {' and '.join(str(p) for p in ACCEPT_P)} (real / model, means "
              "of repetitions 3 and 4): steady error against and with gravity (deg, limit "
              f"{STEADY_LIMIT_DEG}), onset delay (ms, limit {ONSET_LIMIT_MS:g}), overshoot of "
              f"the 90 deg steps up and down (deg, limit {OVERSHOOT_LIMIT_DEG:g}):", "",
              "| P | load | D (N m) | against | with | onset | overshoot up | overshoot down |",
              "|---|---|---|---|---|---|---|---|"]
    for p in ACCEPT_P:
        for lo in loads:
            c = fig["cells"].get((p, lo.name))
            if c is None:
                continue
            row = []
            for name, limit, fmt in (("against", STEADY_LIMIT_DEG, ".2f"),
                                     ("with", STEADY_LIMIT_DEG, ".2f"),
                                     ("onset", ONSET_LIMIT_MS, ".0f"),
                                     ("over_up", OVERSHOOT_LIMIT_DEG, ".2f"),
                                     ("over_down", OVERSHOOT_LIMIT_DEG, ".2f")):
                real, model = c[f"{name}_real"], c[f"{name}_model"]
                passed = abs(real - model) <= limit
                ok &= passed
                row.append(f"{real:{fmt}} / {model:{fmt}}{'' if passed else ' FAIL'}")
            lines.append(f"| {p} | {lo.name} | {lo.d:.2f} | " + " | ".join(row) + " |")
    return "\n".join(lines), ok


def main() -> None:
    global FIGURE_WEIGHT
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="folder of the raw *.json runs")
    ap.add_argument("--sheet", type=Path, default=None,
                    help="the bench's setup sheet (default: Sysid_Testbench_Setup.xlsx in "
                         "DIR or one of its parents)")
    ap.add_argument("--out", type=Path, default=Path("policies/servos/sts3215.json"))
    ap.add_argument("--table", type=Path, default=Path("bench/results/fit_servo.md"))
    ap.add_argument("--iterations", type=int, default=8, help="Levenberg-Marquardt iterations")
    ap.add_argument("--figure-weight", type=float, default=FIGURE_WEIGHT,
                    help="weight of each training run's steady errors and overshoots beside "
                         "its samples in the least squares (default %(default)g; 0: the "
                         "samples alone)")
    ap.add_argument("--no-fit", action="store_true",
                    help="only report: the parameters already in --out, replayed")
    args = ap.parse_args()
    if not (math.isfinite(args.figure_weight) and args.figure_weight >= 0):
        raise SystemExit(f"--figure-weight must be a number >= 0, got {args.figure_weight}")
    FIGURE_WEIGHT = args.figure_weight
    sheet = args.sheet
    if sheet is None:
        found = [p / "Sysid_Testbench_Setup.xlsx" for p in [args.data, *args.data.parents]
                 if (p / "Sysid_Testbench_Setup.xlsx").is_file()]
        if not found:
            raise SystemExit("no Sysid_Testbench_Setup.xlsx beside the data: give --sheet")
        sheet = found[0]
    loads = read_sheet(sheet)
    runs = read_runs(args.data, loads)
    print(f"{len(runs.t)} runs, {len(loads)} loads ({loads[0].d:.2f}-{loads[-1].d:.2f} N m), "
          f"P {sorted(set(runs.p.tolist()))}; fit on repetitions 1-2, report on 3-4", flush=True)
    train, test = runs.select(runs.rep <= 2), runs.select(runs.rep >= 3)
    if args.no_fit:
        params = ServoParams.from_dict(json.loads(args.out.read_text(encoding="utf-8"))["params"])
    else:
        params = fit(train, args.iterations)
        params = replace(params, source=(
            "bench/fit_servo.py on kscalelabs/sysid 6b78737 "
            "data/feetech/STS_3215_12V_20250317 (one STS3215, 12 V, pendulum bench), "
            "repetitions 1-2"))
    for name in ("duty_per_p_tick", *FITTED[1:], "sense_delay_s", "delay_s", "delay_p_s",
                 "deadband_ticks"):
        print(f"  {name}: {getattr(params, name):.4g}")
    print(f"  stiffness at P 32: {params.stiffness(32):.1f} N m/rad "
          f"({math.radians(1) * params.stiffness(32):.3f} N m/deg)")
    fig = figures(test, simulate(params, test))
    text, ok = table(fig, loads, sorted(set(runs.p.tolist()), reverse=True))
    cost = step_cost_us(params)
    text += (f"\n\nCost: {cost:.0f} us per physics step for 6 servos (numpy, this machine; "
             f"the 100 Hz loop runs 2.4 physics steps a tick, so {2.4 * cost / 1e3:.2f} ms "
             "of each 10 ms tick).")
    print(text)
    print("acceptance:", "all checks pass" if ok else "some checks FAIL")
    if not args.no_fit:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"params": params.as_dict()}, indent=2) + "\n",
                            encoding="utf-8")
        print(f"wrote {args.out}")
    args.table.parent.mkdir(parents=True, exist_ok=True)
    args.table.write_text(f"# bench/fit_servo.py\n\n{text}\n\nacceptance: "
                          f"{'all checks pass' if ok else 'some checks FAIL'}\n", encoding="utf-8")
    print(f"wrote {args.table}")


if __name__ == "__main__":
    main()
