"""Where a servo arm settles when told to go somewhere: an arrival model fitted to recordings.

A hobby servo's position loop stops short of its goal under load: a proportional loop sags in
proportion to the static (gravity) torque it holds, its gears' free play lets the link sit on
the loaded flank, and a deadband or a friction stop leaves small errors either way. The
encoder sits on the output shaft, so the readings show all of it: after a settled step a
recording holds the goal that was written (``command``) and the joints as read (``q``). The
forward-kinematics model of the reach task assumes ``q = command``; this module fits

    ``q_j = c_j - delta_j``,
    ``delta_j = s_j + h_j sign(s_j) + (k_j + l_j |s_j|) sign(c_j - p_j) + b_j``,
    ``s_j = beta_j . f_j(c)``

per joint ``j``, with ``f_j(c)`` the *gravity features* of joint ``j`` at the joint angles
``c``: for every frame origin ``o_k`` beyond the joint (the later joints and the tool),
``(z_j x (o_k - o_j)) . g_hat``, the torque about joint ``j``'s axis of a unit weight at
``o_k``. A static gravity torque of point masses at (or between) those origins is a positive
combination of them, so ``beta_j . f_j`` is the loop's sag (compliance times load), ``h_j``
the part of the free play taken up on the load's side, ``k_j`` the part that follows the
motion (``p``: the joints before the step; a lightly loaded joint stays where its last motion
pushed it, a friction stop short of the goal likewise), ``l_j`` the part of that stop that
grows with the load (gear friction grows with the torque the gears carry: on a real STS3215
the stop approaching against gravity is several times the one approaching with it, about
+-0.95 deg per N m about a sag of 1.5 deg per N m, ``l`` about 0.64; ``bench/fit_servo.py``),
and ``b_j`` what stays (a deadband's bias). The fit is linear least squares (the load's sign
and the load's size in the band in later passes, on the load the pass before predicts), with
priors on the coefficients (``SPREAD_BETA``, ``SPREAD_OFFSET``) so that few distinct poses
give modest terms and a joint that holds no load keeps ``beta = 0``.

A lightly loaded joint does not sit on a flank: gravity holds it there only where its torque
beats the gears' friction. Below a sag of ``t_j`` (``free``) the link stays wherever the last
motion left it within the free play, a *play operator*:

    ``q_j = clip(p_j, m_j - h_j, m_j + h_j)``, ``m_j = c_j - beta_j . f_j(c) - b_j``,

so a small reversal leaves the link where it was and a large move leaves it ``h_j`` behind
the motor. ``t_j = 0`` is the loaded model above everywhere (a heavy joint), ``FREE_ALWAYS``
the play operator everywhere (a vertical axis, a light wrist). ``t_j`` and ``h_j`` are chosen
from a grid by the fit's penalised residual, the rest by least squares on the steps each
regime predicts (an active set: which free steps were moved by the motor's flank), iterated.

What the fit is given matters as much: a step that repeats the step before (same command,
from where it settled) measures nothing new and is counted once, so that an episode whose
policy repeats its command until it times out (often one whose tool is pressed against the
table or the block, its joints held by the contact) does not outweigh the rest; and per
joint, steps the first fit cannot explain (beyond ``OUTLIER_SPREADS`` robust standard
deviations) are left out of a second.

Why not a neural network: the data are tens of settled steps, the physics is this linear map,
and the model must be differentiable and cheap in torch for the FK-gradient actor loss
(:meth:`ArrivalModel.torch_delta`). Joint ``j`` turns about its axis in frame ``j`` (the z
axis of a modified D-H frame, a chain robot's ``axis``); the turn moves neither the axis nor
the frame's origin.

Files: :meth:`ArrivalModel.save` / :func:`load_arrival` (JSON, ``fkdrl-arrival/3``; a
``fkdrl-arrival/1`` file is read as the loaded model everywhere, ``t = 0``, and a
``fkdrl-arrival/1`` or ``/2`` file with a band that does not grow with the load, ``l = 0``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from policies.kinematics import FloatArray, joint_frames
from policies.robot import RobotModel

ARRIVAL_FORMAT = "fkdrl-arrival/3"
_FORMATS = ("fkdrl-arrival/1", "fkdrl-arrival/2", ARRIVAL_FORMAT)
NOISE = 2e-3
"""A-priori scatter (rad) of a settled reading about the model: a few encoder steps."""
SPREAD_BETA = 0.3
"""Prior spread of a compliance coefficient (rad per unit feature; a feature is the lever arm
in metres of a unit weight, so 0.3 is 3 deg of sag for a 0.1 m lever at this weight)."""
SPREAD_OFFSET = math.radians(1.5)
"""Prior spread of the play, follow and bias terms (rad): a degree or so, the size of a
hobby servo's free play and deadband. The priors keep a fit from few distinct poses (a reach
policy repeats its command) from explaining them with large, cancelling terms."""
SPREAD_FOLLOW_LOAD = 1.0
"""Prior spread of the band's growth with the load (rad of stop per rad of sag): the real
STS3215's is about 0.64."""
MIN_SAMPLES = 8
NO_LOAD = 1e-6
"""A predicted sag below this (rad) is no load: its sign is taken as 0 (a vertical axis, or
a balanced pose), so float rounding does not pick a flank of the play."""
FREE_ALWAYS = math.pi
"""A ``free`` threshold above any sag (rad): the joint is always in its free play."""
PLAY_GRID = np.radians(np.arange(0.05, 1.5001, 0.05))
"""Free-play half-widths (rad) the fit tries for a joint in its free play."""
FREE_QUANTILES = (0.25, 0.5, 0.75)
"""Quantiles of the steps' predicted sags the fit tries as ``free`` thresholds, beside 0 and
``FREE_ALWAYS``."""
ACTIVE_SET_PASSES = 4
REPEAT_TOLERANCE = math.radians(0.05)
"""rad: a step whose command and start are within this of the step before's command and
settled joints repeats it (counted once)."""
OUTLIER_SPREADS = 4.0
OUTLIER_FLOOR = math.radians(0.3)
"""A step whose residual exceeds ``OUTLIER_SPREADS`` robust standard deviations (and this,
rad) is left out of the second fit."""
_G_HAT = np.array([0.0, 0.0, -1.0])


class ArrivalError(ValueError):
    """An arrival model cannot be fitted or read (the message names the file or the data)."""


def _load_sign(sag: FloatArray) -> FloatArray:
    out: FloatArray = np.where(np.abs(sag) > NO_LOAD, np.sign(sag), 0.0)
    return out


def joint_axes(model: RobotModel) -> FloatArray:
    """``(n, 3)``: each joint's axis in its own frame (``z`` of a D-H frame; a chain robot's
    ``axis``)."""
    if model.chain is not None:
        return np.asarray(model.chain_arrays()[1], dtype=np.float64)
    return np.tile([0.0, 0.0, 1.0], (model.n_joints, 1))


def gravity_features(model: RobotModel, q: npt.ArrayLike) -> list[FloatArray]:
    """Per joint ``j``: ``(..., n - j)`` torques about its axis of unit weights at the frame
    origins beyond it (see the module docstring)."""
    F = joint_frames(model, np.asarray(q, dtype=np.float64))
    n = model.n_joints
    axes = joint_axes(model)
    feats = []
    for j in range(n):
        z = F[..., j, :3, :3] @ axes[j]
        o = F[..., j, :3, 3]
        cols = [np.einsum("...i,i->...", np.cross(z, F[..., k, :3, 3] - o), _G_HAT)
                for k in range(j + 1, n + 1)]
        feats.append(np.stack(cols, axis=-1))
    return feats


@dataclass(frozen=True)
class ArrivalModel:
    """``q = c - delta(c, p)`` per joint (module docstring). ``beta[j]``: ``(n - j,)`` rad per
    unit feature; ``play[j]`` (``h_j``), ``follow[j]`` (``k_j``), ``bias[j]`` (``b_j``): rad.
    ``residual_rad``: RMS per joint of the fit; ``samples``: steps it was fitted to;
    ``free[j]`` (``t_j``): the sag (rad) below which the joint is in its free play (empty:
    never, ``t = 0`` for every joint); ``follow_load[j]`` (``l_j``): the growth of the stop
    with the load, rad per rad of sag (empty: none)."""

    robot: str
    beta: tuple[tuple[float, ...], ...]
    play: tuple[float, ...]
    follow: tuple[float, ...]
    bias: tuple[float, ...]
    residual_rad: tuple[float, ...]
    samples: int
    free: tuple[float, ...] = ()
    follow_load: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if not self.free:
            object.__setattr__(self, "free", (0.0,) * len(self.beta))
        if not self.follow_load:
            object.__setattr__(self, "follow_load", (0.0,) * len(self.beta))

    def delta(self, model: RobotModel, c: npt.ArrayLike, p: npt.ArrayLike) -> FloatArray:
        """How far short of ``c`` ``(..., n)`` the joints settle when they start at ``p``,
        ``(..., n)`` rad."""
        ca = np.asarray(c, dtype=np.float64)
        feats = gravity_features(model, ca)
        sag = np.stack([f @ np.asarray(b) for f, b in zip(feats, self.beta, strict=True)], -1)
        return _delta(sag, ca - np.asarray(p, dtype=np.float64), np.asarray(self.play),
                      np.asarray(self.follow), np.asarray(self.bias), np.asarray(self.free),
                      np.asarray(self.follow_load))

    def arrive(self, model: RobotModel, c: npt.ArrayLike, p: npt.ArrayLike) -> FloatArray:
        """Where the joints settle when commanded ``c`` from ``p`` (rad)."""
        ca = np.asarray(c, dtype=np.float64)
        return ca - self.delta(model, ca, p)

    def torch_delta(self, model: RobotModel) -> Any:
        """A torch module ``c (..., n) -> delta (..., n)`` (float32, differentiable)."""
        from policies.arrival_torch import TorchArrival

        return TorchArrival(model, self.beta, self.play, self.follow, self.bias, self.free,
                            self.follow_load)

    def to_dict(self) -> dict[str, Any]:
        return {"format": ARRIVAL_FORMAT, "robot": self.robot,
                "beta": [list(b) for b in self.beta], "play": list(self.play),
                "follow": list(self.follow), "bias": list(self.bias), "free": list(self.free),
                "follow_load": list(self.follow_load),
                "residual_rad": list(self.residual_rad), "samples": self.samples}

    def save(self, path: str | Path) -> None:
        p = Path(path)
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=2), encoding="utf-8")
        tmp.replace(p)

    def describe(self, model: RobotModel) -> str:
        lines = [f"arrival model of {self.robot}: {self.samples} settled steps"]
        for j, name in enumerate(model.joint_names):
            t = self.free[j]
            regime = ("always free" if t >= FREE_ALWAYS else "loaded" if t <= 0.0
                      else f"free below a sag of {math.degrees(t):.2f} deg")
            lines.append(f"  {name:<12} play with the load {math.degrees(self.play[j]):+5.2f} "
                         f"deg, with the motion {math.degrees(self.follow[j]):+5.2f} deg "
                         f"{self.follow_load[j]:+5.2f} x sag, bias "
                         f"{math.degrees(self.bias[j]):+5.2f} deg ({regime}), residual "
                         f"{math.degrees(self.residual_rad[j]):5.3f} deg")
        return "\n".join(lines)


def _delta(sag: FloatArray, move: FloatArray, play: FloatArray, follow: FloatArray,
           bias: FloatArray, free: FloatArray, follow_load: FloatArray | float = 0.0
           ) -> FloatArray:
    """The model's ``delta`` from the predicted sag and the commanded move ``c - p``: the
    loaded model where ``|sag| >= free``, else the play operator (module docstring)."""
    loaded = (sag + play * _load_sign(sag) + (follow + follow_load * np.abs(sag)) * np.sign(move)
              + bias)
    h = np.abs(play)
    return np.where(np.abs(sag) < free, np.clip(move, sag + bias - h, sag + bias + h), loaded)


def _ridge_fit(A: FloatArray, y: FloatArray, spreads: FloatArray) -> FloatArray:
    """MAP least squares: unit-weight residuals (in units of ``NOISE``) and a zero-mean prior
    of spread ``spreads[k]`` on coefficient ``k``; minimum norm where a column is all zero
    (the gravity features of a vertical axis)."""
    R = np.diag(NOISE / spreads)
    x, *_ = np.linalg.lstsq(np.vstack([A, R]), np.concatenate([y, np.zeros(len(spreads))]),
                            rcond=None)
    return np.asarray(x, dtype=np.float64)


def fit_arrival(model: RobotModel, command: npt.ArrayLike, q: npt.ArrayLike,
                start: npt.ArrayLike, *, free_play: bool = True,
                robust: bool = True) -> ArrivalModel:
    """Fit the arrival model to settled steps: ``command`` ``(N, n)`` written goals, ``q``
    ``(N, n)`` the joints read once settled and ``start`` ``(N, n)`` the joints read before
    the step (rad). ``free_play=False``: the loaded model everywhere (``t = 0``);
    ``robust=False``: every step weighs alike (repeats and outliers kept). Raises
    :class:`ArrivalError` for too few or malformed samples."""
    C = np.asarray(command, dtype=np.float64)
    Q = np.asarray(q, dtype=np.float64)
    S = np.asarray(start, dtype=np.float64)
    n = model.n_joints
    if C.ndim != 2 or C.shape != Q.shape or C.shape != S.shape or C.shape[1] != n:
        raise ArrivalError(f"command, q and start must all be (N, {n}) arrays, got "
                           f"{C.shape}, {Q.shape} and {S.shape}")
    ok = np.all(np.isfinite(C) & np.isfinite(Q) & np.isfinite(S), axis=1)
    C, Q, S = C[ok], Q[ok], S[ok]
    if robust:
        keep = ~_repeats(C, Q, S)
        C, Q, S = C[keep], Q[keep], S[keep]
    if C.shape[0] < MIN_SAMPLES:
        raise ArrivalError(f"{C.shape[0]} settled steps (repeated commands counted once) are "
                           f"too few for an arrival model (at least {MIN_SAMPLES})")
    feats = gravity_features(model, C)
    E, M = C - Q, C - S
    fits = [_fit_joint(feats[j], E[:, j], M[:, j], free_play) for j in range(n)]
    # Robust: steps the model cannot explain (a link pressed against something, a stall)
    # are left out of a second fit.
    for j, f in enumerate(fits if robust else ()):
        r = E[:, j] - _delta(feats[j] @ np.asarray(f.beta), M[:, j],
                             *(np.asarray(v) for v in (f.play, f.follow, f.bias, f.free,
                                                       f.follow_load)))
        spread = 1.4826 * float(np.median(np.abs(r - np.median(r))))
        inlier = np.abs(r) <= max(OUTLIER_SPREADS * spread, OUTLIER_FLOOR)
        if not inlier.all() and inlier.sum() >= MIN_SAMPLES:
            fits[j] = _fit_joint(feats[j][inlier], E[inlier, j], M[inlier, j], free_play)
    return ArrivalModel(robot=model.name, beta=tuple(f.beta for f in fits),
                        play=tuple(f.play for f in fits), follow=tuple(f.follow for f in fits),
                        bias=tuple(f.bias for f in fits),
                        residual_rad=tuple(f.residual for f in fits), samples=len(C),
                        free=tuple(f.free for f in fits),
                        follow_load=tuple(f.follow_load for f in fits))


def _repeats(C: FloatArray, Q: FloatArray, S: FloatArray) -> npt.NDArray[np.bool_]:
    """Steps that command what the step before commanded, starting where it settled: the
    same settled state measured again (a policy that repeats its command until the episode
    times out would otherwise weigh that one pose many times over)."""
    out = np.zeros(len(C), dtype=bool)
    if len(C) > 1:
        out[1:] = ((np.max(np.abs(C[1:] - C[:-1]), axis=1) < REPEAT_TOLERANCE)
                   & (np.max(np.abs(S[1:] - Q[:-1]), axis=1) < REPEAT_TOLERANCE))
    return out


@dataclass(frozen=True)
class _JointFit:
    beta: tuple[float, ...]
    play: float
    follow: float
    bias: float
    free: float
    residual: float
    cost: float
    follow_load: float = 0.0


def _penalised(resid: FloatArray, x: FloatArray, spreads: FloatArray) -> float:
    return float(np.sum((resid / NOISE) ** 2) + np.sum((x / spreads) ** 2))


def _fit_joint(F: FloatArray, e: FloatArray, move: FloatArray, free_play: bool) -> _JointFit:
    """One joint's terms from its gravity features ``F`` ``(N, m)``, its shortfalls ``e =
    c - q`` and commanded moves ``c - p`` (rad): the loaded model, then every ``(free, play)``
    of the grid, the least penalised residual kept."""
    m = F.shape[1]
    ones = np.ones((len(e), 1))
    motion = np.sign(move)[:, None]
    spreads = np.array([SPREAD_BETA] * m + [SPREAD_OFFSET] * 2)
    x = _ridge_fit(np.hstack([F, motion, ones]), e, spreads)
    sag0 = F @ x[:-2]
    # The load's sign and the band's growth with the load, on the sag the pass before
    # predicts (twice: the first pass has no growing band to explain the steps with).
    spreads2 = np.array([SPREAD_BETA] * m + [SPREAD_OFFSET] * 3 + [SPREAD_FOLLOW_LOAD])
    for _ in range(2):
        A2 = np.hstack([F, _load_sign(sag0)[:, None], motion, ones,
                        motion * np.abs(sag0)[:, None]])
        x2 = _ridge_fit(A2, e, spreads2)
        sag0 = F @ x2[:m]
    resid = e - A2 @ x2
    best = _JointFit(tuple(float(v) for v in x2[:m]), float(x2[m]), float(x2[m + 1]),
                     float(x2[m + 2]), 0.0, float(np.sqrt(np.mean(resid**2))),
                     _penalised(resid, x2, spreads2), float(x2[m + 3]))
    if not free_play:
        return best
    levels = np.quantile(np.abs(sag0), FREE_QUANTILES) if m else np.zeros(0)
    thresholds = sorted({float(t) for t in levels if t > NO_LOAD} | {FREE_ALWAYS})
    for t in thresholds:  # beta, follow and bias fitted; the play is the grid's
        for h in PLAY_GRID:
            fit = _fit_free(F, e, move, sag0, t, float(h), spreads)
            if fit.cost < best.cost:
                best = fit
    return best


def _fit_free(F: FloatArray, e: FloatArray, move: FloatArray, sag: FloatArray, t: float,
              h: float, spreads: FloatArray) -> _JointFit:
    """The fit at threshold ``t`` and play ``h``: the loaded steps' rows as in the loaded
    model with ``h`` fixed; a free step whose start lay outside the play band about the motor
    (clipped) is a row ``delta = sag + b +- h``, one inside it (the link stays) fits nothing.
    Which is which follows the fit: recomputed ``ACTIVE_SET_PASSES`` times."""
    m = F.shape[1]
    motion = np.sign(move)
    zero = np.zeros(len(e))
    spreads = np.append(spreads, SPREAD_FOLLOW_LOAD)
    x = np.zeros(m + 3)  # beta, follow, bias, follow_load
    for _ in range(ACTIVE_SET_PASSES):
        free = np.abs(sag) < t
        centre = sag + x[m + 1]
        side = np.where(move > centre + h, 1.0, np.where(move < centre - h, -1.0, 0.0))
        rows = ~free | (side != 0)
        offset = np.where(free, h * side, h * _load_sign(sag))
        A = np.hstack([F, np.where(free, zero, motion)[:, None], np.ones((len(e), 1)),
                       np.where(free, zero, motion * np.abs(sag))[:, None]])
        x = _ridge_fit(A[rows], (e - offset)[rows], spreads)
        sag = F @ x[:m]
    beta, k, b, kl = x[:m], x[m], x[m + 1], x[m + 2]
    resid = e - _delta(sag, move, *(np.asarray(v) for v in (h, k, b, t, kl)))
    cost = _penalised(resid, x, spreads) + (h / SPREAD_OFFSET) ** 2
    return _JointFit(tuple(float(v) for v in beta), h, float(k), float(b), t,
                     float(np.sqrt(np.mean(resid**2))), cost, float(kl))


def load_arrival(path: str | Path, model: RobotModel) -> ArrivalModel:
    """Read an arrival model written by :meth:`ArrivalModel.save`, checked against ``model``."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ArrivalError(f"{p}: not a readable arrival model ({err})") from err
    if not isinstance(data, dict) or data.get("format") not in _FORMATS:
        raise ArrivalError(f"{p}: not an {ARRIVAL_FORMAT} file")
    n = model.n_joints
    try:
        beta = tuple(tuple(float(v) for v in b) for b in data["beta"])
        m = ArrivalModel(robot=str(data["robot"]), beta=beta,
                         play=tuple(float(v) for v in data["play"]),
                         follow=tuple(float(v) for v in data["follow"]),
                         bias=tuple(float(v) for v in data["bias"]),
                         residual_rad=tuple(float(v) for v in data["residual_rad"]),
                         samples=int(data["samples"]),
                         free=tuple(float(v) for v in data.get("free", ())),
                         follow_load=tuple(float(v) for v in data.get("follow_load", ())))
    except (KeyError, TypeError, ValueError) as err:
        raise ArrivalError(f"{p}: malformed arrival model ({err})") from err
    if m.robot != model.name or len(m.beta) != n or any(
            len(b) != n - j for j, b in enumerate(m.beta)) or len(m.play) != n \
            or len(m.free) != n or len(m.follow_load) != n:
        raise ArrivalError(f"{p}: an arrival model of {m.robot!r} with {len(m.beta)} joints, "
                           f"not of {model.name!r} ({n} joints)")
    return m
