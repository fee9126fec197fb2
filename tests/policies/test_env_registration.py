"""The Gymnasium ids of the reach environments: ``gymnasium.make`` builds them by robot,
they pass ``check_env`` (render included) and draw the arm where it is."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import policies.envs  # registers the ids
from policies.envs.registration import RENDER_SIZE, env_ids

pytest.importorskip("pybullet")


def test_every_id_is_registered() -> None:
    assert {"fkdrl/Reach-v0", "fkdrl/ReachPyBullet-v0", "fkdrl/Reach-arm4-v0",
            "fkdrl/ReachPyBullet-arm7-v0"} <= set(env_ids())
    assert set(env_ids()) <= set(gym.registry)
    policies.envs.register_envs()  # again: a no-op, not an error


@pytest.mark.parametrize(("env_id", "kwargs", "joints"), [
    ("fkdrl/Reach-v0", {"robot": "arm7"}, 7),
    ("fkdrl/Reach-arm4-v0", {}, 4),
    ("fkdrl/ReachPyBullet-v0", {}, 4),
])
def test_make_by_robot_and_check_env(env_id: str, kwargs: dict, joints: int) -> None:
    env = gym.make(env_id, render_mode="rgb_array", **kwargs)
    try:
        assert env.action_space.shape == (joints,)
        check_env(env.unwrapped)  # the render check included
        env.reset(seed=3)
        frame = env.render()
        assert frame.shape == (RENDER_SIZE[1], RENDER_SIZE[0], 3) and frame.dtype == np.uint8
        assert frame.std() > 5  # a picture, not a blank
    finally:
        env.close()


def test_the_render_follows_the_arm() -> None:
    env = gym.make("fkdrl/Reach-arm4-v0", render_mode="rgb_array")
    try:
        env.reset(seed=0)
        before = env.render().astype(int)
        env.step(env.action_space.high)  # every joint to its upper limit
        after = env.render().astype(int)
        assert np.mean(np.abs(after - before) > 30) > 0.002
    finally:
        env.close()


def test_render_mode_is_checked() -> None:
    with pytest.raises(ValueError, match="render_mode must be one of"):
        gym.make("fkdrl/Reach-v0", render_mode="human")
    env = gym.make("fkdrl/Reach-v0")
    env.reset(seed=0)
    assert env.render() is None
    env.close()
