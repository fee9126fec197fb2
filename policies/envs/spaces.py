"""Observation and action spaces shared by the reach environments."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from policies.task import ReachTask

# Margins keep measured values (servo overshoot, float32 rounding of +-pi) inside the box.
_JOINT_MARGIN = 0.2  # rad
_ANGLE_BOUND = np.pi + 0.01  # rad


def reach_radius(task: ReachTask) -> float:
    """Upper bound (m) on the distance of any frame from the base: the sum of the link
    lengths (:attr:`policies.robot.RobotModel.reach`) plus 5 cm."""
    return task.model.reach + 0.05


def observation_space(task: ReachTask) -> spaces.Box:
    """Box over ``[q, p_e, p_g]`` (float32): joint limits plus a margin, positions within the
    reach radius around the base (z offset by the table height), angles within +-pi."""
    r = reach_radius(task)
    z0 = task.model.table_height
    pose_lo = np.array([-r, -r, z0 - r, -_ANGLE_BOUND, -_ANGLE_BOUND, -_ANGLE_BOUND])
    pose_hi = np.array([r, r, z0 + r, _ANGLE_BOUND, _ANGLE_BOUND, _ANGLE_BOUND])
    low = np.concatenate([task.lower - _JOINT_MARGIN, pose_lo, pose_lo]).astype(np.float32)
    high = np.concatenate([task.upper + _JOINT_MARGIN, pose_hi, pose_hi]).astype(np.float32)
    return spaces.Box(low, high, dtype=np.float32)


def action_space(task: ReachTask) -> spaces.Box:
    """``[-1, 1]^n`` (float32), scaled onto the joint limits by the task."""
    return spaces.Box(-1.0, 1.0, shape=(task.act_dim,), dtype=np.float32)
