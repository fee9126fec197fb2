"""FK-DRL dynamic planning (section 2.3, Algorithm 1), independent of the update rule.

After the ``T1`` environment steps of an episode, ``P`` planning episodes run in the FK model
``M``: each starts from an unfinished transition ``(s_n, a_n)`` drawn from the replay buffer,
takes ``a_n`` plus Ornstein-Uhlenbeck noise as its first action and the actor's action plus OU
noise afterwards, for at most ``T2`` model steps (ending early on success). Every model
transition is stored in the buffer and followed by an update of the actor and critic.

The ``P`` planning episodes are stepped together (one batched FK call per step); with
``updates_per_transition = 1`` each model step is still followed by ``P`` updates, one per
stored transition, so the update count matches the sequential algorithm exactly. With
``sequential`` they run one after another, as Algorithm 1 repeats steps (1)-(5) ``P`` times:
each episode starts from its own unfinished transition, has its own OU process and acts with
the actor as the previous episode's updates left it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from policies.arrival import ArrivalModel
from policies.envs.fk_env import model_step
from policies.task import ReachTask

if TYPE_CHECKING:  # the buffer holds torch tensors; the run configuration must load without torch
    from policies.algos.buffer import ReplayBuffer


@dataclass(frozen=True)
class PlanningConfig:
    """``episodes`` (P), ``horizon`` (T2), OU noise ``ou_theta``/``ou_sigma`` (per step, on
    the normalised action), updates per stored model transition, and whether the ``P``
    episodes run one after another (``sequential``) or stepped as one batch."""

    episodes: int = 5
    horizon: int = 16
    ou_theta: float = 0.15
    ou_sigma: float = 0.2
    updates_per_transition: float = 1.0
    sequential: bool = False


class OUNoise:
    """Ornstein-Uhlenbeck process per planning episode: ``x += -theta x + sigma N(0, 1)``."""

    def __init__(self, shape: tuple[int, ...], theta: float, sigma: float,
                 rng: np.random.Generator) -> None:
        self.theta, self.sigma, self.rng = theta, sigma, rng
        self.x = np.zeros(shape)

    def __call__(self) -> npt.NDArray[np.float64]:
        self.x = self.x - self.theta * self.x + self.sigma * self.rng.normal(size=self.x.shape)
        return self.x


class FKPlanner:
    """Runs the planning episodes of one training episode."""

    def __init__(self, task: ReachTask, config: PlanningConfig,
                 arrival: ArrivalModel | None = None) -> None:
        self.task = task
        self.config = config
        self.arrival = arrival
        self.start_from: ReplayBuffer | None = None
        """Where the planning episodes start (default: the buffer they store into); fine-tuning
        starts them from the real transitions."""
        self.model_steps = 0
        self._update_credit = 0.0

    def plan(self, buffer: ReplayBuffer, policy: Callable[[np.ndarray], np.ndarray],
             update: Callable[[], None], rng: np.random.Generator) -> int:
        """Plan ``P`` episodes; ``policy(obs) -> action in [-1, 1]`` is deterministic,
        ``update()`` performs one gradient update. Returns the number of updates done."""
        if self.config.sequential:
            return sum(self._plan(1, buffer, policy, update, rng)
                       for _ in range(self.config.episodes))
        return self._plan(self.config.episodes, buffer, policy, update, rng)

    def _plan(self, count: int, buffer: ReplayBuffer,
              policy: Callable[[np.ndarray], np.ndarray], update: Callable[[], None],
              rng: np.random.Generator) -> int:
        """``count`` planning episodes stepped as one batch."""
        cfg = self.config
        obs32, first_action = (self.start_from or buffer).sample_unfinished(count, rng)
        obs: npt.NDArray[np.float64] = obs32.astype(np.float64)
        noise = OUNoise(first_action.shape, cfg.ou_theta, cfg.ou_sigma, rng)
        active = np.ones(count, dtype=bool)
        updates = 0
        for k in range(cfg.horizon):
            base = first_action if k == 0 else policy(obs)
            action = np.clip(base + noise(), -1.0, 1.0)
            next_obs, reward, success, _ = model_step(self.task, obs, action, self.arrival)
            idx = np.flatnonzero(active)
            buffer.add(obs[idx], action[idx], reward[idx], next_obs[idx], success[idx])
            self.model_steps += idx.size
            self._update_credit += idx.size * cfg.updates_per_transition
            while self._update_credit >= 1.0:
                update()
                updates += 1
                self._update_credit -= 1.0
            active &= ~success
            if not active.any():
                break
            obs = next_obs
        return updates
