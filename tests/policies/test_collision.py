"""The arm's collision capsules: distances, the simulator's view of them, and the filter's use.

The truths here are computed without :mod:`policies.collision`: distances by dense sampling,
contacts by PyBullet on the generated URDF (whose collision shapes are the capsules).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pybullet as pb
import pytest

from hil.safety import Flag, SafetyConfig, SafetyError, SafetyFilter, check_measured_pose
from policies.collision import CollisionModel, default_capsules, segment_distances
from policies.kinematics import fk
from policies.robot import load_robot
from policies.urdf import urdf_from_model

ROBOTS = ("arm4", "arm7", "so101")


def test_segment_distance_matches_dense_sampling() -> None:
    rng = np.random.default_rng(3)
    p0, p1, q0, q1 = (rng.normal(size=(200, 3)) for _ in range(4))
    q1[:20] = q0[:20]      # a point
    p1[40:50] = p0[40:50]  # the other one a point
    p1[50:60] = p0[50:60] + 0.3 * (q1[50:60] - q0[50:60])  # parallel
    p1[20:40] = p0[20:40] + 1e-3 * (q1[20:40] - q0[20:40])  # nearly parallel, very short
    t = np.linspace(0.0, 1.0, 401)
    a = p0[:, None, :] + t[None, :, None] * (p1 - p0)[:, None, :]
    b = q0[:, None, :] + t[None, :, None] * (q1 - q0)[:, None, :]
    brute = np.linalg.norm(a[:, :, None, :] - b[:, None, :, :], axis=-1).min(axis=(1, 2))
    exact = segment_distances(p0, p1, q0, q1)
    assert np.all(exact <= brute + 1e-12)           # never more than a distance achieved
    np.testing.assert_allclose(exact, brute, atol=1e-2)  # grid step 1/400 of segments < 8 long


@pytest.mark.parametrize("robot", ["arm4", "arm7"])
def test_default_finger_ends_at_the_tool_point(robot: str) -> None:
    model = load_robot(robot)
    col = CollisionModel(model)
    finger = [k for k, c in enumerate(col.capsules) if c.name == "finger"]
    assert len(finger) == 1
    rng = np.random.default_rng(0)
    for q in rng.uniform(model.lower, model.upper, size=(20, model.n_joints)):
        a, b = col.endpoints(q)
        tip = fk(model, q)[:3, 3]
        # The finger's round end reaches exactly to the tool point, no further.
        k = finger[0]
        axis = (b[k] - a[k]) / np.linalg.norm(b[k] - a[k])
        np.testing.assert_allclose(b[k] + col.radius[k] * axis, tip, atol=1e-9)


def _pybullet_arm(model) -> tuple[int, int, int]:  # type: ignore[no-untyped-def]
    client = pb.connect(pb.DIRECT)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "arm.urdf"
        path.write_text(urdf_from_model(model))
        arm = pb.loadURDF(str(path), useFixedBase=True, physicsClientId=client)
    plane = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=client)
    table = pb.createMultiBody(0, plane, basePosition=[0, 0, model.table_height],
                               physicsClientId=client)
    return client, arm, table


@pytest.mark.parametrize("robot", ROBOTS)
def test_capsules_match_the_simulators_contacts(robot: str) -> None:
    """The generated URDF's collision shapes, as PyBullet measures them, are the capsules the
    filter checks: table clearances and pair gaps agree to 0.1 mm."""
    model = load_robot(robot)
    col = CollisionModel(model)
    client, arm, table = _pybullet_arm(model)
    try:
        rng = np.random.default_rng(11)
        by_frame: dict[int, list[int]] = {}
        for k, c in enumerate(col.capsules):
            by_frame.setdefault(c.frame, []).append(k)
        for q in rng.uniform(model.lower, model.upper, size=(40, model.n_joints)):
            for j, angle in enumerate(q):
                pb.resetJointState(arm, j, float(angle), physicsClientId=client)
            pb.performCollisionDetection(physicsClientId=client)
            tab = col.table_clearances(q)
            pair = col.pair_clearances(q)
            for frame, ks in by_frame.items():
                if frame == 0:
                    continue
                pts = pb.getClosestPoints(arm, table, 1.0, frame - 1, -1, physicsClientId=client)
                sim = min(p[8] for p in pts)
                ours = min(tab[list(col.moving).index(k)] for k in ks)
                assert sim == pytest.approx(ours, abs=1e-4), (robot, frame)
            frames = {(col.capsules[i].frame, col.capsules[j].frame) for i, j in col.pairs}
            for fa, fb in frames:
                pts = pb.getClosestPoints(arm, arm, 1.0, fa - 1, fb - 1, physicsClientId=client)
                sim = min(p[8] for p in pts)
                ours = min(pair[p] for p, (i, j) in enumerate(col.pairs)
                           if {col.capsules[i].frame, col.capsules[j].frame} == {fa, fb})
                # PyBullet gives the nearest of all the shapes of the two links, which may
                # include an unchecked (structural) pair's: never more than ours.
                assert sim <= ours + 1e-4, (robot, fa, fb)
    finally:
        pb.disconnect(client)


def test_structural_pairs_are_named_not_checked() -> None:
    col = CollisionModel(load_robot("arm7"))
    checked = set(col.pairs)
    assert col.excluded and not checked & set(col.excluded)
    frames = {c.frame for c in col.capsules}
    assert frames == set(range(8))
    # Every pair at least two joints apart is either checked or named as excluded.
    everything = {(i, j) for i in range(len(col.capsules)) for j in range(i + 1, len(col.capsules))
                  if abs(col.capsules[i].frame - col.capsules[j].frame) >= 2}
    assert checked | set(col.excluded) == everything


def _folded_onto_itself(model, col: CollisionModel) -> np.ndarray:  # type: ignore[no-untyped-def]
    """A pose in the joint limits with two checked capsules overlapping but nothing in the
    table (arm7's joints, 135 degrees at most, cannot fold it onto itself clear of the table)."""
    rng = np.random.default_rng(7)
    q = rng.uniform(model.lower, model.upper, size=(20000, model.n_joints))
    pair = col.pair_clearances(q).min(axis=-1)
    table = col.table_clearances(q).min(axis=-1)
    hits = q[(pair < -0.002) & (table > 0.0)]
    assert len(hits), "no self-colliding pose found"
    return hits[0]


@pytest.mark.parametrize("robot", ["arm4", "so101"])
def test_filter_refuses_self_collision_and_names_the_links(robot: str) -> None:
    model = load_robot(robot)
    flt = SafetyFilter(model, SafetyConfig(max_step=10.0, speed_fraction=1.0,
                                           workspace_margin=1.0), dt=10.0)
    bad = _folded_onto_itself(model, flt.collision)
    assert not flt.is_safe(bad)
    out = flt.filter(bad, model.home_q)
    assert not out.accepted and out.flags & Flag.SELF_COLLISION
    np.testing.assert_array_equal(out.q, model.home_q)
    assert " on " in out.detail and " and " in out.detail and "mm" in out.detail
    assert out.detail in out.describe()
    with pytest.raises(SafetyError, match=r"not clear: .* on .* and .* on "):
        check_measured_pose(flt, bad)


def test_filter_refuses_a_step_whose_path_crosses_the_table() -> None:
    """Both ends clear, the straight joint path between them through the table: refused."""
    model = load_robot("arm4")
    flt = SafetyFilter(model, SafetyConfig(max_step=10.0, speed_fraction=1.0,
                                           workspace_margin=1.0), dt=10.0)
    col = flt.collision
    rng = np.random.default_rng(1)
    found = None
    for _ in range(20000):
        a, b = rng.uniform(model.lower, model.upper, size=(2, model.n_joints))
        if flt.collisions(a)[0] or flt.collisions(b)[0]:
            continue
        t = np.linspace(0, 1, 201)[:, None]
        path = a + t * (b - a)
        if col.clearances(path).min() < -0.001:
            found = (a, b)
            break
    assert found is not None
    a, b = found
    out = flt.filter(b, a)
    assert not out.accepted and "on the way" in out.detail
    # The same move in the filter's ordinary steps: every accepted step's path is clear.
    small = SafetyFilter(model, SafetyConfig(workspace_margin=1.0), dt=0.01)
    prev = a
    for _ in range(400):
        out = small.filter(b, prev)
        if out.accepted:
            t = np.linspace(0, 1, 41)[:, None]
            assert col.clearances(prev + t * (out.q - prev)).min() >= -1e-9
        prev = out.q


def test_default_capsules_cover_every_link() -> None:
    model = load_robot("arm4")
    caps = default_capsules(model)
    assert {c.frame for c in caps} == set(range(model.n_joints + 1))
    assert caps[-1].name == "finger" and caps[-1].radius == pytest.approx(0.004)


@pytest.mark.parametrize("robot", ["arm4", "so101"])
def test_block_clearance_and_the_path_cost_see_the_block(robot: str) -> None:
    import torch

    from policies.algos.networks import PoseScore
    from policies.ik import solve_ik
    from policies.targets import target_pose_for_block
    from policies.task import START_BLOCK_CLEARANCE, START_CLEARANCE, ReachTask

    model = load_robot(robot)
    task = ReachTask(model)
    col = CollisionModel(model)
    ws = model.workspace
    xy = np.array([sum(ws.x) / 2, sum(ws.y) / 2])
    goal = target_pose_for_block(model, xy, 0.3)
    q_goal = solve_ik(model, goal, model.home_q)
    # At the goal the tool point is 5 mm above the top face: clear, by less than 5 mm.
    gap = float(col.block_clearances(q_goal, xy, 0.3))
    assert 0.0 < gap < 0.005
    lower = goal.copy()
    lower[2] -= 0.02  # the tool point 15 mm into the block
    q_in = solve_ik(model, lower, q_goal)
    assert float(col.block_clearances(q_in, xy, 0.3)) < 0.0
    above = goal.copy()
    above[2] += 0.05
    q_above = solve_ik(model, above, q_goal)

    score = PoseScore(task, table_weight=1.0)

    def cost(q_from: np.ndarray, q_to: np.ndarray) -> float:
        obs = np.concatenate([q_from, np.zeros(6), goal])[None]
        return float(score.path_cost(torch.tensor(obs, dtype=torch.float32),
                                     torch.tensor(q_to[None], dtype=torch.float32))[0])

    assert cost(q_above, q_goal) == 0.0  # straight down from above: nothing in the way
    assert cost(q_goal, q_in) > 0.005  # on down into the block

    # Start poses stand clear of their blocks.
    rng = np.random.default_rng(0)
    xys = np.repeat(xy[None], 64, axis=0)
    yaws = rng.uniform(-np.pi, np.pi, 64)
    starts = task.sample_start_clear_of(rng, xys, yaws)
    assert np.all(col.block_clearances(starts, xys, yaws) >= START_BLOCK_CLEARANCE)
    assert np.all(col.clearances(starts).min(axis=-1) >= START_CLEARANCE)
