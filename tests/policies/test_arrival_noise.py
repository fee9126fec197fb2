"""The randomised FK arm (``--set arrival_noise=SIGMA``): each episode's joints settle short of
every command by offsets drawn for that episode, the replay buffer keeps them, and the
FK-gradient term is taken at the joints the randomised arm reaches."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from policies.algos.buffer import ReplayBuffer
from policies.algos.config import ConfigError, build_config
from policies.algos.rules import FKLoss
from policies.envs.fk_env import FKReachVecEnv
from policies.robot import load_robot
from policies.task import ReachTask, TaskConfig

ARM4 = load_robot("arm4")


def test_joints_settle_short_by_the_episodes_offsets() -> None:
    env = FKReachVecEnv(ARM4, 64, TaskConfig(max_steps=3), seed=0, arrival_noise=0.02)
    task = env.task
    obs, _ = env.reset(seed=1)
    mid = task.action_from_joints((task.lower + task.upper) / 2 * np.ones((64, task.n)))
    offsets = []
    for _ in range(3):
        obs, _, term, trunc, info = env.step(mid)
        offsets.append(info["offset"])
        q_target = task.joints_from_action(mid)
        reached = info["final_obs"][:, :task.n] if "final_obs" in info else obs[:, :task.n]
        assert np.allclose(reached, np.clip(q_target - info["offset"], task.lower, task.upper),
                           atol=1e-5)
    assert np.array_equal(offsets[0], offsets[1])  # one episode: the same arm
    assert np.all(trunc | term)  # all episodes ended after max_steps ...
    nxt = env.step(mid)[4]["offset"]
    assert not np.allclose(nxt, offsets[2])  # ... and the next ones drew new offsets
    spread = np.concatenate([*offsets, nxt]).std()
    assert 0.01 < spread < 0.03
    assert np.abs(nxt).max() <= 3 * 0.02 + 1e-12


def test_without_noise_the_environment_is_unchanged() -> None:
    a = FKReachVecEnv(ARM4, 8, seed=3)
    b = FKReachVecEnv(ARM4, 8, seed=3, arrival_noise=0.0)
    oa, _ = a.reset(seed=4)
    ob, _ = b.reset(seed=4)
    assert np.array_equal(oa, ob)
    act = np.random.default_rng(0).uniform(-1, 1, (8, 4))
    ra, rb = a.step(act), b.step(act)
    assert np.array_equal(ra[0], rb[0]) and "offset" not in rb[4]


def test_the_buffer_keeps_the_offsets_across_save_and_load(tmp_path: Path) -> None:
    buf = ReplayBuffer(16, 16, 4)
    off = np.full((3, 4), 0.01, dtype=np.float32)
    buf.add(np.zeros((3, 16)), np.zeros((3, 4)), np.zeros(3), np.zeros((3, 16)), np.zeros(3), off)
    buf.add(np.zeros((2, 16)), np.zeros((2, 4)), np.zeros(2), np.zeros((2, 16)), np.zeros(2))
    buf.save(tmp_path / "b.npz")
    again = ReplayBuffer(16, 16, 4)
    again.load(tmp_path / "b.npz")
    assert np.array_equal(again.offset[:5], np.concatenate([off, np.zeros((2, 4))]))
    assert again.sample(4, np.random.default_rng(0))["offset"].shape == (4, 4)


def test_the_fk_term_is_taken_where_the_randomised_joints_settle() -> None:
    task = ReachTask(ARM4)
    rng = np.random.default_rng(0)
    q_goal = rng.uniform(task.lower * 0.5, task.upper * 0.5, (8, 4))
    obs = torch.as_tensor(task.observation(task.sample_start(rng, 8), task.tool_pose(q_goal)),
                          dtype=torch.float32)
    offset = torch.full((8, 4), 0.02)
    exact = torch.as_tensor(task.action_from_joints(q_goal), dtype=torch.float32)
    compensating = torch.as_tensor(task.action_from_joints(q_goal + 0.02), dtype=torch.float32)
    loss = FKLoss(task)
    assert float(loss(obs, exact)) < 0.05  # the smoothing of the distance: 0.3 mm
    assert float(loss(obs, exact, offset)) > 0.5  # 0.02 rad short: several mm off
    assert float(loss(obs, compensating, offset)) < 0.05


@pytest.mark.parametrize(("sets", "why"), [(["arrival_noise=-0.1"], "0 to 0.2 rad"),
                                           (["arrival_noise=0.5"], "0 to 0.2 rad")])
def test_bad_noise_is_refused(sets: list[str], why: str) -> None:
    with pytest.raises(ConfigError, match=why):
        build_config(robot=ARM4, algo="fkg-td3", preset="fast", overrides=sets)


def test_noise_in_pybullet_is_refused() -> None:
    with pytest.raises(ConfigError, match="--env fk"):
        build_config(robot=ARM4, algo="fkg-td3", env="pybullet", overrides=["arrival_noise=0.01"])


def test_the_evaluation_arm_settles_short_by_its_offsets() -> None:
    from policies.evaluate import EvalError, episode_offsets, evaluate, rollout_fk

    task = ReachTask(ARM4, TaskConfig(max_steps=2))
    rng = np.random.default_rng(0)
    starts = task.sample_start(rng, 32)
    goals = task.sample_targets(rng, 32)
    c = (task.lower + task.upper) / 2

    def constant(obs: np.ndarray) -> np.ndarray:
        return np.tile(c, (obs.shape[0], 1))

    off = episode_offsets(task, 32, 0.02, seed=5)
    assert np.array_equal(off, episode_offsets(task, 32, 0.02, seed=5))
    res = rollout_fk(task, constant, starts, goals, offsets=off)
    expected, _ = task.errors(task.tool_pose(np.clip(c - off, task.lower, task.upper)), goals)
    assert np.allclose(res["pos_error"], expected)
    plain = evaluate(task, constant, 32, "fk", 7)
    assert evaluate(task, constant, 32, "fk", 7, arrival_noise=0.0) == plain
    noisy = evaluate(task, constant, 32, "fk", 7, arrival_noise=0.02)
    assert noisy["arrival_noise_rad"] == 0.02 and noisy != plain
    with pytest.raises(EvalError, match="--realism"):
        evaluate(task, constant, 4, "pybullet", 7, arrival_noise=0.02)
