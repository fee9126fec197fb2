"""The randomised-arm FK world (:mod:`policies.envs.closed_loop_env`) and the learnt
closed-loop corrections (:mod:`policies.closed_loop_train`): the arms span the ``worn`` to
``worn-x2`` magnitudes, the batched DLS step is the runner's, and a tiny training of a
residual head lowers the true error of randomised arms below the uncorrected actor's."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from policies.closed_loop import Correction, correct, dls_steps, measured_pose, measured_poses
from policies.closed_loop_train import TrainConfig, rollout, shipped_actor, train_head
from policies.envs.closed_loop_env import ArmWorld, ClosedLoopEnvError, draw_arms
from policies.realism import WORN
from policies.robot import load_robot
from policies.task import ReachTask

ARM4 = load_robot("arm4")
TASK = ReachTask(ARM4)


def test_the_arms_span_worn_to_worn_x2() -> None:
    arms = draw_arms(ARM4, np.random.default_rng(0), 4000)
    assert arms.factor.min() >= 1.0 and arms.factor.max() <= 2.0
    z = np.abs(arms.zero)
    assert z.max() <= 2 * WORN.zero_offset and z.max() > 1.8 * WORN.zero_offset
    assert np.abs(arms.da).max() <= 2e-3 and np.abs(arms.da).max() > 1.8e-3
    play = 2 * arms.half_play  # total free play
    assert play.min() >= WORN.backlash[0] and play.max() <= 2 * WORN.backlash[1]
    assert play.max() > 1.8 * WORN.backlash[1]
    effort = np.array([j.max_effort for j in ARM4.joints])
    e = arms.sag * effort
    assert e.min() >= WORN.error_at_torque_limit[0]
    assert e.max() <= 2 * WORN.error_at_torque_limit[1] and e.max() > 1.8 * WORN.error_at_torque_limit[1]
    assert arms.band.max() <= 2 * WORN.stop_band[1]
    one = draw_arms(ARM4, np.random.default_rng(1), 500, factor=1.0)
    assert np.abs(one.zero).max() <= WORN.zero_offset
    assert (2 * one.half_play).max() <= WORN.backlash[1]


def test_a_chain_robot_and_a_bad_factor_are_refused() -> None:
    with pytest.raises(ClosedLoopEnvError, match="URDF chain"):
        draw_arms(load_robot("so101"), np.random.default_rng(0), 2)
    with pytest.raises(ClosedLoopEnvError, match="factor"):
        draw_arms(ARM4, np.random.default_rng(0), 2, factor=(2.0, 1.0))


def test_an_ideal_arm_settles_where_commanded_and_a_zero_offset_is_not_read() -> None:
    arms = draw_arms(ARM4, np.random.default_rng(2), 3, factor=0.0)
    world = ArmWorld(ARM4, arms)
    c = torch.as_tensor(np.tile(ARM4.home_q + 0.1, (3, 1)))
    q = world.settle(c, c - 0.2)
    assert torch.allclose(q, c)
    zero = np.radians([1.0, -0.5, 0.7, 0.3])
    offset = draw_arms(ARM4, np.random.default_rng(2), 3, factor=0.0)
    offset = type(offset)(**{**offset.__dict__, "zero": np.tile(zero, (3, 1))})
    w2 = ArmWorld(ARM4, offset)
    q2 = w2.settle(c, c - 0.2)
    assert np.allclose(q2.numpy(), c.numpy() - zero)
    assert np.allclose(w2.read(q2, np.random.default_rng(0)).numpy(), c.numpy())


def test_a_loaded_worn_arm_sags_along_gravity() -> None:
    arms = draw_arms(ARM4, np.random.default_rng(3), 64, factor=2.0)
    arms = type(arms)(**{**arms.__dict__, "zero": np.zeros_like(arms.zero)})
    world = ArmWorld(ARM4, arms)
    c = torch.as_tensor(np.tile(ARM4.home_q, (64, 1)))
    g = world.gravity_torque(c)
    q = world.settle(c, c)
    # Where the sag beats the friction band, the joint moves the way gravity turns it.
    loaded = (torch.as_tensor(arms.sag) * g).abs() > torch.as_tensor(arms.band)
    assert loaded.sum() > 64
    assert (torch.sign(q - c)[loaded] == torch.sign(g)[loaded]).all()


def test_the_batched_dls_step_is_the_runners() -> None:
    rng = np.random.default_rng(4)
    q = TASK.sample_start(rng, 5)
    goal = TASK.sample_targets(rng, 5)
    observed = TASK.tool_pose(q + 0.01)
    observed[1] = np.nan
    poses, near = measured_poses(ARM4, q, observed, 0.02)
    steps = dls_steps(ARM4, Correction(), q, goal, poses)
    for i in range(5):
        pose, src = measured_pose(ARM4, q[i], None if i == 1 else observed[i], 0.02)
        assert (src == "camera") == near[i]
        assert np.allclose(poses[i], pose)
        want = correct(ARM4, Correction(), q[i], q[i], goal[i], pose)
        assert np.allclose(np.clip(q[i] + steps[i], ARM4.lower, ARM4.upper), want)


def test_a_tiny_training_corrects_randomised_arms_better_than_none() -> None:
    actor = shipped_actor(ARM4)
    head, losses = train_head(ARM4, actor, "actor-residual",
                              TrainConfig(iterations=12, batch=48, steps=3, lr=3e-3, seed=1),
                              log=lambda _: None)
    assert all(math.isfinite(v) for v in losses)
    rng = np.random.default_rng(99)
    arms = draw_arms(ARM4, rng, 96, factor=(1.0, 2.0))
    goal, q0 = TASK.sample_targets(rng, 96), TASK.sample_start(rng, 96)
    with torch.no_grad():
        none = rollout(ARM4, TASK, actor, arms, goal, q0, "none", np.random.default_rng(5), 4,
                       stop_on_success=False)
        learnt = rollout(ARM4, TASK, actor, arms, goal, q0, "actor-residual",
                         np.random.default_rng(5), 4, head, stop_on_success=False)
    # Same arms, targets and noise: the head's last-step true distance is clearly lower.
    assert learnt.true_distance.mean() < 0.8 * none.true_distance.mean()
