"""From a block on the table to the target pose a policy is asked to reach.

One rule per robot, read from its robot file (``target:``), used by training, evaluation,
the runner and the demo alike, so what is trained is what is deployed:

* ``top_down`` (arm7): tool tip ``tip_height`` above the table, tool z axis pointing at the
  table (``pitch = 0, roll = pi``), heading along the block's yaw folded into
  ``[-pi/4, pi/4)`` (a square block looks the same every quarter turn).
* ``toward_block`` (arm4): tool tip ``tip_height`` above the table, heading
  ``atan2(y, x)`` (the only heading the base joint can give), pitch interpolated linearly over
  the radial distance from ``pitch_table`` (clamped at its ends), roll fixed by the geometry.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from policies.kinematics import FloatArray
from policies.robot import RobotModel


def fold_quarter_turn(yaw: npt.ArrayLike) -> FloatArray:
    """Yaw of a square block folded into ``[-pi/4, pi/4)`` (rad)."""
    y = np.asarray(yaw, dtype=np.float64)
    out: FloatArray = (y + np.pi / 4) % (np.pi / 2) - np.pi / 4
    return out


def target_pose_for_block(model: RobotModel, xy: npt.ArrayLike,
                          yaw: npt.ArrayLike | float = 0.0) -> FloatArray:
    """Target pose vectors ``(..., 6)`` for blocks at ``xy`` (``(..., 2)``, m, base frame) with
    yaw ``(...)`` (rad)."""
    p = np.asarray(xy, dtype=np.float64)
    if p.shape[-1:] != (2,):
        raise ValueError(f"xy must have shape (..., 2), got {p.shape}")
    yaw_arr = np.broadcast_to(np.asarray(yaw, dtype=np.float64), p.shape[:-1])
    rule = model.target
    z = np.full(p.shape[:-1], model.table_height + rule.tip_height)
    if rule.rule == "top_down":
        off = rule.heading_offset
        heading = fold_quarter_turn(yaw_arr - off) + off
        heading = (heading + np.pi) % (2 * np.pi) - np.pi
        pitch = np.zeros_like(z)
        roll = np.full_like(z, np.pi)
    else:
        heading = np.arctan2(p[..., 1], p[..., 0])
        radius = np.hypot(p[..., 0], p[..., 1])
        radii = np.array([r for r, _ in rule.pitch_table])
        pitches = np.array([a for _, a in rule.pitch_table])
        pitch = np.interp(radius, radii, pitches)
        roll = np.full_like(z, rule.roll)
    return np.stack([p[..., 0], p[..., 1], z, heading, pitch, roll], axis=-1)


def sample_blocks(model: RobotModel, rng: np.random.Generator,
                  count: int | None = None) -> tuple[FloatArray, FloatArray]:
    """Uniform block placements over the robot's workspace: ``(xy (count, 2), yaw (count,))``;
    with ``count=None`` a single ``(2,)`` and a scalar."""
    shape = () if count is None else (count,)
    x = rng.uniform(*model.workspace.x, size=shape)
    y = rng.uniform(*model.workspace.y, size=shape)
    yaw = rng.uniform(-np.pi, np.pi, size=shape)
    return np.stack([x, y], axis=-1), np.asarray(yaw)
