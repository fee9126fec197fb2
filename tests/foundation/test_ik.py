"""IK and the reachability check behind ``fkdrl robots check``."""

from __future__ import annotations

import numpy as np

from policies.ik import check_workspace, solve_ik
from policies.kinematics import fk, in_limits, pose_errors, pose_from_transform
from policies.robot import Workspace, load_robot


def test_ik_recovers_reachable_poses() -> None:
    model = load_robot("arm7")
    rng = np.random.default_rng(4)
    q_true = rng.uniform(model.lower * 0.6, model.upper * 0.6, size=(16, 7))
    goal = pose_from_transform(fk(model, q_true))
    q = solve_ik(model, goal, model.home_q)
    pos, rot = pose_errors(pose_from_transform(fk(model, q)), goal)
    assert np.all(in_limits(model, q))
    assert np.median(pos) < 1e-4 and np.median(rot) < 1e-3


def test_default_arm4_workspace_is_reachable_and_papers_is_not() -> None:
    model = load_robot("arm4")
    assert check_workspace(model, grid=5).fraction == 1.0
    paper = check_workspace(model, Workspace((0.2, 0.5), (-0.15, 0.15)), grid=7)
    assert paper.fraction < 0.35
    # points beyond the stretched-out reach (0.287 m) can never be reached
    far = np.hypot(*np.meshgrid(paper.xs, paper.ys, indexing="ij")) > 0.287
    assert not paper.reachable[far].any()
