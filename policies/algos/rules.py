"""Update rules: DDPG, TD3 and SAC, optionally with the FK-gradient actor term (``fkg-*``).

Each rule owns its networks and optimisers and exposes ``act(obs, explore)`` and
``update(batch) -> metrics``. DDPG is TD3 with one critic, policy delay 1 and no target
smoothing (as in Stable-Baselines3).

FK gradient (``fk_weight > 0``): the actor's deterministic action is turned into joint angles
and pushed through the differentiable forward kinematics; its pose distance to the goal
``p_g`` (in units of ``eps``) is added to the actor loss. The critic term is then divided by
the batch's mean ``|Q|`` (detached, as in TD3+BC) so that ``fk_weight`` is scale-free. In a
randomised FK environment (``arrival_noise``) each sample's joints settle short of the action
by the offset it was drawn with, and the FK term says so.
"""

from __future__ import annotations

import copy
from typing import Any, cast

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from policies.algos.networks import Actor, Critic, GaussianActor, ObsFeatures, PoseScore
from policies.task import ReachTask


def q_value(critic: nn.Module, f: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """``Q(s, a)`` of one critic of a ``ModuleList`` from precomputed features."""
    return cast(Critic, critic).from_features(f, action)


def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    with torch.no_grad():
        for tp, sp in zip(target.parameters(), source.parameters(), strict=True):
            tp.mul_(1 - tau).add_(sp, alpha=tau)


class FKLoss(nn.Module):
    """Mean :class:`~policies.algos.networks.PoseScore` (pose distance to the goal of
    ``obs``, plus ``table_reg`` times the table dips) of FK(action) in units of ``eps``, plus
    ``joint_reg`` times the mean squared normalised action.

    The joint term resolves redundancy (arm7): it prefers joints near the middle of their
    ranges, which keeps the learned inverse kinematics on one continuous branch instead of
    one that runs into a joint limit inside the workspace. Because the pose distance is a
    norm (not squared) its minimum is sharp, so a small weight does not bias the reach.
    """

    q_mid: torch.Tensor
    q_half: torch.Tensor

    def __init__(self, task: ReachTask, joint_reg: float = 0.0, table_reg: float = 0.0) -> None:
        super().__init__()
        self.joint_reg = joint_reg
        self.table_reg = table_reg
        self.score = PoseScore(task, table_reg)
        self.n = task.n
        self.eps = task.config.eps
        self.arrival: nn.Module | None = None
        """Set to :meth:`policies.arrival.ArrivalModel.torch_delta` to plan where a real
        arm's joints settle rather than where they are commanded."""
        self.register_buffer("q_mid", torch.tensor((task.upper + task.lower) / 2, dtype=torch.float32))
        self.register_buffer("q_half", torch.tensor((task.upper - task.lower) / 2, dtype=torch.float32))

    def forward(self, obs: torch.Tensor, action: torch.Tensor,
                offset: torch.Tensor | None = None) -> torch.Tensor:
        """``offset`` ``(..., n)`` rad: how far short of the command each sample's joints
        settle (a randomised FK environment's arm, ``arrival_noise``)."""
        q = self.q_mid + self.q_half * action
        if self.arrival is not None:
            q = q - self.arrival(q, obs[..., :self.n])
        if offset is not None:
            q = q - offset
        loss = self.score(obs, q).mean() / self.eps
        if self.joint_reg > 0:
            loss = loss + self.joint_reg * action.pow(2).mean()
        return loss


class TD3Rule:
    """TD3 (Fujimoto et al. 2018): twin critics, delayed actor, target policy smoothing."""

    name = "td3"

    def __init__(self, task: ReachTask, *, hidden: tuple[int, ...], actor_lr: float,
                 critic_lr: float, gamma: float, tau: float, explore_noise: float,
                 fk_weight: float = 0.0, policy_delay: int = 2, target_noise: float = 0.2,
                 target_noise_clip: float = 0.5, n_critics: int = 2, joint_reg: float = 0.0,
                 table_reg: float = 0.0, heads: int = 1, arrival_noise: float = 0.0,
                 **_: Any) -> None:
        self.gamma, self.tau = gamma, tau
        self.noisy = arrival_noise > 0
        self.explore_noise = explore_noise
        self.policy_delay = policy_delay
        self.target_noise, self.target_noise_clip = target_noise, target_noise_clip
        self.fk_weight = fk_weight
        self.features = ObsFeatures(task)
        self.actor = Actor(task, hidden, heads, table_reg)
        self.actor_target = copy.deepcopy(self.actor)
        self.critics = nn.ModuleList([Critic(task, hidden) for _ in range(n_critics)])
        self.critics_target = copy.deepcopy(self.critics)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=actor_lr)
        self.critic_opt = torch.optim.Adam(self.critics.parameters(), lr=critic_lr)
        self.fk_loss = FKLoss(task, joint_reg, table_reg) if fk_weight > 0 else None
        self.updates = 0

    def act(self, obs: np.ndarray, explore: bool, rng: np.random.Generator) -> np.ndarray:
        with torch.no_grad():
            a = self.actor(torch.as_tensor(obs, dtype=torch.float32)).numpy()
        if explore and self.explore_noise > 0:
            a = a + rng.normal(0.0, self.explore_noise, size=a.shape)
        return np.clip(a, -1.0, 1.0)

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(obs)

    def update(self, b: dict[str, torch.Tensor]) -> dict[str, float]:
        # The observation features have no parameters: compute them once per batch.
        with torch.no_grad():
            f, f_next = self.features(b["obs"]), self.features(b["next_obs"])
        # Critic: regress every Q_i(s, a) on r + gamma * min_i Q_i'(s', pi'(s') + clipped noise).
        with torch.no_grad():
            next_a = self.actor_target.from_features(f_next, b["next_obs"])
            if self.target_noise > 0:
                noise = (torch.randn_like(next_a) * self.target_noise).clamp(
                    -self.target_noise_clip, self.target_noise_clip)
                next_a = (next_a + noise).clamp(-1.0, 1.0)
            next_q = torch.stack([q_value(c, f_next, next_a)
                                  for c in self.critics_target]).min(0).values
            y = b["rew"] + self.gamma * (1.0 - b["term"]) * next_q
        critic_loss = torch.stack([F.mse_loss(q_value(c, f, b["act"]), y)
                                   for c in self.critics]).sum()
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()
        self.updates += 1
        out = {"critic_loss": float(critic_loss.detach())}

        # Actor (every policy_delay updates): ascend Q_1(s, pi(s)), plus the FK pose term;
        # with several heads every head is trained so, each as a whole actor.
        if self.updates % self.policy_delay == 0:
            offset = b.get("offset") if self.noisy else None
            if self.actor.heads == 1:
                obs, a = b["obs"], self.actor.from_features(f, b["obs"])
            else:
                a = self.actor.all_heads(f)
                obs = b["obs"].unsqueeze(-2).expand(*a.shape[:-1], b["obs"].shape[-1])
                f = f.unsqueeze(-2).expand(*a.shape[:-1], f.shape[-1])
                if offset is not None:
                    offset = offset.unsqueeze(-2)
            q = q_value(self.critics[0], f, a)
            if self.fk_loss is not None:
                fk_term = self.fk_loss(obs, a, offset)
                actor_loss = -(q / q.abs().mean().detach().clamp_min(1e-6)).mean() \
                    + self.fk_weight * fk_term
                out["fk_loss"] = float(fk_term.detach())
            else:
                actor_loss = -q.mean()
            self.actor_opt.zero_grad()
            actor_loss.backward()
            self.actor_opt.step()
            soft_update(self.critics_target, self.critics, self.tau)
            soft_update(self.actor_target, self.actor, self.tau)
            out["actor_loss"] = float(actor_loss.detach())
        return out

    def modules(self) -> dict[str, Any]:
        return {"actor": self.actor, "actor_target": self.actor_target, "critics": self.critics,
                "critics_target": self.critics_target, "actor_opt": self.actor_opt,
                "critic_opt": self.critic_opt}


class DDPGRule(TD3Rule):
    """DDPG (Lillicrap et al. 2016): TD3 with one critic, no delay and no target smoothing."""

    name = "ddpg"

    def __init__(self, task: ReachTask, **kw: Any) -> None:
        kw.update(policy_delay=1, target_noise=0.0, n_critics=1)
        super().__init__(task, **kw)


class SACRule:
    """SAC (Haarnoja et al. 2018): twin critics, squashed Gaussian actor, learned temperature."""

    name = "sac"

    def __init__(self, task: ReachTask, *, hidden: tuple[int, ...], actor_lr: float,
                 critic_lr: float, gamma: float, tau: float, fk_weight: float = 0.0,
                 init_alpha: float = 0.1, joint_reg: float = 0.0, table_reg: float = 0.0,
                 arrival_noise: float = 0.0, **_: Any) -> None:
        self.gamma, self.tau = gamma, tau
        self.noisy = arrival_noise > 0
        self.fk_weight = fk_weight
        self.features = ObsFeatures(task)
        self.actor = GaussianActor(task, hidden)
        self.critics = nn.ModuleList([Critic(task, hidden) for _ in range(2)])
        self.critics_target = copy.deepcopy(self.critics)
        self.log_alpha = torch.tensor(np.log(init_alpha), dtype=torch.float32, requires_grad=True)
        self.target_entropy = -float(task.act_dim)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=actor_lr)
        self.critic_opt = torch.optim.Adam(self.critics.parameters(), lr=critic_lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=actor_lr)
        self.fk_loss = FKLoss(task, joint_reg, table_reg) if fk_weight > 0 else None
        self.updates = 0

    def act(self, obs: np.ndarray, explore: bool, rng: np.random.Generator) -> np.ndarray:
        with torch.no_grad():
            o = torch.as_tensor(obs, dtype=torch.float32)
            a = self.actor.sample(o)[0] if explore else self.actor(o)
        return a.numpy()

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(obs)

    def update(self, b: dict[str, torch.Tensor]) -> dict[str, float]:
        alpha = self.log_alpha.exp().detach()
        # Critic: soft Bellman target with the entropy bonus of the next action.
        with torch.no_grad():
            f, f_next = self.features(b["obs"]), self.features(b["next_obs"])
            next_a, next_logp, _ = self.actor.sample_from_features(f_next)
            next_q = torch.stack([q_value(c, f_next, next_a)
                                  for c in self.critics_target]).min(0).values
            y = b["rew"] + self.gamma * (1.0 - b["term"]) * (next_q - alpha * next_logp)
        critic_loss = torch.stack([F.mse_loss(q_value(c, f, b["act"]), y)
                                   for c in self.critics]).sum()
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()

        # Actor: minimise alpha * log pi - min_i Q_i, plus the FK pose term on the mean action.
        a, logp, mean_a = self.actor.sample_from_features(f)
        q = torch.stack([q_value(c, f, a) for c in self.critics]).min(0).values
        out = {"critic_loss": float(critic_loss.detach())}
        if self.fk_loss is not None:
            fk_term = self.fk_loss(b["obs"], mean_a, b.get("offset") if self.noisy else None)
            soft_q = q - alpha * logp
            actor_loss = -(soft_q / soft_q.abs().mean().detach().clamp_min(1e-6)).mean() \
                + self.fk_weight * fk_term
            out["fk_loss"] = float(fk_term.detach())
        else:
            actor_loss = (alpha * logp - q).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()

        # Temperature: keep the policy entropy near -n.
        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        self.alpha_opt.zero_grad()
        alpha_loss.backward()
        self.alpha_opt.step()

        soft_update(self.critics_target, self.critics, self.tau)
        self.updates += 1
        out.update(actor_loss=float(actor_loss.detach()), alpha=float(alpha))
        return out

    def modules(self) -> dict[str, Any]:
        return {"actor": self.actor, "critics": self.critics, "critics_target": self.critics_target,
                "actor_opt": self.actor_opt, "critic_opt": self.critic_opt,
                "alpha_opt": self.alpha_opt}

    def extra_state(self) -> dict[str, torch.Tensor]:
        return {"log_alpha": self.log_alpha.detach().clone()}

    def load_extra_state(self, state: dict[str, torch.Tensor]) -> None:
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])


RULES = {"ddpg": DDPGRule, "td3": TD3Rule, "sac": SACRule}
