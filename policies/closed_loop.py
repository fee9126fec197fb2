"""Closed-loop correction of a policy's command from what the arm did.

A reach policy trained in the forward-kinematics model is a one-shot map from target to
joints: in training its first step always lands, so on a built arm whose joints settle short
(sag under load, the gears' free play, a friction band) or whose zero and links differ from
the robot file, it commands the same joints step after step and the episode runs out beside
the block (docs/finetune.md). A correction closes the loop: after each step it measures where
the tool got to and moves the command by what is left,

    c_{k+1} = c_k + clip(gain * (J^T J + damping I)^-1 J^T r_k, -max_step, max_step)

with ``c_k`` the command the servos were given, ``J`` the tool's pose Jacobian of the robot
file at the measured joints (:func:`policies.ik.pose_jacobian`) and ``r_k`` the pose residual
from the measured tool pose to the goal (:func:`policies.ik.pose_residual`, position in m and
rotation weighted by the task's ``rot_weight``). Adding the step to the *command*, not to the
reading, is what removes a steady miss: a joint that settles 0.8 deg short of its command is
commanded 0.8 deg further (an integrator, one step per MDP step).

The measured tool pose is the camera's (the tool marker) where it saw the tool this step and
its observation lies within ``camera_gate`` of the forward kinematics of the readings (a
misdetection is not followed). Only the camera sees what the joint readings cannot show (a
servo's zero offset, a link's length); the readings show the rest, since the STS3215's
encoder sits on the output shaft. Where the camera did not see the tool (a pose at which the
marker is hidden or its outline not found), the forward kinematics of the readings is moved
by the *carried* offset: the camera's pose less the forward kinematics at the last
observation it was followed (:class:`CameraOffset`; position in the base frame, rotation
``R_obs R_fk^T``), so that the zero offsets and link errors it saw stay corrected. The gap
changes slowly with the pose: on the worn-x2 SO-101 and arm4 mocks it was the truth's to
2.4-2.8 mm of pose distance (median; 8.7 mm at most) carried from the step before, the
readings' forward kinematics alone 10-16 mm. Before the camera has seen the tool at all, the
forward kinematics of the readings is followed.

When the camera judges, an episode that is corrected ends on a success only where the
observed pose lies within the task's ``eps`` *less a margin* for the camera's own error
(:meth:`Correction.judged_success`): the marker's pose is off the true tool by 0.4-0.6 mm
median and 1-2 mm at the 90th percentile in position, and 0.1-0.3 degrees in orientation
(0.2-0.5 mm of the pose distance at 0.1 m/rad; docs/reality-gap.md), so a step judged just
inside ``eps`` is often just outside it. A step judged inside ``eps`` but not inside
``eps - margin`` is corrected again rather than accepted: the correction aims at the goal, not
at the edge of ``eps``, and a correction that a joint's free play swallowed for a step is
carried by the integrator into the next. The episode's last step, with nothing left to
correct, is judged by ``eps`` alone. Without a correction a further step repeats the
command, so the judge stays the task's.

This is classical closed-loop inverse kinematics (damped least squares), the baseline a
learnt closed-loop policy has to beat. It is pure numpy: the on-robot path runs it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np
import numpy.typing as npt

from policies.ik import pose_jacobian, pose_residual
from policies.kinematics import (
    DEFAULT_ROT_WEIGHT,
    FloatArray,
    euler_from_matrix,
    fk,
    matrix_from_euler,
    pose_from_transform,
)
from policies.robot import RobotModel

CORRECTIONS = ("none", "dls")
"""``none``: the policy's command every step; ``dls``: the policy's first command, then the
damped-least-squares correction of the module docstring."""

Source = Literal["camera", "carried", "fk"]


class CorrectionError(ValueError):
    """A correction setting out of range; the message names it."""


@dataclass(frozen=True)
class Correction:
    """How the command is corrected after each step (units: m, rad).

    ``damping`` (m^2) keeps a step finite near a singular pose (about 3 mm of reach);
    ``gain`` is the share of the measured miss corrected per step; ``max_step`` bounds any
    joint's correction per step; ``camera_gate`` is how far an observed tool position may lie
    from the forward kinematics of the readings and still be followed (a worn arm's
    departures stay within a centimetre; a misdetection is further); ``margin`` (m of pose
    distance) is how far inside ``eps`` the camera must see the tool before a corrected
    episode ends (:meth:`judged_success`; the default is the marker's 90th-percentile pose
    error, about 1.5 mm of position and 0.5 mm of orientation; 0 judges by ``eps``)."""

    mode: Literal["none", "dls"] = "dls"
    gain: float = 1.0
    damping: float = 1e-5
    max_step: float = 0.1
    camera_gate: float = 0.02
    margin: float = 0.002

    RANGES: ClassVar[dict[str, tuple[float, float]]] = {
        "gain": (0.0, 1.5), "damping": (0.0, 1.0), "max_step": (0.0, 1.0),
        "camera_gate": (0.0, 0.2), "margin": (0.0, 0.01)}
    ZERO_ALLOWED: ClassVar[tuple[str, ...]] = ("damping", "margin")

    def __post_init__(self) -> None:
        if self.mode not in CORRECTIONS:
            raise CorrectionError(f"correction {self.mode!r}: choose one of {list(CORRECTIONS)}")
        for name, (lo, hi) in self.RANGES.items():
            v = getattr(self, name)
            if not (isinstance(v, int | float) and lo < v <= hi) and not (
                    name in self.ZERO_ALLOWED and v == 0.0):
                low = "0 <=" if name in self.ZERO_ALLOWED else f"{lo} <"
                raise CorrectionError(f"correction {name}={v!r}: expected {low} value <= {hi}")

    @property
    def active(self) -> bool:
        return self.mode != "none"

    def judged_success(self, d: float, eps: float, last_step: bool) -> bool:
        """Whether a step the camera judged at pose distance ``d`` (m-equivalent) from the
        goal ends the episode as a success: ``d < eps - margin`` while the correction can
        still act, ``d < eps`` at the episode's last step or without a correction (module
        docstring). Raises :class:`CorrectionError` for a margin that leaves nothing of
        ``eps``."""
        if not self.active or last_step:
            return d < eps
        if self.margin >= eps:
            raise CorrectionError(f"correction margin={self.margin!r}: must be below the "
                                  f"task's eps={eps!r}")
        return d < eps - self.margin


@dataclass(frozen=True)
class CameraOffset:
    """The camera's tool pose less the forward kinematics of the readings at one observation:
    ``position`` ``(3,)`` m in the base frame and ``rotation`` ``(3, 3)`` (``R_obs R_fk^T``,
    base frame), carried to the steps the camera does not see (module docstring)."""

    position: FloatArray
    rotation: FloatArray

    @classmethod
    def between(cls, model: RobotModel, q_meas: npt.ArrayLike,
                observed: npt.ArrayLike) -> CameraOffset:
        """The offset of an observed pose ``(6,)`` (the one :func:`measured_pose` followed)
        from the forward kinematics of ``q_meas``."""
        T = fk(model, np.asarray(q_meas, dtype=np.float64))
        p = np.asarray(observed, dtype=np.float64)
        return cls(p[:3] - T[:3, 3], matrix_from_euler(p[3:]) @ T[:3, :3].T)

    def apply(self, model: RobotModel, q_meas: npt.ArrayLike) -> FloatArray:
        """The forward kinematics of ``q_meas`` moved by this offset, a pose ``(6,)``."""
        T = fk(model, np.asarray(q_meas, dtype=np.float64))
        return np.concatenate([T[:3, 3] + self.position,
                               euler_from_matrix(self.rotation @ T[:3, :3])])


def measured_pose(model: RobotModel, q_meas: npt.ArrayLike, observed: npt.ArrayLike | None,
                  gate: float, carried: CameraOffset | None = None
                  ) -> tuple[FloatArray, Source]:
    """The tool pose a correction follows: the camera's ``observed`` pose (``(6,)``; its
    rotation, where unknown (NaN), from the readings) where it lies within ``gate`` m of the
    forward kinematics of ``q_meas``; else that forward kinematics moved by the ``carried``
    offset of the last observation followed; else that forward kinematics alone; and which
    it was."""
    p_fk = pose_from_transform(fk(model, np.asarray(q_meas, dtype=np.float64)))
    fallback: tuple[FloatArray, Source] = (
        (p_fk, "fk") if carried is None else (carried.apply(model, q_meas), "carried"))
    if observed is None:
        return fallback
    p = np.asarray(observed, dtype=np.float64).copy()
    if p.shape != (6,) or not np.isfinite(p[:3]).all():
        return fallback
    if not np.isfinite(p[3:]).all():
        p[3:] = p_fk[3:]
    if float(np.linalg.norm(p[:3] - p_fk[:3])) > gate:
        return fallback
    return p, "camera"


def correct(model: RobotModel, correction: Correction, command: npt.ArrayLike,
            q_meas: npt.ArrayLike, goal: npt.ArrayLike, pose: npt.ArrayLike,
            rot_weight: float = DEFAULT_ROT_WEIGHT) -> FloatArray:
    """The next command (``(n,)`` rad, within the joint limits): ``command`` (the one the
    servos were given) moved by the damped-least-squares step from the measured tool
    ``pose`` to ``goal`` at the measured joints ``q_meas`` (module docstring)."""
    c = np.asarray(command, dtype=np.float64)
    if not correction.active:
        return c.copy()
    q = np.asarray(q_meas, dtype=np.float64)
    r = pose_residual(goal, pose, rot_weight)
    J = pose_jacobian(model, q, rot_weight)
    step = np.linalg.solve(J.T @ J + correction.damping * np.eye(q.shape[-1]), J.T @ r)
    step = np.clip(correction.gain * step, -correction.max_step, correction.max_step)
    return np.clip(c + step, model.lower, model.upper)


def measured_poses(model: RobotModel, q_meas: npt.ArrayLike, observed: npt.ArrayLike,
                   gate: float) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """:func:`measured_pose` over a batch: ``q_meas`` ``(B, n)``, ``observed`` ``(B, 6)`` (a
    row of NaN positions where the camera did not see the tool); the poses ``(B, 6)`` and
    where each is the camera's ``(B,)``."""
    p_fk = pose_from_transform(fk(model, np.asarray(q_meas, dtype=np.float64)))
    p = np.asarray(observed, dtype=np.float64).copy()
    seen = np.isfinite(p[:, :3]).all(-1)
    near = np.zeros_like(seen)
    near[seen] = np.linalg.norm(p[seen, :3] - p_fk[seen, :3], axis=-1) <= gate
    rot_missing = ~np.isfinite(p[:, 3:]).all(-1)
    p[rot_missing, 3:] = p_fk[rot_missing, 3:]
    out = np.where(near[:, None], p, p_fk)
    return out, near


def dls_steps(model: RobotModel, correction: Correction, q_meas: npt.ArrayLike,
              goal: npt.ArrayLike, pose: npt.ArrayLike,
              rot_weight: float = DEFAULT_ROT_WEIGHT) -> FloatArray:
    """The damped-least-squares steps ``(B, n)`` rad of :func:`correct` over a batch (before
    the joint limits): ``correct(...) == clip(command + dls_steps(...), lower, upper)``."""
    q = np.asarray(q_meas, dtype=np.float64)
    r = pose_residual(goal, pose, rot_weight)
    J = pose_jacobian(model, q, rot_weight)
    Jt = np.swapaxes(J, -1, -2)
    A = Jt @ J + correction.damping * np.eye(q.shape[-1])
    step = np.linalg.solve(A, (Jt @ r[..., None]))[..., 0]
    return np.asarray(np.clip(correction.gain * step, -correction.max_step, correction.max_step),
                      dtype=np.float64)
