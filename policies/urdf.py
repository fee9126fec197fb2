"""URDF for PyBullet generated from a robot model, and a serial chain read from a URDF.

:func:`urdf_from_model`: link ``link_i`` carries joint frame ``i``. For a D-H robot joint
``joint_i`` places it in frame ``i-1`` with the fixed transform
``Rx(alpha_{i-1}) Tx(a_{i-1}) Tz(d_i) Rz(theta0_i)`` and turns about its z axis; for a chain
robot (read from a URDF) with the joint's own origin and axis. The tool row becomes a fixed
joint to ``tool``, so the URDF link frame of ``tool`` is exactly ``fk(model, q)``. Each link
gets simple shapes, never meshes: a cylinder (visual and inertia) from its origin to the next
frame's origin, with the mass of the cylinder at ``geometry.density`` plus one servo, and as
collision shapes the robot's capsules (:func:`policies.collision.capsules_of`), so the
simulator's contacts are those the safety filter checks.

:func:`chain_from_urdf`: the joints of a URDF from a base link to a tool link, fixed joints
folded into the origin of the next joint (or into the tool), as a robot file's ``urdf``
section reads them.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from xml.sax.saxutils import quoteattr

import numpy as np

from policies.collision import capsules_of
from policies.kinematics import TOOL_TIP_RADIUS, FloatArray, euler_from_matrix
from policies.robot import (
    Capsule,
    Chain,
    ChainJoint,
    DHRow,
    Origin,
    RobotModel,
    RobotModelError,
    unit_axis,
)


class UrdfError(ValueError):
    """A URDF that does not give a serial chain; the message names the link or joint."""


def _row_transform(row: DHRow) -> FloatArray:
    ca, sa = math.cos(row.alpha), math.sin(row.alpha)
    ct, st = math.cos(row.theta), math.sin(row.theta)
    return np.array([
        [ct, -st, 0.0, row.a],
        [st * ca, ct * ca, -sa, -sa * row.d],
        [st * sa, ct * sa, ca, ca * row.d],
        [0.0, 0.0, 0.0, 1.0],
    ])


def _origin(T: FloatArray, digits: int = 9) -> str:
    # URDF rpy is fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll), our Euler order.
    yaw, pitch, roll = euler_from_matrix(T[:3, :3])
    x, y, z = T[:3, 3]
    f = f".{digits}g"
    return (f'<origin xyz="{x:{f}} {y:{f}} {z:{f}}" '
            f'rpy="{roll:{f}} {pitch:{f}} {yaw:{f}}"/>')


def _segment(start: FloatArray, end: FloatArray, radius: float, density: float,
             extra_mass: float) -> str:
    """Visual and inertial blocks of a cylinder from ``start`` to ``end`` (link frame)."""
    vec = end - start
    length = float(np.linalg.norm(vec))
    if length < 1e-4:
        # A joint with no offset to the next one: a sphere standing for the servo body.
        mass = extra_mass + density * 4.0 / 3.0 * math.pi * radius**3
        inertia = 0.4 * mass * radius**2
        shape = f'<geometry><sphere radius="{radius:.6g}"/></geometry>'
        origin = '<origin xyz="0 0 0" rpy="0 0 0"/>'
        ixx = iyy = izz = inertia
    else:
        z = vec / length
        # Rotation taking +z to the segment direction.
        pitch = math.atan2(math.hypot(z[0], z[1]), z[2])
        yaw = math.atan2(z[1], z[0])
        mid = (start + end) / 2.0
        origin = f'<origin xyz="{mid[0]:.9g} {mid[1]:.9g} {mid[2]:.9g}" rpy="0 {pitch:.9g} {yaw:.9g}"/>'
        mass = extra_mass + density * math.pi * radius**2 * length
        izz = 0.5 * mass * radius**2
        ixx = iyy = mass * (3.0 * radius**2 + length**2) / 12.0
        shape = f'<geometry><cylinder radius="{radius:.6g}" length="{length:.6g}"/></geometry>'
    return (
        f"<inertial>{origin}<mass value=\"{mass:.6g}\"/>"
        f'<inertia ixx="{ixx:.6g}" ixy="0" ixz="0" iyy="{iyy:.6g}" iyz="0" izz="{izz:.6g}"/>'
        f"</inertial>"
        f"<visual>{origin}{shape}<material name=\"grey\"/></visual>"
    )


def _capsule_collision(capsule: Capsule) -> str:
    """A collision block of one capsule (link frame): PyBullet's capsule lies along its z."""
    a, b = np.array(capsule.a), np.array(capsule.b)
    vec = b - a
    length = float(np.linalg.norm(vec))
    r = capsule.radius
    if length < 1e-6:
        return (f'<collision><origin xyz="{a[0]:.9g} {a[1]:.9g} {a[2]:.9g}" rpy="0 0 0"/>'
                f'<geometry><sphere radius="{r:.9g}"/></geometry></collision>')
    z = vec / length
    pitch = math.atan2(math.hypot(z[0], z[1]), z[2])
    yaw = math.atan2(z[1], z[0])
    mid = (a + b) / 2.0
    return (f'<collision><origin xyz="{mid[0]:.9g} {mid[1]:.9g} {mid[2]:.9g}" '
            f'rpy="0 {pitch:.9g} {yaw:.9g}"/>'
            f'<geometry><capsule radius="{r:.9g}" length="{length:.9g}"/></geometry></collision>')


def _collisions(capsules: tuple[Capsule, ...], frame: int) -> str:
    return "".join(_capsule_collision(c) for c in capsules if c.frame == frame)


def urdf_from_model(model: RobotModel, digits: int | None = None) -> str:
    """URDF text for ``model``: ``base_link``, ``link_1..link_n`` (revolute), ``tool`` (fixed).

    ``digits``: significant digits of the joint origins; default 9 for a D-H robot (the text
    PyBullet has always been given) and 17 for a chain robot (its origins round-trip exactly).
    """
    if digits is None:
        digits = 9 if model.chain is None else 17
    geo = model.geometry
    axes = ["0 0 1"] * model.n_joints
    if model.chain is None:
        transforms = [_row_transform(r) for r in (*model.dh, model.tool)]
    else:
        fixed, axis = model.chain_arrays()
        transforms = list(fixed)
        axes = [" ".join(f"{v:.12g}" for v in u) for u in axis]
    parts = [f"<?xml version=\"1.0\"?>\n<robot name={quoteattr(model.name)}>",
             '<material name="grey"><color rgba="0.6 0.6 0.65 1"/></material>']
    # Base link: a column from the table to the first joint frame.
    capsules = capsules_of(model)
    parts.append('<link name="base_link">'
                 + _segment(np.zeros(3), transforms[0][:3, 3], geo.link_radius * 1.3,
                            geo.density, geo.servo_mass) + _collisions(capsules, 0) + "</link>")
    parent = "base_link"
    for i, joint in enumerate(model.joints):
        child = f"link_{i + 1}"
        nxt = transforms[i + 1][:3, 3]
        parts.append(f'<link name="{child}">'
                     + _segment(np.zeros(3), nxt, geo.link_radius, geo.density, geo.servo_mass)
                     + _collisions(capsules, i + 1) + "</link>")
        parts.append(
            f'<joint name={quoteattr(joint.name)} type="revolute">'
            f'<parent link="{parent}"/><child link="{child}"/>{_origin(transforms[i], digits)}'
            f'<axis xyz="{axes[i]}"/>'
            f'<limit lower="{joint.lower:.9g}" upper="{joint.upper:.9g}" '
            f'effort="{joint.max_effort:.6g}" velocity="{joint.max_speed:.6g}"/>'
            f'<dynamics damping="0.01" friction="0.0"/></joint>'
        )
        parent = child
    tip = geo.link_radius * TOOL_TIP_RADIUS
    parts.append('<link name="tool">'
                 + _segment(np.zeros(3), np.zeros(3), tip, geo.density, 0.0) + "</link>")
    parts.append(f'<joint name="tool_fixed" type="fixed"><parent link="{parent}"/>'
                 f'<child link="tool"/>{_origin(transforms[-1], digits)}</joint>')
    parts.append("</robot>\n")
    return "\n".join(parts)


def _floats(text: str | None, where: str, default: str) -> FloatArray:
    parts = (text if text is not None else default).split()
    try:
        values = np.array([float(v) for v in parts], dtype=np.float64)
    except ValueError as err:
        raise UrdfError(f"{where}: expected 3 numbers, got {text!r}") from err
    if values.shape != (3,) or not np.all(np.isfinite(values)):
        raise UrdfError(f"{where}: expected 3 finite numbers, got {text!r}")
    return values


def _joint_origin(joint: ET.Element, where: str) -> FloatArray:
    el = joint.find("origin")
    T = np.eye(4)
    if el is None:
        return T
    xyz = _floats(el.get("xyz"), f"{where} origin xyz", "0 0 0")
    rpy = _floats(el.get("rpy"), f"{where} origin rpy", "0 0 0")
    return Origin((float(xyz[0]), float(xyz[1]), float(xyz[2])),
                  (float(rpy[0]), float(rpy[1]), float(rpy[2]))).matrix()


def chain_from_urdf(text: str, base_link: str, tool_link: str, *,
                    source: str = "<urdf>") -> Chain:
    """The serial chain of URDF ``text`` from ``base_link`` to ``tool_link``.

    Revolute and continuous joints become :class:`~policies.robot.ChainJoint` entries (their
    origin, with the fixed joints since the previous one folded in, and their unit axis; a
    missing axis is the URDF's default ``1 0 0``); the fixed joints after the last one become
    the tool origin. Links off the path (a gripper's jaw) are ignored. Joint limits stay in the
    robot file. Raises :class:`UrdfError` for a malformed URDF, an unknown link, a path that
    does not lead from ``base_link`` to ``tool_link``, or a joint type a serial revolute chain
    cannot hold (prismatic, floating, planar), naming it.

    The text is parsed with :mod:`xml.etree.ElementTree`: fine for a robot description one
    chose to load, not for untrusted input.
    """
    try:
        root = ET.fromstring(text)
    except ET.ParseError as err:
        raise UrdfError(f"{source}: not valid XML: {err}") from err
    if root.tag != "robot":
        raise UrdfError(f"{source}: the root element is <{root.tag}>, a URDF's is <robot>")
    links = {el.get("name") for el in root.findall("link")}
    for name, what in ((base_link, "base link"), (tool_link, "tool link")):
        if name not in links:
            raise UrdfError(f"{source}: no link {name!r} (the {what}); links: "
                            f"{sorted(n for n in links if n)}")
    parent_joint: dict[str, ET.Element] = {}
    for joint in root.findall("joint"):
        child = joint.find("child")
        if child is not None and child.get("link"):
            parent_joint[str(child.get("link"))] = joint
    path: list[ET.Element] = []
    link = tool_link
    while link != base_link:
        up = parent_joint.get(link)
        if up is None:
            raise UrdfError(f"{source}: link {tool_link!r} does not descend from {base_link!r} "
                            f"(link {link!r} has no parent joint)")
        path.append(up)
        parent = up.find("parent")
        link = str(parent.get("link")) if parent is not None else ""
        if len(path) > len(parent_joint):
            raise UrdfError(f"{source}: the joints form a loop above link {tool_link!r}")
    path.reverse()
    joints: list[ChainJoint] = []
    pending = np.eye(4)  # fixed joints since the last revolute one
    for joint in path:
        name = str(joint.get("name"))
        kind = joint.get("type")
        where = f"{source}: joint {name!r}"
        origin = pending @ _joint_origin(joint, where)
        if kind == "fixed":
            pending = origin
            continue
        if kind not in ("revolute", "continuous"):
            raise UrdfError(f"{where} is {kind!r}; a reach chain holds revolute, continuous "
                            "and fixed joints only")
        axis_el = joint.find("axis")
        axis = _floats(axis_el.get("xyz") if axis_el is not None else None, f"{where} axis",
                       "1 0 0")
        try:
            unit = unit_axis(axis.tolist(), f"{where} axis")
        except RobotModelError as err:
            raise UrdfError(str(err)) from err
        joints.append(ChainJoint(name, Origin.from_matrix(origin), unit))
        pending = np.eye(4)
    if not joints:
        raise UrdfError(f"{source}: no revolute joint between {base_link!r} and {tool_link!r}")
    return Chain(tuple(joints), (Origin.from_matrix(pending),),
                 f"{source}: {base_link} -> {tool_link}")
