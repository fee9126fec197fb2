"""The residual head (:mod:`policies.residual`) on a torch actor, for the exported graph."""

from __future__ import annotations

import torch

from policies.residual import Residual
from policies.task import ReachTask


class GoalResidual(torch.nn.Module):
    """``(..., n + 12)`` observation -> ``(..., n)`` rad: the head's correction for the
    observation's goal (:class:`policies.residual.Residual`)."""

    weights: torch.Tensor
    centre: torch.Tensor

    def __init__(self, residual: Residual, task: ReachTask) -> None:
        super().__init__()
        if residual.n != task.n:
            raise ValueError(f"residual head for {residual.n} joints; the robot has {task.n}")
        self.n = task.n
        self.scale = residual.scale
        self.bound = residual.bound
        self.register_buffer("weights", torch.tensor(residual.weights, dtype=torch.float32))
        self.register_buffer("centre", torch.tensor(residual.centre, dtype=torch.float32))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = (obs[..., self.n + 6:self.n + 9] - self.centre) / self.scale
        r = self.weights[:, 0] + x @ self.weights[:, 1:].T
        return r.clamp(-self.bound, self.bound)


class ResidualActor(torch.nn.Module):
    """An actor with the residual head: ``clamp(actor(obs) + r(obs) / q_half, -1, 1)``, a
    normalised action as the actor's (``q_half``: half the joint range, rad)."""

    q_half: torch.Tensor

    def __init__(self, actor: torch.nn.Module, residual: Residual, task: ReachTask) -> None:
        super().__init__()
        self.actor = actor
        self.residual = GoalResidual(residual, task)
        self.register_buffer("q_half", torch.tensor((task.upper - task.lower) / 2,
                                                    dtype=torch.float32))

    def offset(self, obs: torch.Tensor) -> torch.Tensor:
        """The head's share of the normalised action ``(..., n)``."""
        return self.residual(obs) / self.q_half

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return (self.actor(obs) + self.offset(obs)).clamp(-1.0, 1.0)
