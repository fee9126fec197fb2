"""Kinematic identification: correct a robot model's D-H table from observed tool poses.

A real hobby arm is not its robot file: servo horns sit a spline tooth off (joint zero offsets
of a degree or two), printed links are millimetres off their nominal lengths. Given pairs of
measured joint angles ``q`` and observed tool poses (a marker on the tool seen by the camera,
expressed through the camera extrinsics in the *observation frame*, nominally the base frame),
:func:`identify_kinematics` fits corrections to the modified (Craig) D-H parameters by weighted
nonlinear least squares (Levenberg-Marquardt with the analytic Jacobian of
:func:`policies.kinematics.fk`), reports each correction with its standard uncertainty, and
refuses, with :class:`IdentificationError` naming the parameters, data that cannot determine
them. :func:`write_corrected_robot` writes the corrected robot file;
:func:`format_identification` prints the result.

Parameters
----------
Names follow the robot file's fields (``dh[i]`` is the row of joint ``i + 1``, 0-based as in the
loader's messages; a modified D-H row holds ``alpha_{i-1}, a_{i-1}, d_i, theta_i``):

``dh[i].theta``  zero offset of joint ``i + 1`` (rad), added to the row's constant ``theta``
``dh[i].a``, ``dh[i].d``  link length and offset (m)
``dh[i].alpha``  twist (rad); opt-in only (axis misalignment of a printed part)
``tool.a``, ``tool.d``, ``tool.theta``, ``tool.alpha``  the fixed tool row
``base.x``, ``base.y``, ``base.z`` (m), ``base.rx``, ``base.ry``, ``base.rz`` (rad)
    the pose ``T_obs_base`` of the model's base frame in the observation frame, a rotation
    vector and a translation (``base="estimate"`` only). These are errors of the camera
    extrinsics, not of the robot: :meth:`IdentificationResult.corrected_T_base_cam` applies
    them to a ``T_base_cam``.

The default parameter set
-------------------------
With ``params=None`` the fit estimates every zero offset, the ``a`` of every joint row but the
first, every ``d``, and ``tool.a``, ``tool.d``, ``tool.theta``; with ``base="estimate"`` (the
default) also the six base parameters. Row 0's ``a`` and ``alpha`` are left out: they place
joint 1's axis in the base frame, which the base frame defines (an unknown base is the six base
parameters' job). Joint twists ``alpha`` stay nominal unless named. From that candidate list,
:func:`default_parameters` drops, with a note, what the arm's *structure* cannot identify from
the observations at hand, whatever the poses: it takes the Jacobian of the nominal model at
``STRUCTURE_POSES`` seeded random poses within the joint limits and keeps the candidates, in
the order above, whose columns are linearly independent of those already kept. What it finds:

arm4 (base yaw, then three parallel pitch axes), positions only, base estimated:
    kept ``base.*``, ``dh[1..3].theta``, ``dh[1..3].a``, ``dh[1].d``, ``tool.a``.
    Excluded: ``dh[0].theta`` (a yaw of the base: ``base.rz``), ``dh[0].d`` (its height:
    ``base.z``), ``dh[2].d``, ``dh[3].d``, ``tool.d`` (translations along the parallel pitch
    axes, the same as ``dh[1].d``: only their sum is identifiable), ``tool.theta`` (turns the
    tool about itself: needs orientations).
    With orientations ``tool.theta`` is kept. With ``base="known"`` ``dh[0].theta`` and
    ``dh[0].d`` are kept.
arm7 (spherical shoulder and wrist), positions only, base estimated:
    kept ``base.*``, ``dh[1..5].theta``, ``dh[1..5].a``, ``dh[1..6].d``, ``tool.a``.
    Excluded: ``dh[0].theta``, ``dh[0].d`` (the base), ``dh[6].theta`` (the tool point lies
    on joint 7's axis: the turn does not move it), ``dh[6].a`` (a shift along x6 moves the
    tool point as turning joint 6 by ``-a / 0.1612 m`` does: ``-6.2 rad/m x dh[5].theta``),
    ``tool.d`` (along joint 7's axis like ``dh[6].d``), ``tool.theta``.
    With orientations ``dh[6].theta`` and ``dh[6].a`` are kept and ``tool.theta`` is excluded
    instead (a turn about joint 7's axis, like ``dh[6].theta``, while ``tool.a`` is nominally
    zero). With ``base="known"`` ``dh[0].theta`` and ``dh[0].d`` are kept.

``tests/calibration/test_kinematics_id.py`` checks these lists against :func:`default_parameters`.

Which base mode
---------------
``"estimate"`` (default): the observations come through camera extrinsics that are themselves
measured (a board placed on the table by hand, or hand-eye extrinsics computed with the
nominal model), so the observation frame is the base frame only to a few millimetres and a
degree; fitting the robot against it as if exact would put those errors into the D-H table.
The joint-1 zero offset and the base height then become part of the base correction (a
convention: the base frame's x axis is where joint 1 reads zero). ``"known"``: the
observations are in the base frame exactly (synthetic data, or a tracker registered to the
base): the joint-1 zero offset and ``dh[0].d`` are estimated and ``T_obs_base`` is the identity.

Weights and uncertainty
-----------------------
Position residuals are divided by ``sigma_position`` (m), rotation residuals (the rotation
vector of ``R_pred R_obs^T``, rad) by ``sigma_rotation`` (rad), and each sample's rows are
multiplied by ``sqrt(weights[k])``. The a-priori sigmas set the relative weight of the two; the
scale is estimated from the residuals (``sigma0``, the a-posteriori standard deviation of unit
weight, about 1 when the a-priori sigmas match the noise). The covariance of the estimates is
``sigma0^2 (J^T J)^-1`` with ``J`` the weighted Jacobian at the solution; standard
uncertainties are its diagonal's square roots. They hold when the model is right (the D-H
structure can represent the arm) and the noise independent; unmodelled errors (joint
compliance, backlash, a bent axis) show as a ``sigma0`` well above 1.
"""

from __future__ import annotations

import dataclasses
import datetime
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import yaml

from policies.kinematics import (
    fk,
    joint_frames,
    matrix_from_rotation_vector,
    rotation_vector_from_matrix,
    skew_matrix,
)
from policies.robot import (
    ROBOT_FORMAT,
    DerivedFrom,
    DHRow,
    RobotModel,
    ToolPoint,
    load_robot,
    robot_from_dict,
)

FloatArray = npt.NDArray[np.float64]
BaseMode = Literal["estimate", "known"]

STRUCTURE_POSES = 64
"""Random poses (within the joint limits) at which the nominal Jacobian is examined for
structural dependencies; the seed is fixed, so the default set is a function of the model."""
STRUCTURE_SEED = 20240924
_ZERO_COLUMN = 1e-9
"""A column this small, relative to the largest, does not move the tool at all."""
_DEPENDENT = 1e-6
"""A unit column whose part orthogonal to the kept ones is this small is a combination of them
(exact dependencies leave < 1e-14; the independent candidates of both arms leave > 0.29)."""

MAX_CONDITION = 1e4
"""Largest condition number of the column-normalised weighted Jacobian (at the nominal model)
that a fit is attempted with: beyond it some combination of parameters is (nearly) exactly
undetermined, as when a joint never moves. Recordings spread over the joint ranges give 5-60
for both arms."""
MAX_STD_ANGLE = math.radians(1.0)
MAX_STD_LENGTH = 2e-3
"""Largest standard uncertainty (rad, m) a fitted parameter may keep: the size of the errors
the fit is for (zero offsets of 1-2 degrees, lengths a few millimetres off). A parameter less
well determined is not identified, and the fit is refused naming it. Both arms reach 0.1 deg
and 0.2 mm with 300 samples spread over their ranges and 1 mm marker noise."""
MIN_SAMPLES_PER_PARAMETER = 3
"""Samples needed per estimated parameter, so the residual variance (and with it every
reported uncertainty) rests on many more equations than unknowns (9 per parameter with
positions only)."""
NARROW_SPAN = math.radians(20.0)
"""A joint whose recorded range is below this (or a quarter of its limits) is named in the
hints of a refused fit."""
RADIANS_LIMIT = 2.0 * math.pi
"""A joint reading beyond this magnitude is not an angle in radians (degrees, or ticks)."""
MAX_PRIOR_ERROR = 0.1
"""Median distance (m) between observed and nominal tool positions beyond which the
observations are refused (wrong unit, wrong frame, or wrong robot), not fitted."""
MAX_ITERATIONS = 50


class IdentificationError(ValueError):
    """The data cannot identify the requested parameters (or are malformed).

    ``parameters``: the parameter names the data cannot determine (may be empty for malformed
    input); ``hints``: what to record or change so that they can be.
    """

    def __init__(self, message: str, parameters: Sequence[str] = (),
                 hints: Sequence[str] = ()) -> None:
        text = message
        if hints:
            text += "\n" + "\n".join(f"  - {h}" for h in hints)
        super().__init__(text)
        self.parameters = tuple(parameters)
        self.hints = tuple(hints)


@dataclass(frozen=True)
class Prior:
    """A-priori spread (standard deviation) of the corrections, for a fit from data that do
    not determine every parameter on their own: ``angle`` for zero offsets and twists (rad),
    ``length`` for link lengths and offsets (m). The base parameters get none.

    With a prior the fit is a maximum a posteriori one: each correction is also pulled towards
    zero by ``correction / spread``, so a combination the poses leave undetermined stays near
    the robot file instead of being refused, while what the poses do determine is fitted as
    without it. Reach episodes are such data: a reach policy takes the arm through a narrow
    family of poses, which pins down the tool position there (what matters for reaching those
    targets) and not every parameter apart. The parameters the prior holds are reported
    (:attr:`IdentificationResult.held_by_prior`); the corrected model is then good near the
    recorded poses and no better than the robot file far from them.
    """

    angle: float = math.radians(1.0)
    length: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("angle", "length"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise IdentificationError(f"prior {name} must be a positive number, got {v!r}")

    def spreads(self, params: Sequence[_Param]) -> FloatArray:
        """Per parameter: its spread, ``inf`` for the base parameters (no prior)."""
        return np.array([math.inf if p.kind.startswith("base") else
                         (self.length if p.unit == "m" else self.angle) for p in params])


HELD_BY_PRIOR = 0.5
"""A parameter whose posterior uncertainty is above this share of its prior spread is
informed mostly by the prior, not by the data: reported in ``held_by_prior``."""


# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------

_KINDS = ("alpha", "a", "d", "theta")
_BASE_NAMES = ("base.rx", "base.ry", "base.rz", "base.x", "base.y", "base.z")


@dataclass(frozen=True)
class _Param:
    name: str
    kind: str  # "alpha" | "a" | "d" | "theta" | "base_r" | "base_t"
    index: int  # D-H row (n = tool row), or the axis 0..2 of a base parameter

    @property
    def unit(self) -> Literal["rad", "m"]:
        return "m" if self.kind in ("a", "d", "base_t") else "rad"


def _row_name(row: int, n: int) -> str:
    return "tool" if row == n else f"dh[{row}]"


def _all_params(model: RobotModel, base: BaseMode) -> dict[str, _Param]:
    n = model.n_joints
    out: dict[str, _Param] = {}
    if base == "estimate":
        for k, nm in enumerate(_BASE_NAMES):
            out[nm] = _Param(nm, "base_r" if k < 3 else "base_t", k % 3)
    for row in range(n + 1):
        for kind in _KINDS:
            nm = f"{_row_name(row, n)}.{kind}"
            out[nm] = _Param(nm, kind, row)
    return out


def _candidates(model: RobotModel, base: BaseMode) -> list[str]:
    """The default candidates, in the order of preference of the structural selection."""
    n = model.n_joints
    names = list(_BASE_NAMES) if base == "estimate" else []
    names += [f"dh[{i}].theta" for i in range(n)]
    names += [f"dh[{i}].a" for i in range(1, n)]
    names += [f"dh[{i}].d" for i in range(n)]
    names += ["tool.a", "tool.d", "tool.theta"]
    return names


def parameter_meaning(model: RobotModel, name: str) -> str:
    """A short description of parameter ``name`` for ``model`` (for messages and summaries)."""
    n = model.n_joints
    if name.startswith("base."):
        axis = name[-1]
        return (f"base frame rotation about the observation {axis} axis" if name[5] == "r"
                else f"base frame position along the observation {axis} axis")
    row_text, kind = name.split(".")
    if row_text == "tool":
        return {"theta": "tool rotation about its z axis", "a": "tool offset along the last x axis",
                "d": "tool offset along its z axis", "alpha": "tool twist"}[kind]
    row = int(row_text[3:-1])
    joint = model.joint_names[row] if row < n else "tool"
    if kind == "theta":
        return f"zero offset of joint {row + 1} '{joint}'"
    if kind == "d":
        return f"offset of joint {row + 1} '{joint}' along its axis"
    prev = "the base frame" if row == 0 else f"joint {row} '{model.joint_names[row - 1]}'"
    return {"a": f"link length from {prev} to joint {row + 1} '{joint}'",
            "alpha": f"twist from {prev} to joint {row + 1} '{joint}'"}[kind]


# --------------------------------------------------------------------------------------------
# Rotations (small helpers; rotation vectors in rad)
# --------------------------------------------------------------------------------------------


def _left_jacobian_inverse(e: FloatArray) -> FloatArray:
    """``J_l^-1(e)`` of SO(3), ``(..., 3, 3)``: ``log(exp(d) exp(e)) = e + J_l^-1(e) d + ...``."""
    theta = np.linalg.norm(e, axis=-1)[..., None, None]
    K = skew_matrix(e)
    small = theta < 1e-5
    safe = np.where(small, 1.0, theta)
    c = np.where(small, 1.0 / 12.0,
                 1.0 / safe**2 - (1.0 + np.cos(safe)) / (2.0 * safe * np.sin(safe)))
    out: FloatArray = np.eye(3) - 0.5 * K + c * (K @ K)
    return out


# --------------------------------------------------------------------------------------------
# Model evaluation and the analytic Jacobian
# --------------------------------------------------------------------------------------------


def _with_corrections(model: RobotModel, params: Sequence[_Param], x: FloatArray) -> RobotModel:
    """``model`` with the kinematic corrections ``x`` (base entries ignored) added."""
    alpha, a, d, theta = model.dh_arrays()
    arrays = {"alpha": alpha, "a": a, "d": d, "theta": theta}
    for p, v in zip(params, x, strict=True):
        if p.kind in arrays:
            arrays[p.kind][p.index] += v
    rows = tuple(DHRow(float(alpha[i]), float(a[i]), float(d[i]), float(theta[i]))
                 for i in range(model.n_joints + 1))
    return dataclasses.replace(model, dh=rows[:-1], tool=rows[-1])


def _tool_jacobian(model: RobotModel, T_obs_base: FloatArray, params: Sequence[_Param],
                   q: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Tool pose in the observation frame and its derivatives with respect to ``params``.

    Returns ``T_obs_ee`` ``(N, 4, 4)``, ``dp`` ``(N, 3, P)`` (m per unit) and ``w`` ``(N, 3, P)``
    (the spatial angular velocity in the observation frame, rad per unit). Each D-H row is
    ``Rx(alpha) Tx(a) Rz(theta) Tz(d)`` after the previous frame: ``alpha`` turns the rest of
    the chain about the previous frame's x axis through its origin, ``a`` shifts it along that
    axis, ``theta`` turns it about the row's z axis through the row's origin and ``d`` shifts it
    along that axis. Base parameters perturb ``T_obs_base`` on the left (about the observation
    origin).
    """
    frames = joint_frames(model, q)
    R_b, t_b = T_obs_base[:3, :3], T_obs_base[:3, 3]
    T_base_ee = frames[:, -1]
    p_base = T_base_ee[:, :3, 3]
    p_obs = p_base @ R_b.T + t_b
    N = q.shape[0]
    dp = np.zeros((N, 3, len(params)))
    w = np.zeros((N, 3, len(params)))
    eye = np.eye(4)
    for j, par in enumerate(params):
        if par.kind in ("base_r", "base_t"):
            e = np.zeros(3)
            e[par.index] = 1.0
            if par.kind == "base_r":
                w[:, :, j] = e
                dp[:, :, j] = np.cross(e, p_obs)
            else:
                dp[:, :, j] = e
            continue
        prev = frames[:, par.index - 1] if par.index > 0 else np.broadcast_to(eye, (N, 4, 4))
        cur = frames[:, par.index]
        if par.kind == "alpha":
            axis, centre = prev[:, :3, 0], prev[:, :3, 3]
            omega, lin = axis, np.cross(axis, p_base - centre)
        elif par.kind == "a":
            omega, lin = np.zeros((N, 3)), prev[:, :3, 0]
        elif par.kind == "theta":
            axis, centre = cur[:, :3, 2], cur[:, :3, 3]
            omega, lin = axis, np.cross(axis, p_base - centre)
        else:  # "d"
            omega, lin = np.zeros((N, 3)), cur[:, :3, 2]
        dp[:, :, j] = lin @ R_b.T
        w[:, :, j] = omega @ R_b.T
    T_obs_ee = np.empty((N, 4, 4))
    T_obs_ee[:] = T_obs_base @ T_base_ee
    return T_obs_ee, dp, w


@dataclass(frozen=True)
class _Data:
    """Validated observations (zero-weight samples removed); ``_residuals`` applies the
    weights and sigmas."""

    q: FloatArray  # (N, n) rad
    p: FloatArray  # (N, 3) m, observation frame
    R: FloatArray  # (M, 3, 3), the samples that have an orientation
    rot_index: npt.NDArray[np.intp]  # (M,) which samples those are
    sqrt_w: FloatArray  # (N,)
    sigma_p: float
    sigma_r: float

    @property
    def has_rotations(self) -> bool:
        return len(self.rot_index) > 0


def _residuals(model: RobotModel, T_obs_base: FloatArray, params: Sequence[_Param], data: _Data,
               with_jacobian: bool = True) -> tuple[FloatArray, FloatArray]:
    """Weighted residual vector ``(m,)`` and Jacobian ``(m, P)``: positions (predicted minus
    observed, per sample, over ``sigma_p``), then rotations (``log(R_pred R_obs^T)`` over
    ``sigma_r``)."""
    T, dp, w = _tool_jacobian(model, T_obs_base, params, data.q)
    sw = data.sqrt_w
    r_pos = (T[:, :3, 3] - data.p) * (sw[:, None] / data.sigma_p)
    J_pos = dp * (sw[:, None, None] / data.sigma_p)
    parts_r, parts_J = [r_pos.ravel()], [J_pos.reshape(-1, len(params))]
    if data.has_rotations:
        k = data.rot_index
        e = rotation_vector_from_matrix(T[k, :3, :3] @ np.swapaxes(data.R, -1, -2))
        scale = sw[k] / data.sigma_r
        parts_r.append((e * scale[:, None]).ravel())
        J_rot = _left_jacobian_inverse(e) @ w[k] if with_jacobian else w[k]
        parts_J.append((J_rot * scale[:, None, None]).reshape(-1, len(params)))
    return np.concatenate(parts_r), np.concatenate(parts_J)


# --------------------------------------------------------------------------------------------
# Structural identifiability
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ExcludedParameter:
    """A parameter left out of a fit and why.

    ``equivalent``: where the parameter's effect is a combination of kept ones,
    ``((name, coefficient), ...)``: changing it by one unit moves the tool as changing each
    kept parameter by ``coefficient`` of its units does (so its true error shows up in them).
    """

    name: str
    meaning: str
    reason: str
    equivalent: tuple[tuple[str, float], ...] = ()


def _structure_data(model: RobotModel, with_rotations: bool) -> _Data:
    rng = np.random.default_rng(STRUCTURE_SEED)
    q = rng.uniform(model.lower, model.upper, size=(STRUCTURE_POSES, model.n_joints))
    idx = np.arange(STRUCTURE_POSES) if with_rotations else np.zeros(0, dtype=np.intp)
    R = np.broadcast_to(np.eye(3), (len(idx), 3, 3))  # residuals unused: only the Jacobian
    return _Data(q, np.zeros((STRUCTURE_POSES, 3)), R, idx, np.ones(STRUCTURE_POSES), 1e-3,
                 math.radians(0.5))


def _coefficient_text(name: str, coef: float, unit_x: str, unit_k: str) -> str:
    units = "" if unit_x == unit_k else f" {unit_k}/{unit_x}"
    return f"{coef:+.4g}{units} x {name}"


def _structural_selection(model: RobotModel, names: Sequence[str], base: BaseMode,
                          with_rotations: bool) -> tuple[list[str], list[ExcludedParameter]]:
    """Keep, in order, the parameters of ``names`` whose nominal Jacobian columns (at the
    structure poses) are independent of the ones kept before them; explain the others."""
    table = _all_params(model, base)
    params = [table[nm] for nm in names]
    data = _structure_data(model, with_rotations)
    T_id = np.eye(4)
    _, J = _residuals(model, T_id, params, data, with_jacobian=False)
    norms = np.linalg.norm(J, axis=0)
    biggest = float(norms.max()) if len(norms) else 1.0
    J_rot_too: FloatArray | None = None
    if not with_rotations:
        _, J_rot_too = _residuals(model, T_id, params, _structure_data(model, True),
                                  with_jacobian=False)
    kept: list[int] = []
    basis = np.zeros((J.shape[0], 0))
    excluded: list[ExcludedParameter] = []
    for j, par in enumerate(params):
        meaning = parameter_meaning(model, par.name)
        if norms[j] < _ZERO_COLUMN * biggest:
            if J_rot_too is not None and np.linalg.norm(J_rot_too[:, j]) > _ZERO_COLUMN * biggest:
                why = ("does not move the tool position in any pose; it only turns the tool, "
                       "so it is identifiable from observed orientations")
            else:
                why = "does not move the tool in any pose"
            excluded.append(ExcludedParameter(par.name, meaning, why))
            continue
        u = J[:, j] / norms[j]
        rest = u - basis @ (basis.T @ u)
        if np.linalg.norm(rest) < _DEPENDENT:
            coef, *_ = np.linalg.lstsq(J[:, kept], J[:, j], rcond=None)
            terms = [(params[k].name, float(c)) for k, c in zip(kept, coef, strict=True)
                     if abs(c) * norms[k] > 1e-6 * norms[j]]
            text = " + ".join(_coefficient_text(nm, c, par.unit, table[nm].unit) for nm, c in terms)
            why = (f"moves the tool exactly as {text} does in every pose of the nominal model: only "
                   "the combination is identifiable, and it is estimated there")
            excluded.append(ExcludedParameter(par.name, meaning, why, tuple(terms)))
            continue
        kept.append(j)
        basis = np.column_stack([basis, rest / np.linalg.norm(rest)])
    return [params[k].name for k in kept], excluded


def default_parameters(model: RobotModel, *, with_rotations: bool = False,
                       base: BaseMode = "estimate") -> tuple[list[str], list[ExcludedParameter]]:
    """The default parameter set for ``model`` (see the module docstring) and the candidates it
    excludes with the reason. ``with_rotations``: whether tool orientations are observed."""
    _require_dh(model)
    _check_base(base)
    return _structural_selection(model, _candidates(model, base), base, with_rotations)


# --------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ParameterEstimate:
    """One fitted parameter: ``nominal`` value in the input model (0 for base parameters),
    the fitted ``correction`` and its standard uncertainty ``std``, all in ``unit`` (rad or m).
    For base rotations the value is a component of the rotation vector of ``T_obs_base``'s
    rotation and ``std`` the uncertainty of a small rotation about that observation axis."""

    name: str
    meaning: str
    unit: Literal["rad", "m"]
    nominal: float
    correction: float
    std: float

    @property
    def value(self) -> float:
        return self.nominal + self.correction


@dataclass(frozen=True)
class ResidualStats:
    """Distances between predicted and observed tool poses over the samples: position (mm)
    median, 95th percentile and maximum; rotation (deg) the same, NaN without orientations."""

    median_mm: float
    p95_mm: float
    max_mm: float
    median_deg: float = float("nan")
    p95_deg: float = float("nan")
    max_deg: float = float("nan")

    @classmethod
    def of(cls, pos_m: FloatArray, rot_rad: FloatArray) -> ResidualStats:
        mm = pos_m * 1e3
        stats = [float(np.median(mm)), float(np.percentile(mm, 95)), float(mm.max())]
        if len(rot_rad):
            deg = np.degrees(rot_rad)
            stats += [float(np.median(deg)), float(np.percentile(deg, 95)), float(deg.max())]
        return cls(*stats)

    def to_dict(self) -> dict[str, float]:
        d = {"median": self.median_mm, "p95": self.p95_mm, "max": self.max_mm}
        return {k: round(v, 4) for k, v in d.items()}


@dataclass(frozen=True)
class IdentificationResult:
    """A kinematic identification.

    ``model``: the corrected robot (valid, built with :func:`policies.robot.robot_from_dict`;
    same name as ``nominal``, ``sha256`` empty until written, ``derived_from`` the nominal
    robot). ``T_obs_base``: the model's base frame in the observation frame (identity for
    ``base="known"``). ``parameters``: the estimates in fit order; ``covariance``: their
    ``(P, P)`` covariance (units of ``parameters``). ``excluded``: candidates left out and why.
    ``residual_before`` / ``residual_after``: the nominal model (identity base) and the
    corrected one over the samples. ``condition_number``: of the column-normalised weighted
    Jacobian at the solution. ``sigma0``: a-posteriori standard deviation of unit weight.
    ``prior``: the :class:`Prior` of a MAP fit (``None``: least squares); ``held_by_prior``:
    the parameters the data barely inform (posterior uncertainty above ``HELD_BY_PRIOR`` of
    the prior spread), which stay near the robot file.
    """

    model: RobotModel
    nominal: RobotModel
    base: BaseMode
    T_obs_base: FloatArray
    parameters: tuple[ParameterEstimate, ...]
    covariance: FloatArray
    excluded: tuple[ExcludedParameter, ...]
    residual_before: ResidualStats
    residual_after: ResidualStats
    condition_number: float
    sigma0: float
    samples: int
    rotation_samples: int
    iterations: int
    prior: Prior | None = None
    held_by_prior: tuple[str, ...] = ()

    def parameter(self, name: str) -> ParameterEstimate:
        for p in self.parameters:
            if p.name == name:
                return p
        names = [p.name for p in self.parameters]
        raise KeyError(f"{name!r} was not estimated; estimated: {names}")

    def predict(self, q: npt.ArrayLike) -> FloatArray:
        """``T_obs_ee`` ``(..., 4, 4)`` of the corrected model and base for ``q`` ``(..., n)``
        rad: what the observations should read."""
        out: FloatArray = self.T_obs_base @ fk(self.model, q)
        return out

    def corrected_T_base_cam(self, T_base_cam: npt.ArrayLike) -> FloatArray:
        """Camera extrinsics in the corrected base frame, from the ``T_base_cam`` (4x4) through
        which the observations were expressed: ``inv(T_obs_base) @ T_base_cam``."""
        T_base_obs = np.eye(4)
        T_base_obs[:3, :3] = self.T_obs_base[:3, :3].T
        T_base_obs[:3, 3] = -self.T_obs_base[:3, :3].T @ self.T_obs_base[:3, 3]
        out: FloatArray = T_base_obs @ np.asarray(T_base_cam, np.float64)
        return out


# --------------------------------------------------------------------------------------------
# Input validation
# --------------------------------------------------------------------------------------------


def _check_base(base: str) -> None:
    if base not in ("estimate", "known"):
        raise IdentificationError(f"base is {base!r}; use 'estimate' or 'known'")


def _require_dh(model: RobotModel) -> None:
    if model.kinematics != "dh":
        raise IdentificationError(f"robot {model.name!r} describes its kinematics as a URDF chain; "
                                  "kinematic identification corrects D-H tables only (not yet "
                                  "URDF chains)")


def _validate(model: RobotModel, q: npt.ArrayLike, observed: npt.ArrayLike,
              rotations: npt.ArrayLike | None, weights: npt.ArrayLike | None,
              sigma_position: float, sigma_rotation: float) -> _Data:
    n = model.n_joints
    qa = np.asarray(q, dtype=np.float64)
    if qa.ndim != 2 or qa.shape[1] != n:
        raise IdentificationError(f"q must have shape (N, {n}) for robot {model.name!r}, "
                                  f"got {qa.shape}")
    N = qa.shape[0]
    pa = np.asarray(observed, dtype=np.float64)
    if pa.shape != (N, 3):
        raise IdentificationError(f"observed positions must have shape ({N}, 3), got {pa.shape}")
    for label, arr in (("q", qa), ("observed", pa)):
        bad = np.argwhere(~np.isfinite(arr))
        if len(bad):
            raise IdentificationError(f"{label}[{bad[0][0]}] is not finite: {arr[bad[0][0]]}")
    over = np.argwhere(np.abs(qa) > RADIANS_LIMIT)
    if len(over):
        k, j = over[0]
        raise IdentificationError(
            f"q[{k}][{j}] = {qa[k, j]:g} is not an angle in radians (joint "
            f"'{model.joint_names[j]}'): convert degrees or ticks to radians first")
    if rotations is None:
        R = np.zeros((0, 3, 3))
        idx = np.zeros(0, dtype=np.intp)
    else:
        Ra = np.asarray(rotations, dtype=np.float64)
        if Ra.shape != (N, 3, 3):
            raise IdentificationError(f"rotations must have shape ({N}, 3, 3), got {Ra.shape}")
        finite = np.isfinite(Ra).reshape(N, 9)
        partial = np.flatnonzero(finite.any(axis=1) & ~finite.all(axis=1))
        if len(partial):
            raise IdentificationError(
                f"rotations[{partial[0]}] is partly NaN: a sample without an orientation is "
                "all NaN")
        idx = np.flatnonzero(finite.all(axis=1))
        R = Ra[idx]
        err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(axis=(1, 2))
        det = np.linalg.det(R) if len(R) else np.zeros(0)
        bad_r = np.flatnonzero((err > 1e-3) | (det < 0))
        if len(bad_r):
            raise IdentificationError(f"rotations[{idx[bad_r[0]]}] is not a rotation matrix "
                                      f"(|R^T R - I| = {err[bad_r[0]]:.2g}, det {det[bad_r[0]]:.3g})")
    if weights is None:
        w = np.ones(N)
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (N,):
            raise IdentificationError(f"weights must have shape ({N},), got {w.shape}")
        bad_w = np.flatnonzero(~np.isfinite(w) | (w < 0))
        if len(bad_w):
            k = bad_w[0]
            raise IdentificationError(f"weights[{k}] = {w[k]} must be finite and >= 0")
    for label, s in (("sigma_position", sigma_position), ("sigma_rotation", sigma_rotation)):
        if not (math.isfinite(s) and s > 0):
            raise IdentificationError(f"{label} must be a positive number, got {s!r}")
    keep = w > 0
    if not keep.all():  # zero-weight samples take no part (and do not count as samples)
        rot_keep = keep[idx]
        new_index = np.cumsum(keep) - 1
        qa, pa, w = qa[keep], pa[keep], w[keep]
        R, idx = R[rot_keep], new_index[idx[rot_keep]]
    return _Data(qa, pa, R, idx, np.sqrt(w), float(sigma_position), float(sigma_rotation))


def _resolve_params(model: RobotModel, params: Sequence[str] | None, base: BaseMode,
                    with_rotations: bool) -> tuple[list[_Param], list[ExcludedParameter]]:
    table = _all_params(model, base)
    if params is None:
        names, excluded = default_parameters(model, with_rotations=with_rotations, base=base)
        return [table[nm] for nm in names], excluded
    if isinstance(params, str):
        raise IdentificationError(f"params must be a list of parameter names, got the string "
                                  f"{params!r}")
    seen: set[str] = set()
    for nm in params:
        if nm not in table:
            hint = (" (base parameters need base='estimate')" if nm in _BASE_NAMES else "")
            raise IdentificationError(f"unknown parameter {nm!r} for robot {model.name!r}{hint}; "
                                      f"known: {sorted(table)}")
        if nm in seen:
            raise IdentificationError(f"parameter {nm!r} is listed twice")
        seen.add(nm)
    if not params:
        raise IdentificationError("params is empty: name at least one parameter")
    return [table[nm] for nm in params], []


# --------------------------------------------------------------------------------------------
# Conditioning: refuse what the data cannot determine
# --------------------------------------------------------------------------------------------


def _normalised(J: FloatArray) -> tuple[FloatArray, FloatArray]:
    norms = np.linalg.norm(J, axis=0)
    return J / np.where(norms > 0, norms, 1.0), norms


def _condition(J: FloatArray) -> tuple[float, FloatArray, FloatArray]:
    Jn, _ = _normalised(J)
    _, s, Vt = np.linalg.svd(Jn, full_matrices=False)
    cond = float(s[0] / s[-1]) if s[-1] > 0 else math.inf
    return cond, s, Vt


def _data_hints(model: RobotModel, data: _Data, n_params: int, m: int,
                count_only: bool = False) -> list[str]:
    """What to record so that more parameters are determined: joints held within a narrow
    range, too few samples, missing orientations (``count_only``: the first two only)."""
    q = data.q
    n_samples = q.shape[0]
    hints = []
    span = q.max(axis=0) - q.min(axis=0)
    limit_span = model.upper - model.lower
    for j, name in enumerate(model.joint_names):
        if span[j] < min(NARROW_SPAN, 0.25 * limit_span[j]):
            hints.append(
                f"move joint {j + 1} '{name}' over a wider range: the samples span "
                f"{math.degrees(span[j]):.1f} deg of its {math.degrees(model.lower[j]):.0f}.."
                f"{math.degrees(model.upper[j]):.0f} deg")
    if not hints and not count_only:
        cover = span / limit_span
        order = [j for j in np.argsort(cover) if cover[j] < 0.5][:3]
        spread = "; ".join(f"joint {j + 1} '{model.joint_names[j]}' covers {100 * cover[j]:.0f}% "
                           "of its range" for j in order)
        hints.append("record poses spread wider over the joint ranges, not along one path"
                     + (f" ({spread})" if spread else ""))
    if m < n_params or n_samples < MIN_SAMPLES_PER_PARAMETER * n_params:
        hints.append(f"record more samples: {n_samples} give {m} equations for {n_params} parameters "
                     f"(at least {MIN_SAMPLES_PER_PARAMETER * n_params} samples are needed)")
    if not data.has_rotations and not count_only:
        hints.append("observe tool orientations too (rotations=...): they determine the zero "
                     "offsets and lengths that barely move the tool position in these poses")
    return hints


def _check_conditioning(model: RobotModel, params: Sequence[_Param], data: _Data, J: FloatArray,
                        base: BaseMode) -> None:
    """Before the fit: raise :class:`IdentificationError` where ``J`` (the nominal model at
    the recorded poses) leaves some combination of parameters (nearly) undetermined, or the
    samples are too few."""
    names = [p.name for p in params]
    N, m, P = data.q.shape[0], J.shape[0], len(params)
    cond, s, Vt = _condition(J) if m >= P else (math.inf, np.zeros(0), np.zeros((0, P)))
    if cond > MAX_CONDITION:
        if m >= P:
            weak_rows = Vt[s < s[0] / MAX_CONDITION]
            weight = np.abs(weak_rows).max(axis=0)
            order = np.argsort(-weight)
            weak = [names[k] for k in order if weight[k] >= 0.25 * weight.max()]
        else:
            weak = list(names)
        hints: list[str] = []
        structural = {e.name: e for e in _structural_selection(
            model, names, base, data.has_rotations)[1]}
        for nm in weak:
            if nm in structural:
                hints.append(f"{nm} ({structural[nm].meaning}) {structural[nm].reason}, whatever "
                             "the poses: leave it out of params")
        if not all(nm in structural for nm in weak):
            hints += _data_hints(model, data, P, m)
        cond_text = "rank-deficient" if not math.isfinite(cond) else f"condition number {cond:.3g}"
        raise IdentificationError(
            f"the {N} samples cannot identify {', '.join(weak)} of robot {model.name!r} "
            f"({cond_text}, limit {MAX_CONDITION:g}): their effects on the tool are (nearly) "
            "indistinguishable in the recorded poses", weak, hints)
    if N < MIN_SAMPLES_PER_PARAMETER * P:
        raise IdentificationError(
            f"{N} samples for {P} parameters are too few for a trustworthy fit and uncertainty: "
            f"record at least {MIN_SAMPLES_PER_PARAMETER * P} ({MIN_SAMPLES_PER_PARAMETER} per "
            "parameter)", names, _data_hints(model, data, P, m, count_only=True))


def _check_uncertainty(model: RobotModel, estimates: Sequence[ParameterEstimate], data: _Data,
                       m: int) -> None:
    """After the fit: raise :class:`IdentificationError` naming the parameters whose standard
    uncertainty exceeds ``MAX_STD_ANGLE`` / ``MAX_STD_LENGTH``."""
    ratio = [p.std / (MAX_STD_LENGTH if p.unit == "m" else MAX_STD_ANGLE) for p in estimates]
    weak = [estimates[k] for k in np.argsort(ratio)[::-1] if ratio[k] > 1.0]
    if not weak:
        return
    text = ", ".join(f"{p.name} only to ±{_scaled(p.std, p.unit)}" for p in weak)
    raise IdentificationError(
        f"the {data.q.shape[0]} samples determine {text} (limits "
        f"{math.degrees(MAX_STD_ANGLE):g} deg, {MAX_STD_LENGTH * 1e3:g} mm: the size of the "
        f"errors being identified) for robot {model.name!r}",
        [p.name for p in weak], _data_hints(model, data, len(estimates), m))


def _scaled(value: float, unit: str) -> str:
    return f"{value * 1e3:.2f} mm" if unit == "m" else f"{math.degrees(value):.2f} deg"


# --------------------------------------------------------------------------------------------
# The fit
# --------------------------------------------------------------------------------------------


def _update_base(T: FloatArray, delta: FloatArray) -> FloatArray:
    """``T_obs_base`` after the left perturbation ``delta = (rx, ry, rz, x, y, z)``."""
    R = matrix_from_rotation_vector(delta[:3])
    out = np.eye(4)
    out[:3, :3] = R @ T[:3, :3]
    out[:3, 3] = R @ T[:3, 3] + delta[3:]
    return out


def _split(params: Sequence[_Param], step: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The kinematic part of ``step`` (zeros at base entries) and the base 6-vector."""
    kin = step.copy()
    base = np.zeros(6)
    for k, p in enumerate(params):
        if p.kind == "base_r":
            base[p.index] = step[k]
            kin[k] = 0.0
        elif p.kind == "base_t":
            base[3 + p.index] = step[k]
            kin[k] = 0.0
    return kin, base


def _pose_errors(model: RobotModel, T_obs_base: FloatArray, data: _Data
                 ) -> tuple[FloatArray, FloatArray]:
    T, _, _ = _tool_jacobian(model, T_obs_base, [], data.q)
    pos = np.linalg.norm(T[:, :3, 3] - data.p, axis=1)
    if not data.has_rotations:
        return pos, np.zeros(0)
    e = rotation_vector_from_matrix(T[data.rot_index, :3, :3] @ np.swapaxes(data.R, -1, -2))
    return pos, np.linalg.norm(e, axis=1)


def identify_kinematics(model: RobotModel, q: npt.ArrayLike, observed: npt.ArrayLike, *,
                        rotations: npt.ArrayLike | None = None,
                        params: Sequence[str] | None = None,
                        weights: npt.ArrayLike | None = None,
                        base: BaseMode = "estimate",
                        sigma_position: float = 1e-3,
                        sigma_rotation: float = math.radians(0.5),
                        prior: Prior | None = None) -> IdentificationResult:
    """Fit D-H corrections of ``model`` to observed tool poses by weighted least squares.

    ``q``: measured joint angles ``(N, n)``, rad, robot-file order. ``observed``: tool positions
    ``(N, 3)``, m, in the observation frame (the base frame as the camera extrinsics give it).
    ``rotations``: optional tool orientations ``R_obs_ee`` ``(N, 3, 3)``; a sample whose
    orientation was not observed is all NaN. ``params``: parameter names (module docstring),
    ``None`` for the default set. ``weights``: relative weight per sample ``(N,)`` (0 drops a
    sample), default 1. ``base``: ``"estimate"`` or ``"known"`` (module docstring).
    ``sigma_position`` (m), ``sigma_rotation`` (rad): a-priori noise of one position coordinate
    and one rotation component, which set their relative weight. ``prior``: a :class:`Prior`
    for a MAP fit (data that do not determine every parameter are then fitted, not refused).

    Raises :class:`IdentificationError` for malformed input, observations far from the model
    (wrong unit or frame), or (without a prior) data that do not determine every parameter
    (naming them, with hints on what to record).
    """
    _require_dh(model)
    _check_base(base)
    data = _validate(model, q, observed, rotations, weights, sigma_position, sigma_rotation)
    plist, excluded = _resolve_params(model, params, base, data.has_rotations)
    N = data.q.shape[0]
    T_b = np.eye(4)

    pos0, rot0 = _pose_errors(model, T_b, data)
    before = ResidualStats.of(pos0, rot0)
    if np.median(pos0) > MAX_PRIOR_ERROR:
        raise IdentificationError(
            f"the observed tool positions are {np.median(pos0) * 1e3:.0f} mm (median) from the "
            f"positions robot {model.name!r} predicts, where millimetres are expected: are they "
            "in metres, in the base frame, and paired with the right joint readings?")
    spread = prior.spreads(plist) if prior is not None else None

    def residuals(m_: RobotModel, T_: FloatArray, x_: FloatArray) -> tuple[FloatArray, FloatArray]:
        r_, J_ = _residuals(m_, T_, plist, data)
        if spread is None:
            return r_, J_
        # The prior as pseudo-observations: correction / spread, one row per parameter.
        return np.concatenate([r_, x_ / spread]), np.vstack([J_, np.diag(1.0 / spread)])

    x = np.zeros(len(plist))
    r, J = residuals(model, T_b, x)
    if prior is None:
        _check_conditioning(model, plist, data, J, base)
    elif N < 3:
        raise IdentificationError(f"{N} samples are too few for any fit (3 at least)")

    # Levenberg-Marquardt on column-normalised steps; kinematic corrections add, the base
    # pose is updated on the left.
    current = model
    cost = float(r @ r)
    lam = 1e-6
    iterations = 0
    converged = False
    while iterations < MAX_ITERATIONS:
        iterations += 1
        Jn, norms = _normalised(J)
        A = Jn.T @ Jn
        g = Jn.T @ r
        accepted = False
        for _ in range(12):
            step = -np.linalg.solve(A + lam * np.eye(len(plist)), g) / norms
            kin, dbase = _split(plist, step)
            trial_x = x + kin
            trial_model = _with_corrections(model, plist, trial_x)
            trial_T = _update_base(T_b, dbase)
            r_new, J_new = residuals(trial_model, trial_T, trial_x)
            cost_new = float(r_new @ r_new)
            if cost_new <= cost:
                accepted = True
                break
            lam *= 10.0
        if not accepted:  # no step lowers the cost, however short: a minimum
            converged = True
            break
        gain = cost - cost_new
        x, T_b, current, r, J, cost = trial_x, trial_T, trial_model, r_new, J_new, cost_new
        lam = max(lam / 10.0, 1e-12)
        if gain <= 1e-12 * max(cost, 1e-300) or np.max(np.abs(step * norms)) < 1e-10:
            converged = True
            break
    if not converged:
        raise IdentificationError(
            f"the fit of robot {model.name!r} did not converge in {MAX_ITERATIONS} iterations "
            f"(cost {cost:.6g}): the observations may hold outliers or belong to another robot")

    P = J.shape[1]
    m = J.shape[0] - (P if spread is not None else 0)  # the data's rows
    r_data, J_data = r[:m], J[:m]
    sigma0 = math.sqrt(float(r_data @ r_data) / max(m - P, 1))
    if spread is None:
        cond, s, Vt = _condition(J)
        _, norms = _normalised(J)
        # (J^T J)^-1 through the SVD of the normalised Jacobian, scaled back to parameter units.
        inv_n = (Vt.T / s**2) @ Vt
        covariance = sigma0**2 * inv_n / np.outer(norms, norms)
    else:
        # Posterior covariance: the data (scaled by their a-posteriori noise) plus the prior.
        cond = _condition(J)[0]
        information = J_data.T @ J_data / sigma0**2 + np.diag(1.0 / spread**2)
        covariance = np.asarray(np.linalg.pinv(information), dtype=np.float64)
    std = np.sqrt(np.diag(covariance))

    base_rot = rotation_vector_from_matrix(T_b[:3, :3])
    alpha, a, d, theta = model.dh_arrays()
    nominal_arrays = {"alpha": alpha, "a": a, "d": d, "theta": theta}
    estimates = []
    for k, p in enumerate(plist):
        if p.kind == "base_r":
            nominal_v, corr = 0.0, float(base_rot[p.index])
        elif p.kind == "base_t":
            nominal_v, corr = 0.0, float(T_b[p.index, 3])
        else:
            nominal_v, corr = float(nominal_arrays[p.kind][p.index]), float(x[k])
        estimates.append(ParameterEstimate(p.name, parameter_meaning(model, p.name), p.unit,
                                           nominal_v, corr, float(std[k])))

    held: tuple[str, ...] = ()
    if spread is None:
        _check_uncertainty(model, estimates, data, m)
    else:
        held = tuple(p.name for p, sp in zip(estimates, spread, strict=True)
                     if p.std > HELD_BY_PRIOR * sp)

    corrected = robot_from_dict(robot_document(current), source=f"<{model.name} corrected>")
    # A correction of a corrected file still names the original: the arm's own robot file.
    root = model.derived_from or DerivedFrom(model.name, model.sha256)
    corrected = dataclasses.replace(corrected, derived_from=root)
    pos1, rot1 = _pose_errors(corrected, T_b, data)
    return IdentificationResult(
        model=corrected, nominal=model, base=base, T_obs_base=T_b,
        parameters=tuple(estimates), covariance=covariance, excluded=tuple(excluded),
        residual_before=before, residual_after=ResidualStats.of(pos1, rot1),
        condition_number=cond, sigma0=sigma0, samples=N,
        rotation_samples=len(data.rot_index), iterations=iterations, prior=prior,
        held_by_prior=held)


# --------------------------------------------------------------------------------------------
# The corrected robot file
# --------------------------------------------------------------------------------------------


def _deg(x: float) -> float:
    # Rounded so that a limit of -30 degrees reads back as -30.0, not -29.999999999999996.
    return round(math.degrees(x), 10)


def _m(x: float) -> float:
    return round(float(x), 12)


def robot_document(model: RobotModel) -> dict[str, Any]:
    """``model`` as a robot-file mapping (format ``fkdrl-robot/1``, degrees and metres, rounded
    to 1e-10 degree and 1e-12 m) that :func:`policies.robot.robot_from_dict` reads back."""
    rows = [{"alpha": _deg(r.alpha), "a": _m(r.a), "d": _m(r.d), "theta": _deg(r.theta)}
            for r in model.dh]
    t = model.tool
    target: dict[str, Any] = {"rule": model.target.rule, "tip_height": _m(model.target.tip_height),
                              "roll": _deg(model.target.roll)}
    if model.target.pitch_table:
        target["pitch_table"] = [[_m(r), _deg(p)] for r, p in model.target.pitch_table]
    if model.target.heading_offset:
        target["heading_offset"] = _deg(model.target.heading_offset)
    s0 = model.servos[0]
    # The tool point's offset is folded into the tool row when the file is read: take it out
    # again, so the written file states it as the original does.
    oz = model.tool_point.offset[2]
    geometry: dict[str, Any] = {"link_radius": _m(model.geometry.link_radius),
                                "density": model.geometry.density,
                                "servo_mass": model.geometry.servo_mass}
    if model.geometry.finger_length or model.geometry.finger_radius:
        geometry["finger"] = {"length": _m(model.geometry.finger_length),
                              "radius": _m(model.geometry.finger_radius)}
    doc: dict[str, Any] = {
        "format": ROBOT_FORMAT,
        "name": model.name,
        "description": model.description,
        "units": {"angle": "deg", "length": "m"},
        "dh": rows,
        "tool": {"alpha": _deg(t.alpha), "a": _m(t.a), "d": _m(t.d - oz), "theta": _deg(t.theta)},
        "joints": [{"name": j.name, "lower": _deg(j.lower), "upper": _deg(j.upper),
                    "max_speed": _deg(j.max_speed), "max_effort": j.max_effort}
                   for j in model.joints],
        "home": [_deg(v) for v in model.home],
        "table_height": _m(model.table_height),
        "workspace": {"x": [_m(v) for v in model.workspace.x],
                      "y": [_m(v) for v in model.workspace.y]},
        "block": {"size": _m(model.block_size)},
        "target": target,
        "geometry": geometry,
        "servos": {"family": s0.family, "model": s0.model, "ticks_per_rev": s0.ticks_per_rev,
                   "map": [{"joint": s.joint, "id": s.id, "direction": s.direction,
                            "zero_ticks": s.zero_ticks} for s in model.servos]},
    }
    if model.tool_point != ToolPoint():
        doc["tool_point"] = {"name": model.tool_point.name,
                             "offset": [_m(v) for v in model.tool_point.offset]}
    if model.collision:
        names = model.joint_names
        doc["collision"] = [{"link": "base" if c.frame == 0 else names[c.frame - 1],
                             "name": c.name, "a": [_m(v) for v in c.a],
                             "b": [_m(v) for v in c.b], "radius": _m(c.radius)}
                            for c in model.collision]
    if model.sources:
        doc["sources"] = dict(model.sources)
    return doc


def _parameter_line(p: ParameterEstimate) -> str:
    scale, unit = (1e3, "mm") if p.unit == "m" else (180.0 / math.pi, "deg")
    return (f"{p.name:<12} {p.correction * scale:+9.3f} ± {p.std * scale:7.3f} {unit:<3}  "
            f"{p.meaning}")


def write_corrected_robot(result: IdentificationResult, path: str | Path, *, derived_from: str,
                          date: datetime.date | str | None = None) -> RobotModel:
    """Write ``result.model`` as a robot file at ``path`` and return it loaded from there.

    ``derived_from``: what the samples were (a recording's path or id), kept in the file.
    ``date``: of the identification (default today), ISO ``YYYY-MM-DD``.

    The file keeps the source robot's ``name`` and records in ``derived_from`` the original
    robot file's name and sha256 (the source's own ``derived_from`` when the source is itself a
    corrected file), the data, the sample count, the date and the residuals before and after;
    ``description`` says the same in a sentence, and a comment block lists the corrections. Its
    ``sha256``, like every robot file's, is the hash of this file's text, so the two files are
    told apart; a policy or a calibration made for the original file holds for the corrected
    one (:meth:`policies.robot.RobotModel.is_or_corrects`): it is the same arm, better
    described, and the runner's forward kinematics then use the corrected geometry.
    """
    nominal = result.nominal
    if len(nominal.sha256) != 64:
        raise IdentificationError(
            f"the source robot {nominal.name!r} has no file hash (sha256 {nominal.sha256!r}): "
            "identify with a model from policies.robot.load_robot so the corrected file can "
            "name what it was derived from")
    if not isinstance(derived_from, str) or not derived_from.strip():
        raise IdentificationError(f"derived_from must name the data, got {derived_from!r}")
    day = (date if isinstance(date, str) else (date or datetime.date.today()).isoformat())
    try:
        datetime.date.fromisoformat(day)
    except ValueError as err:
        raise IdentificationError(f"date {day!r} is not an ISO date (YYYY-MM-DD)") from err
    b, a = result.residual_before, result.residual_after
    doc = robot_document(result.model)
    doc["description"] = (
        f"{nominal.description} -- corrected by kinematic identification from "
        f"{nominal.name} (sha256 {nominal.sha256[:12]}) on {result.samples} samples of "
        f"{derived_from} ({day}): tool position residual median {b.median_mm:.2f} -> "
        f"{a.median_mm:.2f} mm, max {b.max_mm:.2f} -> {a.max_mm:.2f} mm")
    root = result.model.derived_from or DerivedFrom(nominal.name, nominal.sha256)
    doc["derived_from"] = {
        "robot": root.robot, "sha256": root.sha256,
        "by": f"calibration.kinematics_id (base {result.base})",
        "data": derived_from, "samples": result.samples, "date": day,
        "residual_mm": {"before": b.to_dict(), "after": a.to_dict()},
    }
    header = [f"# {nominal.name}, corrected by kinematic identification ({day}).",
              f"# Derived from {nominal.source} (sha256 {nominal.sha256}).",
              "# Corrections (estimate ± standard uncertainty):"]
    header += [f"#   {_parameter_line(p)}" for p in result.parameters]
    if result.base == "estimate":
        header.append("# base.* are errors of the camera extrinsics (T_obs_base), not of this "
                      "file: apply them to T_base_cam.")
    header += [f"#   not estimated: {e.name} ({e.reason})" for e in result.excluded]
    body = yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=100,
                          allow_unicode=True)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text("\n".join(header) + "\n" + body, encoding="utf-8")
    os.replace(tmp, p)
    return load_robot(p)


# --------------------------------------------------------------------------------------------
# Summary
# --------------------------------------------------------------------------------------------


def expected_corrections(result: IdentificationResult, departure: dict[str, float],
                         T_obs_base: npt.ArrayLike) -> dict[str, float]:
    """What a fit should estimate when the arm truly departs from its robot file by
    ``departure`` (parameter name -> true correction, rad or m) and is observed through the
    true frame ``T_obs_base``: each parameter's own departure plus those of the excluded
    parameters it stands in for (:attr:`ExcludedParameter.equivalent`); with the base
    estimated, the observation frame with joint 1's zero offset and ``dh[0].d`` folded in
    (they commute with the base frame's yaw and height when row 0 has ``a = alpha = 0``, as on
    both built-in arms). For synthetic studies and tests of the fit."""
    out = dict(departure)
    for e in result.excluded:
        for name, coef in e.equivalent:
            if not name.startswith("base."):
                out[name] = out.get(name, 0.0) + coef * departure.get(e.name, 0.0)
    if result.base == "estimate":
        row0 = result.nominal.dh[0]
        if row0.a != 0.0 or row0.alpha != 0.0:
            raise IdentificationError(
                f"{result.nominal.name}: dh[0] has a = {row0.a}, alpha = {row0.alpha}; joint "
                "1's zero offset does not fold into the base frame", ["dh[0].theta"], [])
        Z = np.eye(4)
        Z[:3, :3] = matrix_from_rotation_vector([0.0, 0.0, departure.get("dh[0].theta", 0.0)])
        Z[2, 3] = departure.get("dh[0].d", 0.0)
        T = np.asarray(T_obs_base, dtype=np.float64) @ Z
        rv = rotation_vector_from_matrix(T[:3, :3])
        for k, axis in enumerate("xyz"):
            out[f"base.r{axis}"] = float(rv[k])
            out[f"base.{axis}"] = float(T[k, 3])
    return out


def format_identification(result: IdentificationResult) -> str:
    """A plain-text summary: residuals before and after, each parameter with its uncertainty
    (deg or mm) and the parameters left out."""
    b, a = result.residual_before, result.residual_after
    what = "positions and orientations" if result.rotation_samples else "positions"
    lines = [
        f"kinematic identification of {result.nominal.name}: {result.samples} samples "
        f"({what}), base frame {'estimated' if result.base == 'estimate' else 'known'}, "
        f"{len(result.parameters)} parameters",
        "tool position residual (mm)   median     p95     max",
        f"  nominal model              {b.median_mm:7.2f} {b.p95_mm:7.2f} {b.max_mm:7.2f}",
        f"  corrected model            {a.median_mm:7.2f} {a.p95_mm:7.2f} {a.max_mm:7.2f}",
    ]
    if result.rotation_samples:
        lines += [
            "tool rotation residual (deg)  median     p95     max",
            f"  nominal model              {b.median_deg:7.2f} {b.p95_deg:7.2f} {b.max_deg:7.2f}",
            f"  corrected model            {a.median_deg:7.2f} {a.p95_deg:7.2f} {a.max_deg:7.2f}",
        ]
    lines.append(f"condition number {result.condition_number:.1f} (column-normalised Jacobian), "
                 f"sigma0 {result.sigma0:.2f} (1 when the a-priori noise is right)")
    if result.prior is not None:
        lines.append(f"prior: corrections spread {math.degrees(result.prior.angle):g} deg, "
                     f"{result.prior.length * 1e3:g} mm (a MAP fit: what the poses do not "
                     "determine stays near the robot file)")
    lines.append("correction (estimate ± standard uncertainty):")
    lines += [f"  {_parameter_line(p)}"
              + ("  [held by the prior]" if p.name in result.held_by_prior else "")
              for p in result.parameters]
    if result.excluded:
        lines.append("not estimated:")
        lines += [f"  {e.name:<12} {e.meaning}: {e.reason}" for e in result.excluded]
    return "\n".join(lines)
