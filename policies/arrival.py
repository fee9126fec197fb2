"""Where a servo arm settles when told to go somewhere: an arrival model fitted to recordings.

A hobby servo's position loop stops short of its goal under load: a proportional loop sags in
proportion to the static (gravity) torque it holds, its gears' free play lets the link sit on
the loaded flank, and a deadband or a friction stop leaves small errors either way. The
encoder sits on the output shaft, so the readings show all of it: after a settled step a
recording holds the goal that was written (``command``) and the joints as read (``q``). The
forward-kinematics model of the reach task assumes ``q = command``; this module fits

    ``q_j = c_j - delta_j``,
    ``delta_j = beta_j . f_j(c) + h_j sign(beta_j . f_j(c)) + k_j sign(c_j - p_j) + b_j``

per joint ``j``, with ``f_j(c)`` the *gravity features* of joint ``j`` at the joint angles
``c``: for every frame origin ``o_k`` beyond the joint (the later joints and the tool),
``(z_j x (o_k - o_j)) . g_hat``, the torque about joint ``j``'s axis of a unit weight at
``o_k``. A static gravity torque of point masses at (or between) those origins is a positive
combination of them, so ``beta_j . f_j`` is the loop's sag (compliance times load), ``h_j``
the part of the free play taken up on the load's side, ``k_j`` the part that follows the
motion (``p``: the joints before the step; a lightly loaded joint stays where its last motion
pushed it, a friction stop short of the goal likewise), and ``b_j`` what stays (a deadband's
bias). The fit is linear least squares (the load's sign in a second pass, on the load the first
pass predicts), with priors on the coefficients (``SPREAD_BETA``, ``SPREAD_OFFSET``) so that few distinct poses
give modest terms and a joint that holds no load keeps ``beta = 0``.

Why not a neural network: the data are tens of settled steps, the physics is this linear map,
and the model must be differentiable and cheap in torch for the FK-gradient actor loss
(:meth:`ArrivalModel.torch_delta`). Joint ``j`` turns about its axis in frame ``j`` (the z
axis of a modified D-H frame, a chain robot's ``axis``); the turn moves neither the axis nor
the frame's origin.

Files: :meth:`ArrivalModel.save` / :func:`load_arrival` (JSON, ``fkdrl-arrival/1``).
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

ARRIVAL_FORMAT = "fkdrl-arrival/1"
NOISE = 2e-3
"""A-priori scatter (rad) of a settled reading about the model: a few encoder steps."""
SPREAD_BETA = 0.3
"""Prior spread of a compliance coefficient (rad per unit feature; a feature is the lever arm
in metres of a unit weight, so 0.3 is 3 deg of sag for a 0.1 m lever at this weight)."""
SPREAD_OFFSET = math.radians(1.5)
"""Prior spread of the play, follow and bias terms (rad): a degree or so, the size of a
hobby servo's free play and deadband. The priors keep a fit from few distinct poses (a reach
policy repeats its command) from explaining them with large, cancelling terms."""
MIN_SAMPLES = 8
NO_LOAD = 1e-6
"""A predicted sag below this (rad) is no load: its sign is taken as 0 (a vertical axis, or
a balanced pose), so float rounding does not pick a flank of the play."""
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
    ``residual_rad``: RMS per joint of the fit; ``samples``: steps it was fitted to."""

    robot: str
    beta: tuple[tuple[float, ...], ...]
    play: tuple[float, ...]
    follow: tuple[float, ...]
    bias: tuple[float, ...]
    residual_rad: tuple[float, ...]
    samples: int

    def delta(self, model: RobotModel, c: npt.ArrayLike, p: npt.ArrayLike) -> FloatArray:
        """How far short of ``c`` ``(..., n)`` the joints settle when they start at ``p``,
        ``(..., n)`` rad."""
        ca = np.asarray(c, dtype=np.float64)
        feats = gravity_features(model, ca)
        out = np.stack([f @ np.asarray(b) for f, b in zip(feats, self.beta, strict=True)], -1)
        return (out + np.asarray(self.play) * _load_sign(out)
                + np.asarray(self.follow) * np.sign(ca - np.asarray(p, dtype=np.float64))
                + np.asarray(self.bias))

    def arrive(self, model: RobotModel, c: npt.ArrayLike, p: npt.ArrayLike) -> FloatArray:
        """Where the joints settle when commanded ``c`` from ``p`` (rad)."""
        ca = np.asarray(c, dtype=np.float64)
        return ca - self.delta(model, ca, p)

    def torch_delta(self, model: RobotModel) -> Any:
        """A torch module ``c (..., n) -> delta (..., n)`` (float32, differentiable)."""
        from policies.arrival_torch import TorchArrival

        return TorchArrival(model, self.beta, self.play, self.follow, self.bias)

    def to_dict(self) -> dict[str, Any]:
        return {"format": ARRIVAL_FORMAT, "robot": self.robot,
                "beta": [list(b) for b in self.beta], "play": list(self.play),
                "follow": list(self.follow), "bias": list(self.bias), "residual_rad": list(self.residual_rad),
                "samples": self.samples}

    def save(self, path: str | Path) -> None:
        p = Path(path)
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=2), encoding="utf-8")
        tmp.replace(p)

    def describe(self, model: RobotModel) -> str:
        lines = [f"arrival model of {self.robot}: {self.samples} settled steps"]
        for j, name in enumerate(model.joint_names):
            lines.append(f"  {name:<12} play with the load {math.degrees(self.play[j]):+5.2f} "
                         f"deg, with the motion {math.degrees(self.follow[j]):+5.2f} deg, bias "
                         f"{math.degrees(self.bias[j]):+5.2f} deg, residual "
                         f"{math.degrees(self.residual_rad[j]):5.3f} deg")
        return "\n".join(lines)


def _ridge_fit(A: FloatArray, y: FloatArray, spreads: FloatArray) -> FloatArray:
    """MAP least squares: unit-weight residuals (in units of ``NOISE``) and a zero-mean prior
    of spread ``spreads[k]`` on coefficient ``k``; minimum norm where a column is all zero
    (the gravity features of a vertical axis)."""
    R = np.diag(NOISE / spreads)
    x, *_ = np.linalg.lstsq(np.vstack([A, R]), np.concatenate([y, np.zeros(len(spreads))]),
                            rcond=None)
    return np.asarray(x, dtype=np.float64)


def fit_arrival(model: RobotModel, command: npt.ArrayLike, q: npt.ArrayLike,
                start: npt.ArrayLike) -> ArrivalModel:
    """Fit the arrival model to settled steps: ``command`` ``(N, n)`` written goals, ``q``
    ``(N, n)`` the joints read once settled and ``start`` ``(N, n)`` the joints read before
    the step (rad). Raises :class:`ArrivalError` for too few or malformed samples."""
    C = np.asarray(command, dtype=np.float64)
    Q = np.asarray(q, dtype=np.float64)
    S = np.asarray(start, dtype=np.float64)
    n = model.n_joints
    if C.ndim != 2 or C.shape != Q.shape or C.shape != S.shape or C.shape[1] != n:
        raise ArrivalError(f"command, q and start must all be (N, {n}) arrays, got "
                           f"{C.shape}, {Q.shape} and {S.shape}")
    ok = np.all(np.isfinite(C) & np.isfinite(Q) & np.isfinite(S), axis=1)
    C, Q, S = C[ok], Q[ok], S[ok]
    if C.shape[0] < MIN_SAMPLES:
        raise ArrivalError(f"{C.shape[0]} settled steps are too few for an arrival model "
                           f"(at least {MIN_SAMPLES})")
    E = C - Q
    feats = gravity_features(model, C)
    betas, plays, follows, biases, residuals = [], [], [], [], []
    for j in range(n):
        F = feats[j]
        ones = np.ones((len(C), 1))
        motion = np.sign(C[:, j] - S[:, j])[:, None]
        m = F.shape[1]
        spreads = np.array([SPREAD_BETA] * m + [SPREAD_OFFSET] * 2)
        x = _ridge_fit(np.hstack([F, motion, ones]), E[:, j], spreads)
        load = F @ x[:-2]
        A2 = np.hstack([F, _load_sign(load)[:, None], motion, ones])
        x2 = _ridge_fit(A2, E[:, j], np.append(spreads, SPREAD_OFFSET))
        resid = E[:, j] - A2 @ x2
        betas.append(tuple(float(v) for v in x2[:-3]))
        plays.append(float(x2[-3]))
        follows.append(float(x2[-2]))
        biases.append(float(x2[-1]))
        residuals.append(float(np.sqrt(np.mean(resid**2))))
    return ArrivalModel(robot=model.name, beta=tuple(betas), play=tuple(plays),
                        follow=tuple(follows), bias=tuple(biases), residual_rad=tuple(residuals), samples=len(C))


def load_arrival(path: str | Path, model: RobotModel) -> ArrivalModel:
    """Read an arrival model written by :meth:`ArrivalModel.save`, checked against ``model``."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ArrivalError(f"{p}: not a readable arrival model ({err})") from err
    if not isinstance(data, dict) or data.get("format") != ARRIVAL_FORMAT:
        raise ArrivalError(f"{p}: not an {ARRIVAL_FORMAT} file")
    n = model.n_joints
    try:
        beta = tuple(tuple(float(v) for v in b) for b in data["beta"])
        m = ArrivalModel(robot=str(data["robot"]), beta=beta,
                         play=tuple(float(v) for v in data["play"]),
                         follow=tuple(float(v) for v in data["follow"]),
                         bias=tuple(float(v) for v in data["bias"]),
                         residual_rad=tuple(float(v) for v in data["residual_rad"]),
                         samples=int(data["samples"]))
    except (KeyError, TypeError, ValueError) as err:
        raise ArrivalError(f"{p}: malformed arrival model ({err})") from err
    if m.robot != model.name or len(m.beta) != n or any(
            len(b) != n - j for j, b in enumerate(m.beta)) or len(m.play) != n:
        raise ArrivalError(f"{p}: an arrival model of {m.robot!r} with {len(m.beta)} joints, "
                           f"not of {model.name!r} ({n} joints)")
    return m
