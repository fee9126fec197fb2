"""Forward kinematics and pose distance in torch, for batched training and FK-gradient losses.

Mirrors :mod:`policies.kinematics` (same conventions, same formulas, D-H rows or a URDF
chain) and is differentiable. Not on the on-robot path: only training code imports it.
"""

from __future__ import annotations

import torch

from policies.kinematics import DEFAULT_ROT_WEIGHT
from policies.robot import RobotModel


class TorchFK(torch.nn.Module):
    """``T_base_ee`` ``(..., 4, 4)`` from joint angles ``(..., n)`` (rad) for one robot model."""

    ca: torch.Tensor
    sa: torch.Tensor
    a: torch.Tensor
    d: torch.Tensor
    theta0: torch.Tensor
    fixed: torch.Tensor
    K: torch.Tensor
    K2: torch.Tensor

    def __init__(self, model: RobotModel, dtype: torch.dtype = torch.float32) -> None:
        super().__init__()
        self.n = model.n_joints
        self.is_chain = model.chain is not None
        if model.chain is not None:
            from policies.kinematics import skew_matrix

            fixed, axis = model.chain_arrays()
            K = skew_matrix(axis)
            self.register_buffer("fixed", torch.as_tensor(fixed, dtype=dtype))
            self.register_buffer("K", torch.as_tensor(K, dtype=dtype))
            self.register_buffer("K2", torch.as_tensor(K @ K, dtype=dtype))
            return
        alpha, a, d, theta = model.dh_arrays()
        self.register_buffer("ca", torch.as_tensor(alpha, dtype=dtype).cos())
        self.register_buffer("sa", torch.as_tensor(alpha, dtype=dtype).sin())
        self.register_buffer("a", torch.as_tensor(a, dtype=dtype))
        self.register_buffer("d", torch.as_tensor(d, dtype=dtype))
        self.register_buffer("theta0", torch.as_tensor(theta, dtype=dtype))

    def link_transforms(self, q: torch.Tensor) -> torch.Tensor:
        """``(..., n+1, 4, 4)``: one modified D-H transform per joint row plus the tool row."""
        if q.shape[-1] != self.n:
            raise ValueError(f"q must have shape (..., {self.n}), got {tuple(q.shape)}")
        if self.is_chain:
            return self._chain_link_transforms(q)
        theta = torch.cat([q, q.new_zeros((*q.shape[:-1], 1))], dim=-1) + self.theta0
        ct, st = theta.cos(), theta.sin()
        ca, sa = self.ca.expand_as(ct), self.sa.expand_as(ct)
        a, d = self.a.expand_as(ct), self.d.expand_as(ct)
        zero, one = torch.zeros_like(ct), torch.ones_like(ct)
        rows = [
            torch.stack([ct, -st, zero, a], dim=-1),
            torch.stack([st * ca, ct * ca, -sa, -sa * d], dim=-1),
            torch.stack([st * sa, ct * sa, ca, ca * d], dim=-1),
            torch.stack([zero, zero, zero, one], dim=-1),
        ]
        return torch.stack(rows, dim=-2)

    def _chain_link_transforms(self, q: torch.Tensor) -> torch.Tensor:
        """A URDF chain's rows: ``T(origin_i) R(axis_i, q_i)`` (Rodrigues), then the tool."""
        s, c = q.sin()[..., None, None], q.cos()[..., None, None]
        R = torch.eye(3, dtype=q.dtype, device=q.device) + s * self.K + (1.0 - c) * self.K2
        turn = torch.cat([R, q.new_zeros((*q.shape, 3, 1))], dim=-1)
        bottom = q.new_zeros((*q.shape, 1, 4))
        bottom[..., 0, 3] = 1.0
        turn = torch.cat([turn, bottom], dim=-2)
        joints = self.fixed[: self.n] @ turn
        tool = self.fixed[self.n].expand(*q.shape[:-1], 1, 4, 4)
        return torch.cat([joints, tool], dim=-3)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        mats = self.link_transforms(q)
        while mats.shape[-3] > 1:
            k = mats.shape[-3]
            half = k // 2
            paired = mats[..., 0 : 2 * half : 2, :, :] @ mats[..., 1 : 2 * half : 2, :, :]
            mats = torch.cat([paired, mats[..., 2 * half :, :, :]], dim=-3) if k % 2 else paired
        return mats[..., 0, :, :]


def euler_from_matrix(R: torch.Tensor) -> torch.Tensor:
    """``(heading, pitch, roll)`` ``(..., 3)`` from ``(..., 3, 3)``; gimbal lock as in numpy."""
    cp = torch.hypot(R[..., 0, 0], R[..., 1, 0])
    pitch = torch.atan2(-R[..., 2, 0], cp)
    locked = cp < 1e-9
    heading = torch.where(locked, torch.atan2(-R[..., 0, 1], R[..., 1, 1]),
                          torch.atan2(R[..., 1, 0], R[..., 0, 0]))
    roll = torch.where(locked, torch.zeros_like(cp), torch.atan2(R[..., 2, 1], R[..., 2, 2]))
    return torch.stack([heading, pitch, roll], dim=-1)


def pose_from_transform(T: torch.Tensor) -> torch.Tensor:
    """``(x, y, z, heading, pitch, roll)`` ``(..., 6)`` from ``(..., 4, 4)``."""
    return torch.cat([T[..., :3, 3], euler_from_matrix(T[..., :3, :3])], dim=-1)


def matrix_from_euler(hpr: torch.Tensor) -> torch.Tensor:
    """``Rz(h) Ry(p) Rx(r)`` ``(..., 3, 3)`` from ``(..., 3)`` rad."""
    ch, sh = hpr[..., 0].cos(), hpr[..., 0].sin()
    cp, sp = hpr[..., 1].cos(), hpr[..., 1].sin()
    cr, sr = hpr[..., 2].cos(), hpr[..., 2].sin()
    rows = [
        torch.stack([ch * cp, ch * sp * sr - sh * cr, ch * sp * cr + sh * sr], dim=-1),
        torch.stack([sh * cp, sh * sp * sr + ch * cr, sh * sp * cr - ch * sr], dim=-1),
        torch.stack([-sp, cp * sr, cp * cr], dim=-1),
    ]
    return torch.stack(rows, dim=-2)


def pose_distance_to_transform(T: torch.Tensor, pose_goal: torch.Tensor,
                               rot_weight: float = DEFAULT_ROT_WEIGHT,
                               eps: float = 1e-7) -> torch.Tensor:
    """Robust pose distance ``|p - p_g| + rot_weight * angle`` between transforms ``T``
    ``(..., 4, 4)`` and goal pose vectors ``(..., 6)``; smooth enough to differentiate
    (``eps`` keeps the square roots' gradients finite at zero)."""
    pos = torch.sqrt(((T[..., :3, 3] - pose_goal[..., :3]) ** 2).sum(-1) + eps)
    Rg = matrix_from_euler(pose_goal[..., 3:6])
    Rr = T[..., :3, :3].transpose(-1, -2) @ Rg
    c = (Rr[..., 0, 0] + Rr[..., 1, 1] + Rr[..., 2, 2] - 1.0) / 2.0
    v = torch.stack([Rr[..., 2, 1] - Rr[..., 1, 2], Rr[..., 0, 2] - Rr[..., 2, 0],
                     Rr[..., 1, 0] - Rr[..., 0, 1]], dim=-1)
    s = 0.5 * torch.sqrt((v ** 2).sum(-1) + eps)
    return pos + rot_weight * torch.atan2(s, c)
