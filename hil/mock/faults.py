"""Fault injection for the mock robot: what can go wrong on a real servo bus, each fault set by
one option and drawn from one seeded generator, so a run with the same seed and the same
traffic fails in exactly the same places.

Wire faults act on each reply frame: ``drop`` (probability the reply is lost), ``corrupt``
(one byte flipped), ``garbage`` (random bytes before the reply), ``delay`` (the reply comes
``delay_s`` late: after the host gave up, so it shows up as a stale frame later).
Servo faults: ``missing`` ids never answer; ``stall`` ids stop following their goal after
``stall_after_s``; ``encoder_noise`` (ticks, standard deviation) on every position read;
``zero_offset`` (ticks per joint) between the robot model's zero and the servo's real one;
``sag`` (rad of tracking error per N m of static load: the inverse stiffness of the position
loop), ``deadband`` (ticks: goal changes smaller than this do not move the servo),
``backlash`` (ticks of free play in the gears), ``friction`` (N m of Coulomb friction the
loop must overcome) and ``torque_limit`` (fraction of the robot file's ``max_effort`` the
loop can give).

The servo faults are the same imperfections, in the servos' own units and equal on every
joint, as the per-joint :class:`policies.realism.ServoErrors` of a realism profile
(``MockRobot(realism="worn")``); the mock adds both into one servo model
(:meth:`FaultConfig.servo_errors`, :meth:`policies.realism.ServoErrors.combined`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

from policies.realism import ServoErrors
from policies.robot import RobotModel


def _ids(value: Any) -> tuple[int, ...]:
    if value in (None, ""):
        return ()
    if isinstance(value, int):
        return (value,)
    if isinstance(value, str):
        return tuple(int(v) for v in value.replace(";", ",").split(",") if v.strip())
    return tuple(int(v) for v in value)


def _ints(value: Any) -> tuple[int, ...]:
    return _ids(value)


@dataclass(frozen=True)
class FaultConfig:
    """Faults of the mock robot (all off by default). Probabilities are per reply frame."""

    drop: float = 0.0
    corrupt: float = 0.0
    garbage: float = 0.0
    delay: float = 0.0
    delay_s: float = 0.05
    missing: tuple[int, ...] = ()
    stall: tuple[int, ...] = ()
    stall_after_s: float = 0.0
    encoder_noise: float = 0.0
    zero_offset: tuple[int, ...] = ()
    zero_offset_max: int = 0
    sag: float = 0.0
    deadband: int = 0
    backlash: float = 0.0
    friction: float = 0.0
    torque_limit: float = 1.0
    echo: bool = False

    def __post_init__(self) -> None:
        for name in ("drop", "corrupt", "garbage", "delay"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"fault {name} is a probability in [0, 1], got {p!r}")
        for name in ("delay_s", "stall_after_s", "encoder_noise", "sag", "backlash", "friction"):
            if getattr(self, name) < 0:
                raise ValueError(f"fault {name} must be >= 0, got {getattr(self, name)!r}")
        if not 0.0 < self.torque_limit <= 1.0:
            raise ValueError(f"fault torque_limit is a fraction of max_effort in (0, 1], got "
                             f"{self.torque_limit!r}")
        if self.deadband < 0 or self.zero_offset_max < 0:
            raise ValueError("faults deadband and zero_offset_max must be >= 0")
        object.__setattr__(self, "missing", _ids(self.missing))
        object.__setattr__(self, "stall", _ids(self.stall))
        object.__setattr__(self, "zero_offset", _ints(self.zero_offset))

    @property
    def wire_faults(self) -> bool:
        return bool(self.drop or self.corrupt or self.garbage or self.delay)

    @classmethod
    def from_options(cls, options: Mapping[str, Any]) -> FaultConfig:
        """From string options (a URL query or CLI flags); dashes and underscores both work.

        Unknown names raise ``ValueError`` naming them.
        """
        known = {f.name: f for f in fields(cls)}
        kwargs: dict[str, Any] = {}
        for raw_key, value in options.items():
            key = raw_key.replace("-", "_")
            if key not in known:
                raise ValueError(f"unknown fault option {raw_key!r}; known: {sorted(known)}")
            default = known[key].default
            try:
                if isinstance(default, bool):
                    kwargs[key] = str(value).lower() in ("1", "true", "yes", "on")
                elif isinstance(default, float):
                    kwargs[key] = float(value)
                elif isinstance(default, int):
                    kwargs[key] = int(value)
                else:
                    kwargs[key] = _ids(value)
            except ValueError as err:
                raise ValueError(f"fault option {raw_key}={value!r}: {err}") from err
        return cls(**kwargs)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    def servo_errors(self, model: RobotModel, ticks_per_rev: Sequence[int]) -> ServoErrors:
        """The servo faults as per-joint errors in SI units (rad, N m), each servo's ticks
        converted with its resolution ``ticks_per_rev`` (robot joint order). The zero offset
        is left out: the mock realises it in the servos' zero ticks (``zero_offset`` or
        ``zero_offset_max``)."""
        n = model.n_joints
        tick = [2.0 * math.pi / t for t in ticks_per_rev]
        return ServoErrors(
            zero_offset=(0.0,) * n,
            backlash=tuple(self.backlash * k for k in tick),
            sag=(self.sag,) * n,
            friction=(self.friction,) * n,
            torque_limit=tuple(self.torque_limit * j.max_effort for j in model.joints),
            deadband=tuple(self.deadband * k for k in tick),
            encoder_noise=tuple(self.encoder_noise * k for k in tick),
        )
