"""The reach task on a URDF-chain robot (so101): both environments pass Gymnasium's checker,
and the FK-gradient loss (torch FK of the chain) equals the numpy task distance."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from policies.envs import FKReachEnv
from policies.robot import load_robot
from policies.task import ReachTask

SO101 = load_robot("so101")


def test_fk_env_passes_check_env() -> None:
    check_env(FKReachEnv(SO101), skip_render_check=True)


def test_pybullet_env_passes_check_env() -> None:
    pytest.importorskip("pybullet")
    from policies.envs.pybullet_env import PyBulletReachEnv

    env = PyBulletReachEnv(SO101)
    try:
        check_env(env, skip_render_check=True)
    finally:
        env.close()


def test_fk_gradient_loss_matches_the_task_distance() -> None:
    torch = pytest.importorskip("torch")
    from policies.algos.rules import FKLoss

    task = ReachTask(SO101)
    rng = np.random.default_rng(0)
    obs = task.observation(task.sample_start(rng, 16), task.sample_targets(rng, 16))
    a = rng.uniform(-1, 1, size=(16, 5))
    expected = task.distance(task.tool_pose(task.joints_from_action(a)), obs[:, -6:]).mean()
    got = FKLoss(task)(torch.as_tensor(obs, dtype=torch.float32),
                       torch.as_tensor(a, dtype=torch.float32))
    assert float(got) * task.config.eps == pytest.approx(expected, rel=1e-3)
    # the table term sees the chain's frames: the arm tipped forward into the table costs more
    down = torch.as_tensor(task.action_from_joints(np.array([[0, 1.7, 0, 0, 0]])),
                           dtype=torch.float32)
    o = torch.as_tensor(obs[:1], dtype=torch.float32)
    assert float(FKLoss(task, table_reg=1.0)(o, down)) > float(FKLoss(task)(o, down)) + 1.0
