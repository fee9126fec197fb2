"""The arm's collision geometry: capsules on its links, checked against the table and each other.

A :class:`Capsule` is a segment ``a -> b`` (metres) in the frame of one link, swept by a sphere
of ``radius``: frame ``0`` is the base (it stands on the table and never moves), frame ``i``
(1..n) the frame of joint ``i``, which turns with joints ``1..i`` (:func:`policies.kinematics.joint_frames`).
The tool is rigid on frame ``n``, so its bodies are capsules of frame ``n``.

Where they come from (:func:`capsules_of`):

* a robot file's ``collision:`` list (for the SO-101, bounding capsules of the published
  URDF's meshes, derived by ``bench/so101_geometry.py``);
* otherwise the robot file's ``geometry``, as the generated URDF builds the arm
  (:mod:`policies.urdf`): a column of ``1.3 r`` from the base origin to frame 1, a capsule of
  the link radius ``r`` from each frame's origin to the next, and on the tool link a capsule
  to the root of the finger, then the finger (``geometry.finger``: ``length`` and ``radius``)
  whose round end is the tool point, so the finger's far extreme is the tool point itself.

:class:`CollisionModel` answers, for joint vectors ``q`` (``(..., n)``, rad):

* :meth:`~CollisionModel.table_clearances`: height (m) of each moving capsule's lowest point
  above the table plane ``z = table_height`` (negative: into the table);
* :meth:`~CollisionModel.pair_clearances`: the gap (m) between the surfaces of every checked
  pair of capsules (negative: they overlap).

Checked pairs are capsules on links at least two joints apart, less the pairs that touch in
every configuration (a joint between them shorter than their radii: arm7's elbow, where the
upper arm and the forearm meet in one point). :attr:`CollisionModel.excluded` names those, so
nothing is left out silently. Pure numpy: the safety filter runs this on the robot computer.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from policies.kinematics import FloatArray, joint_frames
from policies.robot import Capsule, RobotModel

__all__ = ["Capsule", "CollisionModel", "capsules_of", "default_capsules", "segment_distances"]

STRUCTURAL_SAMPLES = 256
"""Random configurations (fixed seed) in which a pair must touch every time to count as
structural neighbours and be left unchecked."""

BASE_COLUMN_SCALE = 1.3
"""The generated base column's radius, in link radii (as :mod:`policies.urdf` builds it)."""


def _xyz(v: FloatArray) -> tuple[float, float, float]:
    return float(v[0]), float(v[1]), float(v[2])


def _link_label(model: RobotModel, frame: int) -> str:
    return "base" if frame == 0 else model.joint_names[frame - 1]


def default_capsules(model: RobotModel) -> tuple[Capsule, ...]:
    """Capsules of the robot file's ``geometry`` (see the module docstring)."""
    geo = model.geometry
    r = geo.link_radius
    F = joint_frames(model, model.home_q)
    n = model.n_joints
    out = [Capsule("base column", 0, (0.0, 0.0, 0.0), _xyz(F[0, :3, 3]), BASE_COLUMN_SCALE * r)]
    for i in range(1, n + 1):
        nxt = np.linalg.solve(F[i - 1], F[i])[:3, 3]  # next origin in frame i (q-independent)
        label = f"link {i} ({model.joint_names[i - 1]})"
        if i < n:
            out.append(Capsule(label, i, (0.0, 0.0, 0.0), _xyz(nxt), r))
            continue
        length = float(np.linalg.norm(nxt))
        u = nxt / length if length > 0 else np.array([0.0, 0.0, 1.0])
        f_len = min(geo.finger_length or length / 3.0, length)
        f_rad = geo.finger_radius or r / 3.0
        root = nxt - f_len * u
        out.append(Capsule(label, i, (0.0, 0.0, 0.0), _xyz(root), r))
        out.append(Capsule("finger", i, _xyz(root), _xyz(nxt - min(f_rad, f_len) * u), f_rad))
    return tuple(out)


def capsules_of(model: RobotModel) -> tuple[Capsule, ...]:
    """The robot's capsules: its file's ``collision:`` list, or those of its ``geometry``."""
    if model.collision:
        return model.collision
    return default_capsules(model)


def segment_distances(p0: FloatArray, p1: FloatArray, q0: FloatArray, q1: FloatArray) -> FloatArray:
    """Shortest distance (m) between segments ``p0 -> p1`` and ``q0 -> q1`` (``(..., 3)`` each),
    shape ``(...)``; a zero-length segment is a point."""
    d1 = p1 - p0
    d2 = q1 - q0
    r = p0 - q0
    a = np.einsum("...i,...i", d1, d1)
    e = np.einsum("...i,...i", d2, d2)
    f = np.einsum("...i,...i", d2, r)
    c = np.einsum("...i,...i", d1, r)
    b = np.einsum("...i,...i", d1, d2)
    tiny = 1e-18
    a_ok, e_ok = a > tiny, e > tiny
    a_safe, e_safe = np.maximum(a, tiny), np.maximum(e, tiny)
    # Closest points of the two lines (s on p, t on q), s clamped to the segment; parallel
    # lines take s = 0. Then t for that s, and where t leaves [0, 1], s again for clamped t.
    denom = a * e - b * b
    s = np.where(denom > tiny * np.maximum(a * e, tiny),
                 np.clip((b * f - c * e) / np.maximum(denom, tiny), 0.0, 1.0), 0.0)
    s = np.where(e_ok, s, np.clip(-c / a_safe, 0.0, 1.0))  # q a point: nearest s to it
    t = np.where(e_ok, (b * s + f) / e_safe, 0.0)
    t_c = np.clip(t, 0.0, 1.0)
    s = np.where(t != t_c, np.clip((t_c * b - c) / a_safe, 0.0, 1.0), s)
    t = t_c
    s = np.where(a_ok, s, 0.0)                             # p a point
    t = np.where(a_ok, t, np.where(e_ok, np.clip(f / e_safe, 0.0, 1.0), 0.0))
    diff = (p0 + s[..., None] * d1) - (q0 + t[..., None] * d2)
    out: FloatArray = np.linalg.norm(diff, axis=-1)
    return out


class CollisionModel:
    """The capsules of one robot and the pairs checked between them (module docstring)."""

    def __init__(self, model: RobotModel) -> None:
        self.model = model
        self.capsules = capsules_of(model)
        caps = self.capsules
        self._frame = np.array([c.frame for c in caps])
        self._a = np.array([c.a for c in caps], dtype=np.float64)
        self._b = np.array([c.b for c in caps], dtype=np.float64)
        self.radius = np.array([c.radius for c in caps], dtype=np.float64)
        #: Indices of the capsules that move (checked against the table): not the base's.
        self.moving = np.flatnonzero(self._frame > 0)
        candidates = [(i, j) for i in range(len(caps)) for j in range(i + 1, len(caps))
                      if abs(caps[i].frame - caps[j].frame) >= 2]
        self.pairs: tuple[tuple[int, int], ...] = ()
        self.excluded: tuple[tuple[int, int], ...] = ()
        if candidates:
            rng = np.random.default_rng(0)
            q = rng.uniform(model.lower, model.upper, size=(STRUCTURAL_SAMPLES, model.n_joints))
            idx = np.array(candidates)
            gaps = self._gaps(q, idx)
            always = np.all(gaps < 0.0, axis=0)
            self.pairs = tuple(tuple(p) for p in idx[~always].tolist())
            self.excluded = tuple(tuple(p) for p in idx[always].tolist())
        self._pairs = np.array(self.pairs, dtype=np.int64).reshape(-1, 2)

    # -- geometry ------------------------------------------------------------------------

    def endpoints(self, q: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Every capsule's ``a`` and ``b`` in the base frame, each ``(..., K, 3)`` (m)."""
        qa = np.asarray(q, dtype=np.float64)
        F = joint_frames(self.model, qa)[..., :-1, :, :]  # frames 1..n
        eye = np.broadcast_to(np.eye(4), (*qa.shape[:-1], 1, 4, 4))
        frames = np.concatenate([eye, F], axis=-3)[..., self._frame, :, :]
        R = frames[..., :3, :3]
        t = frames[..., :3, 3]
        a = np.einsum("...ij,...j->...i", R, np.broadcast_to(self._a, (*t.shape[:-1], 3))) + t
        b = np.einsum("...ij,...j->...i", R, np.broadcast_to(self._b, (*t.shape[:-1], 3))) + t
        return a, b

    def table_clearances(self, q: npt.ArrayLike) -> FloatArray:
        """Height (m) of each moving capsule's lowest point above the table, ``(..., M)`` in
        the order of :attr:`moving`."""
        a, b = self.endpoints(q)
        low = np.minimum(a[..., self.moving, 2], b[..., self.moving, 2]) - self.radius[self.moving]
        out: FloatArray = low - self.model.table_height
        return out

    def block_clearances(self, q: npt.ArrayLike, xy: npt.ArrayLike, yaw: npt.ArrayLike,
                         points: int = 17) -> FloatArray:
        """Gap (m, negative: inside) between the moving capsules and a block of the robot's
        ``block_size`` standing on the table at ``xy`` (``(..., 2)``) turned by ``yaw``
        (``(...)``), for joints ``q`` ``(..., n)``: the least over ``points`` points along each
        capsule's axis of their distance to the box, less the radius, ``(...)``. (The points
        make it an upper bound by at most ``r - sqrt(r^2 - (l / 2 (points - 1))^2)`` for a
        capsule of length ``l``.)"""
        a, b = self.endpoints(q)
        mv = self.moving
        u = np.linspace(0.0, 1.0, points)[:, None]
        pts = a[..., mv, None, :] + u * (b[..., mv, None, :] - a[..., mv, None, :])  # (..., M, P, 3)
        p = np.asarray(xy, dtype=np.float64)
        yw = np.asarray(yaw, dtype=np.float64)
        half = self.model.block_size / 2.0
        centre = np.concatenate([p, np.full((*p.shape[:-1], 1), self.model.table_height + half)],
                                axis=-1)[..., None, None, :]
        rel = pts - centre
        c, s = np.cos(yw)[..., None, None], np.sin(yw)[..., None, None]
        local = np.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1],
                          rel[..., 2]], axis=-1)
        out = np.maximum(np.abs(local) - half, 0.0)
        gap = np.linalg.norm(out, axis=-1) - self.radius[mv][:, None]
        result: FloatArray = gap.min(axis=(-1, -2))
        return result

    def _gaps(self, q: npt.ArrayLike, pairs: npt.NDArray[np.int64]) -> FloatArray:
        a, b = self.endpoints(q)
        i, j = pairs[:, 0], pairs[:, 1]
        d = segment_distances(a[..., i, :], b[..., i, :], a[..., j, :], b[..., j, :])
        out: FloatArray = d - self.radius[i] - self.radius[j]
        return out

    def clearances(self, q: npt.ArrayLike) -> FloatArray:
        """Every clearance at once, ``(..., M + P)``: :meth:`table_clearances` then
        :meth:`pair_clearances` (one forward kinematics for both)."""
        a, b = self.endpoints(q)
        low = np.minimum(a[..., self.moving, 2], b[..., self.moving, 2]) - self.radius[self.moving]
        i, j = self._pairs[:, 0], self._pairs[:, 1]
        d = segment_distances(a[..., i, :], b[..., i, :], a[..., j, :], b[..., j, :])
        out: FloatArray = np.concatenate(
            [low - self.model.table_height, d - self.radius[i] - self.radius[j]], axis=-1)
        return out

    def motion_bounds(self) -> FloatArray:
        """``(K, n)``: how far (m) any point of capsule ``k`` can move per radian of joint
        ``j`` (0 for joints after its link): the distance from joint ``j``'s origin to the
        capsule's farthest axis point, bounded along the chain by the fixed lengths between
        frame origins, whatever the other joints. A move ``dq`` shifts every axis point of
        capsule ``k`` by at most ``bounds[k] @ |dq|``."""
        F = joint_frames(self.model, self.model.home_q)
        n = self.model.n_joints
        # Fixed length from origin of frame i to frame i+1 (i = 1..n-1): q-independent.
        hop = [float(np.linalg.norm(np.linalg.solve(F[i - 1], F[i])[:3, 3])) for i in range(1, n)]
        out = np.zeros((len(self.capsules), n))
        for k, c in enumerate(self.capsules):
            far = max(float(np.linalg.norm(c.a)), float(np.linalg.norm(c.b)))
            for j in range(1, c.frame + 1):  # joint j moves frames j..n
                out[k, j - 1] = far + sum(hop[j - 1:c.frame - 1])
        return out

    def pair_clearances(self, q: npt.ArrayLike) -> FloatArray:
        """Gap (m) between the surfaces of each checked pair, ``(..., P)`` in the order of
        :attr:`pairs`; ``(..., 0)`` for an arm with none."""
        qa = np.asarray(q, dtype=np.float64)
        if not self.pairs:
            return np.zeros((*qa.shape[:-1], 0))
        return self._gaps(qa, self._pairs)

    # -- words -----------------------------------------------------------------------------

    def capsule_label(self, k: int) -> str:
        """``"<capsule> on <link>"`` for messages."""
        c = self.capsules[k]
        return f"{c.name!r} on {_link_label(self.model, c.frame)}"

    def pair_label(self, p: int) -> str:
        """The two bodies of checked pair ``p``, for a refusal."""
        i, j = self.pairs[p]
        return f"{self.capsule_label(i)} and {self.capsule_label(j)}"

    def worst(self, q: npt.ArrayLike) -> tuple[float, str]:
        """The smallest clearance (m) at one ``q`` (``(n,)``) over the table and every pair,
        with what it is between (``"... and the table"``, or the two bodies)."""
        tab = self.table_clearances(q)
        pair = self.pair_clearances(q)
        k = int(np.argmin(tab))
        best = (float(tab[k]), f"{self.capsule_label(int(self.moving[k]))} and the table")
        if pair.size:
            p = int(np.argmin(pair))
            if pair[p] < best[0]:
                best = (float(pair[p]), self.pair_label(p))
        return best
