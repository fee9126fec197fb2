"""URDF generated from a robot's modified D-H model, for PyBullet.

Link ``link_i`` carries D-H frame ``i``; joint ``joint_i`` places it in frame ``i-1`` with the
fixed transform ``Rx(alpha_{i-1}) Tx(a_{i-1}) Tz(d_i) Rz(theta0_i)`` and turns about its z axis.
The tool row becomes a fixed joint to ``tool``, so the URDF link frame of ``tool`` is exactly
``fk(model, q)``. Each link gets a cylinder (collision, visual and inertia) from its origin to
the next frame's origin, with the mass of the cylinder at ``geometry.density`` plus one servo.
"""

from __future__ import annotations

import math
from xml.sax.saxutils import quoteattr

import numpy as np

from policies.kinematics import TOOL_TIP_RADIUS, FloatArray, euler_from_matrix
from policies.robot import DHRow, RobotModel


def _row_transform(row: DHRow) -> FloatArray:
    ca, sa = math.cos(row.alpha), math.sin(row.alpha)
    ct, st = math.cos(row.theta), math.sin(row.theta)
    return np.array([
        [ct, -st, 0.0, row.a],
        [st * ca, ct * ca, -sa, -sa * row.d],
        [st * sa, ct * sa, ca, ca * row.d],
        [0.0, 0.0, 0.0, 1.0],
    ])


def _origin(T: FloatArray) -> str:
    # URDF rpy is fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll), our Euler order.
    yaw, pitch, roll = euler_from_matrix(T[:3, :3])
    x, y, z = T[:3, 3]
    return f'<origin xyz="{x:.9g} {y:.9g} {z:.9g}" rpy="{roll:.9g} {pitch:.9g} {yaw:.9g}"/>'


def _segment(start: FloatArray, end: FloatArray, radius: float, density: float,
             extra_mass: float) -> str:
    """Collision, visual and inertial blocks of a cylinder from ``start`` to ``end`` (link frame)."""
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
        f"<collision>{origin}{shape}</collision>"
    )


def urdf_from_model(model: RobotModel) -> str:
    """URDF text for ``model``: ``base_link``, ``link_1..link_n`` (revolute), ``tool`` (fixed)."""
    geo = model.geometry
    rows = (*model.dh, model.tool)
    transforms = [_row_transform(r) for r in rows]
    parts = [f"<?xml version=\"1.0\"?>\n<robot name={quoteattr(model.name)}>",
             '<material name="grey"><color rgba="0.6 0.6 0.65 1"/></material>']
    # Base link: a column from the table to the first joint frame.
    parts.append('<link name="base_link">'
                 + _segment(np.zeros(3), transforms[0][:3, 3], geo.link_radius * 1.3,
                            geo.density, geo.servo_mass) + "</link>")
    parent = "base_link"
    for i, joint in enumerate(model.joints):
        child = f"link_{i + 1}"
        nxt = transforms[i + 1][:3, 3]
        parts.append(f'<link name="{child}">'
                     + _segment(np.zeros(3), nxt, geo.link_radius, geo.density, geo.servo_mass)
                     + "</link>")
        parts.append(
            f'<joint name={quoteattr(joint.name)} type="revolute">'
            f'<parent link="{parent}"/><child link="{child}"/>{_origin(transforms[i])}'
            f'<axis xyz="0 0 1"/>'
            f'<limit lower="{joint.lower:.9g}" upper="{joint.upper:.9g}" '
            f'effort="{joint.max_effort:.6g}" velocity="{joint.max_speed:.6g}"/>'
            f'<dynamics damping="0.01" friction="0.0"/></joint>'
        )
        parent = child
    tip = geo.link_radius * TOOL_TIP_RADIUS
    parts.append('<link name="tool">'
                 + _segment(np.zeros(3), np.zeros(3), tip, geo.density, 0.0) + "</link>")
    parts.append(f'<joint name="tool_fixed" type="fixed"><parent link="{parent}"/>'
                 f'<child link="tool"/>{_origin(transforms[-1])}</joint>')
    parts.append("</robot>\n")
    return "\n".join(parts)
