"""``SimWorld.gravity_load``: the static torque each joint carries, checked against the
simulator's own free fall (a limp arm's first step: ``tau = -M qdd``) on a one-joint pendulum
the test writes itself, on a two-joint chain and on the shipped robots."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pybullet as pb
import pytest

from policies.robot import RobotModel, load_robot
from policies.world import SimWorld

PENDULUM = """format: fkdrl-robot/1
name: pendulum
description: one horizontal joint carrying a 15 cm link
units: {angle: deg, length: m}
dh:
  - {alpha: 90, a: 0, d: 0.1}
tool: {alpha: 0, a: 0.15, d: 0, theta: 0}
joints:
  - {name: j1, lower: -150, upper: 150, max_speed: 180, max_effort: 1.5}
home: [0]
table_height: -0.5
workspace: {x: [0.12, 0.22], y: [-0.12, 0.12]}
block: {size: 0.03}
target: {rule: toward_block, tip_height: 0.035, roll: 90, pitch_table: [[0.10, 60], [0.26, 20]]}
geometry: {link_radius: 0.012, density: 1200, servo_mass: 0.06, finger: {length: 0.04, radius: 0.004}}
servos: {family: feetech, model: sts3215, ticks_per_rev: 4096}
"""


def _free_fall_torque(world: SimWorld, q: np.ndarray) -> np.ndarray:
    """``-M qdd`` of the limp arm's first physics step from rest at ``q``."""
    r, c, n = world.robot, world.client, len(q)
    world.reset_joints(q)
    mass = np.array(pb.calculateMassMatrix(r, q.tolist(), physicsClientId=c))
    pb.setJointMotorControlArray(r, list(range(n)), pb.VELOCITY_CONTROL, forces=[0.0] * n,
                                 physicsClientId=c)
    pb.stepSimulation(physicsClientId=c)
    dq = np.array([s[1] for s in pb.getJointStates(r, list(range(n)), physicsClientId=c)])
    out: np.ndarray = -mass @ (dq / world.config.time_step)
    return out


def _chains(tmp_path: Path) -> list[tuple[RobotModel, np.ndarray]]:
    path = tmp_path / "pendulum.yaml"
    path.write_text(PENDULUM, encoding="utf-8")
    two = tmp_path / "two.yaml"
    two.write_text(PENDULUM.replace("name: pendulum", "name: two").replace(
        "  - {alpha: 90, a: 0, d: 0.1}\n", "  - {alpha: 90, a: 0, d: 0.1}\n"
        "  - {alpha: 0, a: 0.1, d: 0}\n").replace(
        "  - {name: j1,", "  - {name: j0, lower: -150, upper: 150, max_speed: 180, "
        "max_effort: 1.5}\n  - {name: j1,").replace("home: [0]", "home: [0, 0]"),
        encoding="utf-8")
    so101 = load_robot("so101")
    return [(load_robot(str(path)), np.array([0.5])), (load_robot(str(two)), np.array([0.5, 0.3])),
            (load_robot("arm4"), np.array([0.1, 0.05, 0.3, -0.2])), (so101, so101.home_q + 0.1)]


def test_the_gravity_load_is_the_simulators_own(tmp_path: Path) -> None:
    for model, q in _chains(tmp_path):
        with SimWorld(model) as world:
            world.reset_joints(q)
            load = world.gravity_load()
            expect = _free_fall_torque(world, q)
        np.testing.assert_allclose(load, expect, atol=1e-3, err_msg=model.name)
        assert np.abs(load).max() > 0.05, model.name  # every chain here carries a load


def test_a_one_joint_pendulum_carries_m_g_l_cos_q(tmp_path: Path) -> None:
    model, _ = _chains(tmp_path)[0]
    with SimWorld(model) as world:
        loads = []
        for q in (0.0, 0.5, 1.0):
            world.reset_joints([q])
            loads.append(float(world.gravity_load()[0]))
    # The link hangs out horizontally at 0 deg: the load is largest there, and falls as cos q.
    assert loads[0] > 0.05
    assert loads[1] / loads[0] == pytest.approx(np.cos(0.5), rel=0.02)
    assert loads[2] / loads[0] == pytest.approx(np.cos(1.0), rel=0.02)
