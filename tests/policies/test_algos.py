"""Update rules, FK planning and the shared trainer; learning smoke tests on a tiny arm."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from policies.algos.buffer import ReplayBuffer
from policies.algos.config import ConfigError, build_config
from policies.algos.planning import FKPlanner, PlanningConfig
from policies.algos.trainer import Trainer
from policies.evaluate import eval_episodes, rollout_fk
from policies.robot import RobotModel, load_robot
from policies.task import ReachTask, TaskConfig

# A tiny reach task: 2 joints, targets of random joint configurations, 5 cm tolerance,
# 4 steps per episode, 8 environments.
TINY = ["task.targets=joints", "task.eps=0.05", "task.max_steps=4", "num_envs=8",
        "batch_size=128", "learning_starts=512", "eval_every=1000000", "eval_episodes=200",
        "planner.episodes=8", "planner.horizon=4", "planner.updates_per_transition=0.125"]

# (algorithm, environment steps, minimum success). A random policy succeeds about 5% of the
# time; the thresholds sit well below what seed 0 reaches, to stay robust across platforms.
SMOKE = [
    ("ddpg", 8_000, 0.2), ("td3", 6_000, 0.2), ("sac", 5_000, 0.2),
    ("fk-ddpg", 4_000, 0.3), ("fk-td3", 4_000, 0.3), ("fk-sac", 3_000, 0.3),
    ("fkg-ddpg", 3_000, 0.6), ("fkg-td3", 3_000, 0.6), ("fkg-sac", 3_000, 0.6),
]


def _random_success(model: RobotModel) -> float:
    task = ReachTask(model, TaskConfig(targets="joints", eps=0.05, max_steps=4))
    starts, _, goals = eval_episodes(task, 200, seed=10_000)
    rng = np.random.default_rng(0)
    res = rollout_fk(task, lambda o: rng.uniform(task.lower, task.upper, (o.shape[0], 2)),
                     starts, goals)
    return float(res["success"].mean())


@pytest.mark.parametrize(("algo", "steps", "threshold"), SMOKE, ids=[s[0] for s in SMOKE])
def test_each_algorithm_learns_a_tiny_reach(tiny_robot: RobotModel, tmp_path: Path, algo: str,
                                            steps: int, threshold: float) -> None:
    cfg = build_config(robot=tiny_robot, algo=algo, preset="fast", seed=0, overrides=TINY)
    summary = Trainer(cfg, tmp_path, tiny_robot).run(steps=steps, episodes=None, minutes=None,
                                                     progress=False)
    success = summary["last_eval"]["success_rate"]
    print(f"{algo}: success {success:.2f} after {steps} steps")
    assert success >= threshold, f"{algo}: {success:.2f} < {threshold}"
    assert success > 2 * _random_success(tiny_robot)


def test_planning_follows_algorithm_1(tiny_robot: RobotModel) -> None:
    task = ReachTask(tiny_robot, TaskConfig(targets="joints", eps=1e-6, max_steps=4))
    buf = ReplayBuffer(1000, task.obs_dim, task.act_dim)
    rng = np.random.default_rng(0)
    obs = task.observation(task.sample_start(rng, 10), task.sample_targets(rng, 10))
    buf.add(obs, np.zeros((10, 2)), np.zeros(10), obs, np.zeros(10))
    planner = FKPlanner(task, PlanningConfig(episodes=3, horizon=5, updates_per_transition=1.0))
    calls: list[int] = []
    seen: list[np.ndarray] = []

    def policy(o: np.ndarray) -> np.ndarray:
        seen.append(o)
        return np.zeros((o.shape[0], 2))

    n = planner.plan(buf, policy, lambda: calls.append(1), rng)
    # eps is unreachable: P episodes of T2 steps, each stored transition followed by an update.
    assert n == len(calls) == 3 * 5
    assert buf.size == 10 + 15 and planner.model_steps == 15
    assert len(seen) == 4  # the first action is a_n + noise, later ones the actor's
    # Planned transitions keep the goal of the state they started from.
    goals = buf.obs[10:25, -6:].astype(np.float64)
    gap = np.abs(goals[:, None, :] - obs[None, :, -6:]).max(-1).min(-1)
    assert np.all(gap < 1e-6)


def test_update_matched_baseline_counts(tiny_robot: RobotModel) -> None:
    fk = build_config(robot=tiny_robot, algo="fk-td3", preset="paper")
    um = build_config(robot=tiny_robot, algo="td3", preset="paper", update_matched=True)
    assert fk.planning and not um.planning
    # T1 env updates + P * T2 planned updates per episode, all at env-step time for the baseline.
    assert um.env_updates_per_step() * um.task.max_steps == pytest.approx(16 + 5 * 16)
    with pytest.raises(ConfigError):
        build_config(robot=tiny_robot, algo="fk-td3", preset="paper", update_matched=True)


def test_presets(tiny_robot: RobotModel) -> None:
    paper = build_config(robot=tiny_robot, algo="td3", preset="paper")
    assert (paper.actor_lr, paper.critic_lr, paper.gamma, paper.buffer_size, paper.tau,
            paper.batch_size, paper.task.max_steps, paper.planner.horizon,
            paper.planner.episodes) == (1e-4, 5e-4, 0.9, 10_000, 0.005, 32, 16, 16, 5)
    fast = build_config(robot=tiny_robot, algo="fkg-sac", preset="fast", overrides=["fk_weight=2"])
    assert fast.num_envs > 1 and fast.fk_weight == 2.0 and not fast.planning
    assert build_config(robot=tiny_robot, algo="fkg-td3", planning=True).planning
    with pytest.raises(ConfigError, match="unknown field"):
        build_config(robot=tiny_robot, algo="td3", overrides=["nope=1"])
    with pytest.raises(ConfigError, match="task"):
        build_config(robot=tiny_robot, algo="td3", overrides=["task.eps=-1"])


def test_checkpoint_resume_and_weights_only(tiny_robot: RobotModel, tmp_path: Path) -> None:
    cfg = build_config(robot=tiny_robot, algo="fk-sac", preset="fast", overrides=TINY)
    t1 = Trainer(cfg, tmp_path, tiny_robot)
    t1.run(steps=600, episodes=None, minutes=None, progress=False)
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert "actor" in state and "critic_opt" in state
    torch.load(tmp_path / "actor.pt", weights_only=True)
    t2 = Trainer(cfg, tmp_path, tiny_robot)
    t2._load()
    assert (t2.env_steps, t2.updates, t2.buffer.size) == (t1.env_steps, t1.updates, t1.buffer.size)
    for a, b in zip(t1.rule.actor.parameters(), t2.rule.actor.parameters(), strict=True):
        assert torch.equal(a, b)
    t2.run(steps=256, episodes=None, minutes=None, progress=False)
    assert t2.env_steps > t1.env_steps


def test_a_run_with_heads_trains_checkpoints_and_resumes(tiny_robot: RobotModel,
                                                         tmp_path: Path) -> None:
    cfg = build_config(robot=tiny_robot, algo="fkg-td3", preset="fast",
                       overrides=[*TINY, "heads=3"])
    t1 = Trainer(cfg, tmp_path, tiny_robot)
    t1.run(steps=1_024, episodes=None, minutes=None, progress=False)
    assert len(t1.rule.actor.nets) == 3
    t2 = Trainer(cfg, tmp_path, tiny_robot)
    t2._load()
    for a, b in zip(t1.rule.actor.parameters(), t2.rule.actor.parameters(), strict=True):
        assert torch.equal(a, b)
    t2.run(steps=256, episodes=None, minutes=None, progress=False)
    assert t2.env_steps > t1.env_steps


def test_fk_gradient_term_matches_numpy_distance() -> None:
    from policies.algos.rules import FKLoss

    task = ReachTask(load_robot("arm7"))
    rng = np.random.default_rng(0)
    obs = task.observation(task.sample_start(rng, 16), task.sample_targets(rng, 16))
    a = rng.uniform(-1, 1, size=(16, 7))
    expected = task.distance(task.tool_pose(task.joints_from_action(a)), obs[:, -6:]).mean()
    got = FKLoss(task)(torch.as_tensor(obs, dtype=torch.float32),
                       torch.as_tensor(a, dtype=torch.float32))
    assert float(got) * task.config.eps == pytest.approx(expected, rel=1e-3)


def test_fk_loss_table_and_joint_terms() -> None:
    from policies.algos.rules import FKLoss

    task = ReachTask(load_robot("arm7"))
    obs = torch.as_tensor(task.observation(task.model.home_q[None], task.sample_targets(
        np.random.default_rng(0), 1)), dtype=torch.float32)
    up = torch.zeros(1, 7)  # arm7 straight up: every frame far above the table
    down = torch.as_tensor(task.action_from_joints(np.radians([[0, 120, 0, 0, 0, 0, 0]])),
                           dtype=torch.float32)  # shoulder tipped over: elbow under the table
    base = FKLoss(task)
    table = FKLoss(task, table_reg=1.0)
    assert float(table(obs, up)) == pytest.approx(float(base(obs, up)))
    assert float(table(obs, down)) > float(base(obs, down)) + 1.0
    centred = FKLoss(task, joint_reg=1.0)
    assert float(centred(obs, down)) > float(base(obs, down))
