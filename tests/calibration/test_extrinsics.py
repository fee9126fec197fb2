"""Camera pose in the base frame: table board (solvePnP), hand-eye with the board on the arm,
and the check that notices a bumped camera."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.boards import BoardSpec, default_table_board, default_tool_board
from calibration.camera import look_at, project_points, transform_from_rt
from calibration.extrinsics import (
    ExtrinsicsError,
    check_extrinsics,
    extrinsics_from_hand_eye,
    extrinsics_from_table_boards,
)
from calibration.intrinsics import BoardView, detect_board
from policies.kinematics import fk
from policies.robot import RobotModel

pytest.importorskip("pybullet")

from hil.sim.camera import (
    SimBoard,
    VirtualCamera,
    carried_board_poses,
    default_camera_pose,
    default_intrinsics,
    default_virtual_camera,
    table_board_pose,
    tool_board_mount,
)
from policies.world import SimWorld


def _rot_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


@pytest.fixture(scope="module")
def table_view(arm4: RobotModel) -> tuple[BoardView, np.ndarray, VirtualCamera]:
    with SimWorld(arm4) as world:
        world.reset_joints([2.5, 0.5, 0.0, 0.0])
        world.place_block(3.0, 3.0, 0.0)
        cam = default_virtual_camera(world)
        board = default_table_board()
        T_bb = table_board_pose(0.07, 0.09, 0.0)
        SimBoard(world, board, T_bb)
        view = detect_board(cam.render(), board, "table")
        assert view is not None and len(view.ids) >= 18
        return view, T_bb, cam


def test_table_board_gives_the_camera_pose(table_view: tuple) -> None:
    view, T_bb, cam = table_view
    res = extrinsics_from_table_boards([view], [T_bb], cam.intrinsics)
    assert np.linalg.norm(res.T_base_cam[:3, 3] - cam.T_base_cam[:3, 3]) < 0.003
    assert _rot_deg(res.T_base_cam[:3, :3], cam.T_base_cam[:3, :3]) < 0.3
    assert res.rms_px < 0.3
    assert res.residual_mm < 0.5
    assert res.method == "table_board"


def test_check_holds_then_notices_a_bumped_camera(table_view: tuple) -> None:
    view, T_bb, cam = table_view
    T = extrinsics_from_table_boards([view], [T_bb], cam.intrinsics).T_base_cam
    ok = check_extrinsics(view, T_bb, cam.intrinsics, T)
    assert ok.ok and ok.rms_px < 0.5 and ok.moved_mm < 0.5
    bumped = T @ transform_from_rt([0.0, 0.01, 0.0], [0.005, 0.0, 0.0])  # 5 mm, 0.6 deg
    moved = check_extrinsics(view, T_bb, cam.intrinsics, bumped)
    assert not moved.ok
    assert moved.moved_mm == pytest.approx(5.0, abs=1.0)
    assert moved.rotated_deg == pytest.approx(np.degrees(0.01), abs=0.1)
    assert "MOVED" in moved.text()


def test_board_carried_by_the_arm_gives_the_camera_pose(arm4: RobotModel) -> None:
    board = default_tool_board()
    T_ee_board = tool_board_mount()
    with SimWorld(arm4) as world:
        world.place_block(3.0, 3.0, 0.0)
        cam = VirtualCamera(world, default_intrinsics(), default_camera_pose(arm4))
        sb = SimBoard(world, board, np.eye(4))
        views, tool_poses = [], []
        for q in carried_board_poses(arm4, cam.intrinsics, cam.T_base_cam, board, T_ee_board,
                                     np.random.default_rng(0)):
            T_be = fk(arm4, q)  # what the joint readings say
            world.reset_joints(q)
            sb.set_pose(T_be @ T_ee_board)
            view = detect_board(cam.render(), board, f"pose{len(views)}")
            if view is not None and len(view.ids) >= 6:
                views.append(view)
                tool_poses.append(T_be)
            if len(views) == 8:
                break
    assert len(views) == 8
    res = extrinsics_from_hand_eye(views, tool_poses, cam.intrinsics)
    assert np.linalg.norm(res.T_base_cam[:3, 3] - cam.T_base_cam[:3, 3]) < 0.003
    assert _rot_deg(res.T_base_cam[:3, :3], cam.T_base_cam[:3, :3]) < 0.3
    assert res.T_ee_board is not None
    assert np.linalg.norm(res.T_ee_board[:3, 3] - T_ee_board[:3, 3]) < 0.003
    assert res.rms_px < 0.5 and res.residual_mm < 2.0
    with pytest.raises(ExtrinsicsError, match=">= 3 views"):
        extrinsics_from_hand_eye(views[:2], tool_poses[:2], cam.intrinsics)


def test_several_table_placements_combine() -> None:
    from calibration.camera import CameraIntrinsics

    cam = CameraIntrinsics(500, 500, 320, 240, 640, 480)
    T_base_cam = look_at([0.4, -0.4, 0.5], [0.15, 0.0, 0.0])
    board = default_table_board()
    views, poses = [], []
    for k, (x, y, yaw) in enumerate([(0.05, 0.1, 0.0), (0.1, -0.02, 0.5)]):
        T_bb = table_board_pose(x, y, yaw, z=0.0)
        pts = board.corner_points() @ T_bb[:3, :3].T + T_bb[:3, 3]
        uv = project_points(cam, T_base_cam, pts)
        views.append(BoardView(f"p{k}", uv, board.corner_points(),
                               np.arange(board.n_corners, dtype=np.int32), (640, 480)))
        poses.append(T_bb)
    res = extrinsics_from_table_boards(views, poses, cam)
    np.testing.assert_allclose(res.T_base_cam, T_base_cam, atol=1e-6)
    assert res.n_views == 2 and res.residual_mm < 1e-3


@pytest.mark.parametrize("yaw", [0.0, np.pi], ids=["as-laid", "turned-half-way"])
def test_chessboard_table_board_orientation_is_resolved(arm4: RobotModel, yaw: float) -> None:
    board = BoardSpec("chessboard", 7, 4, 0.025)  # 7 + 4 odd: the two ends differ in colour
    with SimWorld(arm4) as world:
        world.reset_joints([2.5, 0.5, 0.0, 0.0])
        world.place_block(3.0, 3.0, 0.0)
        cam = default_virtual_camera(world)
        x0, y0, x1, y1 = board.extent()
        T_bb = table_board_pose(0.0, 0.0, yaw)  # then centred on the workspace:
        T_bb[:3, 3] = [0.17, 0.0, T_bb[2, 3]] - T_bb[:3, :3] @ [(x0 + x1) / 2, (y0 + y1) / 2, 0]
        SimBoard(world, board, T_bb)
        view = detect_board(cam.render(), board, "table")
        assert view is not None
        res = extrinsics_from_table_boards([view], [T_bb], cam.intrinsics)
    assert np.linalg.norm(res.T_base_cam[:3, 3] - cam.T_base_cam[:3, 3]) < 0.003
    assert res.residual_mm < 1.0


def test_reversed_chessboard_corners_are_turned_back() -> None:
    import cv2

    from calibration.intrinsics import detect_chessboard, orient_chessboard

    board = BoardSpec("chessboard", 7, 4, 0.025)
    img, _ = board.image(px_per_square=40)
    found = detect_chessboard(img, 7, 4)
    assert found is not None
    np.testing.assert_allclose(found[0], [79.5, 79.5], atol=0.5)  # the first inner corner
    gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    np.testing.assert_allclose(orient_chessboard(gray, found[::-1], 7, 4), found)
    even = BoardSpec("chessboard", 6, 4, 0.025)  # ends alike: left as found
    pts = detect_chessboard(even.image(px_per_square=40)[0], 6, 4)
    assert pts is not None
    np.testing.assert_allclose(orient_chessboard(gray, pts[::-1], 6, 4), pts[::-1])
