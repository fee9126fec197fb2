"""The FK model environment (the paper's model ``M``): the joints arrive exactly at the
commanded targets and the tool pose is the forward kinematics of the new joint angles (or,
given an arrival model fitted to a real arm, where that arm's joints settle).

:func:`model_step` is the whole transition function, a pure function of ``(s, a)``; the
vectorised :class:`FKReachVecEnv` and the FK planning of FK-DRL both call it. The
single-environment :class:`FKReachEnv` is what ``check_env`` and Stable-Baselines3 see.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import numpy.typing as npt
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from policies.arrival import ArrivalModel
from policies.envs.spaces import action_space, observation_space
from policies.kinematics import FloatArray
from policies.robot import RobotModel
from policies.task import ReachTask, TaskConfig

MAX_ARRIVAL_NOISE = 0.2
"""rad: the largest ``arrival_noise`` (standard deviation of a joint's offset) accepted."""


def draw_joint_offsets(rng: np.random.Generator, count: int, n: int, sigma: float) -> FloatArray:
    """``(count, n)`` joint offsets (rad) of a randomised arm: normal with standard deviation
    ``sigma``, cut at three."""
    return sigma * rng.standard_normal((count, n)).clip(-3.0, 3.0)


def model_step(task: ReachTask, obs: npt.ArrayLike, action: npt.ArrayLike,
               arrival: ArrivalModel | None = None, offset: npt.ArrayLike | None = None
               ) -> tuple[FloatArray, FloatArray, npt.NDArray[np.bool_], FloatArray]:
    """One step of the FK model from observations ``(..., n+12)`` and normalised actions
    ``(..., n)``: ``(next_obs, reward, success, d)``; the goal is carried over unchanged.
    The joints arrive where commanded, or (``arrival``) where the arrival model fitted to
    the real arm says they settle (:mod:`policies.arrival`), less ``offset`` ``(..., n)``
    rad (a randomised arm's, :class:`FKReachVecEnv`), within the limits."""
    q_prev, p_e_prev, p_g = task.split_observation(obs)
    q = task.joints_from_action(action)
    if arrival is not None:
        q = arrival.arrive(task.model, q, q_prev)
    if offset is not None:
        q = q - np.asarray(offset, dtype=np.float64)
    if arrival is not None or offset is not None:
        q = np.clip(q, task.lower, task.upper)
    p_e = task.tool_pose(q)
    d_prev = task.distance(p_e_prev, p_g)
    d = task.distance(p_e, p_g)
    next_obs = np.concatenate([q, p_e, p_g], axis=-1)
    return next_obs, task.reward(d, d_prev), task.success(d), d


class FKReachVecEnv(VectorEnv):
    """``num_envs`` reach episodes stepped together in numpy (autoreset in the same step:
    a finished episode's last observation is in ``info["final_obs"]``, masked by
    ``info["_final_obs"]``; the returned observation already starts the next episode).

    ``info`` also carries per-env ``distance``, ``success``, ``pos_error`` (m) and
    ``rot_error`` (rad) after the step.

    ``arrival_noise`` (rad): each episode draws a joint offset per joint, normal with that
    standard deviation (cut at three), and its joints settle that far short of every command,
    as an arm's sag, play and deadband leave them; ``info["offset"]`` holds the offsets the
    step was taken with. A policy trained so must correct from what it measures: the first
    command of an episode cannot know the offset, the next ones see where the joints went.
    """

    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.SAME_STEP}  # noqa: RUF012

    def __init__(self, model: RobotModel, num_envs: int, config: TaskConfig | None = None,
                 seed: int | None = None, arrival: ArrivalModel | None = None,
                 arrival_noise: float = 0.0) -> None:
        if not 0.0 <= arrival_noise <= MAX_ARRIVAL_NOISE:
            raise ValueError(f"arrival_noise must be 0 to {MAX_ARRIVAL_NOISE} rad, got "
                             f"{arrival_noise!r}")
        self.task = ReachTask(model, config)
        self.arrival = arrival
        self.arrival_noise = float(arrival_noise)
        self.num_envs = num_envs
        self.single_observation_space = observation_space(self.task)
        self.single_action_space = action_space(self.task)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._rng = np.random.default_rng(seed)
        self._obs = np.zeros((num_envs, self.task.obs_dim))
        self._t = np.zeros(num_envs, dtype=np.int64)
        self._offset = np.zeros((num_envs, self.task.n))

    def _fresh(self, count: int) -> FloatArray:
        q = self.task.sample_start(self._rng, count)
        return self.task.observation(q, self.task.sample_targets(self._rng, count))

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[npt.NDArray[np.float32], dict[str, Any]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._obs = self._fresh(self.num_envs)
        self._t[:] = 0
        if self.arrival_noise > 0:
            self._offset = draw_joint_offsets(self._rng, self.num_envs, self.task.n,
                                              self.arrival_noise)
        return self._obs.astype(np.float32), {}

    def step(self, actions: npt.ArrayLike) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        a = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, self.task.act_dim)
        offset = self._offset if self.arrival_noise > 0 else None
        next_obs, reward, success, d = model_step(self.task, self._obs, a, self.arrival, offset)
        self._t += 1
        terminated = success
        truncated = (self._t >= self.task.config.max_steps) & ~terminated
        pos, rot = self.task.errors(next_obs[:, self.task.n:self.task.n + 6],
                                    next_obs[:, self.task.n + 6:])
        info: dict[str, Any] = {"distance": d, "success": success, "pos_error": pos,
                                "rot_error": rot, "steps": self._t.copy()}
        if offset is not None:
            info["offset"] = offset.copy()
        done = terminated | truncated
        self._obs = next_obs
        if done.any():
            info["final_obs"] = next_obs.astype(np.float32)
            info["_final_obs"] = done
            self._obs = next_obs.copy()
            self._obs[done] = self._fresh(int(done.sum()))
            self._t[done] = 0
            if offset is not None:
                self._offset = offset.copy()
                self._offset[done] = draw_joint_offsets(self._rng, int(done.sum()), self.task.n,
                                                        self.arrival_noise)
        return (self._obs.astype(np.float32), reward.astype(np.float32), terminated, truncated,
                info)

    def state_dict(self) -> dict[str, Any]:
        """What the next steps depend on: the generator's state, each environment's
        observation, step count and joint offsets (a training checkpoint keeps it, so a
        resumed run steps the episodes it stopped in)."""
        return {"rng": self._rng.bit_generator.state, "obs": self._obs.copy(),
                "t": self._t.copy(), "offset": self._offset.copy()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Put back a :meth:`state_dict`; one of other shapes is refused naming the field."""
        for name, have in (("obs", self._obs), ("t", self._t), ("offset", self._offset)):
            got = np.asarray(state[name])
            if got.shape != have.shape:
                raise ValueError(f"environment state {name}: shape {got.shape}, expected "
                                 f"{have.shape}")
        rng = np.random.default_rng()
        rng.bit_generator.state = state["rng"]
        self._rng = rng
        self._obs = np.asarray(state["obs"], dtype=np.float64).copy()
        self._t = np.asarray(state["t"], dtype=np.int64).copy()
        self._offset = np.asarray(state["offset"], dtype=np.float64).copy()


class FKReachEnv(gym.Env):
    """Single reach episode in the FK model, Gymnasium API (``check_env`` clean).

    ``info``: ``distance``, ``success``, ``pos_error`` (m), ``rot_error`` (rad) after the step,
    ``is_success`` (the key Stable-Baselines3 reads).
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012

    def __init__(self, model: RobotModel, config: TaskConfig | None = None) -> None:
        self.task = ReachTask(model, config)
        self.observation_space = observation_space(self.task)
        self.action_space = action_space(self.task)
        self._obs = np.zeros(self.task.obs_dim)
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[npt.NDArray[np.float32], dict[str, Any]]:
        super().reset(seed=seed)
        q = self.task.sample_start(self.np_random, 1)[0]
        goal = self.task.sample_targets(self.np_random, 1)[0]
        if options and "target" in options:
            goal = np.asarray(options["target"], dtype=np.float64)
        self._obs = self.task.observation(q, goal)
        self._t = 0
        return self._obs.astype(np.float32), {}

    def step(self, action: npt.ArrayLike) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        next_obs, reward, success, d = model_step(self.task, self._obs, action)
        self._t += 1
        self._obs = next_obs
        terminated = bool(success)
        truncated = (self._t >= self.task.config.max_steps) and not terminated
        n = self.task.n
        pos, rot = self.task.errors(next_obs[n:n + 6], next_obs[n + 6:])
        info = {"distance": float(d), "success": terminated, "is_success": terminated,
                "pos_error": float(pos), "rot_error": float(rot)}
        return next_obs.astype(np.float32), float(reward), terminated, truncated, info
