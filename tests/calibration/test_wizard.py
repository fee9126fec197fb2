"""The wizard end to end on the mock robot, its resume/skip logic, and the CLI verbs."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.store import Calibration, load_calibration, load_intrinsics
from calibration.wizard import WizardError, WizardOptions, run_wizard
from hil.cli import main
from hil.sim.wizard_mock import MockEnv
from policies.robot import RobotModel

from .conftest import REAL_PHOTOS

pytest.importorskip("pybullet")


def test_mock_wizard_file_is_what_the_runner_loads(wizard_file: Path, arm4: RobotModel) -> None:
    cal = load_calibration(wizard_file, arm4)
    assert cal.steps == {"servos": "done", "intrinsics": "done", "extrinsics": "done",
                         "marker": "done", "check": "done"}
    env = MockEnv(arm4, seed=0, print_fn=lambda s: None)
    try:
        truth = env.true_camera
        # The marker's mount, through the calibrated camera and servos: within a millimetre.
        M = cal.require_marker().T_tool_marker
        assert np.linalg.norm(M[:3, 3] - env.true_marker.T_tool_marker[:3, 3]) < 1e-3
        assert cal.servo_map == env.true_servo_map  # zero offsets and the reversed servo found
        cam, T = cal.require_camera()
        assert abs(cam.fx / truth.fx - 1) < 0.005 and abs(cam.fy / truth.fy - 1) < 0.005
        assert np.linalg.norm(T[:3, 3] - env.true_T_base_cam[:3, 3]) < 0.005
        assert cal.extrinsics_report["check"]["ok"] is True
        assert cal.extrinsics_report["block_check"]["mean_mm"] < 2.0
        # The servo map reads the mock's true angles through the real bus code.
        from hil.bus import open_bus

        q = np.radians([30.0, 45.0, -60.0, 20.0])
        env.mock.reset_joints(q)
        with open_bus(env.mock.url, "feetech", arm4, cal.servo_map) as bus:
            np.testing.assert_allclose(bus.read_joint_positions(), q, atol=np.radians(0.2))
    finally:
        env.close()


class _Declines(MockEnv):
    def confirm(self, question: str) -> bool:
        return False


class _BrokenCamera(MockEnv):
    def table_board_frame(self, board, T_base_board):  # type: ignore[no-untyped-def]
        raise WizardError("camera unplugged")


def test_skip_resume_and_redo(tmp_path: Path, arm4: RobotModel) -> None:
    out = tmp_path / "cal.json"
    quiet = {"print_fn": lambda s: None}
    env = MockEnv(arm4, seed=1, **quiet)  # type: ignore[arg-type]
    try:
        cal = run_wizard(arm4, out, env, WizardOptions(
            skip=frozenset({"intrinsics", "extrinsics", "check"})))
    finally:
        env.close()
    assert cal.steps == {"servos": "done", "intrinsics": "skipped", "extrinsics": "skipped",
                         "marker": "skipped", "check": "skipped"}
    assert load_calibration(out, arm4).servo_map == cal.servo_map
    # A second run resumes: the finished step is kept, the person declines the others.
    env = _Declines(arm4, seed=2, **quiet)  # type: ignore[arg-type]
    try:
        again = run_wizard(arm4, out, env)
    finally:
        env.close()
    assert again.steps["servos"] == "done" and again.servo_map == cal.servo_map
    # A step that fails leaves the file with what was done, and names the problem.
    env = _BrokenCamera(arm4, seed=1, **quiet)  # type: ignore[arg-type]
    try:
        with pytest.raises(WizardError, match="intrinsics"):
            run_wizard(arm4, out, env, WizardOptions(redo=frozenset({"extrinsics"}),
                                                     skip=frozenset({"intrinsics"})))
    finally:
        env.close()
    assert load_calibration(out, arm4).steps["servos"] == "done"
    with pytest.raises(WizardError, match="unknown step"):
        run_wizard(arm4, out, _Declines(arm4, **quiet), WizardOptions(skip=frozenset({"x"})))  # type: ignore[arg-type]


def test_wizard_refuses_a_file_for_another_robot(tmp_path: Path, arm4: RobotModel) -> None:
    from calibration.store import save_calibration
    from policies.robot import load_robot

    out = save_calibration(tmp_path / "c.json", Calibration.empty(load_robot("arm7")))
    env = MockEnv(arm4, print_fn=lambda s: None)
    try:
        with pytest.raises(WizardError, match="--fresh"):
            run_wizard(arm4, out, env)
    finally:
        env.close()


# -- CLI ---------------------------------------------------------------------------------------


def test_cli_intrinsics_from_a_folder(tmp_path: Path, chessboard_views: tuple,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    images, truth = chessboard_views
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i, img in enumerate(images):
        cv2.imwrite(str(folder / f"view{i:02d}.png"), img)
    (folder / "notes.txt").write_text("not an image")
    cv2.imwrite(str(folder / "empty.png"), np.full_like(images[0], 128))
    out = tmp_path / "intr.json"
    rc = main(["calibrate", "intrinsics", "--images", str(folder), "--pattern", "chessboard",
               "--cols", "9", "--rows", "6", "--square", "0.025", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0
    assert "RMS reprojection error" in text and "camera matrix K" in text
    assert "skipped empty.png: board not found" in text
    cam, report = load_intrinsics(out)
    assert abs(cam.fx / truth.fx - 1) < 0.005
    assert report["rms_px"] < 0.3 and len(report["views_used"]) >= 10


@pytest.mark.skipif(not (REAL_PHOTOS / "left01.jpg").exists(),
                    reason="real chessboard photos come with Debian's opencv-doc package")
def test_cli_intrinsics_on_real_photographs(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "real"
    folder.mkdir()
    for p in sorted(REAL_PHOTOS.glob("left[0-9]*.jpg")):
        (folder / p.name).write_bytes(p.read_bytes())
    out = tmp_path / "real.json"
    rc = main(["calibrate", "intrinsics", "--images", str(folder), "--pattern", "chessboard",
               "--cols", "9", "--rows", "6", "--square", "0.025", "--out", str(out)])
    assert rc == 0
    assert "RMS reprojection error" in capsys.readouterr().out
    cam, _ = load_intrinsics(out)
    assert 520 < cam.fx < 545


def _render_table(cal: Calibration, model: RobotModel, bump: np.ndarray | None = None,
                  block: tuple[float, float, float] | None = None) -> np.ndarray:
    from hil.sim.camera import PAPER_THICKNESS, SimBoard, default_virtual_camera
    from policies.world import SimWorld

    with SimWorld(model) as world:
        world.reset_joints([2.5, 0.5, 0.0, 0.0])
        cam = default_virtual_camera(world)
        if bump is not None:
            cam.T_base_cam = cam.T_base_cam @ bump
        if block is None:
            world.place_block(3.0, 3.0, 0.0)
            assert cal.table_board is not None
            T = cal.table_board.T_base_board.copy()
            T[2, 3] += PAPER_THICKNESS
            SimBoard(world, cal.table_board.board, T)
        else:
            world.place_block(*block)
        return cam.render()


def test_cli_check_locate_show(tmp_path: Path, wizard_file: Path, arm4: RobotModel,
                               capsys: pytest.CaptureFixture[str]) -> None:
    from calibration.camera import transform_from_rt

    cal = load_calibration(wizard_file, arm4)
    base = ["--robot", "arm4", "--calibration", str(wizard_file)]
    img = tmp_path / "table.png"
    cv2.imwrite(str(img), _render_table(cal, arm4))
    assert main(["calibrate", "check", *base, "--image", str(img)]) == 0
    assert "OK: the stored extrinsics hold" in capsys.readouterr().out
    cv2.imwrite(str(img), _render_table(cal, arm4, bump=transform_from_rt([0, 0.02, 0], [0.01, 0, 0])))
    assert main(["calibrate", "check", *base, "--image", str(img), "--json"]) == 1
    assert json.loads(capsys.readouterr().out)["ok"] is False

    shot = tmp_path / "block.png"
    cv2.imwrite(str(shot), _render_table(cal, arm4, block=(0.16, 0.04, 0.3)))
    assert main(["calibrate", "locate", *base, "--image", str(shot), "--json"]) == 0
    det = json.loads(capsys.readouterr().out)
    assert det["found"] and np.linalg.norm(np.array(det["xy"]) - [0.16, 0.04]) < 0.003
    assert len(det["target_pose"]) == 6

    assert main(["calibrate", "show", str(wizard_file), "--robot", "arm4"]) == 0
    assert "servo wrist" in capsys.readouterr().out
    assert main(["calibrate", "show", str(wizard_file), "--robot", "arm7"]) == 2


def test_cli_board_and_extrinsics(tmp_path: Path, wizard_file: Path, arm4: RobotModel,
                                  capsys: pytest.CaptureFixture[str]) -> None:
    png = tmp_path / "board.png"
    assert main(["calibrate", "board", "--pattern", "charuco", "--cols", "7", "--rows", "5",
                 "--square", "0.03", "--marker", "0.022", "--out", str(png)]) == 0
    assert cv2.imread(str(png)) is not None
    cal = load_calibration(wizard_file, arm4)
    img = tmp_path / "table.png"
    cv2.imwrite(str(img), _render_table(cal, arm4))
    assert cal.table_board is not None
    T = cal.table_board.T_base_board
    yaw = float(np.degrees(np.arctan2(T[1, 0], T[0, 0])))
    out = tmp_path / "extr.json"
    rc = main(["calibrate", "extrinsics", "--robot", "arm4", "--intrinsics", str(wizard_file),
               "--image", str(img), "--pattern", "charuco", "--cols", "7", "--rows", "5",
               "--square", "0.03", "--marker", "0.022",
               "--board-pose", f"{T[0, 3]},{T[1, 3]},{yaw}", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    got = load_calibration(out, arm4)
    assert got.T_base_cam is not None and cal.T_base_cam is not None
    assert np.linalg.norm(got.T_base_cam[:3, 3] - cal.T_base_cam[:3, 3]) < 0.002
