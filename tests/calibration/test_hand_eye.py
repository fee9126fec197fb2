"""``fkdrl calibrate hand-eye``: the mock world, a folder with a joints file, the joints file's
errors, and the wizard's hand-eye extrinsics."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.boards import default_tool_board
from calibration.handeye import HandEyeInputError, pair_images, read_joints_file
from calibration.intrinsics import detect_board
from calibration.store import (
    Calibration,
    load_calibration,
    load_shipped_calibration,
    save_calibration,
    shipped_calibration_path,
)
from hil.cli import main
from policies.robot import RobotModel

pytest.importorskip("pybullet")

from hil.sim.camera import default_camera_pose, tool_board_mount

SHIPPED = shipped_calibration_path("arm4-mock")  # the mock camera's intrinsics, and servos


def _rot_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


@pytest.fixture(scope="module")
def pose_folder(tmp_path_factory: pytest.TempPathFactory, arm4: RobotModel
                ) -> tuple[Path, np.ndarray]:
    """Eight images of the board carried by the mock arm, and their joint readings. In some
    the arm hides part of the board, as it would for a person: those must be skipped."""
    from hil.sim.wizard_mock import MockEnv

    folder = tmp_path_factory.mktemp("hand-eye")
    env = MockEnv(arm4, seed=3, print_fn=lambda s: None, servo_faults=False)
    qs = []
    try:
        samples = env.hand_eye_samples(arm4, default_tool_board(), None)
        for s in samples:
            cv2.imwrite(str(folder / f"{s.name}.png"), s.image)
            qs.append(s.q)
            if len(qs) == 8:
                break
        samples.close()
    finally:
        env.close()
    return folder, np.array(qs)


def _write_csv(path: Path, qs: np.ndarray, header: str | None = None,
               names: list[str] | None = None) -> Path:
    lines = [] if header is None else [header]
    for k, q in enumerate(qs):
        cells = [f"{v:.9f}" for v in q]
        lines.append(",".join(([names[k]] if names else []) + cells))
    path.write_text("# joint readings, rad\n" + "\n".join(lines) + "\n")
    return path


def test_cli_mock_recovers_the_camera_pose_and_keeps_the_file(
        tmp_path: Path, arm4: RobotModel, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cal.json"
    shutil.copy(SHIPPED, out)  # servos, intrinsics, table-board extrinsics and check done
    before = load_calibration(out, arm4)
    rc = main(["calibrate", "hand-eye", "--robot", "arm4", "--mock", "--poses", "8",
               "--out", str(out)])  # the intrinsics come from the file
    text = capsys.readouterr().out
    assert rc == 0
    assert "mm mean" in text and "mm max" in text and "px RMS" in text
    assert "T_base_cam =" in text and "T_ee_board =" in text and f"wrote {out}" in text
    cal = load_calibration(out, arm4)
    truth = default_camera_pose(arm4)
    assert cal.T_base_cam is not None
    assert np.linalg.norm(cal.T_base_cam[:3, 3] - truth[:3, 3]) < 0.003
    assert _rot_deg(cal.T_base_cam[:3, :3], truth[:3, :3]) < 0.3
    rep = cal.extrinsics_report
    assert rep["method"] == "hand_eye" and rep["views"] == 8 and len(rep["poses"]) == 8
    assert rep["mean_mm"] < 2.0 and rep["max_mm"] < 5.0 and rep["rms_px"] < 0.5
    mount = np.array(rep["T_ee_board"])
    assert np.linalg.norm(mount[:3, 3] - tool_board_mount()[:3, 3]) < 0.003
    # The other sections are kept; the old check no longer applies to the new extrinsics.
    assert cal.servo_map == before.servo_map and cal.camera == before.camera
    assert cal.table_board is not None and before.table_board is not None
    np.testing.assert_array_equal(cal.table_board.T_base_board, before.table_board.T_base_board)
    assert cal.steps == {"servos": "done", "intrinsics": "done", "extrinsics": "done",
                         "marker": "stale", "check": "stale"}
    assert cal.marker == before.marker  # kept, to be measured again through the new pose


def test_cli_without_intrinsics_says_what_is_missing(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["calibrate", "hand-eye", "--robot", "arm4", "--mock",
               "--out", str(tmp_path / "new.json")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "no camera intrinsics" in err and "--intrinsics FILE" in err
    assert not (tmp_path / "new.json").exists()


@pytest.mark.parametrize("form", ["csv", "csv-named", "json-named"])
def test_cli_offline_from_a_folder(tmp_path: Path, arm4: RobotModel, form: str,
                                   pose_folder: tuple[Path, np.ndarray],
                                   capsys: pytest.CaptureFixture[str]) -> None:
    folder, qs = pose_folder
    names = [f"pose{k:02d}.png" for k in range(len(qs))]
    order = np.random.default_rng(0).permutation(len(qs))  # named rows in any order
    if form == "csv":
        joints = _write_csv(tmp_path / "joints.csv", qs)
    elif form == "csv-named":
        joints = _write_csv(tmp_path / "joints.csv", qs[order],
                            "image," + ",".join(arm4.joint_names), [names[k] for k in order])
    else:
        joints = tmp_path / "joints.json"
        joints.write_text(json.dumps({"joints": list(arm4.joint_names), "poses": [
            {"image": names[k], "q": qs[k].tolist()} for k in order]}))
    out = tmp_path / "cal.json"
    rc = main(["calibrate", "hand-eye", "--robot", "arm4", "--intrinsics", str(SHIPPED),
               "--images", str(folder), "--joints", str(joints), "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    hidden = [n for n in names if detect_board(cv2.imread(str(folder / n)),
                                               default_tool_board()) is None]
    assert f"hand-eye from {len(names) - len(hidden)} poses" in text and "mm mean" in text
    assert all(f"skipped {n}: board not found" in text for n in hidden)
    cal = load_calibration(out, arm4)
    truth = default_camera_pose(arm4)
    assert cal.T_base_cam is not None and cal.camera is not None
    assert np.linalg.norm(cal.T_base_cam[:3, 3] - truth[:3, 3]) < 0.003
    assert cal.steps["extrinsics"] == "done" and cal.steps["intrinsics"] == "done"
    assert cal.servo_map is None  # nothing invented for the sections not calibrated


def test_cli_offline_names_a_joints_file_that_does_not_fit(
        tmp_path: Path, pose_folder: tuple[Path, np.ndarray],
        capsys: pytest.CaptureFixture[str]) -> None:
    folder, qs = pose_folder
    base = ["calibrate", "hand-eye", "--robot", "arm4", "--intrinsics", str(SHIPPED),
            "--images", str(folder), "--out", str(tmp_path / "cal.json")]
    short = _write_csv(tmp_path / "short.csv", qs[:7])
    assert main([*base, "--joints", str(short)]) == 2
    err = capsys.readouterr().err
    assert "has 7 rows but the folder has 8 images" in err and "pose00.png" in err
    bad = tmp_path / "bad.csv"
    lines = [",".join(f"{v:.6f}" for v in q) for q in qs]
    lines[2] = ",".join(lines[2].split(",")[:3])  # row 3 lost its wrist angle
    bad.write_text("\n".join(lines) + "\n")
    assert main([*base, "--joints", str(bad)]) == 2
    assert "row 3 (line 3): 3 joint angles, arm4 has 4" in capsys.readouterr().err
    assert main([*base]) == 2
    assert "--images needs --joints" in capsys.readouterr().err
    assert not (tmp_path / "cal.json").exists()


def test_joints_file_errors_name_the_row(tmp_path: Path, arm4: RobotModel) -> None:
    images = [Path(f"pose{k:02d}.png") for k in range(3)]
    q = [0.1, 1.0, -0.5, 0.2]
    p = tmp_path / "j.json"
    p.write_text(json.dumps([q, q, [*q, 0.0]]))
    with pytest.raises(HandEyeInputError, match=r"row 3: 5 joint angles, arm4 has 4"):
        read_joints_file(p, arm4)
    p.write_text(json.dumps([q, [10.0, 57.0, -30.0, 12.0], q]))
    with pytest.raises(HandEyeInputError, match=r"row 2: joint 'base_yaw' = 10.0: not an angle "
                                                r"in radians \(degrees\?\)"):
        read_joints_file(p, arm4)
    p.write_text(json.dumps({"joints": ["a", "b", "c", "d"], "poses": [q]}))
    with pytest.raises(HandEyeInputError, match="base_yaw, shoulder, elbow, wrist"):
        read_joints_file(p, arm4)
    c = tmp_path / "j.csv"
    c.write_text("0.1,1.0,-0.5,0.2\n0.1,abc,-0.5,0.2\n")
    with pytest.raises(HandEyeInputError, match=r"row 2 \(line 2\): joint 'shoulder': 'abc'"):
        read_joints_file(c, arm4)
    c.write_text("image,base_yaw,shoulder,elbow,wrist\npose00.png,0.1,1,-0.5,0.2\n"
                 "pose09.png,0.1,1,-0.5,0.2\npose02.png,0.1,1,-0.5,0.2\n")
    rows = read_joints_file(c, arm4)
    with pytest.raises(HandEyeInputError, match=r"row 2: image 'pose09.png' is not in"):
        pair_images(images, rows, c)
    c.write_text("0.1,1,-0.5,0.2\n" * 4)
    with pytest.raises(HandEyeInputError, match=r"has 4 rows but the folder has 3 images.*row 4 "
                                                r"has no image"):
        pair_images(images, read_joints_file(c, arm4), c)


def test_rotations_about_one_axis_do_not_determine_the_camera(arm4: RobotModel) -> None:
    from calibration.extrinsics import ExtrinsicsError
    from calibration.handeye import HandEyeSample, calibrate_hand_eye
    from hil.sim.wizard_mock import MockEnv

    env = MockEnv(arm4, seed=3, print_fn=lambda s: None, servo_faults=False)
    try:
        s = next(env.hand_eye_samples(arm4, default_tool_board(), None))
    finally:
        env.close()
    cam = load_shipped_calibration("arm4-mock", arm4).camera
    assert cam is not None
    # The same view three times with only the base turned: the readings say one axis.
    samples = [HandEyeSample(f"p{k}", s.image, s.q + np.array([0.1 * k, 0.0, 0.0, 0.0])) for k in range(3)]
    with pytest.raises(ExtrinsicsError, match="one axis"):
        calibrate_hand_eye(samples, default_tool_board(), arm4, cam)


def test_mock_wizard_with_hand_eye_extrinsics(tmp_path: Path, arm4: RobotModel,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    shipped = load_shipped_calibration("arm4-mock", arm4)
    out = save_calibration(tmp_path / "wiz.json", Calibration.empty(arm4).with_step(
        "intrinsics", "done", camera=shipped.camera, camera_report=shipped.camera_report))
    rc = main(["calibrate", "wizard", "--mock", "--robot", "arm4", "--mock-nominal-servos",
               "--skip", "servos", "--extrinsics", "hand-eye", "--poses", "8",
               "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0
    assert "hand-eye from 8 poses" in text and "OK: the stored extrinsics hold" in text
    cal = load_calibration(out, arm4)
    assert cal.steps["extrinsics"] == "done" and cal.steps["check"] == "done"
    assert cal.extrinsics_report["method"] == "hand_eye"
    assert cal.T_base_cam is not None and cal.table_board is not None  # kept for `check`
    truth = default_camera_pose(arm4)
    assert np.linalg.norm(cal.T_base_cam[:3, 3] - truth[:3, 3]) < 0.003
    assert cal.extrinsics_report["check"]["ok"] is True
    assert cal.extrinsics_report["block_check"]["mean_mm"] < 2.0
