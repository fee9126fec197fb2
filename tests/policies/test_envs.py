"""The FK model and PyBullet environments: Gymnasium API, shared task, third-party use."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from policies.envs import FKReachEnv, FKReachVecEnv, model_step
from policies.ik import solve_ik
from policies.robot import load_robot
from policies.task import ReachTask, TaskConfig

ROBOTS = ["arm4", "arm7"]


@pytest.mark.parametrize("robot", ROBOTS)
def test_fk_env_passes_check_env(robot: str) -> None:
    check_env(FKReachEnv(load_robot(robot)), skip_render_check=True)


@pytest.mark.parametrize("robot", ROBOTS)
def test_pybullet_env_passes_check_env(robot: str) -> None:
    from policies.envs.pybullet_env import PyBulletReachEnv

    env = PyBulletReachEnv(load_robot(robot))
    try:
        check_env(env, skip_render_check=True)
    finally:
        env.close()


def test_model_step_is_the_task() -> None:
    task = ReachTask(load_robot("arm4"))
    rng = np.random.default_rng(0)
    obs = task.observation(task.sample_start(rng, 6), task.sample_targets(rng, 6))
    a = rng.uniform(-1, 1, size=(6, 4))
    nxt, r, succ, d = model_step(task, obs, a)
    q = task.joints_from_action(a)
    np.testing.assert_allclose(nxt[:, :4], q)
    np.testing.assert_allclose(nxt[:, 4:10], task.tool_pose(q))
    np.testing.assert_array_equal(nxt[:, 10:], obs[:, 10:])
    d_prev = task.distance(obs[:, 4:10], obs[:, 10:])
    np.testing.assert_allclose(r, task.reward(d, d_prev))
    np.testing.assert_array_equal(succ, d < task.config.eps)


def test_vec_env_autoresets_in_the_same_step() -> None:
    env = FKReachVecEnv(load_robot("arm4"), 5, TaskConfig(max_steps=3), seed=0)
    obs, _ = env.reset(seed=3)
    assert obs.shape == (5, 16) and obs.dtype == np.float32
    for _t in range(3):
        obs, _r, term, trunc, info = env.step(np.zeros((5, 4), dtype=np.float32))
    assert np.all(term | trunc)
    assert info["_final_obs"].all()
    # The returned observations start new episodes: new goals.
    assert not np.allclose(info["final_obs"][:, 10:], obs[:, 10:])


def test_vec_env_seeding_is_reproducible() -> None:
    m = load_robot("arm7")
    a = FKReachVecEnv(m, 4).reset(seed=11)[0]
    b = FKReachVecEnv(m, 4).reset(seed=11)[0]
    np.testing.assert_array_equal(a, b)


def test_an_exact_action_succeeds_in_one_step() -> None:
    env = FKReachEnv(load_robot("arm4"))
    obs, _ = env.reset(seed=0)
    q = solve_ik(env.task.model, obs[10:].astype(np.float64), env.task.model.home_q)
    obs, r, term, trunc, info = env.step(env.task.action_from_joints(q))
    assert term and info["is_success"] and not trunc
    assert r > env.task.config.eta


def test_pybullet_next_state_is_measured_and_settled() -> None:
    from policies.envs.pybullet_env import PyBulletReachEnv

    env = PyBulletReachEnv(load_robot("arm4"))
    try:
        obs, _ = env.reset(seed=0)
        q_goal = solve_ik(env.task.model, obs[10:].astype(np.float64), env.task.model.home_q)
        obs, _r, term, _trunc, info = env.step(env.task.action_from_joints(q_goal))
        assert info["settled"] and info["step_time"] > env.step_semantics.min_time
        assert not np.array_equal(obs[:4], q_goal.astype(np.float32))  # measured, not commanded
        np.testing.assert_allclose(obs[:4], q_goal, atol=5e-3)
        assert term  # an exact IK solution reaches the target through the physics too
    finally:
        env.close()


def test_stable_baselines3_trains_on_the_fk_env_unchanged() -> None:
    from stable_baselines3 import TD3

    model = TD3("MlpPolicy", FKReachEnv(load_robot("arm4")), learning_starts=50,
                policy_kwargs={"net_arch": [32, 32]}, seed=0, verbose=0)
    model.learn(total_timesteps=120)
    action, _ = model.predict(np.zeros(16, dtype=np.float32), deterministic=True)
    assert action.shape == (4,)
