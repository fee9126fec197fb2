"""The table check covers the arm's bodies, not only the frame origins.

The truth is computed here independently of :mod:`policies.collision`'s arithmetic: each
capsule is sampled as spheres along its axis, in the base frame from
:func:`policies.kinematics.joint_frames`, and the lowest of their lowest points taken.
"""

from __future__ import annotations

import numpy as np
import pytest

from hil.safety import Flag, SafetyConfig, SafetyError, SafetyFilter, check_measured_pose
from policies.collision import capsules_of
from policies.ik import solve_ik
from policies.kinematics import frame_positions, joint_frames
from policies.robot import RobotModel, load_robot
from policies.targets import target_pose_for_block

POSES = 3000
SAMPLING_ERROR = 2e-4  # m: the axis sampled at 21 points (a capsule's lowest point may lie between two)


def sampled_lowest(model: RobotModel, q: np.ndarray) -> np.ndarray:
    """Lowest point of any moving capsule above the table, ``(N,)`` m: a capsule is the union
    of spheres along its axis, sampled at 21 axis points, and a sphere's lowest point lies its
    radius straight below its centre."""
    frames = np.concatenate([np.broadcast_to(np.eye(4), (len(q), 1, 4, 4)),
                             joint_frames(model, q)[:, :-1]], axis=1)
    lowest = np.full(len(q), np.inf)
    for c in capsules_of(model):
        if c.frame == 0:
            continue
        T = frames[:, c.frame]
        for s in np.linspace(0.0, 1.0, 21):
            p_local = (1 - s) * np.array(c.a) + s * np.array(c.b)
            centre = T[:, :3, :3] @ p_local + T[:, :3, 3]
            lowest = np.minimum(lowest, centre[:, 2] - c.radius)
    return lowest - model.table_height


@pytest.mark.parametrize("clearance", [0.0, 0.01], ids=["no-clearance", "1cm"])
@pytest.mark.parametrize("robot", ["arm4", "arm7", "so101"])
def test_accepted_poses_keep_every_body_above_the_table(robot: str, clearance: float) -> None:
    model = load_robot(robot)
    flt = SafetyFilter(model, SafetyConfig(table_clearance=clearance))
    q = np.random.default_rng(2024).uniform(model.lower, model.upper,
                                            size=(POSES, model.n_joints))
    accepted = np.array([not flt.pose_violations(qi) & Flag.BELOW_TABLE for qi in q])
    truth = sampled_lowest(model, q)
    origins_up = np.all(frame_positions(model, q)[..., 2] - model.table_height >= clearance, axis=-1)

    # Every pose the check accepts keeps every body clear of the table ...
    assert np.all(truth[accepted] >= clearance - 1e-9)
    # ... and every pose it refuses really brings a body that near (to the sampling error):
    # the check is not more cautious than the bodies it models.
    assert np.all(truth[~accepted] < clearance + SAMPLING_ERROR)
    # Frame origins alone would let through poses that lay a body on the table.
    fooled = origins_up & ~accepted
    assert fooled.sum() >= 0.01 * POSES, fooled.sum()


def test_measured_pose_with_a_link_in_the_table_names_the_link() -> None:
    model = load_robot("arm4")
    flt = SafetyFilter(model)
    # Forearm laid flat on the table: every frame origin stays at or above z = 0, but the
    # forearm's body, 12 mm in radius, is in the table.
    q = np.random.default_rng(2024).uniform(model.lower, model.upper, size=(POSES, 4))
    up = np.all(frame_positions(model, q)[..., 2] >= 0, axis=-1)
    fooled = q[up & (flt.collision.table_clearances(q).min(axis=-1) < 0)]
    assert len(fooled) > 0
    with pytest.raises(SafetyError, match=r"not clear: '.*' on \w+ and the table would come "
                                          r"within -\d+\.\d mm"):
        check_measured_pose(flt, fooled[0])


@pytest.mark.parametrize("robot", ["arm4", "arm7", "so101"])
def test_block_targets_stay_reachable(robot: str) -> None:
    # The tool point just above the block's top face: the bodies near it must not make those
    # poses unsafe, or no block could be reached.
    model = load_robot(robot)
    flt = SafetyFilter(model)
    assert flt.is_safe(model.home_q)
    ws = model.workspace
    rng = np.random.default_rng(0)
    for x in np.linspace(*ws.x, 3):
        for y in np.linspace(*ws.y, 3):
            target = target_pose_for_block(model, np.array([x, y]), 0.3)
            starts = np.vstack([model.home_q, rng.uniform(model.lower, model.upper, (6, len(model.home_q)))])
            sols = solve_ik(model, np.broadcast_to(target, (len(starts), 6)), starts)
            assert any(flt.is_safe(s) for s in sols), (x, y)
