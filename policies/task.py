"""The reach task of the FK-DRL paper (section 2.1): observation, action scaling, reward, success.

Plain numpy, no torch and no simulator: training, both environments, evaluation and the
on-robot runner all use this one definition, so what is trained is what is deployed.

Observation ``s = [q, p_e, p_g]`` (``n + 12`` floats):

* ``q``   joint angles, ``(n,)`` rad, joint order of the robot file;
* ``p_e`` tool pose ``(x, y, z, heading, pitch, roll)`` in the base frame (m, rad), computed
  as ``pose_from_transform(fk(model, q))`` from the *measured* joint angles;
* ``p_g`` target pose, same layout, normally ``target_pose_for_block(model, xy, yaw)``.

Action: ``a`` in ``[-1, 1]^n``, mapped affinely onto the joint limits (``-1`` -> lower,
``+1`` -> upper) to give *absolute* joint targets in radians. Exported ONNX policies already
contain this scaling and output radians.

Reward ``r = r_a + r_b + r_c`` with ``d`` the pose distance after the step and ``d_prev`` the
one before it: ``r_a = -d``; ``r_b = 1`` if ``d < d_prev`` else ``0``; ``r_c = eta`` if
``d < eps`` else ``0``. The episode terminates on success (``d < eps``) and is truncated after
``max_steps`` (the paper's ``T1``) steps.

Defaults and what they mean
---------------------------
``distance="geodesic"`` is :func:`policies.kinematics.pose_distance`,
``d = |p_e - p_g| + rot_weight * angle(R_e^T R_g)`` with ``rot_weight = 0.1`` m/rad;
``"raw_euler"`` selects the paper's Euclidean norm over the raw 6-vector difference (it jumps
where Euler angles wrap). With ``eps = 0.01`` a success means the tool tip is within 1 cm *and*
the tool orientation is within 0.1 rad (5.7 degrees) of the target, with the two budgets
shared: 5 mm of position error leaves 2.9 degrees. ``eta = 20`` is large against the per-step
rewards (``r_b <= 1``, ``|r_a| ~ 0.1``) so that finishing at once beats lingering to collect
``r_b``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from functools import cached_property
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import numpy.typing as npt

from policies.kinematics import (
    DEFAULT_ROT_WEIGHT,
    FloatArray,
    fk,
    pose_distance,
    pose_distance_raw_euler,
    pose_errors,
    pose_from_transform,
)
from policies.robot import RobotModel
from policies.targets import sample_blocks, target_pose_for_block

if TYPE_CHECKING:
    from policies.collision import CollisionModel

POSE_FIELDS = ("x", "y", "z", "heading", "pitch", "roll")
DistanceVariant = Literal["geodesic", "raw_euler"]
TargetMode = Literal["blocks", "joints"]


class TaskConfigError(ValueError):
    """A task configuration is invalid; the message names the field."""


@dataclass(frozen=True)
class TaskConfig:
    """Parameters of the reach MDP (see the module docstring for their meaning and units).

    ``eps``: success threshold on the pose distance (m-equivalent). ``eta``: success bonus.
    ``rot_weight``: m per rad in the geodesic distance. ``max_steps``: ``T1``.
    ``targets``: ``"blocks"`` (block placements over the workspace through the robot's target
    rule) or ``"joints"`` (tool poses of uniformly random joint configurations).
    ``start_noise``: half-width (rad) of the uniform noise added to the home pose at reset,
    clipped to the joint limits; 0 starts every episode at home.
    """

    eps: float = 0.01
    eta: float = 20.0
    rot_weight: float = DEFAULT_ROT_WEIGHT
    distance: DistanceVariant = "geodesic"
    max_steps: int = 16
    targets: TargetMode = "blocks"
    start_noise: float = 0.3

    def __post_init__(self) -> None:
        if not self.eps > 0:
            raise TaskConfigError(f"eps must be positive, got {self.eps!r}")
        if self.rot_weight < 0:
            raise TaskConfigError(f"rot_weight must be >= 0, got {self.rot_weight!r}")
        if self.distance not in ("geodesic", "raw_euler"):
            raise TaskConfigError(f"distance must be 'geodesic' or 'raw_euler', got {self.distance!r}")
        if self.targets not in ("blocks", "joints"):
            raise TaskConfigError(f"targets must be 'blocks' or 'joints', got {self.targets!r}")
        if not isinstance(self.max_steps, int) or self.max_steps < 1:
            raise TaskConfigError(f"max_steps must be a positive integer, got {self.max_steps!r}")
        if self.start_noise < 0:
            raise TaskConfigError(f"start_noise must be >= 0, got {self.start_noise!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TaskConfig:
        """Build from a mapping, refusing unknown keys (names them)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise TaskConfigError(f"unknown task field(s) {unknown}; known: {sorted(known)}")
        return cls(**data)


@dataclass(frozen=True)
class StepSemantics:
    """What one MDP step means on a robot with real servos.

    After the joint targets are commanded, the step ends (and the next observation is read)
    once every joint speed is below ``settle_velocity`` (rad/s) for ``settle_time`` seconds,
    but not before ``min_time`` and at the latest after ``max_time`` seconds. The FK model
    environment idealises this as "the joints arrive exactly"; the PyBullet environment
    simulates it with the physics time step ``physics_dt`` (s).
    """

    settle_velocity: float = 0.02
    settle_time: float = 0.02
    min_time: float = 0.05
    max_time: float = 2.0
    physics_dt: float = 1.0 / 240.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> StepSemantics:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise TaskConfigError(f"unknown step field(s) {unknown}; known: {sorted(known)}")
        return cls(**{k: float(v) for k, v in data.items()})


START_BLOCK_CLEARANCE = 0.01
"""m: how far every collision capsule of a start pose stands from the episode's block."""
START_CLEARANCE = 0.003
"""m: how far every collision capsule of a start pose stands above the table and from the
capsules it is checked against (the safety filter's default 2 mm, and a millimetre)."""


class ReachTask:
    """The reach MDP for one robot model; every method is batched over leading axes."""

    def __init__(self, model: RobotModel, config: TaskConfig | None = None) -> None:
        self.model = model
        self.config = config or TaskConfig()
        self.n = model.n_joints
        self.lower = model.lower
        self.upper = model.upper
        self._mid = (self.upper + self.lower) / 2.0
        self._half = (self.upper - self.lower) / 2.0

    # -- layout ------------------------------------------------------------------------------

    @property
    def obs_dim(self) -> int:
        return self.n + 12

    @property
    def act_dim(self) -> int:
        return self.n

    def observation_names(self) -> list[str]:
        """Names of the ``n + 12`` observation entries, e.g. ``q.base_yaw``, ``p_e.x``, ``p_g.roll``."""
        return ([f"q.{j}" for j in self.model.joint_names]
                + [f"p_e.{f}" for f in POSE_FIELDS] + [f"p_g.{f}" for f in POSE_FIELDS])

    def observation(self, q: npt.ArrayLike, p_g: npt.ArrayLike, *,
                    p_e: npt.ArrayLike | None = None) -> FloatArray:
        """``[q, p_e, p_g]``, ``(..., n + 12)``; ``p_e`` defaults to the FK pose of ``q``."""
        qa = np.asarray(q, dtype=np.float64)
        pe = self.tool_pose(qa) if p_e is None else np.asarray(p_e, dtype=np.float64)
        pg = np.broadcast_to(np.asarray(p_g, dtype=np.float64), pe.shape)
        return np.concatenate([qa, pe, pg], axis=-1)

    def split_observation(self, obs: npt.ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(q (..., n), p_e (..., 6), p_g (..., 6))`` from observations ``(..., n + 12)``."""
        o = np.asarray(obs, dtype=np.float64)
        if o.shape[-1] != self.obs_dim:
            raise ValueError(f"observation must have {self.obs_dim} entries for robot "
                             f"{self.model.name!r}, got shape {o.shape}")
        n = self.n
        return o[..., :n], o[..., n:n + 6], o[..., n + 6:n + 12]

    def tool_pose(self, q: npt.ArrayLike) -> FloatArray:
        """FK tool pose vector ``(..., 6)`` of joint angles ``(..., n)`` rad."""
        return pose_from_transform(fk(self.model, q))

    # -- actions -----------------------------------------------------------------------------

    def joints_from_action(self, action: npt.ArrayLike) -> FloatArray:
        """Absolute joint targets (rad) from normalised actions in ``[-1, 1]`` (clipped)."""
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        out: FloatArray = self._mid + self._half * a
        return out

    def action_from_joints(self, q: npt.ArrayLike) -> FloatArray:
        """Inverse of :meth:`joints_from_action` (joint angles clipped to the limits)."""
        qa = np.clip(np.asarray(q, dtype=np.float64), self.lower, self.upper)
        out: FloatArray = (qa - self._mid) / self._half
        return out

    # -- reward and success ------------------------------------------------------------------

    def distance(self, p_e: npt.ArrayLike, p_g: npt.ArrayLike) -> FloatArray:
        """Pose distance ``d`` of the configured variant, ``(...)``."""
        if self.config.distance == "raw_euler":
            return pose_distance_raw_euler(p_e, p_g)
        return pose_distance(p_e, p_g, self.config.rot_weight)

    def errors(self, p_e: npt.ArrayLike, p_g: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Position error (m) and geodesic orientation error (rad), reported by evaluation."""
        return pose_errors(p_e, p_g)

    def success(self, d: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """``d < eps``."""
        out: npt.NDArray[np.bool_] = np.asarray(d) < self.config.eps
        return out

    def reward(self, d: npt.ArrayLike, d_prev: npt.ArrayLike) -> FloatArray:
        """``r_a + r_b + r_c`` for the distance after (``d``) and before (``d_prev``) a step."""
        da = np.asarray(d, dtype=np.float64)
        r_b = (da < np.asarray(d_prev, dtype=np.float64)).astype(np.float64)
        r_c = np.where(self.success(da), self.config.eta, 0.0)
        out: FloatArray = -da + r_b + r_c
        return out

    # -- episodes ----------------------------------------------------------------------------

    def sample_targets(self, rng: np.random.Generator, count: int) -> FloatArray:
        """``count`` target poses ``(count, 6)`` drawn as configured by ``targets``."""
        if self.config.targets == "joints":
            q = rng.uniform(self.lower, self.upper, size=(count, self.n))
            return self.tool_pose(q)
        xy, yaw = sample_blocks(self.model, rng, count)
        return target_pose_for_block(self.model, xy, yaw)

    def sample_start(self, rng: np.random.Generator, count: int) -> FloatArray:
        """Start joint angles ``(count, n)``: home plus uniform ``start_noise``, within limits."""
        s = self.config.start_noise
        q = self.model.home_q + rng.uniform(-s, s, size=(count, self.n))
        out: FloatArray = np.clip(q, self.lower, self.upper)
        return out

    @cached_property
    def collision(self) -> CollisionModel:
        """The robot's collision capsules (:class:`policies.collision.CollisionModel`), built
        once per task."""
        from policies.collision import CollisionModel

        return CollisionModel(self.model)

    def sample_start_clear_of(self, rng: np.random.Generator, xy: npt.ArrayLike,
                              yaw: npt.ArrayLike, q: FloatArray | None = None,
                              tries: int = 100) -> FloatArray:
        """Start joints ``(count, n)`` as :meth:`sample_start` (or ``q``, already drawn), one
        per block (``xy`` ``(count, 2)``, ``yaw`` ``(count,)``), each drawn again until the arm
        stands :data:`START_BLOCK_CLEARANCE` clear of its block (a person puts the block down
        beside the arm, not through it) and :data:`START_CLEARANCE` clear of the table and of
        itself (a pose the arm can stand in, and the runner start from)."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        y = np.asarray(yaw, dtype=np.float64).reshape(-1)
        col = self.collision
        q = self.sample_start(rng, len(p)) if q is None else np.array(q, dtype=np.float64)
        for _ in range(tries):
            bad = np.flatnonzero((col.block_clearances(q, p, y) < START_BLOCK_CLEARANCE)
                                 | (col.clearances(q).min(axis=-1) < START_CLEARANCE))
            if bad.size == 0:
                return q
            q[bad] = self.sample_start(rng, bad.size)
        raise ValueError(f"no start pose within start_noise {self.config.start_noise} rad of home "
                         f"stands clear of the block at {p[bad[0]].round(3).tolist()} after "
                         f"{tries} draws")
