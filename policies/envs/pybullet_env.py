"""The PyBullet reach environment (the paper's 3-D simulation): the mock robot's physics.

Each step commands the action's joint targets to the position-controlled joints of
:class:`policies.world.SimWorld` (speed and torque limits, gravity) and simulates until the
joints settle by the criterion of :class:`policies.task.StepSemantics` (the same one a runner
on real servos waits for). The next observation is built from the *measured* joint angles,
never from the commanded ones. With ``place_block`` the target block sits on the table at the
sampled placement, as in the demo.

With ``realism`` (a profile name such as ``"worn"`` drawn with ``realism_seed``, or a
:class:`~policies.realism.Realism`) the simulated arm is the arm as built rather than its robot
file: a perturbed body and imperfect servo loops in the world, and on the encoder side zero
offsets, a deadband, noise and the encoder's ticks. The observation is then what the encoders
report, and the episode ends when the policy *believes* it has succeeded (the pose by forward
kinematics of the readings, as a runner on a real arm judges it); ``info`` also carries the
truth: ``true_pos_error``, ``true_rot_error``, ``true_distance`` and ``true_success``, from
the simulator's tool pose. Without one (or with ``"ideal"``) the environment is what it always
was.

Block contact is on by default (``block_collision=True``): the block is solid, as a real one
is, and the arm collides with the table and with itself (:class:`policies.world.SimWorld`).
``block_collision=False`` makes the block a marker the arm passes through.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import numpy.typing as npt

from policies.envs.spaces import action_space, observation_space
from policies.kinematics import FloatArray
from policies.realism import Realism, apply_deadband, resolve_realism
from policies.robot import RobotModel
from policies.targets import sample_blocks, target_pose_for_block
from policies.task import ReachTask, StepSemantics, TaskConfig
from policies.world import SimWorld, WorldConfig


class PyBulletReachEnv(gym.Env):
    """Single reach episode on the simulated robot, Gymnasium API.

    ``info``: ``distance``, ``success``/``is_success``, ``pos_error`` (m), ``rot_error`` (rad),
    ``step_time`` (simulated seconds the step took), ``settled`` (whether the settle criterion
    was met before ``max_time``), ``q_command`` (rad), and the truth from the simulator's tool
    pose: ``true_distance``, ``true_success``, ``true_pos_error`` (m), ``true_rot_error`` (rad).
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012

    def __init__(self, model: RobotModel, config: TaskConfig | None = None,
                 step: StepSemantics | None = None, world: WorldConfig | None = None,
                 place_block: bool = True, block_collision: bool = True,
                 realism: Realism | str | None = None, realism_seed: int = 0) -> None:
        self.task = ReachTask(model, config)
        self.step_semantics = step or StepSemantics()
        world_cfg = world or WorldConfig(time_step=self.step_semantics.physics_dt,
                                         block_contact=block_collision)
        self.realism = resolve_realism(model, realism, realism_seed)
        self._real = not self.realism.is_ideal
        self.world = SimWorld(model, world_cfg, self.realism if self._real else None)
        servos = self.realism.servos
        self._zero = servos.array("zero_offset")
        self._deadband = servos.array("deadband")
        self._noise = servos.array("encoder_noise")
        self._tick = np.array([2.0 * np.pi / s.ticks_per_rev for s in model.servos])
        self._q_read = model.home_q.copy()
        self.place_block = place_block
        self.observation_space = observation_space(self.task)
        self.action_space = action_space(self.task)
        self._goal = np.zeros(6)
        self._d = 0.0
        self._t = 0

    def _settle(self) -> tuple[float, bool]:
        """Simulate until the joints settle; returns (simulated seconds, settled)."""
        s = self.step_semantics
        dt = self.world.config.time_step
        elapsed = still = 0.0
        while elapsed < s.max_time - 1e-12:
            self.world.step(1)
            elapsed += dt
            _, dq, _ = self.world.joint_state()
            still = still + dt if np.max(np.abs(dq)) < s.settle_velocity else 0.0
            if elapsed >= s.min_time and still >= s.settle_time:
                return elapsed, True
        return elapsed, False

    def _read_joints(self) -> FloatArray:
        """What the encoders report (rad, the robot file's frame): the true angles plus the
        zero offsets and noise, in whole encoder ticks when the realism quantises."""
        q, _, _ = self.world.joint_state()
        if not self._real:
            return q
        q = q + self._zero
        if np.any(self._noise):
            q = q + self.np_random.normal(0.0, 1.0, q.shape) * self._noise
        if self.realism.quantise:
            q = np.rint(q / self._tick) * self._tick
        return q

    def _observe(self) -> FloatArray:
        self._q_read = self._read_joints()
        return self.task.observation(self._q_read, self._goal)

    def _command(self, q_cmd: FloatArray) -> None:
        """Goals (rad, as read by the encoders) to the servos: the deadband holds a goal near
        the present reading; the link goes where the reading would equal the goal."""
        if not self._real:
            self.world.set_joint_targets(q_cmd)
            return
        goal = apply_deadband(q_cmd, self._q_read, self._deadband)
        self.world.set_joint_targets(np.clip(goal - self._zero, self.task.lower,
                                             self.task.upper))

    def true_errors(self) -> tuple[float, float, float]:
        """Pose distance, position error (m) and rotation error (rad) of the simulator's
        true tool pose from the goal."""
        true_pose = self.world.tool_pose()
        d = float(self.task.distance(true_pose, self._goal))
        pos, rot = self.task.errors(true_pose, self._goal)
        return d, float(pos), float(rot)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[npt.NDArray[np.float32], dict[str, Any]]:
        """Start an episode. ``options``: ``q0`` (start joints, rad), ``block``
        (``(x, y, yaw)``: place the block and target it) or ``target`` (a pose vector)."""
        super().reset(seed=seed)
        options = options or {}
        rng = self.np_random
        q0 = self.task.sample_start(rng, 1)[0]
        if "q0" in options:
            q0 = np.asarray(options["q0"], dtype=np.float64)
        if "target" in options:
            self._goal = np.asarray(options["target"], dtype=np.float64)
            xy, yaw = self._goal[:2], 0.0
        elif self.task.config.targets == "blocks":
            xy, yaw_arr = sample_blocks(self.task.model, rng)
            yaw = float(yaw_arr)
            if "block" in options:
                bx, by, byaw = options["block"]
                xy, yaw = np.array([bx, by], dtype=np.float64), float(byaw)
            self._goal = target_pose_for_block(self.task.model, xy, yaw)
        else:
            self._goal = self.task.sample_targets(rng, 1)[0]
            xy, yaw = self._goal[:2], 0.0
        if self.place_block:
            self.world.place_block(float(xy[0]), float(xy[1]), float(yaw))
            if "q0" not in options:  # the arm starts clear of the block it is to reach
                q0 = self.task.sample_start_clear_of(rng, xy[None], np.array([yaw]))[0]
        # ``q0`` is a reading: the links start where the encoders would read it.
        self.world.reset_joints(np.clip(q0 - self._zero, self.task.lower, self.task.upper)
                                if self._real else q0)
        self._settle()
        obs = self._observe()
        n = self.task.n
        self._d = float(self.task.distance(obs[n:n + 6], self._goal))
        self._t = 0
        return obs.astype(np.float32), {}

    def step(self, action: npt.ArrayLike) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        q_cmd = self.task.joints_from_action(action)
        self._command(q_cmd)
        step_time, settled = self._settle()
        obs = self._observe()
        n = self.task.n
        d = float(self.task.distance(obs[n:n + 6], self._goal))
        reward = float(self.task.reward(d, self._d))
        self._d = d
        self._t += 1
        terminated = bool(self.task.success(d))
        truncated = (self._t >= self.task.config.max_steps) and not terminated
        pos, rot = self.task.errors(obs[n:n + 6], self._goal)
        true_d, true_pos, true_rot = self.true_errors()
        info = {"distance": d, "success": terminated, "is_success": terminated,
                "pos_error": float(pos), "rot_error": float(rot), "step_time": step_time,
                "settled": settled, "q_command": q_cmd, "true_distance": true_d,
                "true_success": bool(self.task.success(true_d)), "true_pos_error": true_pos,
                "true_rot_error": true_rot}
        return obs.astype(np.float32), reward, terminated, truncated, info

    def close(self) -> None:
        self.world.close()
