"""LeRobot calibration files: import into a servo map, export back, and the joint zero they
share (LeRobot's middle of the recorded range is the robot file's zero).

LeRobot's side is written here from LeRobot 0.6.1's own code, not from ours:

* ``MotorsBus._normalize`` / ``_unnormalize`` (``src/lerobot/motors/motors_bus.py``), with
  ``FeetechMotorsBus.apply_drive_mode = True`` (``src/lerobot/motors/feetech/feetech.py``) and
  ``model_resolution_table["sts3215"] = 4096`` (``src/lerobot/motors/feetech/tables.py``):
  ``DEGREES`` is ``(P - mid) * 360 / 4095``, neither clamped nor flipped by drive_mode;
  ``RANGE_M100_100`` clamps ``P`` into the range, maps it onto -100..100 and negates it for
  drive_mode 1; ``RANGE_0_100`` maps onto 0..100 and takes ``100 - x`` for drive_mode 1. The way
  back truncates with ``int()``.
* ``MotorCalibration(id, drive_mode, homing_offset, range_min, range_max)`` (motors_bus.py).
* The follower's modes (``src/lerobot/robots/so_follower/so_follower.py``, ``use_degrees=True``
  by default in ``config_so_follower.py``): shoulder_pan .. wrist_roll in ``DEGREES``, the
  gripper in ``RANGE_0_100``; ``calibrate()`` writes drive_mode 0 and wrist_roll's range 0..4095.
* ``FeetechMotorsBus._get_half_turn_homings``: ``Present_Position = Actual_Position -
  Homing_Offset``, the offset chosen as ``actual - int(4095 / 2)``; Homing_Offset is
  sign-magnitude with the sign in bit 11 (``STS_SMS_SERIES_ENCODINGS_TABLE``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from lerobot_calibration import LEROBOT_FILE

from calibration.lerobot import (
    LeRobotCalibrationError,
    ReversedServoError,
    calibration_from_lerobot,
    lerobot_from_calibration,
    motors_from_dict,
)
from calibration.store import Calibration, load_calibration, save_calibration
from firmware_protocol.feetech_tables import Sts3215
from firmware_protocol.units import decode_sign_magnitude, encode_sign_magnitude
from hil.cli import main
from hil.joint_map import JointMap
from policies.robot import ServoSpec, load_robot

# -- LeRobot 0.6.1's side (module docstring) ------------------------------------------------

DEGREES, RANGE_M100_100, RANGE_0_100 = "degrees", "range_m100_100", "range_0_100"
STS3215_MAX_RES = 4096 - 1
FOLLOWER_MODES = {"shoulder_pan": DEGREES, "shoulder_lift": DEGREES, "elbow_flex": DEGREES,
                  "wrist_flex": DEGREES, "wrist_roll": DEGREES, "gripper": RANGE_0_100}
HALF_TICK_DEG = 0.5 * 360.0 / 4096


def lerobot_normalize(present: float, cal: dict[str, int], mode: str) -> float:
    """What LeRobot's Feetech bus reads for a Present_Position, by norm mode."""
    lo, hi, flip = cal["range_min"], cal["range_max"], bool(cal["drive_mode"])
    if mode == DEGREES:
        return (present - (lo + hi) / 2) * 360 / STS3215_MAX_RES
    frac = (min(hi, max(lo, present)) - lo) / (hi - lo)
    if mode == RANGE_M100_100:
        return -(frac * 200 - 100) if flip else frac * 200 - 100
    assert mode == RANGE_0_100
    return 100 - frac * 100 if flip else frac * 100


def lerobot_unnormalize(value: float, cal: dict[str, int], mode: str) -> int:
    """The Goal_Position LeRobot's Feetech bus writes for a value, by norm mode."""
    lo, hi, flip = cal["range_min"], cal["range_max"], bool(cal["drive_mode"])
    if mode == DEGREES:
        return int(value * STS3215_MAX_RES / 360 + (lo + hi) / 2)
    if mode == RANGE_M100_100:
        v = min(100.0, max(-100.0, -value if flip else value))
        return int((v + 100) / 200 * (hi - lo) + lo)
    assert mode == RANGE_0_100
    v = min(100.0, max(0.0, 100 - value if flip else value))
    return int(v / 100 * (hi - lo) + lo)


def lerobot_present(actual: int, homing_offset: int) -> int:
    """Feetech: ``Present_Position = Actual_Position - Homing_Offset``."""
    return actual - homing_offset


def lerobot_half_turn_homing(actual: int) -> int:
    return actual - int(STS3215_MAX_RES / 2)


SO101 = load_robot("so101")


def test_joint_zero_and_angles_agree_with_lerobots_degrees() -> None:
    motors = motors_from_dict(LEROBOT_FILE)
    cal = calibration_from_lerobot(motors, SO101)
    assert cal.servo_map is not None and cal.steps["servos"] == "done"
    assert [s.id for s in cal.servo_map] == [1, 2, 3, 4, 5]
    assert [s.zero_ticks for s in cal.servo_map] == [2025, 2024, 1991, 2017, 2052]
    assert all(s.direction == 1 for s in cal.servo_map)
    jm = JointMap.for_model(SO101, cal.servo_map)
    rng = np.random.default_rng(0)
    for _ in range(50):
        ticks = np.array([rng.integers(m.range_min, m.range_max + 1)
                          for m in (motors[j] for j in SO101.joint_names)])
        ours = np.degrees(jm.radians_from_ticks(ticks))
        theirs = np.array([motors[j].degrees(t) for j, t in zip(SO101.joint_names, ticks,
                                                                strict=True)])
        # half a tick of rounding the middle, and 360/4095 against 360/4096 per tick
        assert np.all(np.abs(ours - theirs) <= 0.5 * 360 / 4096 + abs(theirs) / 4096 + 1e-9)
    # at LeRobot's zero the robot file's angle is zero
    mids = np.array([round(motors[j].mid + 1e-9) for j in SO101.joint_names])
    assert np.all(np.abs(jm.radians_from_ticks(mids)) <= math.pi / 4096 + 1e-12)


# The file as exported back: the two ranges whose middle falls on a half tick move one end by a
# tick onto fkdrl's zero (wrist_flex 887 .. 3146: 2016.5 -> 2017; wrist_roll 133 .. 3970).
EXPORTED_BACK = {**LEROBOT_FILE,
                 "wrist_flex": {**LEROBOT_FILE["wrist_flex"], "range_max": 3147},
                 "wrist_roll": {**LEROBOT_FILE["wrist_roll"], "range_max": 3971}}


def test_round_trip_gives_back_the_file_with_whole_tick_middles() -> None:
    cal = calibration_from_lerobot(motors_from_dict(LEROBOT_FILE), SO101)
    export = lerobot_from_calibration(cal, SO101)
    assert export.motors == EXPORTED_BACK and export.derived == ()
    assert export.adjusted == {"wrist_flex": "range_max 3146 -> 3147 (middle 2016.5 -> 2017)",
                               "wrist_roll": "range_max 3970 -> 3971 (middle 2051.5 -> 2052)"}
    # the moved file imports to the same servo map, and then exports unchanged
    again = calibration_from_lerobot(motors_from_dict(export.motors), SO101)
    assert again.servo_map == cal.servo_map
    assert lerobot_from_calibration(again, SO101).motors == EXPORTED_BACK
    # LeRobot's own wrist_roll range, 0 .. 4095, cannot grow at the top: it narrows from below
    full = {**LEROBOT_FILE, "wrist_roll": {**LEROBOT_FILE["wrist_roll"], "range_min": 0,
                                           "range_max": 4095}}
    export = lerobot_from_calibration(calibration_from_lerobot(motors_from_dict(full), SO101),
                                      SO101)
    assert export.motors["wrist_roll"]["range_min"] == 1
    assert export.adjusted["wrist_roll"] == "range_min 0 -> 1 (middle 2047.5 -> 2048)"


def test_a_servo_map_of_our_own_exports_and_imports_back() -> None:
    cal = Calibration.empty(SO101).with_step("servos", "done", servo_map=SO101.servos)
    export = lerobot_from_calibration(cal, SO101)
    assert set(export.derived) == {*SO101.joint_names, "gripper"}
    pan = export.motors["shoulder_pan"]
    assert pan["homing_offset"] == 0 and (pan["range_min"] + pan["range_max"]) / 2 == 2048
    # wide enough for the joint's limits
    assert (pan["range_max"] - 2048) * 2 * math.pi / 4096 >= SO101.joints[0].upper
    back = calibration_from_lerobot(motors_from_dict(export.motors), SO101)
    assert back.servo_map == SO101.servos


def _edited(motor: str, **changes: Any) -> dict[str, Any]:
    data = json.loads(json.dumps(LEROBOT_FILE))
    data[motor].update(changes)
    return data


@pytest.mark.parametrize(("data", "message"), [
    pytest.param(_edited("elbow_flex", drive_mode=2), r"elbow_flex\.drive_mode must be 0 or 1",
                 id="drive-mode"),
    pytest.param(_edited("wrist_roll", range_min=4000), r"wrist_roll: range_min 4000 must be "
                 r"below range_max 3970", id="range-inverted"),
    pytest.param(_edited("gripper", homing_offset=3000), r"gripper\.homing_offset must be "
                 r"within \+-2047", id="offset"),
    pytest.param(_edited("gripper", id=5), r"motor ids must be unique, got id\(s\) \[5\]",
                 id="duplicate-id"),
    pytest.param(_edited("shoulder_pan", range_max="3292"), r"shoulder_pan\.range_max must be an "
                 r"integer", id="string"),
    pytest.param([1, 2], r"expected a JSON object of motors", id="not-object"),
])
def test_malformed_files_are_refused_by_field(data: Any, message: str) -> None:
    with pytest.raises(LeRobotCalibrationError, match=message):
        motors_from_dict(data)


def test_a_file_for_another_arm_names_the_motors() -> None:
    data = {k: v for k, v in LEROBOT_FILE.items() if k != "gripper"}
    data["elbow"] = LEROBOT_FILE["gripper"]
    with pytest.raises(LeRobotCalibrationError, match=r"no motor for \['gripper'\]; motors "
                       r"\['elbow'\] are not joints of so101"):
        calibration_from_lerobot(motors_from_dict(data), SO101)


def test_cli_import_then_export(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "my_follower.json"
    src.write_text(json.dumps(LEROBOT_FILE, indent=4))
    cal_path, out = tmp_path / "cal.json", tmp_path / "back.json"
    assert main(["calibrate", "import-lerobot", str(src), "--robot", "so101",
                 "--out", str(cal_path)]) == 0
    text = capsys.readouterr().out
    assert "shoulder_pan" in text and "written" in text
    cal = load_calibration(cal_path, SO101)
    assert cal.servo_map is not None and cal.servo_map[2].zero_ticks == 1991
    assert main(["calibrate", "export-lerobot", str(cal_path), "--robot", "so101",
                 "--out", str(out)]) == 0
    assert json.loads(out.read_text()) == EXPORTED_BACK
    assert "wrist_roll: range_max 3970 -> 3971" in capsys.readouterr().out
    # an existing file is not replaced without --force; a bad file is a usage error
    assert main(["calibrate", "export-lerobot", str(cal_path), "--robot", "so101",
                 "--out", str(out)]) == 2
    assert "exists; pass --force" in capsys.readouterr().err
    src.write_text(json.dumps(_edited("wrist_flex", drive_mode=-1)))
    assert main(["calibrate", "import-lerobot", str(src), "--robot", "so101",
                 "--out", str(cal_path)]) == 2
    assert "wrist_flex.drive_mode must be 0 or 1" in capsys.readouterr().err


def _import(tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str | bytes
            ) -> tuple[int, list[str], Path]:
    src, cal_path = tmp_path / "follower.json", tmp_path / "cal.json"
    src.write_bytes(text.encode() if isinstance(text, str) else text)
    rc = main(["calibrate", "import-lerobot", str(src), "--robot", "so101",
               "--out", str(cal_path)])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.out + cap.err
    return rc, cap.err.splitlines(), cal_path


def test_a_motor_named_twice_is_refused_not_the_last_kept(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # The second elbow_flex, reversed, would silently replace the first (json keeps the last).
    body = json.dumps(LEROBOT_FILE, indent=4)[:-2]
    second = json.dumps({**LEROBOT_FILE["elbow_flex"], "drive_mode": 1})
    rc, err, cal_path = _import(tmp_path, capsys, f'{body},\n    "elbow_flex": {second}\n}}')
    assert rc == 2 and len(err) == 1
    assert "'elbow_flex' is given twice" in err[0] and "follower.json" in err[0]
    assert not cal_path.exists()
    # a field named twice inside one motor too
    rc, err, _ = _import(tmp_path, capsys, json.dumps(LEROBOT_FILE).replace(
        '"drive_mode": 0,', '"drive_mode": 0, "drive_mode": 1,', 1))
    assert rc == 2 and len(err) == 1 and "'drive_mode' is given twice" in err[0]


@pytest.mark.parametrize(("lo", "hi", "ticks", "deg"), [(2000, 2001, "1 tick", "0.1 deg"),
                                                        (1900, 2013, "113 ticks", "9.9 deg")])
def test_a_range_too_small_for_a_joint_is_refused_with_the_numbers(
        lo: int, hi: int, ticks: str, deg: str) -> None:
    with pytest.raises(LeRobotCalibrationError,
                       match=rf"elbow_flex: range_min {lo} \.\. range_max {hi} spans {ticks} "
                             rf"\({deg}\); a joint's recorded range spans at least 114 ticks"):
        motors_from_dict(_edited("elbow_flex", range_min=lo, range_max=hi))
    # the narrowest range taken is a joint's
    assert motors_from_dict(_edited("elbow_flex", range_min=1900, range_max=2014))


def test_deep_nesting_and_oversized_files_are_one_line_errors(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    deep = "[" * 200_000 + "]" * 200_000
    rc, err, _ = _import(tmp_path, capsys, deep)
    assert rc == 2 and len(err) == 1 and "JSON nested 200000 deep (at most 32)" in err[0]
    # brackets inside a string are text, not nesting: refused for what it is
    rc, err, _ = _import(tmp_path, capsys, json.dumps({"x" + "[" * 100: 1}))
    assert rc == 2 and len(err) == 1 and "expected an object, got int" in err[0]
    big = json.dumps(LEROBOT_FILE) + " " * (1 << 20)
    rc, err, _ = _import(tmp_path, capsys, big)
    assert rc == 2 and len(err) == 1 and "larger than 1048576 bytes" in err[0]
    # the same file without the padding imports
    rc, err, _ = _import(tmp_path, capsys, json.dumps(LEROBOT_FILE))
    assert rc == 0, err


# -- LeRobot's formulas, pinned ---------------------------------------------------------------


def test_lerobots_formulas_as_its_code_has_them() -> None:
    cal = {"id": 5, "drive_mode": 0, "homing_offset": 0, "range_min": 1000, "range_max": 3000}
    flipped = {**cal, "drive_mode": 1}
    # degrees: the middle is zero, 4095 ticks a turn, and drive_mode changes nothing
    assert lerobot_normalize(2000, cal, DEGREES) == 0.0
    assert lerobot_normalize(3000, cal, DEGREES) == pytest.approx(1000 * 360 / 4095)
    assert lerobot_normalize(3000, flipped, DEGREES) == lerobot_normalize(3000, cal, DEGREES)
    assert lerobot_normalize(4000, cal, DEGREES) == pytest.approx(2000 * 360 / 4095)  # no clamp
    # the ranges: clamped, and flipped by drive_mode
    assert lerobot_normalize(1500, cal, RANGE_M100_100) == -50.0
    assert lerobot_normalize(1500, flipped, RANGE_M100_100) == 50.0
    assert lerobot_normalize(500, cal, RANGE_M100_100) == -100.0
    assert lerobot_normalize(1500, cal, RANGE_0_100) == 25.0
    assert lerobot_normalize(1500, flipped, RANGE_0_100) == 75.0
    # and back, truncated
    assert lerobot_unnormalize(90.0, cal, DEGREES) == int(90 * 4095 / 360 + 2000) == 3023
    assert lerobot_unnormalize(50.0, flipped, RANGE_M100_100) == 1500
    assert lerobot_unnormalize(75.0, flipped, RANGE_0_100) == 1500
    # our reading of LeRobot's degrees is the same formula, for either drive_mode
    for dm in (0, 1):
        m = motors_from_dict({**LEROBOT_FILE, "wrist_roll": {**cal, "drive_mode": dm}})
        assert m["wrist_roll"].degrees(2345) == lerobot_normalize(2345, cal, DEGREES)


def test_homing_offset_sign_and_encoding_match_lerobots() -> None:
    # lerobot-calibrate at the middle of the range: the offset makes the servo read 2047
    actual = 3517
    offset = lerobot_half_turn_homing(actual)
    assert lerobot_present(actual, offset) == 2047
    reg = Sts3215.HOMING_OFFSET.value
    assert (reg.address, reg.size) == (31, 2)  # LeRobot's "Homing_Offset": (31, 2)
    assert reg.note == "present = actual - offset" and reg.sign_bit == 11
    # sign-magnitude, the sign in bit 11 (LeRobot's STS_SMS_SERIES_ENCODINGS_TABLE)
    assert encode_sign_magnitude(-1470, 11) == (1 << 11) | 1470
    assert decode_sign_magnitude((1 << 11) | 1470, 11) == -1470


def test_import_reads_drive_mode_as_lerobots_bus_does(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    data = _edited("elbow_flex", drive_mode=1)
    cal = calibration_from_lerobot(motors_from_dict(data), SO101)
    assert cal.servo_map is not None and cal.servo_map[2].direction == 1
    assert cal.servo_report["drive_mode_ignored"] == ["elbow_flex"]
    jm = JointMap.for_model(SO101, cal.servo_map)
    m = data["elbow_flex"]
    for p in np.linspace(m["range_min"], m["range_max"], 100).round():
        ticks = np.array([s.zero_ticks for s in cal.servo_map], dtype=float)
        ticks[2] = p
        ours = math.degrees(float(jm.radians_from_ticks(ticks)[2]))
        assert abs(ours - lerobot_normalize(p, m, DEGREES)) <= HALF_TICK_DEG  # 882+3100: whole
    src = tmp_path / "f.json"
    src.write_text(json.dumps(data))
    assert main(["calibrate", "import-lerobot", str(src), "--robot", "so101",
                 "--out", str(tmp_path / "cal.json")]) == 0
    assert "drive_mode 1 on elbow_flex: LeRobot's bus reads a joint in degrees without it" in (
        capsys.readouterr().out)


# -- every joint agrees within half a tick, or the export refuses -------------------------------


@pytest.fixture(scope="module")
def so101_wizard(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``fkdrl calibrate wizard --mock --robot so101``, servo step only (its wrist_roll servo is
    mounted reversed)."""
    out = tmp_path_factory.mktemp("so101-wizard") / "so101.json"
    assert main(["calibrate", "wizard", "--mock", "--robot", "so101", "--out", str(out),
                 "--fresh", "--skip", "intrinsics,extrinsics,marker,check"]) == 0
    return out


def _remounted(cal: Calibration) -> Calibration:
    """``cal`` with every reversed servo turned over (what the refusal asks for): direction +1,
    the same zero."""
    assert cal.servo_map is not None
    specs = tuple(ServoSpec(s.joint, s.id, s.family, s.model, s.ticks_per_rev, 1, s.zero_ticks)
                  for s in cal.servo_map)
    return cal.with_step("servos", "done", servo_map=specs, servo_report=cal.servo_report)


def _check_every_joint(cal: Calibration, motors: dict[str, dict[str, int]]) -> None:
    """At 100 points over each joint's range, LeRobot's reading (the follower's mode) of the
    exported file equals fkdrl's joint angle within half a tick; the held gripper's 0..100
    likewise spans its [lower, upper]."""
    assert cal.servo_map is not None
    jm = JointMap.for_model(SO101, cal.servo_map)
    rest = np.array([s.zero_ticks for s in cal.servo_map], dtype=np.float64)
    for k, (spec, joint) in enumerate(zip(cal.servo_map, SO101.joints, strict=True)):
        assert FOLLOWER_MODES[spec.joint] == DEGREES
        q = np.linspace(joint.lower, joint.upper, 100)
        points = np.clip(np.round(spec.zero_ticks + spec.direction * q * 4096 / (2 * math.pi)),
                         0, 4095)
        for p in points:
            ticks = rest.copy()
            ticks[k] = p
            ours = math.degrees(float(jm.radians_from_ticks(ticks)[k]))
            theirs = lerobot_normalize(p, motors[spec.joint], DEGREES)
            assert abs(ours - theirs) <= HALF_TICK_DEG, (spec.joint, p, ours, theirs)
    for h in SO101.held:
        m = motors[h.name]
        assert FOLLOWER_MODES[h.name] == RANGE_0_100
        for p in np.linspace(m["range_min"], m["range_max"], 100).round():
            ours = h.direction * (p - h.zero_ticks) * 2 * math.pi / 4096
            pct = lerobot_normalize(p, m, RANGE_0_100)
            theirs = h.lower + pct / 100 * (h.upper - h.lower)
            assert abs(math.degrees(ours - theirs)) <= HALF_TICK_DEG, (h.name, p)


def test_wizard_calibration_with_a_reversed_servo_is_refused_with_the_remedy(
        so101_wizard: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cal = load_calibration(so101_wizard, SO101)
    assert cal.servo_map is not None
    assert [s.joint for s in cal.servo_map if s.direction < 0] == ["wrist_roll"]
    with pytest.raises(ReversedServoError) as err:
        lerobot_from_calibration(cal, SO101)
    assert err.value.joints == ("wrist_roll",)
    out = tmp_path / "my_arm.json"
    assert main(["calibrate", "export-lerobot", str(so101_wizard), "--robot", "so101",
                 "--out", str(out)]) == 2
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and "wrist_roll: the servo map reads this servo reversed" in lines[0]
    assert "ignores drive_mode" in lines[0] and "wrist_roll up to 326 deg from fkdrl" in lines[0]
    assert "Mount the servo as the arm's assembly guide does" in lines[0]
    assert not out.exists()


def test_wizard_calibration_remounted_agrees_at_every_joint(
        so101_wizard: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cal = _remounted(load_calibration(so101_wizard, SO101))
    path, out = tmp_path / "cal.json", tmp_path / "my_arm.json"
    save_calibration(path, cal)
    assert main(["calibrate", "export-lerobot", str(path), "--robot", "so101",
                 "--out", str(out)]) == 0
    motors = json.loads(out.read_text())
    assert all(m["drive_mode"] == 0 for m in motors.values())
    _check_every_joint(cal, motors)
    back = calibration_from_lerobot(motors_from_dict(motors), SO101)
    assert back.servo_map == cal.servo_map


@pytest.mark.parametrize("source", ["imported", "robot-file"])
def test_every_joint_agrees_within_half_a_tick(source: str) -> None:
    own = Calibration.empty(SO101).with_step("servos", "done", servo_map=SO101.servos)
    if source == "imported":
        cal = calibration_from_lerobot(motors_from_dict(LEROBOT_FILE), SO101)
        # the imported gripper is LeRobot's, not the robot file's held servo: joints only
        motors = {**lerobot_from_calibration(cal, SO101).motors,
                  "gripper": lerobot_from_calibration(own, SO101).motors["gripper"]}
    else:
        cal, motors = own, lerobot_from_calibration(own, SO101).motors
    _check_every_joint(cal, motors)
