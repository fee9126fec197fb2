"""Forward kinematics and pose math on a robot model (plain numpy, no simulator, no torch).

The model itself (data classes, the robot-file loader) is :mod:`policies.robot`.

Conventions
-----------
* D-H parameters follow the modified (Craig) convention of equation (1) of the FK-DRL paper:
  ``T_{i-1,i} = Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(theta_i) Tz(d_i)``.
* A chain robot (read from a URDF, ``model.kinematics == "urdf"``) follows the URDF's:
  ``T_{i-1,i} = T(origin_i) R(axis_i, q_i)``, the joint's fixed origin, then a turn about its
  axis (Rodrigues); the tool row is its fixed tool origin. Everything below the per-row
  transforms (the chain product, frame origins, link bodies) is the same for both.
* Frames are named in variables: ``T_base_ee`` is the pose of the tool (end-effector) frame
  expressed in the base frame, a ``(..., 4, 4)`` homogeneous transform in metres.
* Joint angles are radians; lengths are metres. Robot files may be written in degrees
  (``units: {angle: deg}``) and are converted once, when loaded.
* The pose vector of the paper is ``(x, y, z, heading, pitch, roll)`` with
  ``R = Rz(heading) Ry(pitch) Rx(roll)`` (intrinsic z-y'-x'', the aerospace convention).

Gimbal lock: at ``pitch = ±pi/2`` only ``heading - roll`` (pitch = +pi/2) or
``heading + roll`` (pitch = -pi/2) is defined. :func:`pose_from_transform` then returns
``roll = 0`` and puts the whole rotation about the vertical into ``heading``. The raw Euler
distance of the paper jumps there; :func:`pose_distance` (geodesic) does not.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from policies.robot import FloatArray as FloatArray  # re-exported: the array type of the pose math
from policies.robot import RobotModel

_GIMBAL_EPS = 1e-9

# --------------------------------------------------------------------------------------------
# Forward kinematics
# --------------------------------------------------------------------------------------------


def link_transforms(model: RobotModel, q: npt.ArrayLike) -> FloatArray:
    """Per-row transforms ``T_{i-1,i}`` for the n joints and the tool row.

    ``q``: joint angles, shape ``(..., n)``, radians. Returns ``(..., n+1, 4, 4)``.
    """
    qa = np.asarray(q, dtype=np.float64)
    n = model.n_joints
    if qa.shape[-1:] != (n,):
        raise ValueError(f"q must have shape (..., {n}) for robot {model.name!r}, got {qa.shape}")
    if model.chain is not None:
        return _chain_link_transforms(model, qa)
    theta = np.concatenate([qa, np.zeros((*qa.shape[:-1], 1))], axis=-1) + model._theta
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = np.cos(model._alpha), np.sin(model._alpha)
    out = np.zeros((*theta.shape, 4, 4))
    out[..., 0, 0] = ct
    out[..., 0, 1] = -st
    out[..., 0, 3] = model._a
    out[..., 1, 0] = st * ca
    out[..., 1, 1] = ct * ca
    out[..., 1, 2] = -sa
    out[..., 1, 3] = -sa * model._d
    out[..., 2, 0] = st * sa
    out[..., 2, 1] = ct * sa
    out[..., 2, 2] = ca
    out[..., 2, 3] = ca * model._d
    out[..., 3, 3] = 1.0
    return out


def axis_rotations(axis: FloatArray, q: FloatArray) -> FloatArray:
    """Rotations ``(..., n, 3, 3)`` by angles ``q`` ``(..., n)`` (rad) about unit axes ``axis``
    ``(n, 3)``: ``I + sin(q) K + (1 - cos(q)) K^2`` with ``K`` the axis' cross-product matrix."""
    K = skew_matrix(axis)
    K2 = K @ K
    s, c = np.sin(q)[..., None, None], np.cos(q)[..., None, None]
    out: FloatArray = np.eye(3) + s * K + (1.0 - c) * K2
    return out


def _chain_link_transforms(model: RobotModel, q: FloatArray) -> FloatArray:
    """:func:`link_transforms` of a chain robot: ``T(origin_i) R(axis_i, q_i)``, then the tool
    origin; ``(..., n+1, 4, 4)``."""
    fixed, axis = model._fixed, model._axis
    n = model.n_joints
    turn = np.zeros((*q.shape, 4, 4))
    turn[..., :3, :3] = axis_rotations(axis, q)
    turn[..., 3, 3] = 1.0
    out = np.empty((*q.shape[:-1], n + 1, 4, 4))
    out[..., :n, :, :] = fixed[:n] @ turn
    out[..., n, :, :] = fixed[n]
    return out


def _chain(mats: FloatArray) -> FloatArray:
    """Ordered product over axis -3 by pairwise reduction (log depth, batched matmul)."""
    while mats.shape[-3] > 1:
        k = mats.shape[-3]
        half = k // 2
        paired = np.matmul(mats[..., 0 : 2 * half : 2, :, :], mats[..., 1 : 2 * half : 2, :, :])
        mats = np.concatenate([paired, mats[..., 2 * half :, :, :]], axis=-3) if k % 2 else paired
    return mats[..., 0, :, :]


_COLUMN_PATH_MIN_BATCH = 256


def _fk_columns(model: RobotModel, q: FloatArray) -> FloatArray:
    """``fk`` for large flat batches ``(B, n)``: the product ``A <- A @ T_i`` written on the
    columns of ``A`` as whole-batch arrays of shape ``(3, B)``, ~10 vector operations per row
    instead of a small matmul per pose (several times faster at B in the thousands)."""
    batch = q.shape[0]
    theta = np.concatenate([q, np.zeros((batch, 1))], axis=1).T + model._theta[:, None]
    ct, st = np.cos(theta), np.sin(theta)
    c0 = np.zeros((3, batch))
    c1 = np.zeros((3, batch))
    c2 = np.zeros((3, batch))
    c0[0] = c1[1] = c2[2] = 1.0
    p = np.zeros((3, batch))
    for i in range(theta.shape[0]):
        ca, sa = math.cos(model._alpha[i]), math.sin(model._alpha[i])
        u = c1 * ca + c2 * sa if sa != 0.0 or ca != 1.0 else c1
        w = c2 * ca - c1 * sa if sa != 0.0 or ca != 1.0 else c2
        if model._a[i] != 0.0:
            p += c0 * model._a[i]
        if model._d[i] != 0.0:
            p += w * model._d[i]
        c0, c1 = c0 * ct[i] + u * st[i], u * ct[i] - c0 * st[i]
        c2 = w
    out = np.zeros((batch, 4, 4))
    out[:, :3, 0] = c0.T
    out[:, :3, 1] = c1.T
    out[:, :3, 2] = c2.T
    out[:, :3, 3] = p.T
    out[:, 3, 3] = 1.0
    return out


def fk(model: RobotModel, q: npt.ArrayLike) -> FloatArray:
    """Forward kinematics: ``T_base_ee`` of shape ``(..., 4, 4)`` for ``q`` of shape ``(..., n)``.

    Equation (1) of the paper (or a chain robot's URDF transforms) chained over all joint rows
    and the fixed tool row. Small batches multiply the per-row matrices pairwise; large D-H
    batches use the column recurrence of :func:`_fk_columns`. Both compute the same product.
    """
    qa = np.asarray(q, dtype=np.float64)
    size = qa.size // max(qa.shape[-1], 1) if qa.ndim > 1 else 1
    if (size >= _COLUMN_PATH_MIN_BATCH and qa.shape[-1:] == (model.n_joints,)
            and model.chain is None):
        flat = _fk_columns(model, qa.reshape(-1, model.n_joints))
        return flat.reshape(*qa.shape[:-1], 4, 4)
    return _chain(link_transforms(model, qa))


def joint_frames(model: RobotModel, q: npt.ArrayLike) -> FloatArray:
    """Frames 1..n (joint ``i``'s frame, 0-based ``i - 1``) and the tool frame in the base
    frame, shape ``(..., n+1, 4, 4)``: the running product of :func:`link_transforms`."""
    mats = link_transforms(model, q)
    out = np.empty_like(mats)
    acc = mats[..., 0, :, :]
    out[..., 0, :, :] = acc
    for i in range(1, mats.shape[-3]):
        acc = acc @ mats[..., i, :, :]
        out[..., i, :, :] = acc
    return out


def frame_positions(model: RobotModel, q: npt.ArrayLike) -> FloatArray:
    """Origins of frames 1..n and the tool frame in the base frame, shape ``(..., n+1, 3)``.

    Used by the safety filter (the tool's box) and the URDF test.
    """
    out: FloatArray = joint_frames(model, q)[..., :3, 3]
    return out


TOOL_TIP_RADIUS = 0.6
"""Radius of the tool tip's sphere, in link radii (the URDF's ``tool`` link, drawn only:
the finger of :mod:`policies.collision` is what collides)."""

# --------------------------------------------------------------------------------------------
# Pose vectors and distances
# --------------------------------------------------------------------------------------------


def euler_from_matrix(R: npt.ArrayLike) -> FloatArray:
    """``(heading, pitch, roll)`` with ``R = Rz(heading) Ry(pitch) Rx(roll)``; ``(..., 3)``, rad.

    At gimbal lock (``|cos(pitch)| < 1e-9``) roll is set to 0 (see module docstring).
    """
    Ra = np.asarray(R, dtype=np.float64)
    cp = np.hypot(Ra[..., 0, 0], Ra[..., 1, 0])
    pitch = np.arctan2(-Ra[..., 2, 0], cp)
    locked = cp < _GIMBAL_EPS
    heading = np.where(locked, np.arctan2(-Ra[..., 0, 1], Ra[..., 1, 1]),
                       np.arctan2(Ra[..., 1, 0], Ra[..., 0, 0]))
    roll = np.where(locked, 0.0, np.arctan2(Ra[..., 2, 1], Ra[..., 2, 2]))
    return np.stack([heading, pitch, roll], axis=-1)


def matrix_from_euler(hpr: npt.ArrayLike) -> FloatArray:
    """Rotation ``Rz(heading) Ry(pitch) Rx(roll)`` of shape ``(..., 3, 3)`` from ``(..., 3)`` rad."""
    e = np.asarray(hpr, dtype=np.float64)
    ch, sh = np.cos(e[..., 0]), np.sin(e[..., 0])
    cp, sp = np.cos(e[..., 1]), np.sin(e[..., 1])
    cr, sr = np.cos(e[..., 2]), np.sin(e[..., 2])
    R = np.empty((*e.shape[:-1], 3, 3))
    R[..., 0, 0] = ch * cp
    R[..., 0, 1] = ch * sp * sr - sh * cr
    R[..., 0, 2] = ch * sp * cr + sh * sr
    R[..., 1, 0] = sh * cp
    R[..., 1, 1] = sh * sp * sr + ch * cr
    R[..., 1, 2] = sh * sp * cr - ch * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def pose_from_transform(T: npt.ArrayLike) -> FloatArray:
    """The paper's pose vector ``(x, y, z, heading, pitch, roll)``, shape ``(..., 6)``, m and rad."""
    Ta = np.asarray(T, dtype=np.float64)
    return np.concatenate([Ta[..., :3, 3], euler_from_matrix(Ta[..., :3, :3])], axis=-1)


def transform_from_pose(pose: npt.ArrayLike) -> FloatArray:
    """Inverse of :func:`pose_from_transform`: ``(..., 6)`` -> ``(..., 4, 4)``."""
    p = np.asarray(pose, dtype=np.float64)
    T = np.zeros((*p.shape[:-1], 4, 4))
    T[..., :3, :3] = matrix_from_euler(p[..., 3:6])
    T[..., :3, 3] = p[..., :3]
    T[..., 3, 3] = 1.0
    return T


def rotation_angle_between(Ra: npt.ArrayLike, Rb: npt.ArrayLike) -> FloatArray:
    """Geodesic angle (rad, in [0, pi]) of ``Ra^T Rb``; accurate near 0 and near pi."""
    A = np.asarray(Ra, dtype=np.float64)
    B = np.asarray(Rb, dtype=np.float64)
    Rr = np.swapaxes(A, -1, -2) @ B
    cos_part = (Rr[..., 0, 0] + Rr[..., 1, 1] + Rr[..., 2, 2] - 1.0) / 2.0
    vx = Rr[..., 2, 1] - Rr[..., 1, 2]
    vy = Rr[..., 0, 2] - Rr[..., 2, 0]
    vz = Rr[..., 1, 0] - Rr[..., 0, 1]
    sin_part = 0.5 * np.sqrt(vx * vx + vy * vy + vz * vz)
    return np.arctan2(sin_part, cos_part)


def rotation_vector_from_matrix(R: npt.ArrayLike) -> FloatArray:
    """Axis-angle (Rodrigues) vector ``(..., 3)``, rad, of rotations ``(..., 3, 3)``.

    Accurate over the whole range: the skew part gives the axis away from ``pi`` (keeping
    angles down to 1e-15 rad), and near ``pi`` the axis comes from the symmetric part.
    """
    Ra = np.asarray(R, dtype=np.float64)
    v = np.stack([Ra[..., 2, 1] - Ra[..., 1, 2], Ra[..., 0, 2] - Ra[..., 2, 0],
                  Ra[..., 1, 0] - Ra[..., 0, 1]], axis=-1)
    s = 0.5 * np.linalg.norm(v, axis=-1)
    c = (Ra[..., 0, 0] + Ra[..., 1, 1] + Ra[..., 2, 2] - 1.0) / 2.0
    angle = np.arctan2(s, c)
    # angle / sin(angle), with its limit 1 at 0
    ratio = np.where(s > 1e-12, angle / np.maximum(s, 1e-300), 1.0)
    out: FloatArray = 0.5 * v * ratio[..., None]
    near_pi = c < -0.99
    if np.any(near_pi):
        # R + I = 2 a a^T (1 - cos) + ... ; the largest diagonal gives a well-scaled axis.
        B = (Ra[near_pi] + np.swapaxes(Ra[near_pi], -1, -2)) / 2.0 - c[near_pi, None, None] * np.eye(3)
        k = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), axis=-1)
        axis = B[np.arange(len(k)), k]
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        sign = np.where(np.sum(axis * v[near_pi], axis=-1) < 0, -1.0, 1.0)
        out[near_pi] = axis * (sign * angle[near_pi])[..., None]
    return out


def skew_matrix(v: npt.ArrayLike) -> FloatArray:
    """Cross-product matrices ``(..., 3, 3)`` of vectors ``(..., 3)``:
    ``skew_matrix(a) @ b == np.cross(a, b)``."""
    v = np.asarray(v, dtype=np.float64)
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def matrix_from_rotation_vector(r: npt.ArrayLike) -> FloatArray:
    """Rotations ``(..., 3, 3)`` of rotation vectors ``r`` ``(..., 3)``, rad (Rodrigues; the
    inverse of :func:`rotation_vector_from_matrix`, accurate down to zero angle)."""
    v = np.asarray(r, dtype=np.float64)
    theta = np.linalg.norm(v, axis=-1)[..., None, None]
    K = skew_matrix(v)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    out: FloatArray = np.eye(3) + a * K + b * (K @ K)
    return out


DEFAULT_ROT_WEIGHT = 0.1
"""Metres of pose distance per radian of rotation error: 1 cm counts like 5.7 degrees."""


def pose_errors(pose_a: npt.ArrayLike, pose_b: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Position error (m) and geodesic rotation error (rad) between pose vectors ``(..., 6)``."""
    a = np.asarray(pose_a, dtype=np.float64)
    b = np.asarray(pose_b, dtype=np.float64)
    pos = np.linalg.norm(a[..., :3] - b[..., :3], axis=-1)
    rot = rotation_angle_between(matrix_from_euler(a[..., 3:6]), matrix_from_euler(b[..., 3:6]))
    return pos, rot


def pose_distance(pose_a: npt.ArrayLike, pose_b: npt.ArrayLike,
                  rot_weight: float = DEFAULT_ROT_WEIGHT) -> FloatArray:
    """Gimbal-lock-robust pose distance: ``|p_a - p_b| + rot_weight * angle(R_a^T R_b)``.

    Continuous everywhere (it depends on the rotations, not on their Euler angles).
    """
    pos, rot = pose_errors(pose_a, pose_b)
    return pos + rot_weight * rot


def pose_distance_raw_euler(pose_a: npt.ArrayLike, pose_b: npt.ArrayLike) -> FloatArray:
    """The paper's distance: Euclidean norm of the 6-vector difference, Euler angles raw.

    Kept for comparison; it jumps where the Euler angles wrap or at gimbal lock.
    """
    a = np.asarray(pose_a, dtype=np.float64)
    b = np.asarray(pose_b, dtype=np.float64)
    out: FloatArray = np.linalg.norm(a - b, axis=-1)
    return out


def in_limits(model: RobotModel, q: npt.ArrayLike, tol: float = 1e-9) -> npt.NDArray[np.bool_]:
    """Whether every joint of ``q`` (``(..., n)``, rad) is within its limits."""
    qa = np.asarray(q, dtype=np.float64)
    ok: npt.NDArray[np.bool_] = np.all((qa >= model.lower - tol) & (qa <= model.upper + tol), axis=-1)
    return ok
