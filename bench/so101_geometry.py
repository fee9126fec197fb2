"""The SO-101's geometry from its published URDF and meshes: the numbers behind the robot file.

Measures, on TheRobotStudio/SO-ARM100 ``Simulation/SO101/so101_new_calib.urdf`` and its STL
meshes (the commit ``policies/robots/so101.yaml`` was copied from):

1. the URDF's forward kinematics against the project's (:func:`policies.kinematics.joint_frames`):
   which URDF link frame each project frame is, and the largest mismatch over random joints;
2. the table plane: the lowest point of the base link's meshes in the base frame;
3. the tool point: the fixed jaw's tip (the URDF's ``gripperframe``) against the midpoint of
   the two jaw tips at the held opening (joint ``gripper`` at 0.17 rad), and the offset in the
   tool frame that would select the midpoint;
4. the hard stops of shoulder_lift, elbow_flex and wrist_flex, the other joints at zero: where
   the meshes of the two links beside the joint (and beyond) first interpenetrate, by PyBullet
   (convex hulls of the meshes) and by the meshes themselves (their vertices inside the other
   link's solid, voxelized at ``--voxel`` m);
5. the wrist camera mount (``Optional/SO101_Wrist_Cam_Hex-Nut_Mount_32x32_UVC_Module``): its
   size, and the capsule that stands for it;
6. bounding capsules of every part (each contains every vertex of its part: radius = largest
   vertex distance to the segment; one per part by default), printed as the robot file's
   ``collision:`` block;
7. a summary for the docs.

Get the meshes (a clone of https://github.com/TheRobotStudio/SO-ARM100, Apache-2.0)::

    git clone https://github.com/TheRobotStudio/SO-ARM100 /tmp/SO-ARM100
    mkdir -p /tmp/so101 && cd /tmp/SO-ARM100 && git checkout 0c8e2892f2196d97376ee2a4c0844d4b08e137b1
    cp -r Simulation/SO101/. /tmp/so101/
    cp -r --parents Optional/SO101_Wrist_Cam_Hex-Nut_Mount_32x32_UVC_Module /tmp/so101/

(or, from a bare mirror, ``git --git-dir=MIRROR show 0c8e289:Simulation/SO101/<file>`` for
each file that ``git --git-dir=MIRROR ls-tree -r 0c8e289 Simulation/SO101`` lists). Then, from
the repository root::

    python bench/so101_geometry.py [--urdf-dir /tmp/so101] [--voxel 0.0005] [--json out.json]

Takes about a minute on one core (the voxelized hard-stop sweep is most of it). Nothing is
asserted; the figures are copied into ``policies/robots/so101.yaml`` by hand.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from policies.kinematics import joint_frames
from policies.robot import RobotModel, load_robot, matrix_from_rpy

FloatArray = npt.NDArray[np.float64]

URDF_NAME = "so101_new_calib.urdf"
URDF_COMMIT = "0c8e2892f2196d97376ee2a4c0844d4b08e137b1"
CAMERA_DIR = "Optional/SO101_Wrist_Cam_Hex-Nut_Mount_32x32_UVC_Module"
CAMERA_STL = "stl/SO-ARM101_camera_wrist_mount.stl"

HELD_GRIPPER = 0.17
"""The gripper joint's held opening (rad), as the robot file's ``servos.held`` has it."""
JAW_TIP_BAND = 0.002
"""A jaw's tip: its vertices within this distance (m) of its extreme along the tool's z."""
PENETRATION_TOL = 0.0005
"""Depth (m) two meshes may overlap before it counts as contact (mesh tolerance, and the
servo horns that the URDF puts in the parent link while they turn with the child)."""
STOP_STEP = 0.005
"""Joint step (rad) of the hard-stop sweeps."""
SWEEP_LIMIT = 3.0
"""How far (rad) a hard-stop sweep goes each way before it gives up."""


# --------------------------------------------------------------------------------------------
# STL and URDF
# --------------------------------------------------------------------------------------------


def read_stl(path: Path) -> FloatArray:
    """Triangles ``(T, 3, 3)`` (the file's units) of a binary or ASCII STL file."""
    data = path.read_bytes()
    if len(data) >= 84:
        count = int.from_bytes(data[80:84], "little")
        if len(data) == 84 + 50 * count:
            rec = np.dtype([("normal", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
            return np.frombuffer(data, dtype=rec, count=count, offset=84)["v"].astype(np.float64)
    words = data.decode("ascii", errors="replace").split()
    if not words or words[0] != "solid":
        raise ValueError(f"{path}: neither a binary STL (size 84 + 50 n) nor an ASCII one")
    verts = [[float(w) for w in words[i + 1:i + 4]] for i, w in enumerate(words) if w == "vertex"]
    if not verts or len(verts) % 3:
        raise ValueError(f"{path}: ASCII STL with {len(verts)} vertices (not a multiple of 3)")
    return np.array(verts, dtype=np.float64).reshape(-1, 3, 3)


def transform(xyz: Sequence[float], rpy: Sequence[float]) -> FloatArray:
    """``(4, 4)`` of a URDF origin (m, fixed-axis roll-pitch-yaw)."""
    T = np.eye(4)
    T[:3, :3] = matrix_from_rpy(rpy)
    T[:3, 3] = xyz
    return T


def rotation(axis: FloatArray, angle: float) -> FloatArray:
    """``(4, 4)`` turn by ``angle`` (rad) about the unit ``axis``."""
    k = axis / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K
    return T


def apply(T: FloatArray, points: FloatArray) -> FloatArray:
    """Points ``(..., 3)`` mapped by the homogeneous ``T`` ``(4, 4)``."""
    out: FloatArray = points @ T[:3, :3].T + T[:3, 3]
    return out


@dataclass(frozen=True)
class Mesh:
    """One ``<collision>`` (or ``<visual>``) mesh of a link: ``part`` (the STL's name), its
    triangles ``(T, 3, 3)`` and unique vertices ``(V, 3)`` in the link frame (m)."""

    part: str
    triangles: FloatArray
    vertices: FloatArray


@dataclass(frozen=True)
class UrdfJoint:
    name: str
    kind: str
    parent: str
    child: str
    origin: FloatArray
    axis: FloatArray
    lower: float
    upper: float


@dataclass
class Urdf:
    """A URDF's links (their meshes) and joints, read with ``xml.etree``."""

    path: Path
    root: str
    meshes: dict[str, list[Mesh]] = field(default_factory=dict)
    joints: dict[str, UrdfJoint] = field(default_factory=dict)

    @property
    def links(self) -> list[str]:
        return list(self.meshes)

    def parent_joint(self, link: str) -> UrdfJoint | None:
        return next((j for j in self.joints.values() if j.child == link), None)

    def poses(self, q: dict[str, float]) -> dict[str, FloatArray]:
        """Every link's frame ``(4, 4)`` in the root link's frame for joint angles ``q``
        (rad, by joint name; a missing joint is at 0)."""
        out = {self.root: np.eye(4)}
        pending = list(self.joints.values())
        while pending:
            rest = []
            for j in pending:
                if j.parent not in out:
                    rest.append(j)
                    continue
                T = out[j.parent] @ j.origin
                if j.kind in ("revolute", "continuous"):
                    T = T @ rotation(j.axis, q.get(j.name, 0.0))
                out[j.child] = T
            if len(rest) == len(pending):
                raise ValueError(f"{self.path}: joints {[j.name for j in rest]} hang off no link")
            pending = rest
        return out

    def vertices(self, link: str, parts: Iterable[str] | None = None) -> FloatArray:
        """Unique vertices ``(V, 3)`` (m, link frame) of a link's meshes (or of ``parts``)."""
        keep = None if parts is None else set(parts)
        vs = [m.vertices for m in self.meshes[link] if keep is None or m.part in keep]
        return np.concatenate(vs) if vs else np.zeros((0, 3))


def _floats(text: str | None, default: str) -> FloatArray:
    return np.array([float(v) for v in (text or default).split()], dtype=np.float64)


def read_urdf(path: Path) -> Urdf:
    """The links, meshes and joints of a URDF; each link's ``<collision>`` meshes (its
    ``<visual>`` ones where it has none), placed in the link frame and scaled to metres."""
    root = ET.parse(path).getroot()
    meshes: dict[str, list[Mesh]] = {}
    cache: dict[Path, FloatArray] = {}
    for link in root.findall("link"):
        name = link.get("name", "")
        blocks = link.findall("collision") or link.findall("visual")
        out = []
        for block in blocks:
            mesh = block.find("geometry/mesh")
            if mesh is None:
                continue
            file = path.parent / mesh.get("filename", "").removeprefix("package://")
            if file not in cache:
                cache[file] = read_stl(file)
            scale = _floats(mesh.get("scale"), "1 1 1")
            o = block.find("origin")
            T = transform(_floats(None if o is None else o.get("xyz"), "0 0 0"),
                          _floats(None if o is None else o.get("rpy"), "0 0 0"))
            tri = apply(T, cache[file] * scale)
            out.append(Mesh(file.stem, tri, np.unique(tri.reshape(-1, 3), axis=0)))
        meshes[name] = out
    joints = {}
    for j in root.findall("joint"):
        o = j.find("origin")
        lim = j.find("limit")
        parent, child = j.find("parent"), j.find("child")
        assert parent is not None and child is not None
        joints[j.get("name", "")] = UrdfJoint(
            j.get("name", ""), j.get("type", ""), parent.get("link", ""), child.get("link", ""),
            transform(_floats(None if o is None else o.get("xyz"), "0 0 0"),
                      _floats(None if o is None else o.get("rpy"), "0 0 0")),
            _floats(None if j.find("axis") is None else j.find("axis").get("xyz"),  # type: ignore[union-attr]
                    "1 0 0"),
            float(lim.get("lower", "0")) if lim is not None else 0.0,
            float(lim.get("upper", "0")) if lim is not None else 0.0)
    children = {j.child for j in joints.values()}
    roots = [name for name in meshes if name not in children]
    if len(roots) != 1:
        raise ValueError(f"{path}: expected one root link, got {roots}")
    return Urdf(path, roots[0], meshes, joints)


# --------------------------------------------------------------------------------------------
# Solids: a link's meshes voxelized, to tell whether a point lies inside the part
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Solid:
    """A link's parts as an occupancy grid in the link frame: voxel ``(i, j, k)`` (centre
    ``origin + (i, j, k) * pitch``) is inside when ``inside[i, j, k]``, shrunk by ``erosion``
    voxels so that a point inside lies at least that deep in the part."""

    origin: FloatArray
    pitch: float
    inside: npt.NDArray[np.bool_]

    def contains(self, points: FloatArray) -> npt.NDArray[np.bool_]:
        """Which points ``(N, 3)`` (m, link frame) lie inside, ``(N,)``."""
        idx = np.rint((points - self.origin) / self.pitch).astype(np.int64)
        shape = np.array(self.inside.shape)
        ok = np.all((idx >= 0) & (idx < shape), axis=1)
        out = np.zeros(len(points), dtype=bool)
        i = idx[ok]
        out[ok] = self.inside[i[:, 0], i[:, 1], i[:, 2]]
        return out


def _fill_mesh(tri: FloatArray, origin: FloatArray, pitch: float,
               shape: tuple[int, int, int]) -> npt.NDArray[np.bool_]:
    """Inside of one closed mesh by ray parity along z through every voxel column."""
    nx, ny, nz = shape
    # Column rays a hair off the voxel centres, so that no ray runs exactly through a
    # vertex or an edge of a CAD mesh (it would count one crossing twice).
    jitter = pitch * np.array([0.0123457, 0.0345679])
    xy = tri[:, :, :2] - origin[:2] - jitter
    lo = np.clip(np.ceil(xy.min(axis=1) / pitch), 0, [nx, ny]).astype(np.int64)
    hi = np.clip(np.floor(xy.max(axis=1) / pitch), -1, [nx - 1, ny - 1]).astype(np.int64)
    counts = np.zeros((nx, ny, nz + 1), dtype=np.int32)
    span = np.maximum(hi - lo + 1, 0)
    for t in np.flatnonzero(span[:, 0] * span[:, 1]):
        gi, gj = np.meshgrid(np.arange(lo[t, 0], hi[t, 0] + 1), np.arange(lo[t, 1], hi[t, 1] + 1),
                             indexing="ij")
        px, py = gi.ravel() * pitch, gj.ravel() * pitch
        (x0, y0), (x1, y1), (x2, y2) = xy[t]
        det = (y1 - y2) * (x0 - x2) + (x2 - x1) * (y0 - y2)
        if abs(det) < 1e-18:
            continue
        w0 = ((y1 - y2) * (px - x2) + (x2 - x1) * (py - y2)) / det
        w1 = ((y2 - y0) * (px - x2) + (x0 - x2) * (py - y2)) / det
        w2 = 1.0 - w0 - w1
        hit = (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
        if not hit.any():
            continue
        z = w0[hit] * tri[t, 0, 2] + w1[hit] * tri[t, 1, 2] + w2[hit] * tri[t, 2, 2]
        kz = np.clip(np.ceil((z - origin[2]) / pitch), 0, nz).astype(np.int64)
        np.add.at(counts, (gi.ravel()[hit], gj.ravel()[hit], kz), 1)
    out: npt.NDArray[np.bool_] = (np.cumsum(counts, axis=2)[:, :, :nz] % 2) == 1
    return out


def _erode(grid: npt.NDArray[np.bool_], steps: int) -> npt.NDArray[np.bool_]:
    out = grid.copy()
    for _ in range(steps):
        shrunk = out.copy()
        for axis in range(3):
            for shift in (1, -1):
                shrunk &= np.roll(out, shift, axis=axis)
        out = shrunk
        for axis in range(3):  # np.roll wraps: the faces of the grid are outside
            idx = [slice(None)] * 3
            idx[axis] = 0
            out[tuple(idx)] = False
            idx[axis] = -1
            out[tuple(idx)] = False
    return out


def solid_of(meshes: Sequence[Mesh], pitch: float, depth: float) -> Solid:
    """The union of ``meshes`` (each closed) voxelized at ``pitch`` (m), shrunk by ``depth``
    (m, rounded to whole voxels)."""
    verts = np.concatenate([m.vertices for m in meshes])
    origin = verts.min(axis=0) - 2 * pitch
    shape = tuple(int(v) for v in np.ceil((verts.max(axis=0) + 2 * pitch - origin) / pitch) + 1)
    inside = np.zeros(shape, dtype=bool)
    for m in meshes:
        inside |= _fill_mesh(m.triangles, origin, pitch, shape)  # type: ignore[arg-type]
    return Solid(origin, pitch, _erode(inside, round(depth / pitch)))


# --------------------------------------------------------------------------------------------
# Hard stops
# --------------------------------------------------------------------------------------------

HORN_RADIUS = 0.0105
"""The STS3215's horn and idler discs reach 10 mm from the servo axis; the URDF puts them in
the parent link, in the child's pocket, so near the joint axis the two links always overlap."""


@dataclass(frozen=True)
class Stop:
    """Where a joint, swept one way (``direction`` +1 / -1) from zero with the other joints at
    zero, first brings two links across it into contact: by the meshes (``mesh``: the angle
    in rad, ``None`` if free up to :data:`SWEEP_LIMIT`; ``mesh_pair``) and by PyBullet's
    convex hulls (``hull``, ``hull_pair``; pairs whose hulls overlap already at zero are
    ``hull_overlap_at_zero`` and not counted)."""

    joint: str
    direction: int
    urdf_limit: float
    mesh: float | None
    mesh_pair: tuple[str, str] | None
    hull: float | None
    hull_pair: tuple[str, str] | None
    hull_overlap_at_zero: tuple[tuple[str, str], ...]


def descendants(urdf: Urdf, link: str) -> set[str]:
    out = {link}
    grew = True
    while grew:
        grew = False
        for j in urdf.joints.values():
            if j.parent in out and j.child not in out:
                out.add(j.child)
                grew = True
    return out


class Bullet:
    """The URDF in a PyBullet DIRECT client: joints by name, links by name."""

    def __init__(self, path: Path) -> None:
        import pybullet as pb

        self.pb = pb
        self.client = pb.connect(pb.DIRECT)
        self.body = pb.loadURDF(str(path), useFixedBase=True,
                                flags=pb.URDF_USE_SELF_COLLISION, physicsClientId=self.client)
        self.link: dict[str, int] = {}
        self.joint: dict[str, int] = {}
        for j in range(pb.getNumJoints(self.body, physicsClientId=self.client)):
            info = pb.getJointInfo(self.body, j, physicsClientId=self.client)
            self.joint[info[1].decode()] = j
            self.link[info[12].decode()] = j
        base = pb.getBodyInfo(self.body, physicsClientId=self.client)[0].decode()
        self.link[base] = -1

    def set(self, q: dict[str, float]) -> None:
        for name, j in self.joint.items():
            self.pb.resetJointState(self.body, j, q.get(name, 0.0), physicsClientId=self.client)

    def penetration(self, a: str, b: str) -> float:
        """Deepest penetration (m, >= 0) between links ``a`` and ``b`` at the set joints."""
        pts = self.pb.getClosestPoints(self.body, self.body, 0.0, self.link[a], self.link[b],
                                       physicsClientId=self.client)
        return max([0.0] + [-pt[8] for pt in pts])

    def close(self) -> None:
        self.pb.disconnect(physicsClientId=self.client)


class MeshContact:
    """Contact between two links by their meshes: a vertex of one deeper than
    :data:`PENETRATION_TOL` inside the other's solid; near a joint's axis the horn is let be."""

    def __init__(self, urdf: Urdf, pitch: float) -> None:
        self.urdf = urdf
        self.solids = {link: solid_of(ms, pitch, PENETRATION_TOL)
                       for link, ms in urdf.meshes.items() if ms}
        self.verts = {link: urdf.vertices(link) for link in self.solids}

    def count(self, poses: dict[str, FloatArray], a: str, b: str) -> int:
        """Vertices of ``a`` inside ``b`` plus those of ``b`` inside ``a``."""
        joint = next((j for j in self.urdf.joints.values()
                      if {j.parent, j.child} == {a, b} and j.kind == "revolute"), None)
        total = 0
        for x, y in ((a, b), (b, a)):
            pts = apply(np.linalg.inv(poses[y]) @ poses[x], self.verts[x])
            hit = self.solids[y].contains(pts)
            if joint is not None and hit.any():
                # In the child's frame the joint axis runs through the origin along `axis`.
                in_child = pts if y == joint.child else apply(
                    np.linalg.inv(poses[joint.child]) @ poses[y], pts)
                k = joint.axis / np.linalg.norm(joint.axis)
                radial = np.linalg.norm(in_child - np.outer(in_child @ k, k), axis=1)
                hit &= radial > HORN_RADIUS
            total += int(hit.sum())
        return total


def find_stops(urdf: Urdf, contact: MeshContact, bullet: Bullet, joints: Sequence[str],
               held: dict[str, float], coarse: float = 0.01) -> list[Stop]:
    """:class:`Stop` of each joint in ``joints``, both ways; ``held`` fixes other joints."""
    out = []
    for name in joints:
        j = urdf.joints[name]
        moving = descendants(urdf, j.child)
        fixed_side = [lk for lk in contact.solids if lk not in moving]
        pairs = [(a, b) for a in fixed_side for b in contact.solids if b in moving]
        bullet.set(held)
        overlap = tuple(p for p in pairs if bullet.penetration(*p) > PENETRATION_TOL)
        hull_pairs = [p for p in pairs if p not in overlap]

        def mesh_hit(angle: float, name: str = name,
                     pairs: list[tuple[str, str]] = pairs) -> tuple[str, str] | None:
            poses = urdf.poses({**held, name: angle})
            return next((p for p in pairs if contact.count(poses, *p) > 0), None)

        def hull_hit(angle: float, name: str = name,
                     hull_pairs: list[tuple[str, str]] = hull_pairs) -> tuple[str, str] | None:
            bullet.set({**held, name: angle})
            return next((p for p in hull_pairs if bullet.penetration(*p) > PENETRATION_TOL), None)

        for direction in (1, -1):
            limit = j.upper if direction > 0 else j.lower
            found: list[tuple[float | None, tuple[str, str] | None]] = []
            for hit in (mesh_hit, hull_hit):
                found.append(_first(hit, direction, coarse))
            out.append(Stop(name, direction, limit, found[0][0], found[0][1], found[1][0],
                            found[1][1], overlap))
    return out


def _first(hit: Callable[[float], tuple[str, str] | None], direction: int,
           coarse: float) -> tuple[float | None, tuple[str, str] | None]:
    """The first angle (to 1 mrad) from zero going ``direction`` where ``hit`` names a pair."""
    prev = 0.0
    for t in np.arange(coarse, SWEEP_LIMIT + 1e-9, coarse):
        if hit(direction * t) is not None:
            for s in np.arange(prev + 0.001, t + 1e-9, 0.001):
                pair = hit(direction * s)
                if pair is not None:
                    return direction * float(s), pair
            return direction * float(t), hit(direction * t)
        prev = float(t)
    return None, None


# --------------------------------------------------------------------------------------------
# The project's frames against the URDF's links
# --------------------------------------------------------------------------------------------


def urdf_q(model: RobotModel, q: FloatArray, gripper: float = HELD_GRIPPER) -> dict[str, float]:
    """The URDF's joint angles for the project's ``q`` ``(n,)``: by name, the gripper held."""
    return {**dict(zip(model.joint_names, (float(v) for v in q), strict=True)), "gripper": gripper}


@dataclass(frozen=True)
class FrameMatch:
    """Project frame ``frame`` (0 base, ``1..n`` joints, ``n + 1`` tool) is URDF link
    ``link`` times the fixed ``offset`` ``(4, 4)``, to within ``mismatch_m`` (m) and
    ``mismatch_rad`` (rad) over the sampled joint vectors."""

    frame: int
    label: str
    link: str
    offset: FloatArray
    mismatch_m: float
    mismatch_rad: float


def _angle(R: FloatArray) -> float:
    """Rotation angle (rad) of ``R`` ``(3, 3)``; accurate near zero (no arccos)."""
    return float(2.0 * np.arcsin(min(1.0, np.linalg.norm(R - np.eye(3)) / (2.0 * math.sqrt(2.0)))))


def match_frames(urdf: Urdf, model: RobotModel, samples: int, rng: np.random.Generator
                 ) -> list[FrameMatch]:
    """For each project frame the URDF link frame it equals up to a fixed transform (the
    one with the smallest drift over ``samples`` random joint vectors within the limits; among
    equals, the one nearest to it)."""
    qs = rng.uniform(model.lower, model.upper, size=(samples, model.n_joints))
    qs[0] = 0.0
    frames = joint_frames(model, qs)  # (S, n+1, 4, 4): frames 1..n, tool
    eye = np.broadcast_to(np.eye(4), (samples, 1, 4, 4))
    frames = np.concatenate([eye, frames], axis=1)
    poses = [urdf.poses(urdf_q(model, q)) for q in qs]
    labels = ["base", *model.joint_names, "tool"]
    out = []
    for i, label in enumerate(labels):
        found = []
        for link in poses[0]:
            X = np.array([np.linalg.solve(p[link], frames[s, i]) for s, p in enumerate(poses)])
            dm = float(np.max(np.linalg.norm(X[:, :3, 3] - X[0, :3, 3], axis=1)))
            dr = max(_angle(X[0, :3, :3].T @ x[:3, :3]) for x in X)
            size = float(np.linalg.norm(X[0, :3, 3])) + _angle(X[0, :3, :3])
            found.append((dm + dr > 1e-6, dm + dr, size, link, X[0], dm, dr))
        _, _, _, link, X0, dm, dr = min(found, key=lambda f: (f[0], f[1] if f[0] else f[2]))
        out.append(FrameMatch(i, label, link, X0, dm, dr))
    return out


def in_frame(urdf: Urdf, matches: Sequence[FrameMatch], frame: int, link: str,
             points: FloatArray, gripper: float = HELD_GRIPPER) -> FloatArray:
    """``points`` ``(N, 3)`` of URDF ``link`` (its frame) in project frame ``frame``, at the
    joints' zero (the pair's relative pose does not depend on them when ``link`` is rigid on
    the frame, or hangs off it by the gripper joint alone)."""
    poses = urdf.poses({"gripper": gripper})
    T_link_frame = np.linalg.solve(poses[link], poses[matches[frame].link] @ matches[frame].offset)
    return apply(np.linalg.inv(T_link_frame), points)


# --------------------------------------------------------------------------------------------
# Tool point and jaws
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class JawTips:
    """The jaws in the tool frame (m): each jaw's tip (centroid of its vertices within
    :data:`JAW_TIP_BAND` of its extreme along the tool's z), its extreme along z, and the inner
    faces' gap across the tip."""

    fixed_tip: FloatArray
    moving_tip: FloatArray
    fixed_end: float
    moving_end: float
    gap: float

    @property
    def midpoint(self) -> FloatArray:
        out: FloatArray = (self.fixed_tip + self.moving_tip) / 2.0
        return out


def jaw_tips(urdf: Urdf, model: RobotModel, matches: Sequence[FrameMatch],
             fixed_part: str, gripper: float = HELD_GRIPPER) -> JawTips:
    tool = model.n_joints + 1
    fixed = in_frame(urdf, matches, tool, "gripper", urdf.vertices("gripper", [fixed_part]), gripper)
    jaw_link = next(j.child for j in urdf.joints.values() if j.name == "gripper")
    moving = in_frame(urdf, matches, tool, jaw_link, urdf.vertices(jaw_link), gripper)

    def tip(v: FloatArray) -> tuple[FloatArray, float]:
        end = float(v[:, 2].max())
        out: FloatArray = v[v[:, 2] > end - JAW_TIP_BAND].mean(axis=0)
        return out, end

    (ft, fe), (mt, me) = tip(fixed), tip(moving)
    # Inner faces over the last centimetre of the jaws: the fixed jaw's face toward the moving
    # jaw and the moving jaw's face toward the fixed one, along the line between the tips.
    u = (mt - ft) * np.array([1.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    near_f = fixed[fixed[:, 2] > fe - 0.01] @ u
    near_m = moving[moving[:, 2] > me - 0.01] @ u
    return JawTips(ft, mt, fe, me, float(near_m.min() - near_f.max()))


# --------------------------------------------------------------------------------------------
# Bounding capsules
# --------------------------------------------------------------------------------------------

ROUND = 1e-4
"""The YAML's resolution (m): endpoints rounded to it, radii rounded up and then checked."""


@dataclass(frozen=True)
class Fit:
    """A capsule ``a -> b`` of ``radius`` (m) in its frame, containing every point it was
    fitted to."""

    a: FloatArray
    b: FloatArray
    radius: float

    @property
    def volume(self) -> float:
        return math.pi * self.radius**2 * float(np.linalg.norm(self.b - self.a)) + \
            4.0 / 3.0 * math.pi * self.radius**3


def point_segment_distances(p: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    """Distances ``(N,)`` of points ``(N, 3)`` to the segment ``a -> b``."""
    d = b - a
    dd = float(d @ d)
    t = np.clip((p - a) @ d / dd, 0.0, 1.0) if dd > 0 else np.zeros(len(p))
    out: FloatArray = np.linalg.norm(p - a - t[:, None] * d, axis=1)
    return out


def _circle_centre(xy: FloatArray, iters: int = 200) -> FloatArray:
    """Near the centre of the smallest circle around 2-D points (Badoiu-Clarkson)."""
    c = (xy.min(axis=0) + xy.max(axis=0)) / 2.0
    for k in range(1, iters + 1):
        far = xy[np.argmax(np.einsum("ij,ij->i", xy - c, xy - c))]
        c = c + (far - c) / (k + 1)
    return c


def _capsule_along(p: FloatArray, u: FloatArray, centre: FloatArray | None = None) -> Fit:
    """The smallest-volume capsule around ``p`` whose axis runs along unit ``u`` (through the
    smallest circle of the points seen along ``u``, or through ``centre``)."""
    e1 = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    xy = np.stack([p @ e1, p @ e2], axis=1)
    c = _circle_centre(xy) if centre is None else centre
    d2 = np.einsum("ij,ij->i", xy - c, xy - c)
    t = p @ u
    r0 = math.sqrt(float(d2.max()))
    best: Fit | None = None
    for r in r0 * np.linspace(1.0, 1.8, 33):
        h = np.sqrt(np.maximum(r * r - d2, 0.0))
        t0, t1 = float(np.min(t + h)), float(np.max(t - h))
        base = c[0] * e1 + c[1] * e2
        if t0 > t1:  # a sphere does it
            t0 = t1 = (t0 + t1) / 2.0
        fit = Fit(base + t0 * u, base + t1 * u, 0.0)
        fit = Fit(fit.a, fit.b, float(point_segment_distances(p, fit.a, fit.b).max()))
        if best is None or fit.volume < best.volume:
            best = fit
    assert best is not None
    return best


def _principal_axis(p: FloatArray) -> FloatArray:
    w, v = np.linalg.eigh(np.cov((p - p.mean(axis=0)).T))
    out: FloatArray = v[:, np.argmax(w)]
    return out


def fit_capsule(p: FloatArray, rng: np.random.Generator, refine: int = 80) -> Fit:
    """A tight capsule containing every point of ``p`` ``(N, 3)``: along the principal axis,
    then the axis turned by a shrinking random search for less volume."""
    u = _principal_axis(p)
    best = _capsule_along(p, u)
    step = 0.3
    for _ in range(refine):
        cand = u + step * rng.normal(size=3)
        cand /= np.linalg.norm(cand)
        fit = _capsule_along(p, cand)
        if fit.volume < best.volume:
            best, u = fit, cand
        else:
            step = max(step * 0.93, 0.005)
    return best


def _slabs(tri: FloatArray, u: FloatArray, cuts: Sequence[float]) -> list[FloatArray]:
    """The vertices of the triangles that reach into each slab between ``cuts`` along ``u``:
    a triangle across a cut is in both slabs, so the capsules' union holds every triangle
    (each lies whole in one capsule) and therefore the solid they bound."""
    t = tri @ u  # (T, 3)
    lo, hi = t.min(axis=1), t.max(axis=1)
    edges = [-np.inf, *cuts, np.inf]
    out = []
    for k in range(len(edges) - 1):
        keep = (hi >= edges[k]) & (lo <= edges[k + 1])
        out.append(np.unique(tri[keep].reshape(-1, 3), axis=0))
    return out


def fit_capsules(tri: FloatArray, max_count: int, rng: np.random.Generator,
                 gain: float = 0.8, sample: int = 4000) -> list[Fit]:
    """1..``max_count`` capsules around the triangles ``(T, 3, 3)``, the mesh cut into slabs
    across its principal axis; one more capsule only when it brings the total volume under
    ``gain`` times that of one fewer. The cuts are searched on a subsample of the vertices;
    the capsules are then fitted to every vertex of their slab."""
    verts = np.unique(tri.reshape(-1, 3), axis=0)
    u = _principal_axis(verts)
    t = verts @ u
    qs = np.quantile(t, np.linspace(0.08, 0.92, 15))

    def quick(cuts: Sequence[float]) -> float:
        total = 0.0
        for part in _slabs(tri, u, cuts):
            if len(part) > sample:
                part = part[rng.choice(len(part), sample, replace=False)]
            total += _capsule_along(part, _principal_axis(part) if len(part) > 3 else u).volume
        return total

    best_cuts: list[float] = []
    best_vol = quick([])
    for count in range(2, max_count + 1):
        options = [[float(c)] for c in qs] if count == 2 else \
            [[float(a), float(b)] for i, a in enumerate(qs) for b in qs[i + 2:]]
        vols = [quick(c) for c in options]
        k = int(np.argmin(vols))
        if vols[k] < gain * best_vol:
            best_cuts, best_vol = options[k], vols[k]
        else:
            break
    return [fit_capsule(part, rng) for part in _slabs(tri, u, best_cuts)]


def rounded(fit: Fit, points: FloatArray) -> Fit:
    """``fit`` at the YAML's resolution: the endpoints rounded, the radius rounded up and grown
    by the most the rounding moved the axis, then, if need be, until every one of ``points``
    (those ``fit`` was made to hold) is inside."""
    a = np.round(fit.a / ROUND) * ROUND
    b = np.round(fit.b / ROUND) * ROUND
    moved = max(float(np.linalg.norm(a - fit.a)), float(np.linalg.norm(b - fit.b)))
    r = math.ceil((fit.radius + moved) / ROUND) * ROUND
    if len(points):
        inside = point_segment_distances(points, fit.a, fit.b) <= fit.radius + 1e-12
        need = float(point_segment_distances(points[inside], a, b).max(initial=0.0))
        while r < need:
            r += ROUND
    return Fit(a, b, round(r, 6))


def box_volume(points: FloatArray) -> float:
    """Volume (m^3) of the box around ``points`` along their principal axes."""
    _, v = np.linalg.eigh(np.cov((points - points.mean(axis=0)).T))
    local = points @ v
    return float(np.prod(local.max(axis=0) - local.min(axis=0)))


# --------------------------------------------------------------------------------------------
# The wrist camera mount
# --------------------------------------------------------------------------------------------

CAMERA_MODULE = 0.032
"""The 32 x 32 mm UVC camera board the mount carries (m)."""


def camera_capsule(mount: FloatArray, tips: JawTips) -> Fit:
    """A capsule in the tool frame standing for the wrist camera and its mount.

    The repository publishes the mount's mesh in its print orientation, with no placement on the
    arm. It screws into the two hex-nut recesses on the fixed jaw's outer face, the camera board
    looking along the jaws: the capsule lies along the tool's z on the side of the fixed jaw
    away from the moving one, as long as the mount's longest side and as thick as the mount's
    depth plus the board."""
    ext = np.sort(mount.max(axis=0) - mount.min(axis=0))  # (3,) smallest .. largest, m
    outward = tips.fixed_tip - tips.moving_tip
    outward[2] = 0.0
    outward /= np.linalg.norm(outward)
    radius = max(ext[1], CAMERA_MODULE) / 2.0
    # The mount's back on the jaw's outer face, 15 mm from it; the capsule runs along the
    # jaw from the wrist servo's end over the mount's longest side.
    centre_off = tips.fixed_tip[:2] + outward[:2] * (0.015 + radius)
    z1 = tips.fixed_end - 0.02 - radius
    z0 = z1 - max(ext[2] - 2 * radius, 0.0)
    a = np.array([centre_off[0], centre_off[1], z0])
    b = np.array([centre_off[0], centre_off[1], z1])
    return Fit(a, b, float(radius))


# --------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------


def _fmt(v: FloatArray) -> str:
    """A vector as the robot file writes it: 4 decimals, trailing zeros dropped."""
    return "[" + ", ".join(f"{x:.4f}".rstrip("0").rstrip(".") or "0" for x in v) + "]"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--urdf-dir", type=Path, default=Path("/tmp/so101"))
    ap.add_argument("--stops", action="store_true", help="sweep the hard stops (slow)")
    ap.add_argument("--voxel", type=float, default=0.0005)
    ap.add_argument("--capsules", type=int, default=1,
                    help="most capsules per part (1, as so101.yaml: a capsule around the whole "
                         "mesh holds its convex hull, which pybullet collides; more are tighter "
                         "but their union misses the hull between them)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    urdf = read_urdf(args.urdf_dir / URDF_NAME)
    model = load_robot("so101")
    rng = np.random.default_rng(0)
    out: dict[str, Any] = {"urdf": URDF_NAME, "commit": URDF_COMMIT}

    print("1. frames: project frame = URDF link x fixed offset")
    matches = match_frames(urdf, model, 200, rng)
    for m in matches:
        print(f"   {m.label:14s} = {m.link:22s} offset {_fmt(m.offset[:3, 3])} m, "
              f"drift {m.mismatch_m * 1e3:.4f} mm / {math.degrees(m.mismatch_rad):.5f} deg")
    out["frames"] = {m.label: {"link": m.link, "drift_mm": m.mismatch_m * 1e3} for m in matches}

    print("2. table plane")
    base = urdf.vertices(urdf.root)
    lowest = float(base[:, 2].min())
    part = min(urdf.meshes[urdf.root], key=lambda ms: float(ms.vertices[:, 2].min())).part
    print(f"   lowest point of the base link's meshes: z = {lowest * 1e3:.2f} mm ({part})")
    out["table_height_m"] = lowest

    print("3. tool point (tool frame, m)")
    fixed_part = "wrist_roll_follower_so101_v1"
    tips = jaw_tips(urdf, model, matches, fixed_part)
    offset = tips.midpoint
    print(f"   fixed jaw tip   {_fmt(tips.fixed_tip)}  (its end at z = {tips.fixed_end * 1e3:.1f} mm)")
    print(f"   moving jaw tip  {_fmt(tips.moving_tip)}  (its end at z = {tips.moving_end * 1e3:.1f} mm)")
    print(f"   jaws' midpoint  {_fmt(offset)}  ({np.linalg.norm(offset - tips.fixed_tip) * 1e3:.1f} mm "
          f"from the fixed jaw's tip), gap {tips.gap * 1e3:.1f} mm at {HELD_GRIPPER} rad")
    base_offset = np.array(model.tool_point.offset)
    print(f"   current tool point: {model.tool_point.name!r}, offset {_fmt(base_offset)} from the "
          "`tool:` frame (the URDF's gripperframe); as offsets from that frame:")
    print(f"     fixed jaw's end {_fmt(np.array([*tips.fixed_tip[:2], tips.fixed_end]) + base_offset)}, "
          f"jaws' midpoint {_fmt(np.array([*offset[:2], tips.fixed_end]) + base_offset)}")
    out["tool"] = {"fixed_tip": tips.fixed_tip.tolist(), "moving_tip": tips.moving_tip.tolist(),
                   "midpoint": offset.tolist(), "gap_m": tips.gap}

    if args.stops:
        print(f"4. hard stops (voxel {args.voxel * 1e3:.1f} mm; the other joints at zero)")
        contact = MeshContact(urdf, args.voxel)
        bullet = Bullet(urdf.path)
        stops = find_stops(urdf, contact, bullet, ["shoulder_lift", "elbow_flex", "wrist_flex"],
                           {"gripper": HELD_GRIPPER})
        bullet.close()
        for s in stops:
            def show(a: float | None, p: tuple[str, str] | None) -> str:
                return "free" if a is None else f"{a:+.3f} rad ({p[0]} / {p[1]})" if p else f"{a:+.3f}"
            print(f"   {s.joint:14s} {'+' if s.direction > 0 else '-'}: URDF limit {s.urdf_limit:+.3f}, "
                  f"meshes {show(s.mesh, s.mesh_pair)}, hulls {show(s.hull, s.hull_pair)}")
        out["stops"] = [{"joint": s.joint, "direction": s.direction, "urdf": s.urdf_limit,
                         "mesh": s.mesh, "hull": s.hull} for s in stops]

    print("5. wrist camera mount")
    mount = read_stl(args.urdf_dir / CAMERA_DIR / CAMERA_STL).reshape(-1, 3) / 1000.0
    ext = mount.max(axis=0) - mount.min(axis=0)
    cam = rounded(camera_capsule(mount, tips), np.zeros((0, 3)))
    print(f"   mount {ext[0] * 1e3:.1f} x {ext[1] * 1e3:.1f} x {ext[2] * 1e3:.1f} mm; capsule "
          f"{_fmt(cam.a)} -> {_fmt(cam.b)} r {cam.radius * 1e3:.1f} mm (tool frame)")

    print(f"6. bounding capsules (each holds every vertex of its part), {time.perf_counter() - t0:.0f} s")
    frame_of_link = {}
    for m in matches[:-1]:
        frame_of_link.setdefault(m.link, m.frame)
    jaw_link = urdf.joints["gripper"].child
    lines = []
    total_box = total_caps = 0.0
    n = model.n_joints
    for link, meshes in urdf.meshes.items():
        if not meshes:
            continue
        frame = frame_of_link.get(link, n if link in ("gripper", jaw_link) else None)
        if frame is None:
            print(f"   {link}: no project frame carries it; skipped")
            continue
        label = "base" if frame == 0 else model.joint_names[frame - 1]
        for mesh in meshes:
            if frame == n:  # the tool link's parts, in frame n (the tool is rigid on it)
                poses = urdf.poses({"gripper": HELD_GRIPPER})
                T = np.linalg.solve(poses[matches[n].link] @ matches[n].offset, poses[link])
            else:
                T = np.linalg.inv(matches[frame].offset)
            tri = apply(T, mesh.triangles)
            verts = np.unique(tri.reshape(-1, 3), axis=0)
            fits = [rounded(f, verts) for f in fit_capsules(tri, args.capsules, rng)]
            total_box += box_volume(verts)
            for k, f in enumerate(fits):
                total_caps += f.volume
                name = mesh.part if len(fits) == 1 else f"{mesh.part} {k + 1}"
                lines.append(f"  - {{link: {label}, name: {name}, a: {_fmt(f.a)}, b: {_fmt(f.b)}, "
                             f"radius: {f.radius:.4f}}}")
    F0 = joint_frames(model, np.zeros(n))
    T_tool = np.linalg.solve(F0[n - 1], F0[n])  # the tool frame in frame n
    ca, cb = apply(T_tool, np.stack([cam.a, cam.b]))
    lines.append(f"  - {{link: {model.joint_names[-1]}, name: wrist camera, a: {_fmt(ca)}, "
                 f"b: {_fmt(cb)}, radius: {cam.radius:.4f}}}")
    print(f"   capsules {total_caps * 1e6:.0f} cm^3 against the parts' boxes {total_box * 1e6:.0f} cm^3")
    print("collision:")
    print("\n".join(lines))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    print(f"done in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
