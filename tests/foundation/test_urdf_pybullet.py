"""The generated URDF in PyBullet has the same tool frame as ``fk``, for D-H robots and for
URDF-chain robots (so101)."""

from __future__ import annotations

import numpy as np
import pytest

from policies.kinematics import euler_from_matrix, fk, rotation_angle_between
from policies.robot import load_robot

pytest.importorskip("pybullet")
from policies.world import SimWorld


@pytest.mark.parametrize("name", ["arm4", "arm7", "so101"])
def test_pybullet_tool_frame_equals_fk(name: str) -> None:
    model = load_robot(name)
    rng = np.random.default_rng(5)
    with SimWorld(model) as world:
        for q in rng.uniform(model.lower, model.upper, size=(40, model.n_joints)):
            world.reset_joints(q)
            T_sim, T_fk = world.tool_transform(), fk(model, q)
            assert np.linalg.norm(T_sim[:3, 3] - T_fk[:3, 3]) < 1e-6
            assert rotation_angle_between(T_sim[:3, :3], T_fk[:3, :3]) < 1e-6
        # position control under gravity holds the home pose
        world.reset_joints(model.home_q)
        world.step(240)
        q_meas, _, _ = world.joint_state()
        assert np.max(np.abs(q_meas - model.home_q)) < np.radians(2)
        assert np.isfinite(euler_from_matrix(world.tool_transform()[:3, :3])).all()
