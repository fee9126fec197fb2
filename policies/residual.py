"""A residual head on the actor, fitted to what the recorded episodes missed.

A policy trained in the forward-kinematics model is a one-shot map from target to joints; on
a built arm (zero offsets, link lengths, sag, free play) its command lands a few millimetres
to a centimetre off, and it repeats the command. The recordings say by how much: after each
recorded step the judge measured the tool (the camera's tool pose, or the forward kinematics
of the readings), and one damped-least-squares step from there
(:func:`policies.closed_loop.dls_steps`, the runner's ``--correction dls``) estimates the
command that would have put the tool on the target,

    c*_k = c_k + dls(J(q_k), g - y_k)

with ``c_k`` the command written, ``q_k`` the measured joints after the step, ``y_k`` the
judged tool pose and ``g`` the goal. Per episode the estimates are averaged, weighed by how
close their step came (the linearisation's error grows with the miss; the camera's noise is
the floor). The difference between that command and the actor's own for the episode's
first observation is what the actor misses on this arm at that target. The head is a
function of the goal alone, smooth and small,

    r(g) = clip(W phi(g), -bound, bound),    phi(g) = [1, (p_g - centre) / scale]

(rad per joint; ``p_g`` the goal's position, m), fitted by weighted least squares with a
Gaussian prior at zero on every coefficient (:class:`ResidualPrior`), so that a few episodes
give a near-constant correction and more of them its slopes over the workspace. No
kinematics are identified: the robot file's Jacobian turns the judged miss into joints.

The exported policy adds it to the actor's action (:mod:`policies.residual_torch`) in the
same ONNX graph. This module is numpy; the fit and its file (``residual.json`` in a run)
are data.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from policies.closed_loop import Correction, dls_steps, measured_poses
from policies.episodes import RecordingError, episode_tables, episode_transitions
from policies.kinematics import FloatArray
from policies.task import ReachTask

RESIDUAL_FILE = "residual.json"
RESIDUAL_FORMAT = "fkdrl-residual/1"
JUDGES = ("fk", "camera")


class ResidualError(ValueError):
    """A residual head cannot be fitted or read (the message names the file or setting)."""


@dataclass(frozen=True)
class ResidualPrior:
    """The fit's prior and noise (rad). ``bias``: prior standard deviation of the constant
    term per joint; ``slope``: of each linear term per ``scale`` of goal position; ``noise``:
    standard deviation of one episode's estimate (about the camera's 0.5 mm over a 0.2 m
    lever); ``bound``: the most the head adds to any joint; ``floor_m``/``lever``: an
    estimate from a step whose judged miss was ``e`` m weighs ``1 / (floor_m^2 + (lever
    e)^2)`` (the linearised step's error grows with the miss)."""

    bias: float = 0.05
    slope: float = 0.03
    noise: float = 0.003
    bound: float = 0.1
    floor_m: float = 5e-4
    lever: float = 0.1

    def __post_init__(self) -> None:
        for name in ("bias", "slope", "noise", "bound", "floor_m"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and np.isfinite(v) and v > 0):
                raise ResidualError(f"residual prior {name}={v!r}: expected a positive number")
        if not (np.isfinite(self.lever) and self.lever >= 0):
            raise ResidualError(f"residual prior lever={self.lever!r}: expected >= 0")


@dataclass(frozen=True)
class ResidualSamples:
    """One row per recorded episode with a judged step: ``obs0`` ``(E, n + 12)`` the
    episode's first observation (the planning model's FK), ``goal`` ``(E, 6)``, ``command``
    ``(E, n)`` rad the estimated command that reaches the goal, ``miss_m`` ``(E,)`` the
    judged position miss of the episode's closest step, ``steps`` how many judged steps were
    used."""

    obs0: FloatArray
    goal: FloatArray
    command: FloatArray
    miss_m: FloatArray
    steps: int

    def __len__(self) -> int:
        return len(self.goal)


def residual_samples(task: ReachTask, recordings: Sequence[str | Path], judge: str = "camera",
                     correction: Correction | None = None,
                     prior: ResidualPrior | None = None) -> ResidualSamples:
    """The per-episode estimates of the module docstring from ``recordings`` (read only),
    judged by ``judge``: ``camera`` uses the steps where the camera saw the tool within the
    correction's gate of the readings' forward kinematics, ``fk`` every step (it sees the
    readings' sag and free play, not a zero offset or a link's length)."""
    if judge not in JUDGES:
        raise ResidualError(f"judge must be one of {list(JUDGES)}, got {judge!r}")
    corr = correction or Correction()
    prior = prior or ResidualPrior()
    n = task.n
    model = task.model
    rows: dict[str, list[Any]] = {"obs0": [], "goal": [], "command": [], "miss_m": []}
    used = 0
    for directory in recordings:
        try:
            tables = list(episode_tables(directory, robot=model.name, strict=True))
        except RecordingError as err:
            raise ResidualError(str(err)) from err
        for e, table in tables:
            tr = episode_transitions(table, e.status)
            if not len(tr):
                continue
            q_next = tr.next_obs[:, :n]
            goal = tr.obs[:, n + 6:]
            if judge == "camera":
                pose, seen = measured_poses(model, q_next, tr.next_p_obs, corr.camera_gate)
            else:
                pose, seen = task.tool_pose(q_next), np.ones(len(tr), bool)
            if not seen.any():
                continue
            est = tr.command[seen] + dls_steps(model, corr, q_next[seen], goal[seen], pose[seen],
                                               task.config.rot_weight)
            miss = np.linalg.norm(goal[seen, :3] - pose[seen, :3], axis=-1)
            w = 1.0 / (prior.floor_m ** 2 + (prior.lever * miss) ** 2)
            q0 = tr.obs[0, :n]
            rows["obs0"].append(task.observation(q0, goal[0]))
            rows["goal"].append(goal[0])
            rows["command"].append(np.clip((w[:, None] * est).sum(0) / w.sum(),
                                           task.lower, task.upper))
            rows["miss_m"].append(float(miss.min()))
            used += int(seen.sum())
    if not rows["goal"]:
        raise ResidualError(
            f"no recorded step judged by {judge!r} in "
            f"{', '.join(repr(str(d)) for d in recordings)}"
            + (" (the camera never saw the tool marker)" if judge == "camera" else ""))
    return ResidualSamples(obs0=np.asarray(rows["obs0"]), goal=np.asarray(rows["goal"]),
                           command=np.asarray(rows["command"]),
                           miss_m=np.asarray(rows["miss_m"]), steps=used)


@dataclass(frozen=True)
class Residual:
    """``r(g) = clip(weights @ [1, (p_g - centre) / scale], -bound, bound)`` rad per joint
    (``weights`` ``(n, 4)``; ``centre`` m, ``scale`` m)."""

    weights: tuple[tuple[float, ...], ...]
    centre: tuple[float, float, float]
    scale: float
    bound: float
    fit: dict[str, Any]

    @property
    def n(self) -> int:
        return len(self.weights)

    def features(self, goal: npt.ArrayLike) -> FloatArray:
        g = np.asarray(goal, dtype=np.float64)
        x = (g[..., :3] - np.asarray(self.centre)) / self.scale
        return np.concatenate([np.ones((*x.shape[:-1], 1)), x], axis=-1)

    def __call__(self, goal: npt.ArrayLike) -> FloatArray:
        """``(..., n)`` rad for goals ``(..., 6)``."""
        out: FloatArray = np.clip(self.features(goal) @ np.asarray(self.weights).T,
                                  -self.bound, self.bound)
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"format": RESIDUAL_FORMAT, "weights": [list(w) for w in self.weights],
                "centre": list(self.centre), "scale": self.scale, "bound": self.bound,
                "fit": self.fit}

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2), encoding="utf-8")

    @staticmethod
    def load(path: str | Path, n: int | None = None) -> Residual:
        """Read ``residual.json``; refuse one of another format, or of ``n`` joints other
        than the robot's, naming the field."""
        from policies.jsonfile import read_json

        try:
            data = read_json(Path(path))
        except (OSError, ValueError) as err:
            raise ResidualError(f"{path}: not readable ({err})") from err
        if not isinstance(data, dict) or data.get("format") != RESIDUAL_FORMAT:
            raise ResidualError(f"{path}: not a {RESIDUAL_FORMAT} file (format)")
        try:
            weights = tuple(tuple(float(v) for v in row) for row in data["weights"])
            centre = tuple(float(v) for v in data["centre"])
            scale, bound = float(data["scale"]), float(data["bound"])
        except (KeyError, TypeError, ValueError) as err:
            raise ResidualError(f"{path}: field {err} missing or not numbers") from err
        if not weights or any(len(w) != 4 for w in weights):
            raise ResidualError(f"{path}: weights must be n rows of 4, got "
                                f"{[len(w) for w in weights]}")
        if n is not None and len(weights) != n:
            raise ResidualError(f"{path}: weights are for {len(weights)} joints; the robot "
                                f"has {n}")
        if len(centre) != 3 or not scale > 0 or not bound > 0 or not all(
                np.isfinite(v) for row in weights for v in row):
            raise ResidualError(f"{path}: centre (3 m), scale (> 0), bound (> 0) or weights "
                                "(finite) out of range")
        return Residual(weights, (centre[0], centre[1], centre[2]), scale, bound,
                        dict(data.get("fit") or {}))


def workspace_frame(task: ReachTask) -> tuple[tuple[float, float, float], float]:
    """The centre (m) and scale (m) of the goal features: the block workspace's middle at
    the tool's height over a block, and half its larger side."""
    m = task.model
    ws = m.workspace
    centre = (sum(ws.x) / 2, sum(ws.y) / 2, m.table_height + m.target.tip_height)
    scale = max(ws.x[1] - ws.x[0], ws.y[1] - ws.y[0]) / 2
    return (float(centre[0]), float(centre[1]), float(centre[2])), float(scale)


def fit_residual(task: ReachTask, actor: Callable[[FloatArray], FloatArray],
                 samples: ResidualSamples, prior: ResidualPrior | None = None) -> Residual:
    """The head of the module docstring: per joint, the MAP linear map from the goal
    features to ``samples.command - actor(samples.obs0)`` (``actor``: observations ``(E, n +
    12)`` -> joint targets ``(E, n)`` rad, the actor the head goes on)."""
    p = prior or ResidualPrior()
    if not len(samples):
        raise ResidualError("no episode to fit the residual head to")
    centre, scale = workspace_frame(task)
    target = samples.command - np.asarray(actor(samples.obs0), dtype=np.float64)
    probe = Residual(tuple((0.0,) * 4 for _ in range(task.n)), centre, scale, p.bound, {})
    phi = probe.features(samples.goal)  # (E, 4)
    prec = np.diag(1.0 / np.array([p.bias, p.slope, p.slope, p.slope]) ** 2)
    A = phi.T @ phi / p.noise ** 2 + prec
    W = np.linalg.solve(A, phi.T @ target / p.noise ** 2).T  # (n, 4)
    fitted = Residual(tuple(tuple(float(v) for v in row) for row in W), centre, scale,
                      p.bound, {})
    left = target - fitted(samples.goal)
    fit = {"episodes": len(samples), "steps": samples.steps,
           "miss_mm_median": float(np.median(samples.miss_m) * 1e3),
           "target_rms_deg": [float(v) for v in np.degrees(np.sqrt((target ** 2).mean(0)))],
           "left_rms_deg": [float(v) for v in np.degrees(np.sqrt((left ** 2).mean(0)))],
           "prior": {"bias": p.bias, "slope": p.slope, "noise": p.noise, "bound": p.bound}}
    return Residual(fitted.weights, centre, scale, p.bound, fit)
