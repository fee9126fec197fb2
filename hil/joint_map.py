"""Joint radians <-> servo ticks: the one place where bus units become robot units.

For servo ``i`` (a :class:`policies.kinematics.ServoSpec`)::

    q_i = direction_i * (ticks_i - zero_ticks_i) * 2 pi / ticks_per_rev_i        (rad)

Encoder wrap: a single-turn magnetic encoder (STS3215, Dynamixel X) reports ticks in
``[0, ticks_per_rev)``, so a joint whose zero sits near the ends of that range reads, say,
4090 for a small negative angle. Reading maps every tick count to the one angle congruent
to it modulo a full turn that lies closest to the middle of the joint's range (or within
``[-pi, pi)`` of it), so any joint range narrower than a turn reads continuously across the
wrap. Writing wraps the goal back into ``[0, ticks_per_rev)``. Potentiometer servos (LX-16A:
ticks 0..1000 over 240 degrees) cannot wrap; their goals are clipped to the tick range.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from policies.kinematics import FloatArray
from policies.robot import RobotModel, ServoSpec

IntArray = npt.NDArray[np.int64]

TAU = 2.0 * math.pi


def merge_servo_map(model: RobotModel, overrides: Sequence[ServoSpec] | None) -> tuple[ServoSpec, ...]:
    """The robot's default servo map with ``overrides`` (from the servo calibration)
    replacing entries by joint name; the result is in the robot's joint order.

    Raises ``ValueError`` for an override naming a joint the robot does not have, or for
    duplicate servo ids in the result.
    """
    by_joint = {s.joint: s for s in model.servos}
    for spec in overrides or ():
        if spec.joint not in by_joint:
            raise ValueError(f"servo map names joint {spec.joint!r}; robot {model.name} has "
                             f"{list(model.joint_names)}")
        by_joint[spec.joint] = spec
    merged = tuple(by_joint[name] for name in model.joint_names)
    ids = [s.id for s in merged]
    if len(set(ids)) != len(ids):
        raise ValueError(f"servo ids must be unique, got {ids}")
    return merged


@dataclass(frozen=True)
class JointMap:
    """Conversion between joint angles ``(n,)`` rad (robot joint order) and servo ticks.

    ``tick_ranges``: per servo the ``(min, max)`` position ticks the servo accepts; when it
    spans a whole turn the encoder wraps, otherwise goals are clipped to it.
    ``centers``: per joint the angle (rad) around which readings are unwrapped, normally the
    middle of the joint's limits.
    """

    servos: tuple[ServoSpec, ...]
    tick_ranges: tuple[tuple[int, int], ...]
    centers: tuple[float, ...]

    @classmethod
    def for_model(cls, model: RobotModel, servos: Sequence[ServoSpec] | None = None,
                  tick_ranges: Sequence[tuple[int, int]] | None = None) -> JointMap:
        """Map for ``model``: its default servo map with ``servos`` overrides merged in."""
        merged = merge_servo_map(model, servos)
        ranges = tuple(tick_ranges) if tick_ranges is not None else tuple(
            (0, s.ticks_per_rev - 1) for s in merged)
        centers = tuple((j.lower + j.upper) / 2.0 for j in model.joints)
        return cls(merged, ranges, centers)

    def __post_init__(self) -> None:
        n = len(self.servos)
        if len(self.tick_ranges) != n or len(self.centers) != n:
            raise ValueError("servos, tick_ranges and centers must have one entry per joint")
        object.__setattr__(self, "_dir", np.array([s.direction for s in self.servos], dtype=np.float64))
        object.__setattr__(self, "_zero", np.array([s.zero_ticks for s in self.servos], dtype=np.float64))
        object.__setattr__(self, "_tpr", np.array([s.ticks_per_rev for s in self.servos], dtype=np.float64))
        object.__setattr__(self, "_center", np.array(self.centers, dtype=np.float64))
        lo = np.array([r[0] for r in self.tick_ranges], dtype=np.int64)
        hi = np.array([r[1] for r in self.tick_ranges], dtype=np.int64)
        object.__setattr__(self, "_lo", lo)
        object.__setattr__(self, "_hi", hi)
        object.__setattr__(self, "_tpr_ticks", self._tpr.astype(np.int64))
        object.__setattr__(self, "_wraps", (hi - lo + 1) == self._tpr_ticks)
        # Most arms are all one kind: every encoder wraps, or none does.
        object.__setattr__(self, "_all_wrap", bool(np.all(self._wraps)))
        object.__setattr__(self, "_none_wrap", not bool(np.any(self._wraps)))
        object.__setattr__(self, "_ids", tuple(s.id for s in self.servos))

    _dir: FloatArray = field(init=False, repr=False, compare=False, default_factory=lambda: np.zeros(0))
    _zero: FloatArray = field(init=False, repr=False, compare=False, default_factory=lambda: np.zeros(0))
    _tpr: FloatArray = field(init=False, repr=False, compare=False, default_factory=lambda: np.zeros(0))
    _center: FloatArray = field(init=False, repr=False, compare=False, default_factory=lambda: np.zeros(0))
    _lo: IntArray = field(init=False, repr=False, compare=False, default_factory=lambda: np.zeros(0, dtype=np.int64))
    _hi: IntArray = field(init=False, repr=False, compare=False, default_factory=lambda: np.zeros(0, dtype=np.int64))
    _wraps: npt.NDArray[np.bool_] = field(init=False, repr=False, compare=False, default_factory=lambda: np.zeros(0, dtype=bool))
    _ids: tuple[int, ...] = field(init=False, repr=False, compare=False, default=())
    _tpr_ticks: IntArray = field(init=False, repr=False, compare=False, default_factory=lambda: np.zeros(0, dtype=np.int64))
    _all_wrap: bool = field(init=False, repr=False, compare=False, default=False)
    _none_wrap: bool = field(init=False, repr=False, compare=False, default=False)

    @property
    def n(self) -> int:
        return len(self.servos)

    @property
    def ids(self) -> tuple[int, ...]:
        """Servo ids in joint order."""
        return self._ids

    def radians_from_ticks(self, ticks: npt.ArrayLike) -> FloatArray:
        """Joint angles ``(n,)`` rad from present positions ``(n,)`` in ticks (unwrapped
        around each joint's range centre)."""
        t = np.asarray(ticks, dtype=np.float64)
        raw = self._dir * (t - self._zero) * TAU / self._tpr
        if self._none_wrap:
            return raw
        # Congruent angle nearest the centre; only where the encoder actually wraps.
        unwrapped = self._center + np.mod(raw - self._center + math.pi, TAU) - math.pi
        return unwrapped if self._all_wrap else np.where(self._wraps, unwrapped, raw)

    def joint_radians(self, k: int, ticks: int) -> float:
        """Angle (rad) of joint ``k`` alone at ``ticks``: :meth:`radians_from_ticks` for
        one servo, without building arrays."""
        s = self.servos[k]
        raw = s.direction * (ticks - s.zero_ticks) * TAU / s.ticks_per_rev
        if not self._wraps[k]:
            return raw
        c = self.centers[k]
        return c + (raw - c + math.pi) % TAU - math.pi

    def ticks_from_radians(self, q: npt.ArrayLike) -> IntArray:
        """Goal ticks ``(n,)`` for joint angles ``q`` ``(n,)`` rad: wrapped into the
        encoder's turn, or clipped to the tick range of a servo that cannot wrap."""
        qa = np.asarray(q, dtype=np.float64)
        if qa.shape != (self.n,):
            raise ValueError(f"expected {self.n} joint angles, got shape {qa.shape}")
        if not np.isfinite(qa).all():
            raise ValueError(f"joint angles must be finite, got {qa}")
        return self.ticks_from_checked_radians(qa)

    def ticks_from_checked_radians(self, q: FloatArray) -> IntArray:
        """:meth:`ticks_from_radians` of a float64 ``(n,)`` array of finite angles (rad)
        that the caller has already checked."""
        t = np.rint(self._zero + self._dir * q * self._tpr / TAU).astype(np.int64)
        if self._none_wrap:
            return np.minimum(np.maximum(t, self._lo), self._hi)
        wrapped = self._lo + np.mod(t - self._lo, self._tpr_ticks)
        if self._all_wrap:
            return wrapped
        return np.where(self._wraps, wrapped, np.minimum(np.maximum(t, self._lo), self._hi))

    def with_servos(self, servos: Sequence[ServoSpec]) -> JointMap:
        """The same map with other servo specs (same joints, same order)."""
        return replace(self, servos=tuple(servos))
