"""Numerical inverse kinematics and the workspace reachability check.

The IK is a batched damped-least-squares solver on the 6-D pose error (position in m,
rotation as an axis-angle vector weighted by ``rot_weight`` m/rad), with a finite-difference
Jacobian from :func:`policies.kinematics.fk` and joint limits enforced by clamping. It serves
the reachability report (``fkdrl robots check``) and the runner's refusal of unreachable targets;
it is not a controller.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from policies.kinematics import (
    DEFAULT_ROT_WEIGHT,
    FloatArray,
    fk,
    frame_positions,
    matrix_from_euler,
    pose_errors,
    pose_from_transform,
    rotation_vector_from_matrix,
)
from policies.robot import RobotModel, Workspace
from policies.targets import target_pose_for_block


def _pose_residual(model: RobotModel, q: FloatArray, T_goal: FloatArray,
                   rot_weight: float) -> FloatArray:
    T = fk(model, q)
    dp = T_goal[..., :3, 3] - T[..., :3, 3]
    R_err = T_goal[..., :3, :3] @ np.swapaxes(T[..., :3, :3], -1, -2)
    return np.concatenate([dp, rot_weight * rotation_vector_from_matrix(R_err)], axis=-1)


def pose_jacobian(model: RobotModel, q: npt.ArrayLike, rot_weight: float = DEFAULT_ROT_WEIGHT,
                  T_ref: FloatArray | None = None, err: FloatArray | None = None) -> FloatArray:
    """``(..., 6, n)``: how the tool pose moves per radian of each joint at ``q`` (position
    rows in m, rotation rows as an axis-angle vector in the base frame weighted by
    ``rot_weight`` m/rad), by forward differences. ``T_ref`` (``(..., 4, 4)``, default the
    tool at ``q``) and its residual ``err`` at ``q`` only save recomputing them."""
    q = np.asarray(q, dtype=np.float64)
    if T_ref is None:
        T_ref = fk(model, q)
    if err is None:
        err = _pose_residual(model, q, T_ref, rot_weight)
    h = 1e-6
    J = np.empty((*q.shape[:-1], 6, q.shape[-1]))
    for j in range(q.shape[-1]):
        qp = q.copy()
        qp[..., j] += h
        J[..., :, j] = (err - _pose_residual(model, qp, T_ref, rot_weight)) / h
    return J


def pose_residual(pose_goal: npt.ArrayLike, pose: npt.ArrayLike,
                  rot_weight: float = DEFAULT_ROT_WEIGHT) -> FloatArray:
    """``(..., 6)``: what is left from ``pose`` to ``pose_goal`` (pose vectors): the position
    difference (m) and the rotation from one to the other as an axis-angle vector in the base
    frame times ``rot_weight`` (m/rad), the units of :func:`pose_jacobian`."""
    g, p = np.asarray(pose_goal, dtype=np.float64), np.asarray(pose, dtype=np.float64)
    R_err = matrix_from_euler(g[..., 3:]) @ np.swapaxes(matrix_from_euler(p[..., 3:]), -1, -2)
    return np.concatenate([g[..., :3] - p[..., :3],
                           rot_weight * rotation_vector_from_matrix(R_err)], axis=-1)


def solve_ik(model: RobotModel, target_pose: npt.ArrayLike, q0: npt.ArrayLike,
             iterations: int = 150, rot_weight: float = DEFAULT_ROT_WEIGHT,
             damping: float = 1e-3) -> FloatArray:
    """Joint angles ``(..., n)`` (rad, within limits) that bring the tool near ``target_pose``
    (``(..., 6)`` pose vectors), starting from ``q0`` (broadcast to ``(..., n)``)."""
    goal = np.asarray(target_pose, dtype=np.float64)
    T_goal = np.zeros((*goal.shape[:-1], 4, 4))
    T_goal[..., :3, :3] = matrix_from_euler(goal[..., 3:])
    T_goal[..., :3, 3] = goal[..., :3]
    T_goal[..., 3, 3] = 1.0
    n = model.n_joints
    q = np.array(np.broadcast_to(np.asarray(q0, dtype=np.float64), (*goal.shape[:-1], n)))
    lo, hi = model.lower, model.upper
    eye = np.eye(n)
    for _ in range(iterations):
        err = _pose_residual(model, q, T_goal, rot_weight)
        J = pose_jacobian(model, q, rot_weight, T_goal, err)
        JT = np.swapaxes(J, -1, -2)
        lam = damping + 0.1 * np.linalg.norm(err, axis=-1)[..., None, None] ** 2
        step = np.linalg.solve(JT @ J + lam * eye, (JT @ err[..., None]))[..., 0]
        q = np.clip(q + np.clip(step, -0.5, 0.5), lo, hi)
    return q


@dataclass(frozen=True)
class ReachReport:
    """Result of a reachability check over a grid of block placements."""

    xs: FloatArray
    ys: FloatArray
    reachable: npt.NDArray[np.bool_]
    position_error: FloatArray
    rotation_error: FloatArray
    q: FloatArray

    @property
    def fraction(self) -> float:
        return float(self.reachable.mean())


def check_workspace(model: RobotModel, workspace: Workspace | None = None, grid: int = 11,
                    seeds: int = 8, pos_tol: float = 2e-3, rot_tol: float = np.radians(1.0),
                    rng_seed: int = 0,
                    progress: Callable[[int, int], None] | None = None) -> ReachReport:
    """Which block placements on a ``grid x grid`` lattice over ``workspace`` (default: the
    robot's) give a target pose the arm reaches within its limits, with no frame origin below
    the table. Uses several IK starts per cell (home plus random); ``progress(done, total)``
    is called after each start's batch of solves."""
    ws = workspace or model.workspace
    xs = np.linspace(*ws.x, grid)
    ys = np.linspace(*ws.y, grid)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    goals = target_pose_for_block(model, np.stack([X, Y], axis=-1), 0.0)
    rng = np.random.default_rng(rng_seed)
    starts = [model.home_q] + [rng.uniform(model.lower, model.upper) for _ in range(seeds - 1)]
    best_q = np.zeros((grid, grid, model.n_joints))
    best_score = np.full((grid, grid), np.inf)
    best_pos = np.full((grid, grid), np.inf)
    best_rot = np.full((grid, grid), np.inf)
    for k, q0 in enumerate(starts):
        q = solve_ik(model, goals, q0)
        pos, rot = pose_errors(pose_from_transform(fk(model, q)), goals)
        above = np.all(frame_positions(model, q)[..., 2] >= model.table_height - 1e-9, axis=-1)
        score = np.where(above, pos / pos_tol + rot / rot_tol, np.inf)
        better = score < best_score
        best_score = np.where(better, score, best_score)
        best_pos = np.where(better, pos, best_pos)
        best_rot = np.where(better, rot, best_rot)
        best_q = np.where(better[..., None], q, best_q)
        if progress is not None:
            progress(k + 1, len(starts))
    reachable = (best_pos <= pos_tol) & (best_rot <= rot_tol)
    return ReachReport(xs, ys, reachable, best_pos, best_rot, best_q)
