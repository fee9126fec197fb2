"""Servo calibration: per joint the zero offset, the direction and the range of motion.

With torque off, a person:

1. holds the arm in the **reference pose** ``q_ref`` (by default the model's zero pose, the
   one the simulator calls zero, so that after calibration sim angles equal real angles);
   the ticks read there give each servo's ``zero_ticks``;
2. turns each joint a little in its **positive sense** (right-hand rule about the joint's
   axis: the D-H ``z`` axis); the sign of the tick change gives ``direction``;
3. turns each joint slowly through its **whole range**; the extremes give the range of motion,
   which is checked against the robot model's joint limits.

Encoder wrap: a single-turn encoder jumps from ``ticks_per_rev - 1`` to 0 (4095 -> 0).
Samples are unwrapped incrementally (each step taken as the shortest way round), so a sweep
that crosses the wrap, or a zero that sits next to it, is measured correctly; a joint that
does not turn fully simply never crosses it.

Everything here is pure arithmetic on recorded ticks except :func:`calibrate_servos`, which
drives a :class:`~hil.bus.ServoBus` and an :class:`Operator` (a person at a terminal, or the
mock world playing one).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from policies.robot import RobotModel, ServoSpec

TAU = 2.0 * math.pi
MIN_DIRECTION_TICKS_FRACTION = 5.0 / 360.0
"""A positive-sense move must turn the joint by at least 5 degrees to count."""
LIMIT_TOLERANCE_RAD = math.radians(3.0)
"""How far short of a model limit a measured range may end before it is an error."""


class ServoCalibrationError(ValueError):
    """A measurement that cannot be right (no motion, range beyond a turn, limits unreachable)."""


def unwrap_ticks(samples: npt.ArrayLike, ticks_per_rev: int) -> npt.NDArray[np.int64]:
    """Continuous tick counts from raw single-turn readings ``(N,)``: each step between
    consecutive samples is taken as the shortest way round the encoder (so samples must be
    less than half a turn apart). The first sample is kept as is."""
    s = np.asarray(samples, dtype=np.int64).ravel()
    if s.size == 0:
        return s
    d = np.diff(s)
    half = ticks_per_rev // 2
    d = (d + half) % ticks_per_rev - half
    return np.concatenate([[s[0]], s[0] + np.cumsum(d)])


def _signed_ticks(a: int, b: int, tpr: int) -> int:
    """Shortest signed tick difference ``b - a`` on a wrapping encoder."""
    half = tpr // 2
    return int((b - a + half) % tpr - half)


@dataclass(frozen=True)
class JointCalibration:
    """Result for one joint: the servo spec to use, the measured range (rad, model convention)
    and any warnings."""

    spec: ServoSpec
    range_rad: tuple[float, float]
    warnings: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {"joint": self.spec.joint, "zero_ticks": self.spec.zero_ticks,
                "direction": self.spec.direction,
                "range_deg": [round(math.degrees(v), 2) for v in self.range_rad],
                "warnings": list(self.warnings)}


def calibrate_joint(nominal: ServoSpec, lower: float, upper: float, q_ref: float,
                    ref_ticks: int, positive_ticks: Sequence[int], sweep_ticks: Sequence[int],
                    tick_range: tuple[int, int] | None = None) -> JointCalibration:
    """Zero, direction and range of one joint from its recorded ticks.

    ``nominal``: the servo's spec before calibration (id, family, model, ticks per turn);
    ``lower``/``upper``: the model's limits (rad); ``q_ref``: the reference pose angle (rad) at
    which ``ref_ticks`` was read; ``positive_ticks``: samples while the person turned the joint
    in its positive sense, starting at the reference pose; ``sweep_ticks``: samples over the
    whole range, starting at the reference pose. ``tick_range``: the servo's position range
    when it cannot wrap (potentiometer servos), else ``None``.
    """
    tpr = nominal.ticks_per_rev
    name = nominal.joint
    warnings: list[str] = []
    pos = unwrap_ticks([ref_ticks, *positive_ticks], tpr)
    moved = int(pos[int(np.argmax(np.abs(pos - pos[0])))] - pos[0])  # the farthest excursion
    if abs(moved) < MIN_DIRECTION_TICKS_FRACTION * tpr:
        raise ServoCalibrationError(
            f"joint {name!r}: turned only {abs(moved) * 360.0 / tpr:.1f} degrees during the "
            "direction step; turn it at least 10 degrees in its positive sense")
    direction = 1 if moved > 0 else -1
    zero = round(ref_ticks - direction * q_ref * tpr / TAU) % tpr

    sweep = unwrap_ticks([ref_ticks, *sweep_ticks], tpr)
    q = direction * (sweep - ref_ticks) * TAU / tpr + q_ref
    lo, hi = float(q.min()), float(q.max())
    if hi - lo >= TAU:
        raise ServoCalibrationError(
            f"joint {name!r}: the sweep covered {math.degrees(hi - lo):.0f} degrees, a whole "
            "turn or more; samples too far apart, or the horn slipped")
    if hi - lo < math.radians(10.0):
        raise ServoCalibrationError(f"joint {name!r}: the sweep covered only "
                                    f"{math.degrees(hi - lo):.1f} degrees; turn it through its "
                                    "whole range")
    short = []
    if lo > lower + LIMIT_TOLERANCE_RAD:
        short.append(f"lower limit {math.degrees(lower):.1f} deg not reached (stopped at "
                     f"{math.degrees(lo):.1f} deg)")
    if hi < upper - LIMIT_TOLERANCE_RAD:
        short.append(f"upper limit {math.degrees(upper):.1f} deg not reached (stopped at "
                     f"{math.degrees(hi):.1f} deg)")
    if short:
        warnings.append(f"joint {name!r}: " + "; ".join(short) + ": if the joint cannot go "
                        "further, narrow its limits in the robot file, or the policy may "
                        "command poses the arm cannot take")
    if tick_range is not None:
        t_lo, t_hi = tick_range
        for qv in (lower, upper):
            t = zero + direction * qv * tpr / TAU
            if not t_lo <= t <= t_hi:
                raise ServoCalibrationError(
                    f"joint {name!r}: limit {math.degrees(qv):.1f} deg would need tick "
                    f"{t:.0f}, outside the servo's range {t_lo}..{t_hi}: re-mount the horn "
                    "nearer the middle of the servo's travel")
    spec = ServoSpec(nominal.joint, nominal.id, nominal.family, nominal.model, tpr, direction,
                     zero)
    return JointCalibration(spec, (lo, hi), tuple(warnings))


# --------------------------------------------------------------------------------------------
# The interactive procedure
# --------------------------------------------------------------------------------------------


class Operator(Protocol):
    """Who moves the arm: a person at a terminal (:class:`TerminalOperator`), or the mock
    world (:class:`hil.sim.wizard_mock.MockOperator`). Each method returns when the motion
    is done; ``sample`` reads and records the ticks once, and is called as often as the
    motion needs (at least every few degrees)."""

    def say(self, text: str) -> None: ...

    def hold_reference_pose(self, q_ref: npt.NDArray[np.float64]) -> None: ...

    def turn_positive(self, joint: int, name: str, sample: Callable[[], None]) -> None: ...

    def sweep(self, joint: int, name: str, lower: float, upper: float,
              sample: Callable[[], None]) -> None: ...


class TicksReader(Protocol):
    def read_ticks(self) -> npt.NDArray[np.int64]: ...

    def set_torque(self, enabled: bool) -> None: ...


@dataclass
class ServoCalibrationResult:
    joints: list[JointCalibration] = field(default_factory=list)
    q_ref: tuple[float, ...] = ()

    @property
    def servo_map(self) -> tuple[ServoSpec, ...]:
        return tuple(j.spec for j in self.joints)

    @property
    def warnings(self) -> list[str]:
        return [w for j in self.joints for w in j.warnings]

    def report(self) -> dict[str, Any]:
        return {"q_ref_deg": [round(math.degrees(v), 3) for v in self.q_ref],
                "joints": [j.to_dict() for j in self.joints]}


def reference_pose(model: RobotModel) -> npt.NDArray[np.float64]:
    """The pose the person holds for the zero step: the model's zero pose where every joint
    allows it (simulator zero = model zero), else the home pose."""
    zero = np.zeros(model.n_joints)
    if np.all((model.lower <= zero) & (zero <= model.upper)):
        return zero
    return model.home_q


def calibrate_servos(bus: TicksReader, model: RobotModel, operator: Operator,
                     q_ref: npt.ArrayLike | None = None,
                     tick_ranges: Sequence[tuple[int, int] | None] | None = None
                     ) -> ServoCalibrationResult:
    """Run the three steps of the module docstring for every joint of ``model``.

    The bus must list the servos in joint order (``open_bus`` with the robot's nominal map);
    ``tick_ranges[j]`` is the position range of servo ``j`` when it cannot wrap. Torque is
    switched off first and left off.
    """
    q0 = reference_pose(model) if q_ref is None else np.asarray(q_ref, dtype=np.float64)
    bus.set_torque(False)
    operator.say("Torque is off: the arm is limp. Support it while you move it.")
    operator.hold_reference_pose(q0)
    ref = np.asarray(bus.read_ticks(), dtype=np.int64)
    result = ServoCalibrationResult(q_ref=tuple(float(v) for v in q0))
    for j, (nominal, limits) in enumerate(zip(model.servos, model.joints, strict=True)):
        positive: list[int] = []
        sweep: list[int] = []

        def sample_into(buf: list[int], j: int = j) -> Callable[[], None]:
            return lambda: buf.append(int(bus.read_ticks()[j]))

        operator.hold_reference_pose(q0)
        start = int(bus.read_ticks()[j])
        if abs(_signed_ticks(int(ref[j]), start, nominal.ticks_per_rev)) > \
                nominal.ticks_per_rev * 2.0 / 360.0:
            operator.say(f"joint {limits.name}: not back at the reference pose; using the "
                         "first reading")
        operator.turn_positive(j, limits.name, sample_into(positive))
        operator.hold_reference_pose(q0)
        operator.sweep(j, limits.name, limits.lower, limits.upper, sample_into(sweep))
        tr = None if tick_ranges is None else tick_ranges[j]
        result.joints.append(calibrate_joint(nominal, limits.lower, limits.upper, float(q0[j]),
                                             int(ref[j]), positive, sweep, tr))
    operator.hold_reference_pose(q0)
    return result


class TerminalOperator:
    """A person at a terminal: prompts, and samples while they move until they press Enter."""

    def __init__(self, rate_hz: float = 50.0, input_fn: Callable[[str], str] = input,
                 print_fn: Callable[[str], None] = print,
                 sleep: Callable[[float], None] | None = None) -> None:
        import time

        self.period = 1.0 / rate_hz
        self.input = input_fn
        self.print = print_fn
        self.sleep = sleep or time.sleep

    def say(self, text: str) -> None:
        self.print(text)

    def hold_reference_pose(self, q_ref: npt.NDArray[np.float64]) -> None:
        deg = ", ".join(f"{math.degrees(v):.0f}" for v in q_ref)
        self.input(f"Put the arm in the reference pose (joint angles {deg} deg) and press "
                   "Enter ")

    def _sample_until_enter(self, prompt: str, sample: Callable[[], None]) -> None:
        done = threading.Event()

        def wait() -> None:
            self.input(prompt)
            done.set()

        t = threading.Thread(target=wait, daemon=True)
        t.start()
        while not done.is_set():
            sample()
            self.sleep(self.period)
        sample()

    def turn_positive(self, joint: int, name: str, sample: Callable[[], None]) -> None:
        self._sample_until_enter(f"Turn joint {name!r} about 20-30 degrees in its POSITIVE "
                                 "sense (right-hand rule about its axis), then press Enter ",
                                 sample)

    def sweep(self, joint: int, name: str, lower: float, upper: float,
              sample: Callable[[], None]) -> None:
        self._sample_until_enter(
            f"Turn joint {name!r} slowly to both ends of its range (the model allows "
            f"{math.degrees(lower):.0f}..{math.degrees(upper):.0f} deg), then press Enter ",
            sample)
