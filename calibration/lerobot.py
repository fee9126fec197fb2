"""LeRobot calibration files <-> the servo map of an fkdrl calibration.

A LeRobot calibration file (``~/.cache/huggingface/lerobot/calibration/robots/so101_follower/
<id>.json``, written by ``lerobot-calibrate``) is a JSON mapping of motor name to
``{"id", "drive_mode", "homing_offset", "range_min", "range_max"}``, integers. What they mean,
as read in LeRobot 0.6.1 (``src/lerobot/motors/motors_bus.py``, ``motors/feetech/feetech.py``,
``robots/so_follower/so_follower.py``):

* ``homing_offset``: the value LeRobot writes to the servo's Homing_Offset register (EEPROM,
  sign-magnitude, +-2047 on the STS3215). The servo then reports
  ``Present_Position = Actual_Position - Homing_Offset``; ``lerobot-calibrate`` chooses it so
  that the arm, placed at the middle of its range, reads ``4095 // 2 = 2047``.
* ``range_min``, ``range_max``: the extreme Present_Position ticks recorded while each joint
  was moved through its range (already offset; wrist_roll gets ``0 .. 4095``), written to the
  Min/Max_Position_Limit registers, which the servo then enforces. When the file and the
  servo's registers differ, LeRobot's follower offers to write the file to the servos.
* ``drive_mode``: 0, or 1 for a reversed motor (LeRobot's so101_follower always writes 0).
* How LeRobot turns Present_Position ``P`` into a joint value (``MotorsBus._normalize``), by the
  motor's norm mode; the SO-101 follower reads every motor but the gripper in ``DEGREES`` (its
  default ``use_degrees=True``) and the gripper in ``RANGE_0_100``:

  - ``DEGREES``: ``(P - mid) * 360 / 4095`` with ``mid = (range_min + range_max) / 2``.
    **drive_mode is not applied**: a drive_mode 1 motor reads exactly as a drive_mode 0 one.
  - ``RANGE_M100_100``: ``[range_min, range_max]`` onto ``[-100, 100]``, negated for drive_mode 1.
  - ``RANGE_0_100``: onto ``[0, 100]``, ``100 - x`` for drive_mode 1.

The mapping to an fkdrl servo map (``q = direction * (ticks - zero_ticks) * 2 pi / 4096``, ticks
being Present_Position as the bus reads it):

* the servos keep the Homing_Offset LeRobot wrote (nothing here writes EEPROM), so fkdrl reads
  the same Present_Position ticks LeRobot does;
* **joint zero**: LeRobot's zero, the middle of the recorded range, is the robot file's zero
  (for the SO-101 the URDF's ``so101_new_calib`` zero): ``zero_ticks = floor(mid + 0.5)``;
* ``direction = +1`` whatever ``drive_mode`` says: that is how LeRobot's bus reads a joint in
  degrees (a drive_mode 1 joint is listed in the import's report, ``drive_mode_ignored``);
* ``id`` is the motor's.

Servos the robot file holds still (``servos.held``: the SO-101's gripper) are not in the servo
map; their LeRobot entry is kept with the others in the calibration's servo report
(``servos.report.lerobot``).

Export (:func:`lerobot_from_calibration`) writes, for every joint, an entry whose LeRobot angle
equals fkdrl's within half a tick over the whole encoder: LeRobot's ``mid`` is fkdrl's
``zero_ticks`` exactly, and the rest is the two scales (``360 / 4095`` against ``360 / 4096``
per tick: ``|P - zero| / 4095 < 0.5`` of a tick). A motor imported and unchanged since is
written as imported; where its recorded range has a half-tick middle (LeRobot's wrist_roll,
``0 .. 4095``, always has), one end moves by a tick so that the middle is fkdrl's zero
(:attr:`LeRobotExport.adjusted`). Otherwise (a servo map from the wizard's servo step) the
entry is derived: ``homing_offset`` 0 (the servo's factory value: fkdrl never writes it, so
the ticks it calibrated are raw), the range centred on ``zero_ticks`` wide enough
for the joint's limits in the robot file (clipped to the encoder), ``drive_mode`` 0; such
entries are listed in :attr:`LeRobotExport.derived`. A joint whose servo runs reversed
(``direction = -1``) is refused (:class:`ReversedServoError`): LeRobot reads joints in degrees
without drive_mode, and no register of the STS3215 is documented to reverse a servo (its Phase
byte, address 18, is a special-function byte: LeRobot's Feetech bus clears its bit 4, the angle
feedback mode, and the table documents no direction bit), so no file makes LeRobot read that
joint the way fkdrl does. The held gripper is read in ``RANGE_0_100``, which applies ``drive_mode``; its
derived entry keeps ``drive_mode 1`` for a reversed gripper servo.
"""


from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from calibration.store import Calibration, CalibrationFileError
from policies.robot import RobotModel, ServoSpec

FIELDS = ("id", "drive_mode", "homing_offset", "range_min", "range_max")
"""The fields of one motor in a LeRobot calibration file, in its order."""

MAX_RES = 4095
"""LeRobot's ``model_resolution_table["sts3215"] - 1``: the top tick, and its degrees scale."""

HOMING_OFFSET_MAX = 2047
"""The STS3215's Homing_Offset is sign-magnitude with the sign in bit 11: +-2047."""

MIN_RANGE_TICKS = 114
"""The narrowest recorded range (ticks, 10 degrees) taken for a joint's: ``lerobot-calibrate``
records each joint's extremes while the person moves it, so a narrower one is a joint that was
not moved (a few ticks of encoder flicker), not a joint's range."""

MAX_FILE_BYTES = 1 << 20
"""The largest LeRobot calibration file read (1 MiB): one holds a few hundred bytes a motor."""

MAX_DEPTH = 32
"""The deepest nesting of JSON arrays and objects read (a calibration file nests 2 deep)."""

REPORT_KEY = "lerobot"
"""Where the imported LeRobot entries are kept in the calibration's servo report."""

LEROBOT_VERSION = "0.6.1"
"""The LeRobot release whose bus, follower and file format this module follows."""

NORM_DEGREES = "degrees"
NORM_RANGE_M100_100 = "range_m100_100"
NORM_RANGE_0_100 = "range_0_100"
"""LeRobot's ``MotorNormMode`` values. The SO-101 follower reads a robot file's joints in
``degrees`` (``use_degrees=True``, its default) and a held servo (the gripper) in
``range_0_100``."""


class LeRobotCalibrationError(ValueError):
    """A LeRobot calibration file that cannot be read or mapped; the message names the motor
    and field."""


class ReversedServoError(LeRobotCalibrationError):
    """A servo map with a reversed joint servo, which no LeRobot file can describe to LeRobot's
    follower (module docstring); ``joints`` names them."""

    def __init__(self, message: str, joints: tuple[str, ...]) -> None:
        super().__init__(message)
        self.joints = joints


@dataclass(frozen=True)
class LeRobotMotor:
    """One motor of a LeRobot calibration file (integers, Present_Position ticks)."""

    name: str
    id: int
    drive_mode: int
    homing_offset: int
    range_min: int
    range_max: int

    @property
    def mid(self) -> float:
        """LeRobot's joint zero: the middle of the recorded range (ticks)."""
        return (self.range_min + self.range_max) / 2.0

    def degrees(self, ticks: float) -> float:
        """LeRobot's ``DEGREES`` angle of a Present_Position reading (``motors_bus.py``): the
        same for either drive_mode."""
        return (ticks - self.mid) * 360.0 / MAX_RES

    def as_dict(self) -> dict[str, int]:
        return {k: int(getattr(self, k)) for k in FIELDS}


def _int(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise LeRobotCalibrationError(f"{where} must be an integer, got {value!r}")
    return value


def motors_from_dict(data: Any, where: str = "<lerobot>") -> dict[str, LeRobotMotor]:
    """Validate a parsed LeRobot calibration (motor name -> fields) and return its motors."""
    if not isinstance(data, Mapping) or not data:
        raise LeRobotCalibrationError(f"{where}: expected a JSON object of motors "
                                      "(name -> {id, drive_mode, homing_offset, range_min, "
                                      f"range_max}}), got {type(data).__name__}")
    out: dict[str, LeRobotMotor] = {}
    for name, entry in data.items():
        w = f"{where}: {name}"
        if not isinstance(entry, Mapping):
            raise LeRobotCalibrationError(f"{w}: expected an object, got {type(entry).__name__}")
        missing = [k for k in FIELDS if k not in entry]
        if missing:
            raise LeRobotCalibrationError(f"{w}: missing field(s) {missing}")
        unknown = sorted(set(entry) - set(FIELDS))
        if unknown:
            raise LeRobotCalibrationError(f"{w}: unknown field(s) {unknown}")
        m = LeRobotMotor(str(name), *(_int(entry[k], f"{w}.{k}") for k in FIELDS))
        if not 0 <= m.id <= 253:
            raise LeRobotCalibrationError(f"{w}.id must be 0..253, got {m.id}")
        if m.drive_mode not in (0, 1):
            raise LeRobotCalibrationError(f"{w}.drive_mode must be 0 or 1, got {m.drive_mode}")
        if abs(m.homing_offset) > HOMING_OFFSET_MAX:
            raise LeRobotCalibrationError(f"{w}.homing_offset must be within "
                                          f"+-{HOMING_OFFSET_MAX}, got {m.homing_offset}")
        for key in ("range_min", "range_max"):
            if not 0 <= getattr(m, key) <= MAX_RES:
                raise LeRobotCalibrationError(f"{w}.{key} must be 0..{MAX_RES}, "
                                              f"got {getattr(m, key)}")
        if m.range_min >= m.range_max:
            raise LeRobotCalibrationError(f"{w}: range_min {m.range_min} must be below "
                                          f"range_max {m.range_max}")
        span = m.range_max - m.range_min
        if span < MIN_RANGE_TICKS:
            raise LeRobotCalibrationError(
                f"{w}: range_min {m.range_min} .. range_max {m.range_max} spans {span} "
                f"tick{'s' if span != 1 else ''} ({span * 360.0 / MAX_RES:.1f} deg); a joint's "
                f"recorded range spans at least {MIN_RANGE_TICKS} ticks "
                f"({MIN_RANGE_TICKS * 360.0 / MAX_RES:.0f} deg): calibrate again, moving this "
                "joint through its whole range when lerobot-calibrate asks")
        out[m.name] = m
    ids = [m.id for m in out.values()]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise LeRobotCalibrationError(f"{where}: motor ids must be unique, got id(s) {dup}")
    return out


def _no_duplicate_keys(where: str) -> Any:
    """A ``json`` ``object_pairs_hook`` that refuses an object naming one key twice (``json``
    would keep the last silently: a motor's second entry would replace its first)."""

    def hook(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key, value in pairs:
            if key in out:
                raise LeRobotCalibrationError(f"{where}: {key!r} is given twice; a calibration "
                                              "names each motor (and each field) once")
            out[key] = value
        return out

    return hook


def _depth(text: str) -> int:
    """The deepest nesting of arrays and objects in JSON ``text`` (brackets inside strings
    not counted), found without parsing it, so a file nested too deep for ``json``'s
    recursion is refused by name rather than by a RecursionError."""
    depth = deepest = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth -= 1
    return deepest


def read_lerobot_file(path: str | Path) -> dict[str, LeRobotMotor]:
    """Read and validate a LeRobot calibration file: at most :data:`MAX_FILE_BYTES`, nested at
    most :data:`MAX_DEPTH` deep, each key once per object (:class:`LeRobotCalibrationError`
    names the file and what is wrong)."""
    p = Path(path)
    if p.exists() and not p.is_dir() and not p.is_file():
        # A FIFO or a device: reading it could block, or never end.
        raise LeRobotCalibrationError(f"{p}: not a regular file")
    try:
        with open(p, "rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)
        text = raw.decode("utf-8")
    except FileNotFoundError as err:
        raise LeRobotCalibrationError(f"{p}: no such file") from err
    except (OSError, UnicodeDecodeError) as err:
        raise LeRobotCalibrationError(f"{p}: cannot be read: {err}") from err
    if len(raw) > MAX_FILE_BYTES:
        raise LeRobotCalibrationError(f"{p}: larger than {MAX_FILE_BYTES} bytes; a LeRobot "
                                      "calibration file holds a few hundred bytes a motor")
    depth = _depth(text)
    if depth > MAX_DEPTH:
        raise LeRobotCalibrationError(f"{p}: JSON nested {depth} deep (at most {MAX_DEPTH}); "
                                      "a LeRobot calibration file nests 2 deep")
    try:
        data = json.loads(text, object_pairs_hook=_no_duplicate_keys(str(p)))
    except json.JSONDecodeError as err:
        raise LeRobotCalibrationError(f"{p}: not JSON: {err}") from err
    except RecursionError as err:  # not reached after the depth check; kept as a backstop
        raise LeRobotCalibrationError(f"{p}: JSON nested too deep to read") from err
    except LeRobotCalibrationError:
        raise  # a key given twice (the hook's)
    except ValueError as err:  # a number of more than 4,300 digits: no JSONDecodeError
        raise LeRobotCalibrationError(f"{p}: holds a number too long to read") from err
    return motors_from_dict(data, str(p))


def _check_names(motors: Mapping[str, LeRobotMotor], model: RobotModel, where: str) -> None:
    expected = [*model.joint_names, *(h.name for h in model.held)]
    missing = [n for n in expected if n not in motors]
    extra = [n for n in motors if n not in expected]
    if missing or extra:
        parts = []
        if missing:
            parts.append(f"no motor for {missing}")
        if extra:
            parts.append(f"motors {extra} are not joints of {model.name}")
        raise LeRobotCalibrationError(f"{where}: {'; '.join(parts)} (robot {model.name} has "
                                      f"joints {list(model.joint_names)} and held servos "
                                      f"{[h.name for h in model.held]})")


def servo_spec_from_motor(m: LeRobotMotor, nominal: ServoSpec) -> ServoSpec:
    """The fkdrl servo spec of a LeRobot motor (module docstring) for the joint of
    ``nominal`` (the robot file's entry: family, model and ticks per turn). Direction +1 for
    either drive_mode: LeRobot's bus reads a joint in ``DEGREES`` without it."""
    if nominal.ticks_per_rev != MAX_RES + 1:
        raise LeRobotCalibrationError(f"{m.name}: the robot file's servo has "
                                      f"{nominal.ticks_per_rev} ticks per turn; LeRobot's "
                                      f"Feetech calibration is for {MAX_RES + 1}")
    zero = math.floor(m.mid + 0.5)
    return ServoSpec(nominal.joint, m.id, nominal.family, nominal.model, nominal.ticks_per_rev,
                     1, zero)


def calibration_from_lerobot(motors: Mapping[str, LeRobotMotor], model: RobotModel, *,
                             source: str = "") -> Calibration:
    """A calibration with the servo step done from LeRobot's ``motors`` (the camera steps
    pending), for ``model``: every joint and held servo of the robot needs its motor."""
    _check_names(motors, model, source or "LeRobot calibration")
    specs = tuple(servo_spec_from_motor(motors[s.joint], s) for s in model.servos)
    report = {"method": "imported from a LeRobot calibration file", "source": source,
              REPORT_KEY: {name: m.as_dict() for name, m in motors.items()},
              "held": {h.name: motors[h.name].as_dict() for h in model.held},
              # LeRobot's bus reads these in degrees as if drive_mode were 0; so does fkdrl.
              "drive_mode_ignored": [j for j in model.joint_names if motors[j].drive_mode]}
    return Calibration.empty(model).with_step("servos", "done", servo_map=specs,
                                              servo_report=report)


@dataclass(frozen=True)
class LeRobotExport:
    """A LeRobot calibration (``motors``, JSON-ready), the motors whose entry was derived
    rather than carried over from an import (``derived``), and imported motors whose range
    moved by a tick so that its middle is fkdrl's zero (``adjusted``: motor -> what moved)."""

    motors: dict[str, dict[str, int]]
    derived: tuple[str, ...]
    adjusted: dict[str, str] = field(default_factory=dict)


def _span(lower: float, upper: float, zero: int) -> tuple[int, int]:
    """A range of ticks centred on ``zero`` that holds the joint limits (rad), clipped to the
    encoder symmetrically (LeRobot's zero is the range's middle)."""
    half = math.ceil(max(abs(lower), abs(upper)) * (MAX_RES + 1) / (2.0 * math.pi))
    half = max(1, min(half, zero, MAX_RES - zero))
    return zero - half, zero + half


def _whole_middle(m: LeRobotMotor, zero: int) -> tuple[LeRobotMotor, str]:
    """``m`` with its range moved by one tick at one end when its middle is half a tick from
    ``zero`` (``floor(mid + 0.5)``), so that LeRobot's zero is fkdrl's; and what moved."""
    if m.range_min + m.range_max == 2 * zero:
        return m, ""
    if m.range_max < MAX_RES:
        moved = replace(m, range_max=m.range_max + 1)
        return moved, f"range_max {m.range_max} -> {moved.range_max} (middle {m.mid:g} -> {zero})"
    # the top of the encoder (LeRobot's wrist_roll, 0 .. 4095): narrow from below
    moved = replace(m, range_min=m.range_min + 1)
    return moved, f"range_min {m.range_min} -> {moved.range_min} (middle {m.mid:g} -> {zero})"


def _reversed_error(joints: list[tuple[str, float]]) -> ReversedServoError:
    names = [j for j, _ in joints]
    apart = ", ".join(f"{j} up to {2.0 * math.degrees(a):.0f} deg" for j, a in joints)
    return ReversedServoError(
        f"{', '.join(names)}: the servo map reads {'this servo' if len(names) == 1 else 'these servos'} "
        "reversed (direction -1), which a LeRobot calibration cannot say: LeRobot's SO-101 "
        "follower reads its joints in degrees, where its Feetech bus ignores drive_mode "
        f"((Present_Position - mid) * 360 / 4095, lerobot/motors/motors_bus.py, LeRobot "
        f"{LEROBOT_VERSION}), so LeRobot would read the joint mirrored ({apart} from fkdrl), and "
        "no STS3215 register is documented to reverse a servo. Mount the servo as the arm's "
        "assembly guide does, so that it turns the robot file's positive way, calibrate the "
        "servos again (`fkdrl calibrate wizard --robot ROBOT --redo servos`), then export",
        tuple(names))


def lerobot_from_calibration(cal: Calibration, model: RobotModel) -> LeRobotExport:
    """The LeRobot calibration of ``cal``'s servo map (module docstring); a reversed joint
    servo raises :class:`ReversedServoError` naming every such joint."""
    if cal.servo_map is None:
        raise CalibrationFileError("the calibration has no servo map (its servo step is "
                                   f"{cal.steps.get('servos', 'pending')}): run the wizard's "
                                   "servo step (`fkdrl calibrate wizard --redo servos`) or "
                                   "import-lerobot first")
    imported = cal.servo_report.get(REPORT_KEY, {}) if isinstance(cal.servo_report, Mapping) else {}
    out: dict[str, dict[str, int]] = {}
    derived: list[str] = []
    adjusted: dict[str, str] = {}
    reversed_joints = [(s.joint, max(abs(j.lower), abs(j.upper)))
                       for s, j in zip(cal.servo_map, model.joints, strict=True) if s.direction < 0]
    if reversed_joints:
        raise _reversed_error(reversed_joints)
    for spec, joint in zip(cal.servo_map, model.joints, strict=True):
        raw = imported.get(spec.joint) if isinstance(imported, Mapping) else None
        if raw is not None:
            try:
                m = motors_from_dict({spec.joint: raw}, "servos.report.lerobot")[spec.joint]
            except LeRobotCalibrationError:
                m = None
            if m is not None and servo_spec_from_motor(m, spec) == spec:
                m, moved = _whole_middle(m, spec.zero_ticks)
                out[spec.joint] = m.as_dict()
                if moved:
                    adjusted[spec.joint] = moved
                continue
        if spec.ticks_per_rev != MAX_RES + 1:
            raise LeRobotCalibrationError(f"{spec.joint}: {spec.ticks_per_rev} ticks per turn; "
                                          f"LeRobot's Feetech calibration is for {MAX_RES + 1}")
        lo, hi = _span(joint.lower, joint.upper, spec.zero_ticks)
        out[spec.joint] = {"id": spec.id, "drive_mode": 0, "homing_offset": 0,
                           "range_min": lo, "range_max": hi}
        derived.append(spec.joint)
    for h in model.held:
        raw = imported.get(h.name) if isinstance(imported, Mapping) else None
        if raw is not None:
            try:
                out[h.name] = motors_from_dict({h.name: raw}, "servos.report.lerobot")[h.name].as_dict()
                continue
            except LeRobotCalibrationError:
                pass
        tick = 2.0 * math.pi / (MAX_RES + 1)
        ends = sorted(h.zero_ticks + h.direction * round(a / tick) for a in (h.lower, h.upper))
        out[h.name] = {"id": h.id, "drive_mode": int(h.direction < 0), "homing_offset": 0,
                       "range_min": max(0, ends[0]), "range_max": min(MAX_RES, ends[1])}
        derived.append(h.name)
    return LeRobotExport(out, tuple(derived), adjusted)
