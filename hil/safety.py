"""The safety filter between a policy and the servos.

Every joint command goes through :meth:`SafetyFilter.filter` before it is written to the bus:

1. a command with a NaN or an infinity is rejected (the previous command is held);
2. each joint is clamped to its limits (shrunk by ``limit_margin``);
3. the change from the previous command is limited per tick, by ``max_step`` and by the
   joint speed limit (``speed_fraction * max_speed * dt``, and ``max_speed_rad_s * dt``), so
   the servos never see a jump;
4. the arm's collision capsules (:mod:`policies.collision`: the robot file's ``collision:``
   list, or capsules of its link geometry) must keep ``table_clearance`` above the table plane
   and ``self_clearance`` from each other, over the whole path from the previous command to
   this one, not only at its end (:meth:`SafetyFilter.path_violations`), and the tool must stay
   inside the workspace rectangle grown by ``workspace_margin`` (and under
   ``max_tool_height``; from a pose already outside, it may not go further out); a command
   that fails is rejected, the previous command is held, and
   :attr:`Filtered.detail` names the bodies that would meet.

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

from hil.fields import ConfigFieldError, Number, Rule, check_fields
from policies.collision import CollisionModel
from policies.kinematics import FloatArray, frame_positions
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
    ``table_clearance``: minimum height of every collision capsule's lowest point above the
    table (m). ``self_clearance``: minimum gap between two of the arm's own capsules that are
    checked against each other (m; :attr:`policies.collision.CollisionModel.pairs`). Both
    default to 2 mm: the capsules hold every vertex of the meshes, and pybullet's contact check
    on the meshes' convex hulls adds a margin of about 0.7 mm (``bench/bench_collision.py``).
    ``workspace_margin``: how far outside the robot file's workspace rectangle the tool may go
    (m); home poses and the approach to a block pass through points beside the rectangle, so
    this is a margin, not the rectangle itself. ``None`` (default) takes 0.15 m or half the
    arm's reach, whichever is larger (see :func:`default_workspace_margin`).
    ``max_tool_height``: highest tool position above the table (m), ``None`` for no ceiling.
    """

    max_step: float = 0.05
    speed_fraction: float = 0.8
    max_speed_rad_s: float | None = None
    limit_margin: float = 0.0
    table_clearance: float = 0.002
    self_clearance: float = 0.002
    workspace_margin: float | None = None
    max_tool_height: float | None = None

    # The margins and clearances within a range: past its end a margin switches its check off
    # (a workspace margin of 100 m admits every tool position) or leaves no pose at all. The
    # speed caps and the ceiling only tighten the checks, and null switches them off.
    FIELD_RULES: ClassVar[dict[str, Rule]] = {
        "max_step": Number(gt=0),
        "speed_fraction": Number(gt=0, le=1),
        "max_speed_rad_s": Number(gt=0, optional=True),
        "limit_margin": Number(ge=0, le=1),
        "table_clearance": Number(ge=0, le=0.1),
        "self_clearance": Number(ge=0, le=0.1),
        "workspace_margin": Number(ge=0, le=1, optional=True),
        "max_tool_height": Number(gt=0, optional=True),
    }

    def __post_init__(self) -> None:
        check_fields(self, self.FIELD_RULES)


def default_workspace_margin(model: RobotModel) -> float:
    """0.15 m, or half the arm's reach (sum of its D-H lengths) for larger arms (m).

    Joint-space moves between home and a reach pass beside the workspace rectangle by a
    distance that grows with the arm: arm7 (0.98 m reach), going from straight up to a top-down
    reach, swings the tool ~0.16 m beyond the rectangle's far edge, and its shipped policy, from
    the start poses of its test set (home with 0.3 rad of noise), up to 0.488 m (median 0.31 m;
    the step-limited path, ``bench/bench_collision.py --policies``): half the reach, 0.49 m, was
    chosen to admit that (arm4: 0.166 m; it stays within 0.15 m).
    """
    return max(0.15, 0.5 * model.reach)


class Flag(enum.IntFlag):
    """What the filter did to one command (stored per tick in the recording)."""

    NONE = 0
    NOT_FINITE = 1
    CLAMPED = 2
    STEP_LIMITED = 4
    BELOW_TABLE = 8
    OUTSIDE_WORKSPACE = 16
    WRONG_SHAPE = 32
    SELF_COLLISION = 64

    @property
    def rejected(self) -> bool:
        return bool(self & (Flag.NOT_FINITE | Flag.BELOW_TABLE | Flag.OUTSIDE_WORKSPACE
                            | Flag.WRONG_SHAPE | Flag.SELF_COLLISION))


@dataclass(frozen=True)
class Filtered:
    """One filtered command: ``q`` (``(n,)``, rad) is what may be sent; ``flags`` says why it
    differs from the request; ``accepted`` is False when the previous command was held;
    ``detail`` says what a collision refusal was between (``""`` otherwise)."""

    q: FloatArray
    flags: Flag
    detail: str = ""

    @property
    def accepted(self) -> bool:
        return not self.flags.rejected

    def describe(self) -> str:
        names = [f.name.lower() for f in Flag if f and f in self.flags and f.name]
        text = ",".join(names) or "ok"
        return f"{text}: {self.detail}" if self.detail else text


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
            room = float(np.min(model.upper - model.lower)) / 2
            raise ConfigFieldError("SafetyConfig", "limit_margin", f"a margin that leaves room "
                                   f"inside {model.name}'s joint limits (<= {room:.3g} rad)",
                                   c.limit_margin)
        #: Largest change per tick for each joint, ``(n,)`` rad.
        speed = c.speed_fraction * model.max_speed
        if c.max_speed_rad_s is not None:
            speed = np.minimum(speed, c.max_speed_rad_s)
        self.step_limit = np.minimum(c.max_step, speed * dt)
        self.collision = CollisionModel(model)
        n_table = len(self.collision.moving)
        #: The least each clearance of :meth:`CollisionModel.clearances` may be (m).
        self._floor = np.concatenate([np.full(n_table, c.table_clearance),
                                      np.full(len(self.collision.pairs), c.self_clearance)])
        self._n_table = n_table
        # Per clearance, how far it can change per radian of each joint (m/rad): a table
        # clearance by its capsule's motion, a pair's by the motion of both.
        bounds = self.collision.motion_bounds()
        pairs = np.array(self.collision.pairs, dtype=np.int64).reshape(-1, 2)
        self._lipschitz = np.vstack([bounds[self.collision.moving],
                                     bounds[pairs[:, 0]] + bounds[pairs[:, 1]]])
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

    def _margins(self, q: FloatArray) -> FloatArray:
        """Every clearance less its floor, ``(M + P,)`` m: negative where one is violated."""
        out: FloatArray = self.collision.clearances(q) - self._floor
        return out

    def _collision_flags(self, margins: FloatArray) -> tuple[Flag, str]:
        """Flags and the words for the worst violated clearance among ``margins``."""
        bad = margins < -1e-12
        if not bad.any():
            return Flag.NONE, ""
        flags = Flag.NONE
        if bad[:self._n_table].any():
            flags |= Flag.BELOW_TABLE
        if bad[self._n_table:].any():
            flags |= Flag.SELF_COLLISION
        k = int(np.argmin(margins))
        col = self.collision
        if k < self._n_table:
            what = f"{col.capsule_label(int(col.moving[k]))} and the table"
            floor = self.config.table_clearance
        else:
            what = col.pair_label(k - self._n_table)
            floor = self.config.self_clearance
        gap = margins[k] + floor
        return flags, f"{what} would come within {gap * 1e3:.1f} mm (the least is {floor * 1e3:.1f} mm)"

    def collisions(self, q: npt.ArrayLike) -> tuple[Flag, str]:
        """The collision checks of one joint vector ``q`` (``(n,)``, rad): ``BELOW_TABLE`` /
        ``SELF_COLLISION`` and the words naming the worst pair (``(NONE, "")`` when clear)."""
        return self._collision_flags(self._margins(np.asarray(q, dtype=np.float64)))

    def _outside(self, q: FloatArray) -> float:
        """How far (m) the tool of ``q`` is outside the tool box (and over the ceiling)."""
        tool = frame_positions(self.model, q)[-1]
        (x0, x1), (y0, y1) = self.tool_box_xy
        dx = max(x0 - tool[0], tool[0] - x1, 0.0)
        dy = max(y0 - tool[1], tool[1] - y1, 0.0)
        ceiling = self.config.max_tool_height
        dz = 0.0 if ceiling is None else max(tool[2] - self.model.table_height - ceiling, 0.0)
        return math.sqrt(dx * dx + dy * dy + dz * dz)

    def _tool_flags(self, q: FloatArray, q_from: FloatArray | None = None) -> Flag:
        """``OUTSIDE_WORKSPACE`` when the tool of ``q`` is outside the tool box; from a
        ``q_from`` already outside it, only when the step takes the tool further out (so an
        arm that starts beside the box may come back into it)."""
        out = self._outside(q)
        if out == 0.0:
            return Flag.NONE
        if q_from is not None and out <= self._outside(q_from) + 1e-12:
            return Flag.NONE
        return Flag.OUTSIDE_WORKSPACE

    def pose_violations(self, q: npt.ArrayLike) -> Flag:
        """FK checks of a joint vector ``q`` (``(n,)``, rad): a capsule nearer the table than
        ``table_clearance``, two nearer each other than ``self_clearance``, the tool outside
        the workspace."""
        qa = np.asarray(q, dtype=np.float64)
        return self.collisions(qa)[0] | self._tool_flags(qa)

    def path_violations(self, q_from: npt.ArrayLike, q_to: npt.ArrayLike) -> tuple[Flag, str]:
        """The collision checks over the straight joint-space path ``q_from -> q_to`` (rad),
        with the words for a refusal. ``q_from`` is taken as checked already.

        Each clearance changes along the path by at most its Lipschitz bound times ``|dq|``
        (:meth:`policies.collision.CollisionModel.motion_bounds`), so the ends' margins prove a
        stretch clear when their sum exceeds that bound; a stretch they cannot prove is halved,
        down to 1/64 of the step, and one still unproven there counts as a collision (the
        filter errs toward refusing)."""
        a = np.asarray(q_from, dtype=np.float64)
        b = np.asarray(q_to, dtype=np.float64)
        m_b = self._margins(b)
        flags, words = self._collision_flags(m_b)
        if flags:
            return flags, words
        return self._stretch(a, b, self._margins(a), m_b, depth=6)

    def _stretch(self, a: FloatArray, b: FloatArray, m_a: FloatArray, m_b: FloatArray,
                 depth: int) -> tuple[Flag, str]:
        reach = self._lipschitz @ np.abs(b - a)
        if np.all(m_a + m_b >= reach):
            return Flag.NONE, ""
        mid = 0.5 * (a + b)
        m_mid = self._margins(mid)
        flags, words = self._collision_flags(m_mid)
        if flags:
            return flags, f"{words}, on the way"
        if depth == 0:
            unproven = np.minimum(m_a, m_b) - reach  # the worst the stretch might reach
            flags, words = self._collision_flags(unproven)
            return flags, f"{words}, on the way (not provably clear)"
        for lo, hi, m_lo, m_hi in ((a, mid, m_a, m_mid), (mid, b, m_mid, m_b)):
            flags, words = self._stretch(lo, hi, m_lo, m_hi, depth - 1)
            if flags:
                return flags, words
        return Flag.NONE, ""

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
        violations, detail = self.path_violations(prev, q)
        violations |= self._tool_flags(q, prev)
        if violations:
            return Filtered(prev.copy(), flags | violations, detail)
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
    puts a collision capsule nearer the table than ``table_clearance`` or two of them nearer
    each other than ``self_clearance``. Raises :class:`SafetyError` naming the joint or the
    bodies."""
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
    collision, words = safety.collisions(q_in)
    if collision:
        raise SafetyError(
            f"the measured pose is not clear: {words}: check the servo calibration (zero "
            "offsets and directions), or move the arm apart by hand (torque off)")
    flags = safety._tool_flags(q_in)
    if flags & Flag.OUTSIDE_WORKSPACE:
        (x0, x1), (y0, y1) = safety.tool_box_xy
        raise SafetyError(
            f"the measured pose puts the tool outside the safe box x [{x0:.3f}, {x1:.3f}] m, "
            f"y [{y0:.3f}, {y1:.3f}] m: move the arm toward home by hand (torque off) or widen "
            "SafetyConfig.workspace_margin")
