"""Block localization in the mock world with the extrinsics from a calibration (not the
simulator's truth)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from calibration.localize import RED, BlockDetection, HsvRange, locate_block
from calibration.store import load_calibration
from policies.robot import RobotModel
from policies.targets import fold_quarter_turn, sample_blocks, target_pose_for_block

pb = pytest.importorskip("pybullet")

from hil.sim.camera import default_virtual_camera  # noqa: E402
from policies.world import SimWorld  # noqa: E402


def test_fifty_placements_with_calibrated_extrinsics(world: SimWorld, arm4: RobotModel,
                                                     wizard_file: Path) -> None:
    cal = load_calibration(wizard_file, arm4)
    cam = default_virtual_camera(world)  # the camera the wizard calibrated
    assert not np.allclose(cal.T_base_cam, cam.T_base_cam)  # estimated, not the truth
    xy, yaw = sample_blocks(arm4, np.random.default_rng(7), 50)
    pos_err, yaw_err = [], []
    for p, a in zip(xy, yaw, strict=True):
        world.place_block(float(p[0]), float(p[1]), float(a))
        det = locate_block(cam.render(), cal, arm4)
        assert det.found, det.reason
        assert det.count == 1 and 0.5 < det.confidence <= 1.0
        assert det.z == pytest.approx(arm4.table_height + arm4.block_size / 2)
        pos_err.append(np.linalg.norm(det.xy - p))
        yaw_err.append(abs(float(fold_quarter_turn(det.yaw - a))))
    mean_mm = 1000 * float(np.mean(pos_err))
    median_deg = float(np.degrees(np.median(yaw_err)))
    assert mean_mm < 2.0, f"mean position error {mean_mm:.2f} mm"
    assert median_deg < 3.0, f"median yaw error {median_deg:.2f} deg"


def test_target_pose_follows_the_robot_rule(world: SimWorld, arm4: RobotModel,
                                            wizard_file: Path) -> None:
    cal = load_calibration(wizard_file, arm4)
    world.place_block(0.17, 0.05, 0.3)
    det = locate_block(default_virtual_camera(world).render(), cal, arm4)
    np.testing.assert_allclose(det.target_pose(arm4),
                               target_pose_for_block(arm4, det.xy, det.yaw))


def test_no_block(world: SimWorld, arm4: RobotModel, wizard_file: Path) -> None:
    cal = load_calibration(wizard_file, arm4)
    world.place_block(3.0, 3.0, 0.0)
    det = locate_block(default_virtual_camera(world).render(), cal, arm4)
    assert not det.found and det.count == 0
    assert det.reason.startswith("no block")
    assert np.isnan(det.xy).all() and det.confidence == 0.0
    with pytest.raises(ValueError, match="no block"):
        det.target_pose(arm4)


def test_several_blocks(world: SimWorld, arm4: RobotModel, wizard_file: Path) -> None:
    cal = load_calibration(wizard_file, arm4)
    h = arm4.block_size / 2
    vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[h, h, h], rgbaColor=[0.85, 0.1, 0.1, 1],
                               physicsClientId=world.client)
    other = pb.createMultiBody(0, -1, vis, basePosition=[0.2, -0.08, h],
                               physicsClientId=world.client)
    try:
        world.place_block(0.14, 0.07, 0.2)
        det = locate_block(default_virtual_camera(world).render(), cal, arm4)
    finally:
        pb.removeBody(other, physicsClientId=world.client)
    assert not det.found and det.count == 2
    assert "several blocks" in det.reason and len(det.candidates) == 2


def test_speckle_noise_is_ignored(world: SimWorld, arm4: RobotModel, wizard_file: Path) -> None:
    cal = load_calibration(wizard_file, arm4)
    world.place_block(0.18, -0.05, -0.4)
    img = default_virtual_camera(world).render()
    rng = np.random.default_rng(3)
    for u, v in zip(rng.integers(0, 640, 60), rng.integers(0, 480, 60), strict=True):
        img[v : v + 2, u : u + 2] = (30, 30, 220)  # small red specks
    det = locate_block(img, cal, arm4)
    assert det.found, det.reason
    assert np.linalg.norm(det.xy - [0.18, -0.05]) < 0.003


def test_hsv_ranges_and_errors(arm4: RobotModel, wizard_file: Path) -> None:
    cal = load_calibration(wizard_file, arm4)
    assert HsvRange.parse("100,130") == HsvRange(100, 130)
    with pytest.raises(ValueError):
        HsvRange.parse("1,2,3")
    blue = np.zeros((480, 640, 3), np.uint8)
    det = locate_block(blue, cal, arm4, hsv=(RED, HsvRange(100, 130)))
    assert isinstance(det, BlockDetection) and det.reason == "no block: no red region"
    with pytest.raises(ValueError, match="calibrated at 640x480"):
        locate_block(np.zeros((100, 100, 3), np.uint8), cal, arm4)
    with pytest.raises(ValueError, match="needs T_base_cam"):
        locate_block(blue, cal.camera, arm4)


def test_shipped_mock_calibration_locates_blocks_in_the_mock_world(world: SimWorld,
                                                                   arm4: RobotModel) -> None:
    from calibration.store import load_shipped_calibration

    cal = load_shipped_calibration("arm4-mock", arm4)
    assert cal.servo_map == arm4.servos  # the demo's mock servos are mounted as the file says
    cam = default_virtual_camera(world)
    for p, a in [((0.13, -0.1), 0.2), ((0.21, 0.1), -0.6), ((0.17, 0.0), 1.0)]:
        world.place_block(p[0], p[1], a)
        det = locate_block(cam.render(), cal, arm4)
        assert det.found and np.linalg.norm(det.xy - p) < 0.002
