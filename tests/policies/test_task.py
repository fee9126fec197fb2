"""The reach task: layout, action scaling, reward terms, success, configuration."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from policies.kinematics import pose_distance_raw_euler
from policies.robot import load_robot
from policies.task import ReachTask, StepSemantics, TaskConfig, TaskConfigError


@pytest.fixture(scope="module", params=["arm4", "arm7"])
def task(request: pytest.FixtureRequest) -> ReachTask:
    return ReachTask(load_robot(request.param))


def test_observation_layout(task: ReachTask) -> None:
    rng = np.random.default_rng(0)
    q = task.sample_start(rng, 5)
    goal = task.sample_targets(rng, 5)
    obs = task.observation(q, goal)
    assert obs.shape == (5, task.n + 12)
    q2, pe, pg = task.split_observation(obs)
    np.testing.assert_array_equal(q2, q)
    np.testing.assert_allclose(pe, task.tool_pose(q))
    np.testing.assert_array_equal(pg, goal)
    names = task.observation_names()
    assert len(names) == task.obs_dim
    assert names[task.n] == "p_e.x" and names[-1] == "p_g.roll"


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=4, max_size=4))
def test_action_scaling_round_trip(a: list[float]) -> None:
    t = ReachTask(load_robot("arm4"))
    q = t.joints_from_action(a)
    assert np.all(q >= t.lower - 1e-12) and np.all(q <= t.upper + 1e-12)
    np.testing.assert_allclose(t.action_from_joints(q), a, atol=1e-12)


def test_action_ends_map_to_limits(task: ReachTask) -> None:
    np.testing.assert_allclose(task.joints_from_action(-np.ones(task.n)), task.lower)
    np.testing.assert_allclose(task.joints_from_action(np.ones(task.n)), task.upper)
    np.testing.assert_allclose(task.joints_from_action(5 * np.ones(task.n)), task.upper)


@pytest.mark.parametrize(("d", "d_prev", "expected"), [
    pytest.param(0.2, 0.1, -0.2, id="farther: r_a only"),
    pytest.param(0.1, 0.2, -0.1 + 1, id="closer: r_a + r_b"),
    pytest.param(0.005, 0.2, -0.005 + 1 + 20, id="success: r_a + r_b + r_c"),
    pytest.param(0.005, 0.004, -0.005 + 20, id="success but not closer"),
    pytest.param(0.01, 0.2, -0.01 + 1, id="d == eps is not success"),
])
def test_reward_terms(d: float, d_prev: float, expected: float) -> None:
    t = ReachTask(load_robot("arm4"))
    assert t.reward(d, d_prev) == pytest.approx(expected)


def test_reward_configurable() -> None:
    t = ReachTask(load_robot("arm4"), TaskConfig(eps=0.05, eta=3.0))
    assert t.reward(0.04, 0.1) == pytest.approx(-0.04 + 1 + 3)
    assert bool(t.success(0.049)) and not bool(t.success(0.05))


def test_default_success_means_a_centimetre_and_a_few_degrees() -> None:
    t = ReachTask(load_robot("arm4"))
    goal = np.array([0.15, 0.0, 0.03, 0.0, 0.5, np.pi / 2])
    near = goal + np.array([0.006, 0, 0, 0, np.radians(2.0), 0])
    far = goal + np.array([0.011, 0, 0, 0, 0, 0])
    tilted = goal + np.array([0, 0, 0, 0, np.radians(6.0), 0])
    assert bool(t.success(t.distance(near, goal)))
    assert not bool(t.success(t.distance(far, goal)))
    assert not bool(t.success(t.distance(tilted, goal)))


def test_raw_euler_variant() -> None:
    t = ReachTask(load_robot("arm7"), TaskConfig(distance="raw_euler"))
    a = np.array([0.4, 0, 0.03, 0, 0, np.pi - 0.01])
    b = np.array([0.4, 0, 0.03, 0, 0, -np.pi + 0.01])
    assert t.distance(a, b) == pytest.approx(pose_distance_raw_euler(a, b))
    assert t.distance(a, b) > 6.0  # the wrap the geodesic default avoids
    assert ReachTask(load_robot("arm7")).distance(a, b) == pytest.approx(0.1 * 0.02, abs=1e-9)


def test_joint_space_targets_are_reachable(task: ReachTask) -> None:
    t = ReachTask(task.model, TaskConfig(targets="joints"))
    goals = t.sample_targets(np.random.default_rng(1), 10)
    assert goals.shape == (10, 6)


@pytest.mark.parametrize("bad", [
    {"eps": 0.0}, {"distance": "manhattan"}, {"max_steps": 0}, {"targets": "circles"},
    {"start_noise": -1.0}, {"rot_weight": -0.1},
])
def test_config_validation(bad: dict[str, object]) -> None:
    with pytest.raises(TaskConfigError):
        TaskConfig(**bad)  # type: ignore[arg-type]


def test_config_round_trip() -> None:
    cfg = TaskConfig(eps=0.02, distance="raw_euler")
    assert TaskConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(TaskConfigError, match="unknown"):
        TaskConfig.from_dict({"epsilon": 0.1})
    step = StepSemantics(max_time=1.0)
    assert StepSemantics.from_dict(step.to_dict()) == step


def test_on_robot_modules_import_neither_torch_nor_pybullet() -> None:
    code = ("import sys, policies.task, policies.onnx_policy; "
            "bad = [m for m in ('torch', 'pybullet', 'gymnasium') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
