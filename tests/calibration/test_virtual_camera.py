"""The virtual camera's pixel conventions: a rendered point lands where OpenCV projects it."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calibration.boards import BoardSpec
from calibration.camera import CameraIntrinsics, project_points
from calibration.intrinsics import detect_chessboard
from policies.robot import RobotModel

pytest.importorskip("pybullet")

from hil.sim.camera import (
    SimBoard,
    VirtualCamera,
    default_camera_pose,
    default_virtual_camera,
    projection_matrix,
    table_board_pose,
)
from policies.world import SimWorld

BOARD = BoardSpec("chessboard", 9, 6, 0.02)
K = CameraIntrinsics(600.0, 590.0, 330.0, 230.0, 640, 480)


def _corner_offsets(model: RobotModel, dist: tuple[float, ...] | None,
                    supersample: int = 2) -> np.ndarray:
    with SimWorld(model) as world:
        world.reset_joints([2.5, 0.5, 0.0, 0.0])
        cam = VirtualCamera(world, K, default_camera_pose(model), distortion=dist,
                            supersample=supersample)
        world.place_block(3.0, 3.0, 0.0)  # out of view
        sb = SimBoard(world, BOARD, table_board_pose(0.1, 0.06, -0.2))
        img = cam.render()
        assert img.shape == (480, 640, 3) and img.dtype == np.uint8
        found = detect_chessboard(img, BOARD.cols, BOARD.rows)
        assert found is not None
        pts = (sb.T_base_board[:3, :3] @ BOARD.corner_points().T).T + sb.T_base_board[:3, 3]
        expected = project_points(cam.intrinsics, cam.T_base_cam, pts)
        if np.abs(found - expected).max() > 5:  # the detector may list the corners reversed
            found = found[::-1]
        return found - expected


def test_rendered_corners_land_where_opencv_projects_them(arm4: RobotModel) -> None:
    d = _corner_offsets(arm4, None)
    bias = np.abs(d.mean(axis=0))
    rms = float(np.sqrt((d**2).sum(axis=1).mean()))
    assert bias.max() < 0.05, f"pixel-centre convention off by {bias} px"
    assert rms < 0.15


def test_lens_distortion_is_applied_to_the_image(arm4: RobotModel) -> None:
    d = _corner_offsets(arm4, (-0.25, 0.08, 0.001, -0.0005, 0.0))
    assert float(np.sqrt((d**2).sum(axis=1).mean())) < 0.2


def test_image_is_bgr_with_a_red_block(arm4: RobotModel) -> None:
    with SimWorld(arm4) as world:
        world.reset_joints([2.5, 0.5, 0.0, 0.0])
        cam = default_virtual_camera(world)
        world.place_block(0.17, 0.0, 0.0)
        img = cam.render()
        uv = project_points(cam.intrinsics, cam.T_base_cam, [[0.17, 0.0, 0.015]])[0]
        b, g, r = img[round(uv[1]), round(uv[0])].astype(int)
        assert r > 120 and r > 3 * b and r > 3 * g


def test_projection_matrix_maps_the_principal_point_to_its_pixel() -> None:
    P = projection_matrix(500.0, 500.0, 10.0, 20.0, 64, 48, 0.1, 10.0)
    # The renderer samples pixel i at NDC 2 i / W - 1 (see the module docstring).
    clip = P @ np.array([0.0, 0.0, -1.0, 1.0])  # a point on the optical axis (GL eye frame)
    ndc = clip[:3] / clip[3]
    assert ndc[0] == pytest.approx(2 * 10.0 / 64 - 1)
    # Rows are counted from the bottom there: row v from the top is row H - 1 - v.
    assert ndc[1] == pytest.approx(2 * (48 - 1 - 20.0) / 48 - 1)


def test_camera_renders_a_world_under_its_lock(arm4: RobotModel) -> None:
    import threading

    lock = threading.RLock()
    with SimWorld(arm4) as world:
        cam = default_virtual_camera(world, lock=lock)
        with lock:  # re-entrant: a caller holding the lock can still render
            img = cam.render()
        assert img.shape == (cam.intrinsics.height, cam.intrinsics.width, 3)
        assert cam.intrinsics.dist  # the mock camera has lens distortion
        assert cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).std() > 5
