"""The closed-loop correction (:mod:`policies.closed_loop`): it removes a steady miss the
readings show (joints settling short) and, followed through the camera, one they cannot show
(a zero offset); it follows the camera only within its gate; its settings are checked."""

from __future__ import annotations

import numpy as np
import pytest

from policies.closed_loop import Correction, CorrectionError, correct, measured_pose
from policies.ik import solve_ik
from policies.kinematics import fk, pose_from_transform
from policies.robot import load_robot
from policies.targets import target_pose_for_block
from policies.task import ReachTask

ARM4 = load_robot("arm4")
TASK = ReachTask(ARM4)


def _goal_and_ik(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    xy, yaw = TASK.sample_targets(rng, 1)[:, :2][0], 0.0
    goal = target_pose_for_block(ARM4, xy, yaw)
    return goal, solve_ik(ARM4, goal, ARM4.home_q)


def _tool(q: np.ndarray) -> np.ndarray:
    return pose_from_transform(fk(ARM4, q))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_joint_that_settles_short_is_commanded_further(seed: int) -> None:
    goal, q_star = _goal_and_ik(seed)
    short = np.radians([0.8, -1.2, 1.0, 0.6])  # each joint settles this short of its command
    c = q_star.copy()
    miss = []
    for _ in range(4):
        q = c - short
        miss.append(float(TASK.distance(_tool(q), goal)))
        c = correct(ARM4, Correction(), c, q, goal, _tool(q))
    assert miss[0] > 3e-3  # the one-shot command misses by millimetres
    assert miss[2] < 2e-4 and miss[3] < miss[0] / 50
    # "none" gives the command back.
    assert np.array_equal(correct(ARM4, Correction("none"), c, c - short, goal, _tool(c)), c)


def test_a_zero_offset_is_removed_through_the_camera_only() -> None:
    goal, q_star = _goal_and_ik(3)
    zero = np.radians([1.0, -0.8, 0.9, -1.0])  # the encoder reads q_true + zero
    c = q_star.copy()
    for source in ("fk", "camera"):
        c = q_star.copy()
        for _ in range(4):
            q_true = c - zero  # the servo drives its reading to the command
            q_read = q_true + zero
            observed = _tool(q_true) if source == "camera" else None
            pose, used = measured_pose(ARM4, q_read, observed, 0.02)
            assert used == source
            c = correct(ARM4, Correction(), c, q_read, goal, pose)
        true_miss = float(TASK.distance(_tool(c - zero), goal))
        if source == "fk":
            assert true_miss > 2e-3  # the readings say it has arrived; it has not
        else:
            assert true_miss < 2e-4


def test_the_camera_is_followed_within_its_gate_only() -> None:
    _, q = _goal_and_ik(4)
    p_fk = _tool(q)
    near = p_fk.copy()
    near[:3] += [0.005, 0.0, 0.0]
    assert measured_pose(ARM4, q, near, 0.02)[1] == "camera"
    far = p_fk.copy()
    far[:3] += [0.03, 0.0, 0.0]  # a misdetection, 3 cm off the readings
    pose, used = measured_pose(ARM4, q, far, 0.02)
    assert used == "fk" and np.allclose(pose, p_fk)
    position_only = near.copy()
    position_only[3:] = np.nan
    pose, used = measured_pose(ARM4, q, position_only, 0.02)
    assert used == "camera" and np.allclose(pose[3:], p_fk[3:]) and np.allclose(pose[:3], near[:3])
    assert measured_pose(ARM4, q, None, 0.02)[1] == "fk"


def test_a_step_is_bounded_and_stays_within_the_limits() -> None:
    goal, q_star = _goal_and_ik(5)
    far_q = np.clip(q_star + 0.8, ARM4.lower, ARM4.upper)
    c = correct(ARM4, Correction(max_step=0.05), far_q, far_q, goal, _tool(far_q))
    assert np.max(np.abs(c - far_q)) <= 0.05 + 1e-12
    assert np.all(c >= ARM4.lower) and np.all(c <= ARM4.upper)


@pytest.mark.parametrize(("kw", "message"), [
    ({"mode": "pid"}, "choose one of"), ({"gain": 0.0}, "gain=0.0"),
    ({"max_step": 2.0}, "max_step=2.0"), ({"camera_gate": -1.0}, "camera_gate=-1.0")])
def test_settings_out_of_range_are_refused_by_name(kw: dict[str, object], message: str) -> None:
    with pytest.raises(CorrectionError, match=message):
        Correction(**kw)  # type: ignore[arg-type]


def test_a_corrected_step_judged_inside_eps_by_less_than_the_margin_is_corrected_again() -> None:
    eps = 0.01
    c = Correction()  # margin 2 mm: the camera's own pose error at the 90th percentile
    assert c.margin == 0.002
    assert c.judged_success(0.0079, eps, last_step=False)
    assert not c.judged_success(0.0085, eps, last_step=False)  # inside eps, not by the margin
    assert c.judged_success(0.0085, eps, last_step=True)  # nothing left to correct with
    assert not c.judged_success(0.0101, eps, last_step=True)
    # Without a correction a further step would repeat the command: the task's eps.
    assert Correction("none").judged_success(0.0085, eps, last_step=False)
    assert Correction(margin=0.0).judged_success(0.0099, eps, last_step=False)
    with pytest.raises(CorrectionError, match=r"margin=0\.002: must be below the task.s eps=0\.002"):
        c.judged_success(0.001, 0.002, last_step=False)
    with pytest.raises(CorrectionError, match=r"margin=-0.001: expected 0 <= value <= 0.01"):
        Correction(margin=-0.001)


def test_where_the_camera_does_not_see_the_tool_its_last_offset_is_carried() -> None:
    """The camera saw the tool once, near the goal; at the later steps it does not: the
    readings' forward kinematics moved by the carried offset still removes most of a zero
    offset that the readings alone cannot show."""
    from policies.closed_loop import CameraOffset

    goal, q_star = _goal_and_ik(6)
    zero = np.radians([1.0, -0.8, 0.9, -1.0])  # the encoder reads q_true + zero
    q_true = q_star.copy()
    seen = CameraOffset.between(ARM4, q_true + zero, _tool(q_true))
    assert np.allclose(seen.apply(ARM4, q_true + zero), _tool(q_true), atol=1e-9)
    assert measured_pose(ARM4, q_true + zero, None, 0.02, seen)[1] == "carried"
    near = _tool(q_true)
    near[:3] += [0.005, 0.0, 0.0]
    assert measured_pose(ARM4, q_true + zero, near, 0.02, seen)[1] == "camera"
    misses = {}
    for name, carried in (("fk", None), ("carried", seen)):
        c = q_star + np.radians([3.0, -2.0, 2.0, 1.5])  # a first command that misses
        for _ in range(5):
            q_read = c  # the servo drives its reading to the command
            pose, used = measured_pose(ARM4, q_read, None, 0.02, carried)
            assert used == name
            c = correct(ARM4, Correction(), c, q_read, goal, pose)
        misses[name] = float(TASK.distance(_tool(c - zero), goal))
    assert misses["fk"] > 5e-3  # the readings say it has arrived; it has not
    assert misses["carried"] < misses["fk"] / 5
