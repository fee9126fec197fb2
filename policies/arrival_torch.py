"""The arrival model (:mod:`policies.arrival`) in torch, for the FK-gradient actor loss."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from policies.arrival import NO_LOAD, joint_axes
from policies.kinematics_torch import TorchFK
from policies.robot import RobotModel


class TorchArrival(torch.nn.Module):
    """``(c, p) (..., n) -> delta (..., n)``: how far short of ``c`` the joints settle when
    they start at ``p`` (rad)."""

    g_hat: torch.Tensor
    axes: torch.Tensor
    play: torch.Tensor
    follow: torch.Tensor
    bias: torch.Tensor
    free: torch.Tensor
    follow_load: torch.Tensor

    def __init__(self, model: RobotModel, beta: Sequence[Sequence[float]],
                 play: Sequence[float], follow: Sequence[float],
                 bias: Sequence[float], free: Sequence[float],
                 follow_load: Sequence[float] | None = None) -> None:
        super().__init__()
        self.fk = TorchFK(model)
        self.n = model.n_joints
        self.betas = torch.nn.ParameterList(
            [torch.nn.Parameter(torch.tensor(list(b), dtype=torch.float32), requires_grad=False)
             for b in beta])
        self.register_buffer("g_hat", torch.tensor([0.0, 0.0, -1.0]))
        self.register_buffer("axes", torch.tensor(joint_axes(model), dtype=torch.float32))
        self.register_buffer("play", torch.tensor(list(play), dtype=torch.float32))
        self.register_buffer("follow", torch.tensor(list(follow), dtype=torch.float32))
        self.register_buffer("bias", torch.tensor(list(bias), dtype=torch.float32))
        self.register_buffer("free", torch.tensor(list(free), dtype=torch.float32))
        self.register_buffer("follow_load", torch.tensor(
            list(follow_load) if follow_load else [0.0] * self.n, dtype=torch.float32))

    def forward(self, c: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        mats = self.fk.link_transforms(c)
        frames = [mats[..., 0, :, :]]
        for i in range(1, mats.shape[-3]):
            frames.append(frames[-1] @ mats[..., i, :, :])
        out = []
        for j in range(self.n):
            z, o = frames[j][..., :3, :3] @ self.axes[j], frames[j][..., :3, 3]
            cols = [torch.linalg.cross(z, frames[k][..., :3, 3] - o) @ self.g_hat
                    for k in range(j + 1, self.n + 1)]
            out.append(torch.stack(cols, -1) @ self.betas[j])
        sag = torch.stack(out, -1)
        load = torch.where(sag.abs() > NO_LOAD, torch.sign(sag), torch.zeros_like(sag))
        move = c - p
        loaded = (sag + self.play * load
                  + (self.follow + self.follow_load * sag.abs()) * torch.sign(move) + self.bias)
        h = self.play.abs()
        centre = sag + self.bias
        in_play = torch.minimum(torch.maximum(move, centre - h), centre + h)
        return torch.where(sag.abs() < self.free, in_play, loaded)
