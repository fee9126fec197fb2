"""The safety filter between a policy and the servos.

Every joint command goes through :meth:`SafetyFilter.filter` before it is written to the bus:

1. a command with a NaN or an infinity is rejected (the previous command is held);
2. each joint is clamped to its limits (shrunk by ``limit_margin``);
3. the change from the previous command is limited per tick, by ``max_step`` and by the
   joint speed limit (``speed_fraction * max_speed * dt``, and ``max_speed_rad_s * dt``), so
   the servos never see a jump;
4. forward kinematics of the limited command must keep every body of the arm at least
   ``table_clearance`` above the table plane: the links as capsules of the robot file's link
   radius between consecutive frame origins, the link carrying the tool flat at the tool tip,
   and the tip (:func:`policies.kinematics.body_clearances`), and the tool inside the
   workspace rectangle grown by ``workspace_margin`` (and under ``max_tool_height``); a command
   that fails is rejected and the previous command is held.

The filter only ever outputs the previous command or a command that passed every check, so if
the previous command was safe, so is everything that comes out (property-tested in
``tests/runner/test_runner_safety.py``). The runner starts it from the measured pose after
:func:`check_measured_pose` has accepted that pose.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import numpy.typing as npt

from hil.fields import Number, Rule, check_fields
from policies.kinematics import (
    FloatArray,
    body_clearances,
    body_names,
    clearances_of_frames,
    frame_positions,
)
from policies.robot import RobotModel


class SafetyError(Exception):
    """The robot is not in a state the runner may act from (for example outside its limits)."""


@dataclass(frozen=True)
class SafetyConfig:
    """Limits applied to every command (radians, seconds, metres).

    ``max_step``: largest joint change per servo tick (rad). ``speed_fraction``: fraction of each
    joint's ``max_speed`` a command may ask for. ``max_speed_rad_s``: a joint speed no command
    may exceed whatever the servos could do (rad/s; ``None``: only ``speed_fraction``).
    ``limit_margin``: how far inside the joint limits commands are clamped (rad).
    ``table_clearance``: minimum height of every link body's lowest point above the table (m).
    ``workspace_margin``: how far outside the robot file's workspace rectangle the tool may go
    (m); home poses and the approach to a block pass through points beside the rectangle, so
    this is a margin, not the rectangle itself. ``None`` (default) takes 0.15 m or 30 % of the
    arm's reach, whichever is larger (see :func:`default_workspace_margin`).
    ``max_tool_height``: highest tool position above the table (m), ``None`` for no ceiling.
    """

    max_step: float = 0.05
    speed_fraction: float = 0.8
    max_speed_rad_s: float | None = None
    limit_margin: float = 0.0
    table_clearance: float = 0.0
    workspace_margin: float | None = None
    max_tool_height: float | None = None

    FIELD_RULES: ClassVar[dict[str, Rule]] = {
        "max_step": Number(gt=0),
        "speed_fraction": Number(gt=0, le=1),
        "max_speed_rad_s": Number(gt=0, optional=True),
        "limit_margin": Number(ge=0),
        "table_clearance": Number(ge=0),
        "workspace_margin": Number(ge=0, optional=True),
        "max_tool_height": Number(gt=0, optional=True),
    }

    def __post_init__(self) -> None:
        check_fields(self, self.FIELD_RULES)


def default_workspace_margin(model: RobotModel) -> float:
    """0.15 m, or 30 % of the arm's reach (sum of its D-H lengths) for larger arms (m).

    Joint-space moves between home and a reach pass beside the workspace rectangle by a
    distance that grows with the arm: arm7 (0.98 m reach), going from straight up to a top-down
    reach, swings the tool ~0.16 m beyond the rectangle's far edge; arm4 stays within 0.15 m.
    """
    return max(0.15, 0.3 * model.reach)


class Flag(enum.IntFlag):
    """What the filter did to one command (stored per tick in the recording)."""

    NONE = 0
    NOT_FINITE = 1
    CLAMPED = 2
    STEP_LIMITED = 4
    BELOW_TABLE = 8
    OUTSIDE_WORKSPACE = 16
    WRONG_SHAPE = 32

    @property
    def rejected(self) -> bool:
        return bool(self & (Flag.NOT_FINITE | Flag.BELOW_TABLE | Flag.OUTSIDE_WORKSPACE
                            | Flag.WRONG_SHAPE))


@dataclass(frozen=True)
class Filtered:
    """One filtered command: ``q`` (``(n,)``, rad) is what may be sent; ``flags`` says why it
    differs from the request; ``accepted`` is False when the previous command was held."""

    q: FloatArray
    flags: Flag

    @property
    def accepted(self) -> bool:
        return not self.flags.rejected

    def describe(self) -> str:
        names = [f.name.lower() for f in Flag if f and f in self.flags and f.name]
        return ",".join(names) or "ok"


class SafetyFilter:
    """Applies :class:`SafetyConfig` to joint commands for ``model`` at servo tick ``dt`` (s)."""

    def __init__(self, model: RobotModel, config: SafetyConfig | None = None,
                 dt: float = 0.01) -> None:
        if not math.isfinite(dt) or dt <= 0:
            raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
        self.model = model
        self.config = config or SafetyConfig()
        self.dt = dt
        c = self.config
        self.lower = model.lower + c.limit_margin
        self.upper = model.upper - c.limit_margin
        if np.any(self.lower > self.upper):
            raise ValueError("SafetyConfig.limit_margin leaves no room inside the joint limits")
        #: Largest change per tick for each joint, ``(n,)`` rad.
        speed = c.speed_fraction * model.max_speed
        if c.max_speed_rad_s is not None:
            speed = np.minimum(speed, c.max_speed_rad_s)
        self.step_limit = np.minimum(c.max_step, speed * dt)
        # The tool box: the workspace rectangle and the home tool position (so the arm may
        # always go home), grown by the margin; (x range, y range) in the base frame, m.
        ws = model.workspace
        m = default_workspace_margin(model) if c.workspace_margin is None else c.workspace_margin
        home_tool = frame_positions(model, model.home_q)[-1]
        self.tool_box_xy = (
            (min(ws.x[0], home_tool[0]) - m, max(ws.x[1], home_tool[0]) + m),
            (min(ws.y[0], home_tool[1]) - m, max(ws.y[1], home_tool[1]) + m),
        )

    # -- checks --------------------------------------------------------------------------

    def pose_violations(self, q: npt.ArrayLike) -> Flag:
        """FK checks of a joint vector ``q`` (``(n,)``, rad): a link body nearer the table
        than ``table_clearance`` (:func:`policies.kinematics.body_clearances`) / the tool
        outside the workspace."""
        frames = frame_positions(self.model, np.asarray(q, dtype=np.float64))
        flags = Flag.NONE
        if np.min(clearances_of_frames(self.model, frames)) < self.config.table_clearance - 1e-12:
            flags |= Flag.BELOW_TABLE
        tool = frames[-1]
        (x0, x1), (y0, y1) = self.tool_box_xy
        outside = not (x0 <= tool[0] <= x1 and y0 <= tool[1] <= y1)
        ceiling = self.config.max_tool_height
        if ceiling is not None and tool[2] > self.model.table_height + ceiling:
            outside = True
        if outside:
            flags |= Flag.OUTSIDE_WORKSPACE
        return flags

    def is_safe(self, q: npt.ArrayLike) -> bool:
        """Whether ``q`` (rad) is within the (margined) limits and passes the FK checks."""
        qa = np.asarray(q, dtype=np.float64)
        if qa.shape != (self.model.n_joints,) or not np.all(np.isfinite(qa)):
            return False
        if np.any(qa < self.lower - 1e-12) or np.any(qa > self.upper + 1e-12):
            return False
        return self.pose_violations(qa) == Flag.NONE

    # -- the filter ----------------------------------------------------------------------

    def filter(self, q_request: npt.ArrayLike, q_previous: npt.ArrayLike) -> Filtered:
        """Filter one command ``q_request`` (``(n,)``, rad) given the command sent on the
        previous tick ``q_previous`` (``(n,)``, rad)."""
        prev = np.asarray(q_previous, dtype=np.float64)
        req = np.asarray(q_request, dtype=np.float64)
        if req.shape != prev.shape or req.shape != (self.model.n_joints,):
            return Filtered(prev.copy(), Flag.WRONG_SHAPE)
        if not np.all(np.isfinite(req)):
            return Filtered(prev.copy(), Flag.NOT_FINITE)
        flags = Flag.NONE
        q = np.clip(req, self.lower, self.upper)
        if np.any(q != req):
            flags |= Flag.CLAMPED
        delta = q - prev
        limited = np.clip(delta, -self.step_limit, self.step_limit)
        if np.any(limited != delta):
            flags |= Flag.STEP_LIMITED
        # Clip again: stepping from a previous command outside the margined limits must not
        # leave them either (the step then moves toward the limit, never past it).
        q = np.clip(prev + limited, self.lower, self.upper)
        violations = self.pose_violations(q)
        if violations:
            return Filtered(prev.copy(), flags | violations)
        return Filtered(q, flags)

    def ramp(self, q_from: npt.ArrayLike, q_to: npt.ArrayLike) -> list[FloatArray]:
        """Joint-space waypoints from ``q_from`` to ``q_to`` (rad), one per tick, each within the
        step limit; the last equals ``q_to`` clamped to the limits. Not FK-checked: each
        waypoint still goes through :meth:`filter`."""
        a = np.asarray(q_from, dtype=np.float64)
        b = np.clip(np.asarray(q_to, dtype=np.float64), self.lower, self.upper)
        ticks = int(np.ceil(np.max(np.abs(b - a) / self.step_limit))) if np.any(a != b) else 0
        return [a + (b - a) * (k / ticks) for k in range(1, ticks + 1)]


def check_measured_pose(safety: SafetyFilter, q_measured: npt.ArrayLike,
                        tolerance: float = np.radians(2.0)) -> None:
    """Refuse to enable torque from a measured pose ``q_measured`` (``(n,)``, rad) that is not
    finite, lies outside the joint limits by more than ``tolerance`` (rad, encoder noise), or
    puts a link body (its radius included) nearer the table than ``table_clearance``. Raises
    :class:`SafetyError` naming the joint or the link."""
    model = safety.model
    q = np.asarray(q_measured, dtype=np.float64)
    if q.shape != (model.n_joints,) or not np.all(np.isfinite(q)):
        raise SafetyError(f"measured joint angles are not {model.n_joints} finite numbers: {q}")
    for name, angle, lo, hi in zip(model.joint_names, q, model.lower, model.upper, strict=True):
        if angle < lo - tolerance or angle > hi + tolerance:
            raise SafetyError(
                f"joint {name!r} measures {np.degrees(angle):.1f} deg, outside its limits "
                f"[{np.degrees(lo):.1f}, {np.degrees(hi):.1f}] deg: move it back by hand "
                "(torque off) before enabling")
    q_in = np.clip(q, model.lower, model.upper)
    flags = safety.pose_violations(q_in)
    if flags & Flag.BELOW_TABLE:
        heights = body_clearances(model, q_in)
        worst = int(np.argmin(heights))
        raise SafetyError(
            f"the measured pose puts {body_names(model)[worst]} {heights[worst] * 1e3:.1f} mm "
            f"from the table plane (it must stay {safety.config.table_clearance * 1e3:.1f} mm "
            "above it, link radius included): check the servo calibration (zero offsets and "
            "directions)")
    if flags & Flag.OUTSIDE_WORKSPACE:
        (x0, x1), (y0, y1) = safety.tool_box_xy
        raise SafetyError(
            f"the measured pose puts the tool outside the safe box x [{x0:.3f}, {x1:.3f}] m, "
            f"y [{y0:.3f}, {y1:.3f}] m: move the arm toward home by hand (torque off) or widen "
            "SafetyConfig.workspace_margin")
