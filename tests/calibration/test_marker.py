"""The tool marker: found in the mock camera's frames with the expected accuracy, no
observation (never a pose) when it is missing, partly hidden or implausible, its file form, and
its mount recovered from views (synthetic, and by the wizard on the mock)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from calibration.camera import project_points
from calibration.marker import (
    MarkerError,
    ToolMarker,
    ToolObserver,
    predicted_corners,
    solve_marker_mount,
)
from calibration.store import Calibration, load_calibration, save_calibration
from policies.ik import solve_ik
from policies.kinematics import fk, rotation_angle_between
from policies.robot import RobotModel
from policies.targets import sample_blocks, target_pose_for_block

pb = pytest.importorskip("pybullet")

from hil.sim.camera import (  # noqa: E402
    default_virtual_camera,
    mock_tool_marker,
)
from policies.world import SimWorld  # noqa: E402

POSES = 4


def _reach_poses(model: RobotModel, n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xy, yaw = sample_blocks(model, rng, n)
    targets = target_pose_for_block(model, xy, yaw)
    return solve_ik(model, targets, np.broadcast_to(model.home_q, (n, model.n_joints)))


@pytest.fixture(scope="module")
def frames(arm4: RobotModel) -> Iterator[dict[str, Any]]:
    """Renders of the mock arm4 at reach poses: images, true tool poses, the joints, the
    world and camera (left set up for the tests that paint over or move things)."""
    world = SimWorld(arm4)
    cam = default_virtual_camera(world)
    world.place_block(3.0, 3.0, 0.0)
    images, truths = [], []
    qs = _reach_poses(arm4, POSES)
    for q in qs:
        world.reset_joints(q)
        images.append(cam.render())
        truths.append(world.tool_transform())
    yield {"images": images, "truths": truths, "q": qs, "cam": cam, "world": world}
    world.close()


def _observer(arm4: RobotModel, cam: Any) -> ToolObserver:
    return ToolObserver(mock_tool_marker(arm4), cam.intrinsics, cam.T_base_cam)


def test_marker_found_in_rendered_frames_with_expected_accuracy(
        arm4: RobotModel, frames: dict[str, Any]) -> None:
    obs = _observer(arm4, frames["cam"])
    pos, rot = [], []
    for img, T, q in zip(frames["images"], frames["truths"], frames["q"], strict=True):
        o, _ = obs(img, fk(arm4, q))
        if o is None:
            continue
        pos.append(np.linalg.norm(o.position - T[:3, 3]))
        if o.orientation_known:
            rot.append(np.degrees(rotation_angle_between(o.T_base_tool[:3, :3], T[:3, :3])))
        assert o.err_px < 0.5 and np.isfinite(o.pose[:3]).all()
    assert len(pos) >= POSES - 1
    assert np.median(pos) < 2e-3, np.round(np.array(pos) * 1e3, 2)
    assert max(pos) < 6e-3
    assert rot and np.median(rot) < 1.5


def test_a_missing_or_hidden_marker_is_no_observation(arm4: RobotModel,
                                                      frames: dict[str, Any]) -> None:
    obs = _observer(arm4, frames["cam"])
    img, q = frames["images"][0], frames["q"][0]
    T_exp = fk(arm4, q)
    o, _ = obs(img, T_exp)
    assert o is not None
    uv = predicted_corners(obs.marker, obs.cam, obs.T_base_cam, T_exp)
    # Half of the marker behind something grey (a link, a hand): not seen.
    hidden = img.copy()
    half = np.array([uv[0], uv[1], (uv[1] + uv[2]) / 2, (uv[0] + uv[3]) / 2])
    cv2.fillPoly(hidden, [np.round(half).astype(np.int32)], (120, 120, 120))
    o, why = obs(hidden, T_exp)
    assert o is None and why
    # One corner clipped: the outline no longer fits the square, or is not found.
    clipped = img.copy()
    cv2.circle(clipped, tuple(int(v) for v in np.round(uv[2])), 4, (120, 120, 120), -1)
    o, why = obs(clipped, T_exp)
    assert o is None, why
    # Another frame of an empty table.
    blank = np.full_like(img, 200)
    o, why = obs(blank, T_exp)
    assert o is None and "not found" in why
    # A marker where the arm cannot be: implausible.
    far = T_exp.copy()
    far[:3, 3] += [0.0, 0.0, 0.08]
    obs_far = ToolObserver(obs.marker, obs.cam, obs.T_base_cam, roi_margin_px=400)
    o, why = obs_far(img, far)
    assert o is None and "implausible" in why


def test_the_arm_hides_the_marker_when_it_faces_away(arm4: RobotModel,
                                                     frames: dict[str, Any]) -> None:
    """Base turned so that the tool's marker side faces away from the camera, the link
    between: rendered, not detected, no pose."""
    world, cam = frames["world"], frames["cam"]
    q = arm4.home_q.copy()
    q[0] = np.radians(120.0)
    q[3] = np.radians(-90.0)
    world.reset_joints(q)
    img = cam.render()
    T = world.tool_transform()
    facing = (T @ mock_tool_marker(arm4).T_tool_marker)[:3, 2] @ (cam.T_base_cam[:3, 3] - T[:3, 3])
    assert facing < 0  # the printed face looks away from the camera
    o, why = _observer(arm4, cam)(img, fk(arm4, q))
    assert o is None, why


def test_marker_file_form_and_validation() -> None:
    T = np.eye(4)
    T[:3, 3] = [-0.03, 0.014, 0.0]
    m = ToolMarker("4x4_50", 7, 0.025, T)
    assert m.dictionary == "4X4_50"
    assert ToolMarker.from_dict(m.to_dict()) == m
    with pytest.raises(MarkerError, match="id must be"):
        ToolMarker(id=50)
    with pytest.raises(MarkerError, match="dictionary"):
        ToolMarker("7X7_3")
    with pytest.raises(MarkerError, match="size"):
        ToolMarker(size=0.0)
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(MarkerError, match="rigid"):
        ToolMarker(T_tool_marker=bad)
    with pytest.raises(MarkerError, match="missing field 'size'"):
        ToolMarker.from_dict({"dictionary": "4X4_50", "id": 1, "T_tool_marker": T.tolist()})


def test_mount_solved_from_synthetic_views(arm4: RobotModel) -> None:
    """Corners projected from a known mount (0.1 px noise), one view of a wrong arm pose:
    the mount comes back within a tenth of a millimetre, the bad view is left out."""
    from hil.sim.camera import default_camera_pose, default_intrinsics, mock_marker_mount

    cam = default_intrinsics()
    T_bc = default_camera_pose(arm4)
    truth = ToolMarker().with_mount(mock_marker_mount(arm4))
    rng = np.random.default_rng(4)
    views = []
    for k, q in enumerate(_reach_poses(arm4, 10, seed=5)):
        T_bt = fk(arm4, q)
        T_bm = T_bt @ truth.T_tool_marker
        uv = project_points(cam, T_bc, truth.corner_points() @ T_bm[:3, :3].T + T_bm[:3, 3])
        uv += rng.normal(0.0, 0.1, uv.shape)
        if k == 3:  # the joints read were not where the arm was
            T_bt = fk(arm4, q + np.radians([0.0, 3.0, 0.0, 0.0]))
        views.append((f"v{k}", T_bt, uv))
    res = solve_marker_mount(views, ToolMarker(), cam, T_bc)
    assert "v3" in {n for n, _ in res.skipped}
    M = res.marker.T_tool_marker
    assert np.linalg.norm(M[:3, 3] - truth.T_tool_marker[:3, 3]) < 2e-4
    assert np.degrees(rotation_angle_between(M[:3, :3], truth.T_tool_marker[:3, :3])) < 0.3
    assert max(res.position_sigma_mm) < 0.2
    with pytest.raises(MarkerError, match="at least 4"):
        solve_marker_mount(views[:3], ToolMarker(), cam, T_bc)


@pytest.mark.parametrize("robot", ["arm4", "so101"])
def test_wizard_marker_step_recovers_the_mock_mount(robot: str, tmp_path: Path) -> None:
    """The wizard's marker step on the mock (camera calibration given as its truth): the
    mount it writes is the mock's within half a millimetre and a quarter of a degree, and the
    file reads back with it. The SO-101's table lies 30.1 mm above its base's origin: the
    camera renders the arm where the base frame puts it (the step failed at 7-53 px while the
    virtual camera stood that much higher than its stated pose)."""
    from calibration.wizard import WizardOptions, run_wizard
    from hil.sim.wizard_mock import MockEnv
    from policies.robot import load_robot

    model = load_robot(robot)
    env = MockEnv(model, servo_faults=False, print_fn=lambda _t: None)
    try:
        cal = Calibration.empty(model)
        cal = cal.with_step("intrinsics", "done", camera=env.true_camera)
        cal = cal.with_step("extrinsics", "done", T_base_cam=env.true_T_base_cam)
        path = save_calibration(tmp_path / "cal.json", cal)
        got = run_wizard(model, path, env, WizardOptions(skip=frozenset({"servos", "check"}),
                                                        marker_poses=4))
    finally:
        env.close()
    assert got.steps["marker"] == "done"
    M, truth = got.require_marker().T_tool_marker, env.true_marker.T_tool_marker
    assert np.linalg.norm(M[:3, 3] - truth[:3, 3]) < 5e-4
    assert np.degrees(rotation_angle_between(M[:3, :3], truth[:3, :3])) < 0.25
    back = load_calibration(path, model)
    assert back.marker == got.marker and back.marker_report["views"] == 4
