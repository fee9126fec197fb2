"""Shared, expensive fixtures: the mock world's views and one unattended wizard run."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from calibration.boards import BoardSpec, default_intrinsics_board
from calibration.camera import CameraIntrinsics
from policies.robot import RobotModel, load_robot

TRUE_K = CameraIntrinsics(600.0, 602.0, 322.0, 236.0, 640, 480)
TRUE_DIST = (-0.22, 0.07, 0.0012, -0.0008, 0.0)
REAL_PHOTOS = Path("/usr/share/doc/opencv-doc/examples/data")  # Debian package opencv-doc


@pytest.fixture(scope="session")
def arm4() -> RobotModel:
    return load_robot("arm4")


def render_views(model: RobotModel, board: BoardSpec, dist: tuple[float, ...] | None,
                 count: int, seed: int) -> tuple[list[np.ndarray], CameraIntrinsics]:
    """Images of ``board`` held in front of a camera with ``TRUE_K`` (and ``dist``)."""
    from hil.sim.camera import SimBoard, VirtualCamera, default_camera_pose, random_board_poses
    from policies.world import SimWorld

    with SimWorld(model) as world:
        world.reset_joints([2.5, 0.5, 0.0, 0.0])  # arm turned away
        cam = VirtualCamera(world, TRUE_K, default_camera_pose(model), distortion=dist)
        sb = SimBoard(world, board, np.eye(4))
        rng = np.random.default_rng(seed)
        images = []
        for T in random_board_poses(TRUE_K, cam.T_base_cam, board, count, rng):
            sb.set_pose(T)
            images.append(cam.render())
        sb.remove()
        return images, cam.intrinsics


@pytest.fixture(scope="session")
def chessboard_views(arm4: RobotModel) -> tuple[list[np.ndarray], CameraIntrinsics]:
    return render_views(arm4, default_intrinsics_board(), None, 12, seed=1)


@pytest.fixture(scope="session")
def distorted_views(arm4: RobotModel) -> tuple[list[np.ndarray], CameraIntrinsics]:
    return render_views(arm4, default_intrinsics_board(), TRUE_DIST, 14, seed=2)


@pytest.fixture(scope="session")
def wizard_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``fkdrl calibrate wizard --mock --robot arm4`` run once, unattended, through the CLI."""
    from hil.cli import main

    out = tmp_path_factory.mktemp("wizard") / "arm4.json"
    rc = main(["calibrate", "wizard", "--mock", "--robot", "arm4", "--out", str(out),
               "--views", "10", "--fresh"])
    assert rc == 0
    return out


@pytest.fixture(scope="module")
def world(arm4: RobotModel) -> Iterator[Any]:
    """The mock world with the arm turned away from the table (a block on it in full view)."""
    pytest.importorskip("pybullet")
    from policies.world import SimWorld

    with SimWorld(arm4) as w:
        w.reset_joints([2.5, 0.5, 0.0, 0.0])
        yield w
