"""LeRobot calibration files: import into a servo map, export back, and the joint zero they
share (LeRobot's middle of the recorded range is the robot file's zero)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from calibration.lerobot import (
    LeRobotCalibrationError,
    calibration_from_lerobot,
    lerobot_from_calibration,
    motors_from_dict,
)
from calibration.store import Calibration, load_calibration
from hil.cli import main
from hil.joint_map import JointMap
from policies.robot import load_robot

# A calibration as lerobot-calibrate writes it for an SO-101 follower (values of the kind it
# records: half-turn homing offsets, ranges in offset Present_Position ticks; the elbow's range
# is lopsided, so its middle is not 2047, and the mid of wrist_flex falls on a half tick).
LEROBOT_FILE: dict[str, dict[str, int]] = {
    "shoulder_pan": {"id": 1, "drive_mode": 0, "homing_offset": -1470, "range_min": 758,
                     "range_max": 3292},
    "shoulder_lift": {"id": 2, "drive_mode": 0, "homing_offset": 157, "range_min": 822,
                      "range_max": 3226},
    "elbow_flex": {"id": 3, "drive_mode": 0, "homing_offset": -1096, "range_min": 882,
                   "range_max": 3100},
    "wrist_flex": {"id": 4, "drive_mode": 0, "homing_offset": 1179, "range_min": 887,
                   "range_max": 3146},
    "wrist_roll": {"id": 5, "drive_mode": 0, "homing_offset": -1504, "range_min": 133,
                   "range_max": 3970},
    "gripper": {"id": 6, "drive_mode": 0, "homing_offset": 1407, "range_min": 1990,
                "range_max": 3416},
}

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


def test_round_trip_gives_back_the_file() -> None:
    cal = calibration_from_lerobot(motors_from_dict(LEROBOT_FILE), SO101)
    export = lerobot_from_calibration(cal, SO101)
    assert export.motors == LEROBOT_FILE and export.derived == ()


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
    assert json.loads(out.read_text()) == LEROBOT_FILE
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
