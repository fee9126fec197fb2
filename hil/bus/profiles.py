"""The servo families: one registry entry each, with the facts the bus, the mock servo, the
runner and the command line share: which protocol object, which control table, which of its
registers play each role (present position, goal, torque, ...), how the bus talks to it
(registers or commands), its factory baud rate, its nominal supply and the status bits that
mean a hazard.

A new family is its protocol module and table in :mod:`firmware_protocol` plus one builder
here, listed in :data:`_BUILDERS`.

Register addresses, sizes and signed encodings come from :mod:`firmware_protocol`'s control
tables; this module only names roles and the units the bus converts at its boundary.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from firmware_protocol.tables import ControlTable
from hil.joint_map import JointMap, merge_servo_map
from policies.robot import RobotModel, ServoSpec

PROTOCOLS = ("feetech", "scs", "dynamixel", "lx")
"""Protocol names accepted by :func:`hil.bus.open_bus` and the mock."""


@dataclass(frozen=True)
class FamilyProfile:
    """One protocol variant as the bus uses it.

    Units: ``speed_unit_rad_s`` is the angular speed of one speed-register unit (rad/s);
    ``voltage_unit_v`` volts per voltage unit; ``load_full_scale`` the load/current value
    meaning 100 % of the servo's torque; ``return_delay_unit_s`` seconds per unit of the
    return-delay register.
    """

    # The register roles are members of ``table``: a ControlTable for the register
    # families; for LX, members of firmware_protocol.lx_tables.Lx16a (a command map).
    name: str
    family: str
    """Servo family as robot files name it (``ServoSpec.family``)."""
    protocol: Any  # a firmware_protocol ServoProtocol
    table: type[Any]
    model: str
    model_number: int
    ticks_per_rev: int
    position_range: tuple[int, int]
    id: Any
    baud_rate: Any
    return_delay: Any
    status_return_level: Any
    torque_enable: Any
    goal_position: Any
    goal_speed: Any
    present_position: Any
    present_speed: Any
    present_load: Any
    present_voltage: Any
    present_temperature: Any
    model_number_reg: Any
    moving: Any
    speed_unit_rad_s: float
    voltage_unit_v: float
    load_full_scale: int
    return_delay_unit_s: float
    baud_codes: tuple[tuple[int, int], ...]
    """``(baud, register value)`` pairs of the baud-rate register."""
    default_baud: int
    """Line rate (bit/s) an arm's servos of this family are set to (1 Mbaud for the register
    families, as the mock and the shipped robot files assume; LX is fixed at 115200)."""
    supply_v: float
    """Nominal supply (V) of the family's arms; the mock powers its servos with it."""
    hazard: Any
    """The status bits (the family's ``IntFlag``) that stop the runner: over-temperature,
    supply out of range, overload; not the bits that only report a refused command."""
    bus_kind: str = "register"
    """``register``: sync read/write of control-table registers (one :class:`ServoBus`);
    ``command``: one command per value, no sync (the LX bus and its mock chain)."""
    hardware_error: ControlTable | None = None
    ping_params: bool = False
    """Ping replies carry model number and firmware version (Dynamixel 2.0)."""

    @property
    def zero_ticks(self) -> int:
        """Default joint zero: the middle of the position range."""
        lo, hi = self.position_range
        return (lo + hi + 1) // 2

    @property
    def endian(self) -> Any:
        return self.protocol.endian

    def encode(self, reg: ControlTable, value: int) -> bytes:
        """Register bytes for ``value`` (signed encodings handled by the table)."""
        return reg.register.encode(int(value), self.endian)

    def decode(self, reg: ControlTable, data: bytes) -> int:
        return reg.register.decode(bytes(data), self.endian)

    def baud_code(self, baud: int) -> int:
        for b, code in self.baud_codes:
            if b == baud:
                return code
        raise ValueError(f"{self.name}: baud {baud} not supported; choose from "
                         f"{[b for b, _ in self.baud_codes]}")

    def baud_from_code(self, code: int) -> int | None:
        for b, c in self.baud_codes:
            if c == code:
                return b
        return None


def _feetech(name: str) -> FamilyProfile:
    from firmware_protocol.feetech import FEETECH_STS, FeetechStatus
    from firmware_protocol.feetech_tables import Sts3215 as T

    # STS speed registers count encoder steps per second (manual: "50 steps/s = 0.732 rpm").
    return FamilyProfile(
        name=name, family="feetech", protocol=FEETECH_STS, table=T,
        model="sts3215", model_number=777, ticks_per_rev=4096, position_range=(0, 4095),
        id=T.ID, baud_rate=T.BAUD_RATE, return_delay=T.RETURN_DELAY_TIME,
        status_return_level=T.RESPONSE_STATUS_LEVEL, torque_enable=T.TORQUE_ENABLE,
        goal_position=T.GOAL_POSITION, goal_speed=T.GOAL_SPEED,
        present_position=T.PRESENT_POSITION, present_speed=T.PRESENT_SPEED,
        present_load=T.PRESENT_LOAD, present_voltage=T.PRESENT_VOLTAGE,
        present_temperature=T.PRESENT_TEMPERATURE, model_number_reg=T.MODEL_NUMBER,
        moving=T.MOVING, speed_unit_rad_s=2 * math.pi / 4096, voltage_unit_v=0.1,
        load_full_scale=1000, return_delay_unit_s=2e-6,
        baud_codes=((1_000_000, 0), (500_000, 1), (250_000, 2), (128_000, 3), (115_200, 4)),
        default_baud=1_000_000, supply_v=7.4,
        hazard=(FeetechStatus.VOLTAGE | FeetechStatus.OVERHEAT | FeetechStatus.OVERCURRENT
                | FeetechStatus.OVERLOAD),
    )


SCS0009_SPAN_DEG = 300.0
"""Angular range of the SCS0009's 1024 position steps (datasheet: 300 degrees, 0..1023,
0.293 degrees per step)."""


def _scs(name: str) -> FamilyProfile:
    from firmware_protocol.feetech import FEETECH_SCS, FeetechStatus
    from firmware_protocol.feetech_tables import SCS_POSITION_STEPS
    from firmware_protocol.feetech_tables import Scs as T

    # Potentiometer servos: positions 0..1023 over 300 degrees, so they do not wrap and
    # goals are clipped (see hil.joint_map). A full turn would be 1228.8 steps; the servo
    # map holds whole ticks per turn, and rounding to 1229 moves no position by as much as
    # 0.1 step within the servo's range. The Scs table has the registers the bus uses at
    # the STS addresses, big-endian, and no homing offset (the bus writes none).
    # The table leaves the speed unit to the datasheet; taken, as on the STS, to be one
    # position step per second.
    ticks_per_rev = round(SCS_POSITION_STEPS * 360.0 / SCS0009_SPAN_DEG)
    return FamilyProfile(
        name=name, family="scs", protocol=FEETECH_SCS, table=T,
        model="scs0009", model_number=1284, ticks_per_rev=ticks_per_rev,
        position_range=(0, SCS_POSITION_STEPS - 1),
        id=T.ID, baud_rate=T.BAUD_RATE, return_delay=T.RETURN_DELAY_TIME,
        status_return_level=T.RESPONSE_STATUS_LEVEL, torque_enable=T.TORQUE_ENABLE,
        goal_position=T.GOAL_POSITION, goal_speed=T.GOAL_SPEED,
        present_position=T.PRESENT_POSITION, present_speed=T.PRESENT_SPEED,
        present_load=T.PRESENT_LOAD, present_voltage=T.PRESENT_VOLTAGE,
        present_temperature=T.PRESENT_TEMPERATURE, model_number_reg=T.MODEL_NUMBER,
        moving=T.MOVING, speed_unit_rad_s=2 * math.pi / ticks_per_rev, voltage_unit_v=0.1,
        load_full_scale=1000, return_delay_unit_s=2e-6,
        baud_codes=((1_000_000, 0), (500_000, 1), (250_000, 2), (128_000, 3), (115_200, 4)),
        default_baud=1_000_000, supply_v=7.4,
        hazard=(FeetechStatus.VOLTAGE | FeetechStatus.OVERHEAT | FeetechStatus.OVERCURRENT
                | FeetechStatus.OVERLOAD),
    )


def _dynamixel(name: str) -> FamilyProfile:
    from firmware_protocol.dynamixel import DYNAMIXEL, DynamixelStatus
    from firmware_protocol.dynamixel_tables import Xl430 as T

    # X series velocities count 0.229 rev/min (e-Manual, "Profile Velocity (112)"); the
    # XL430 reports load (0.1 %) where the XL330 reports current.
    return FamilyProfile(
        name=name, family="dynamixel", protocol=DYNAMIXEL, table=T, model="xl430",
        model_number=1060,
        ticks_per_rev=4096, position_range=(0, 4095),
        id=T.ID, baud_rate=T.BAUD_RATE, return_delay=T.RETURN_DELAY_TIME,
        status_return_level=T.STATUS_RETURN_LEVEL, torque_enable=T.TORQUE_ENABLE,
        goal_position=T.GOAL_POSITION, goal_speed=T.PROFILE_VELOCITY,
        present_position=T.PRESENT_POSITION, present_speed=T.PRESENT_VELOCITY,
        present_load=T.PRESENT_LOAD, present_voltage=T.PRESENT_INPUT_VOLTAGE,
        present_temperature=T.PRESENT_TEMPERATURE, model_number_reg=T.MODEL_NUMBER,
        moving=T.MOVING, speed_unit_rad_s=0.229 * 2 * math.pi / 60, voltage_unit_v=0.1,
        load_full_scale=1000, return_delay_unit_s=2e-6,
        baud_codes=((9600, 0), (57_600, 1), (115_200, 2), (1_000_000, 3), (2_000_000, 4),
                    (3_000_000, 5), (4_000_000, 6)),
        hardware_error=T.HARDWARE_ERROR_STATUS, ping_params=True,
        # ALERT: a hardware error (overheat, input voltage, overload...) latched in the
        # Hardware Error Status register, which the bus reads when it is set.
        default_baud=1_000_000, supply_v=12.0, hazard=DynamixelStatus.ALERT,
    )


def _lx(name: str) -> FamilyProfile:
    from firmware_protocol.lx import BAUD_RATE, LX, POSITION_MAX, LxFault
    from firmware_protocol.lx_tables import Lx16a as T

    # LX servos have commands, not registers; the roles name entries of the command map.
    # They have no return delay, status level, speed or load readback, and a fixed baud.
    return FamilyProfile(
        name=name, family="lx", protocol=LX, table=T, model="lx16a", model_number=0,
        ticks_per_rev=1500, position_range=(0, POSITION_MAX),
        id=T.ID, baud_rate=T.BAUD_RATE, return_delay=None, status_return_level=None,
        torque_enable=T.TORQUE_ENABLE, goal_position=T.GOAL_POSITION, goal_speed=None,
        present_position=T.PRESENT_POSITION, present_speed=T.PRESENT_SPEED,
        present_load=T.PRESENT_LOAD, present_voltage=T.VOLTAGE,
        present_temperature=T.TEMPERATURE, model_number_reg=None, moving=T.MOVING,
        speed_unit_rad_s=0.0, voltage_unit_v=0.001, load_full_scale=1,
        return_delay_unit_s=0.0, baud_codes=((BAUD_RATE, 0),),
        default_baud=BAUD_RATE, supply_v=7.4, bus_kind="command",
        hazard=LxFault.OVER_TEMPERATURE | LxFault.OVER_VOLTAGE | LxFault.LOCKED_ROTOR,
    )


_BUILDERS = {"feetech": _feetech, "scs": _scs, "dynamixel": _dynamixel, "lx": _lx}

# The model number each servo reports (its MODEL_NUMBER register, or a Dynamixel 2.0 ping
# reply), by protocol: what `fkdrl bus scan` prints as a name. Numbers from the vendors'
# control tables: Feetech STS/SMS and SCS memory tables (register 3, as LeRobot's
# motors/feetech/tables.py lists them), ROBOTIS e-Manual "Model Number" (address 0) of each
# servo. LX servos report no model number.
MODEL_NAMES: dict[str, dict[int, str]] = {
    "feetech": {777: "STS3215", 2825: "STS3250", 11272: "SM8512BL"},
    "scs": {1284: "SCS0009"},
    "dynamixel": {
        12: "AX-12A", 18: "AX-18A", 30: "MX-28 (2.0)", 311: "MX-64 (2.0)",
        321: "MX-106 (2.0)", 350: "XL-320", 1020: "XM430-W350", 1030: "XM430-W210",
        1060: "XL430-W250", 1070: "XC430-W150", 1080: "XC430-W240", 1090: "2XL430-W250",
        1120: "XM540-W270", 1130: "XM540-W150", 1190: "XL330-M077", 1200: "XL330-M288",
    },
    "lx": {},
}


def model_name(protocol: str, model_number: int | None) -> str | None:
    """The servo model a model number names on ``protocol`` (``"STS3215"``), or ``None``
    when the number is unknown (or was not read)."""
    if model_number is None:
        return None
    return MODEL_NAMES.get(protocol, {}).get(int(model_number))
_CACHE: dict[str, FamilyProfile] = {}


def default_baud(protocol: str) -> int:
    """The line rate an arm's servos of family ``protocol`` listen at by default (bit/s)."""
    return profile_for(protocol).default_baud


def hazard_names(flags: Any) -> str | None:
    """The hazard bits set in a status flag value of any family (``"OVERHEAT, OVERLOAD"``),
    or ``None`` when there are none (or the value is no family's status type)."""
    if not flags:
        return None
    for protocol in PROTOCOLS:
        hazard = profile_for(protocol).hazard
        if type(hazard) is type(flags):
            bad = [m.name for m in type(flags) if m.value and m in (flags & hazard)]
            return ", ".join(n for n in bad if n) or None
    return None


def adapt_servo_map(servos: tuple[ServoSpec, ...], profile: FamilyProfile,
                    overridden: set[str]) -> tuple[ServoSpec, ...]:
    """Servo specs made for another family (a robot file naming feetech servos, opened
    with ``lx``) get this family's resolution and centre zero; ids and directions stay.
    Specs in ``overridden`` (joint names, from the servo calibration) are kept as given."""
    out = []
    for s in servos:
        if s.family != profile.family and s.joint not in overridden:
            s = ServoSpec(s.joint, s.id, profile.family, profile.model, profile.ticks_per_rev,
                          s.direction, profile.zero_ticks)
        out.append(s)
    return tuple(out)


def held_goal_ticks(model: RobotModel, profile: FamilyProfile) -> dict[int, int]:
    """Each held servo's goal (``model.held``, a gripper at a set opening): id -> ticks of
    its set angle, within its limits. Held servos share the robot's servo family; opened as
    another family they get its resolution and centre zero, as :func:`adapt_servo_map` does."""
    if not model.held:
        return {}
    same = model.servos[0].family == profile.family
    tpr = model.servos[0].ticks_per_rev if same else profile.ticks_per_rev
    lo, hi = profile.position_range
    wraps = hi - lo + 1 == tpr
    out: dict[int, int] = {}
    for h in model.held:
        zero = h.zero_ticks if same else profile.zero_ticks
        a = min(max(h.angle, h.lower), h.upper)
        ticks = round(zero + h.direction * a * tpr / (2.0 * math.pi))
        out[h.id] = ticks % tpr if wraps else min(max(ticks, lo), hi)
    return out


def joint_map_for(model: RobotModel, profile: FamilyProfile,
                  servo_map: Sequence[ServoSpec] | None = None) -> JointMap:
    """The joint map of ``model``'s servos speaking ``profile``'s family, with the servo
    calibration's ``servo_map`` overrides merged in by joint name."""
    merged = merge_servo_map(model, servo_map)
    specs = adapt_servo_map(merged, profile, {s.joint for s in servo_map or ()})
    centers = tuple((j.lower + j.upper) / 2.0 for j in model.joints)
    return JointMap(specs, (profile.position_range,) * len(specs), centers)


def profile_for(protocol: str) -> FamilyProfile:
    """The profile of ``protocol`` (one of :data:`PROTOCOLS`); ``ValueError`` otherwise."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; expected one of {list(PROTOCOLS)}")
    if protocol not in _BUILDERS:
        raise NotImplementedError(f"protocol {protocol!r} is not available yet")
    if protocol not in _CACHE:
        _CACHE[protocol] = _BUILDERS[protocol](protocol)
    return _CACHE[protocol]
