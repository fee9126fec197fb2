"""The table check covers the link bodies, not only the frame origins.

The truth is computed here independently of :func:`policies.kinematics.body_clearances`: the
surface of each body (capsules around the links between joints, the tool link's cylinder with
its flat end at the tip, the tip's sphere) is sampled densely and its lowest sampled point
taken.
"""

from __future__ import annotations

import numpy as np
import pytest

from hil.safety import Flag, SafetyConfig, SafetyError, SafetyFilter, check_measured_pose
from policies.ik import solve_ik
from policies.kinematics import TOOL_TIP_RADIUS, body_clearances, frame_positions
from policies.robot import RobotModel, load_robot
from policies.targets import target_pose_for_block

POSES = 4000
RIM_ANGLES = 180  # rim sampled every 2 degrees: at most r (1 - cos 1 deg) = 1.5e-4 r too high
SAMPLING_ERROR = 2e-4  # m, above the largest rim-sampling error of the two arms (r = 4 cm)


def _perpendicular_basis(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors ``(..., 3)`` perpendicular to the unit vectors ``u`` and each other."""
    helper = np.where(np.abs(u[..., 2:3]) < 0.9, [0.0, 0.0, 1.0], [1.0, 0.0, 0.0])
    e1 = np.cross(u, helper)
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    return e1, np.cross(u, e1)


def sampled_lowest(model: RobotModel, q: np.ndarray) -> np.ndarray:
    """Lowest sampled surface point of any body of the arm above the table, ``(N,)`` m."""
    r = model.geometry.link_radius
    pts = frame_positions(model, q)                      # (N, n+1, 3)
    n = model.n_joints
    t = np.linspace(0.0, 1.0, 101)
    lowest = []
    # Links between joints: capsules, i.e. spheres of radius r around every axis point.
    for i in range(n - 1):
        axis = pts[:, i, None, :] + t[None, :, None] * (pts[:, i + 1] - pts[:, i])[:, None, :]
        lowest.append(axis[..., 2].min(axis=1) - r)
    # The tool link: a cylinder around its axis (rings of radius r at 41 axis points), with a
    # round end at the wrist joint and a flat end at the tip; the tip's sphere.
    a, b = pts[:, n - 1], pts[:, n]
    vec = b - a
    length = np.linalg.norm(vec, axis=-1, keepdims=True)
    u = vec / np.maximum(length, 1e-300)
    e1, e2 = _perpendicular_basis(u)
    phi = np.linspace(0.0, 2 * np.pi, RIM_ANGLES, endpoint=False)
    ring = np.cos(phi)[None, :, None] * e1[:, None, :] + np.sin(phi)[None, :, None] * e2[:, None, :]
    for s in np.linspace(0.0, 1.0, 41):
        surface = (a + s * vec)[:, None, :] + r * ring
        lowest.append(surface[..., 2].min(axis=1))
    lowest.append(a[:, 2] - r)
    lowest.append(b[:, 2] - TOOL_TIP_RADIUS * r)
    return np.min(np.stack(lowest, axis=-1), axis=-1) - model.table_height


def _old_check(model: RobotModel, q: np.ndarray, clearance: float) -> np.ndarray:
    """The check before link bodies: every frame origin at least ``clearance`` up."""
    z = frame_positions(model, q)[..., 2] - model.table_height
    return np.all(z >= clearance - 1e-12, axis=-1)


@pytest.mark.parametrize("clearance", [0.0, 0.01], ids=["no-clearance", "1cm"])
@pytest.mark.parametrize("robot", ["arm4", "arm7"])
def test_accepted_poses_keep_every_link_body_above_the_table(robot: str,
                                                             clearance: float) -> None:
    model = load_robot(robot)
    flt = SafetyFilter(model, SafetyConfig(table_clearance=clearance))
    q = np.random.default_rng(2024).uniform(model.lower, model.upper,
                                            size=(POSES, model.n_joints))
    accepted = np.array([not flt.pose_violations(qi) & Flag.BELOW_TABLE for qi in q])
    truth = sampled_lowest(model, q)
    old = _old_check(model, q, clearance)

    # Every pose the check accepts keeps every body clear of the table ...
    assert np.all(truth[accepted] >= clearance - 1e-9)
    # ... and every pose it refuses really brings a body that near (to the sampling error):
    # the check is not more cautious than the bodies it models.
    assert np.all(truth[~accepted] < clearance + SAMPLING_ERROR)
    # The old check accepted poses that push a link body into (or within clearance of) the
    # table; the new one refuses them, and accepts nothing the old one refused.
    fooled = old & ~accepted
    assert fooled.sum() >= 0.01 * POSES, fooled.sum()
    assert np.all(truth[fooled] < clearance)
    assert np.all(old[accepted])


@pytest.mark.parametrize("robot", ["arm4", "arm7"])
def test_batched_clearances_match_one_pose_at_a_time(robot: str) -> None:
    model = load_robot(robot)
    q = np.random.default_rng(5).uniform(model.lower, model.upper, size=(50, model.n_joints))
    batch = body_clearances(model, q)
    assert batch.shape == (50, model.n_joints + 1)
    np.testing.assert_allclose(batch, [body_clearances(model, qi) for qi in q], atol=1e-12)
    np.testing.assert_allclose(batch.min(axis=-1), sampled_lowest(model, q),
                               atol=SAMPLING_ERROR)


def test_measured_pose_with_a_link_in_the_table_names_the_link() -> None:
    model = load_robot("arm4")
    flt = SafetyFilter(model)
    # Forearm laid flat on the table: every frame origin stays at or above z = 0 (the old
    # check let it through), but the forearm's body, 12 mm in radius, is in the table.
    q = np.random.default_rng(2024).uniform(model.lower, model.upper, size=(POSES, 4))
    fooled = q[_old_check(model, q, 0.0) & (body_clearances(model, q).min(axis=-1) < 0)]
    assert len(fooled) > 0
    with pytest.raises(SafetyError, match=r"puts (link \d|the tool tip).* mm from the table"):
        check_measured_pose(flt, fooled[0])


@pytest.mark.parametrize("robot", ["arm4", "arm7"])
def test_block_targets_stay_reachable(robot: str) -> None:
    # The tool tip touches the block's top face (3 cm up): the bodies near the tip must not
    # make those poses unsafe, or no block could be reached.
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
