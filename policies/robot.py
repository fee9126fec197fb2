"""The robot file: data classes of a robot model, its YAML loader and the validation that
names the bad field (``dh[2].a``, ``servos.wrist.direction``).

A robot file (``policies/robots/*.yaml``, format ``fkdrl-robot/1``) holds the kinematics,
joint limits and speeds, the home pose, the table height, the workspace, the target-pose rule,
link geometry and the servo map. Angles may be written in degrees and lengths in millimetres
(``units``); they are converted once, here, to radians and metres. The math on a model is
:mod:`policies.kinematics`.

The kinematics are one of three sections:

* ``dh``: the modified (Craig) D-H table, one row per joint, and the ``tool`` row;
* ``chain``: a serial chain as a URDF describes it, one entry per revolute joint
  (``joint`` name, ``xyz`` and ``rpy`` of its origin in the previous joint's frame, its
  ``axis``), and ``tool``: the fixed origin (or list of origins, applied in order) from the
  last joint's frame to the tool frame. The numbers are the URDF's, in its units: metres and
  radians whatever ``units`` says, ``rpy`` fixed-axis roll-pitch-yaw
  (``R = Rz(yaw) Ry(pitch) Rx(roll)``), so they can be copied from a URDF as they stand;
* ``urdf``: ``{file, base_link, tool_link}``, the same chain read from a URDF file (a path
  relative to the robot file) at load time: the joints from ``base_link`` to ``tool_link``,
  fixed joints folded into the next origin (:func:`policies.urdf.chain_from_urdf`); an
  optional ``tool`` adds origins after ``tool_link``. The robot's :attr:`RobotModel.sha256`
  then covers the URDF text too.

A chain robot's joint ``i`` turns its frame about ``axis_i`` by ``q_i`` after the fixed origin:
``T_{i-1,i}(q_i) = T(origin_i) R(axis_i, q_i)``, the URDF's own convention, so joint zero is
where the URDF has it.

A robot file may also name servos that the reach does not move but that must hold still on
the bus (``servos.held``: a gripper at a set opening): their id, and the angle they hold.

A robot file written by a calibration (``calibration.kinematics_id``) is a full robot file with the
source robot's name plus a ``derived_from`` entry: the source robot and the sha256 of its text
(required), and informational provenance (``by``, ``data``, ``samples``, ``date``,
``residual_mm``). Its own :attr:`RobotModel.sha256` is, as for every file, the hash of its text.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import yaml

from firmware_protocol import dynamixel, feetech, lx

FloatArray = npt.NDArray[np.float64]

ROBOT_FORMAT = "fkdrl-robot/1"


class RobotModelError(ValueError):
    """A robot description is malformed; the message names the offending field."""


@dataclass(frozen=True)
class DHRow:
    """One modified D-H row: ``alpha`` (rad) and ``a`` (m) of the previous frame, ``d`` (m), and
    a constant ``theta`` offset (rad) added to the joint angle."""

    alpha: float
    a: float
    d: float
    theta: float = 0.0


def matrix_from_rpy(rpy: Sequence[float]) -> FloatArray:
    """The URDF's rotation of ``rpy = (roll, pitch, yaw)`` (rad): ``Rz(yaw) Ry(pitch) Rx(roll)``,
    ``(3, 3)``."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def rpy_from_matrix(R: FloatArray) -> tuple[float, float, float]:
    """``(roll, pitch, yaw)`` (rad) of a rotation ``(3, 3)``, the inverse of
    :func:`matrix_from_rpy` (at ``pitch = +-pi/2`` roll is 0)."""
    cp = math.hypot(float(R[0, 0]), float(R[1, 0]))
    pitch = math.atan2(-float(R[2, 0]), cp)
    if cp < 1e-12:
        return 0.0, pitch, math.atan2(-float(R[0, 1]), float(R[1, 1]))
    return (math.atan2(float(R[2, 1]), float(R[2, 2])), pitch,
            math.atan2(float(R[1, 0]), float(R[0, 0])))


@dataclass(frozen=True)
class Origin:
    """A fixed transform as a URDF ``<origin>`` writes it: ``xyz`` (m) and ``rpy`` (rad)."""

    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def matrix(self) -> FloatArray:
        """The homogeneous transform ``(4, 4)``."""
        T = np.eye(4)
        T[:3, :3] = matrix_from_rpy(self.rpy)
        T[:3, 3] = self.xyz
        return T

    @classmethod
    def from_matrix(cls, T: FloatArray) -> Origin:
        x, y, z = (float(v) for v in T[:3, 3])
        return cls((x, y, z), rpy_from_matrix(T[:3, :3]))


@dataclass(frozen=True)
class ChainJoint:
    """One revolute joint of a serial chain: its URDF ``name``, the fixed ``origin`` of its
    frame in the previous joint's frame (fixed joints before it folded in), and its unit
    rotation ``axis`` in its own frame."""

    name: str
    origin: Origin
    axis: tuple[float, float, float]


@dataclass(frozen=True)
class Chain:
    """A robot's kinematics as a serial chain read from a URDF: the joints in order, the fixed
    ``tool`` origins from the last joint's frame to the tool frame (applied in order), and
    where it was read from (``source``: the URDF and its links, for messages)."""

    joints: tuple[ChainJoint, ...]
    tool: tuple[Origin, ...]
    source: str = ""

    def tool_matrix(self) -> FloatArray:
        """The tool origins folded into one transform ``(4, 4)``."""
        T = np.eye(4)
        for o in self.tool:
            T = T @ o.matrix()
        return T


@dataclass(frozen=True)
class HeldServo:
    """A servo on the bus that the reach does not move (a gripper): its ``name``, ``id`` and
    the ``angle`` (rad, its joint's convention: ``direction * (ticks - zero_ticks)`` turned
    into radians) it holds, within ``[lower, upper]`` (rad)."""

    name: str
    id: int
    angle: float
    lower: float
    upper: float
    direction: int
    zero_ticks: int


@dataclass(frozen=True)
class JointSpec:
    """Limits of one revolute joint: radians, rad/s and N m."""

    name: str
    lower: float
    upper: float
    max_speed: float
    max_effort: float


@dataclass(frozen=True)
class ServoSpec:
    """Where a joint's servo sits on the bus and how its ticks map to the joint angle.

    ``joint_angle = direction * (ticks - zero_ticks) * 2 pi / ticks_per_rev``.
    """

    joint: str
    id: int
    family: str
    model: str
    ticks_per_rev: int
    direction: int
    zero_ticks: int


@dataclass(frozen=True)
class TargetRule:
    """How a block pose on the table becomes the target tool pose handed to a policy.

    ``top_down``: tool z axis pointing at the table, heading along the block's yaw (a square
    block's four headings folded into the quarter turn around ``heading_offset``, rad: the one
    that keeps a wrist camera beside the jaws off the arm).
    ``toward_block``: heading ``atan2(y, x)``, pitch interpolated from ``pitch_table``
    (radial distance in m -> pitch in rad), and the fixed ``roll`` (rad) that the arm's
    geometry imposes (for arm4, whose pitch joints are parallel, 90 degrees).
    The tool tip is placed ``tip_height`` metres above the table.
    """

    rule: Literal["top_down", "toward_block"]
    tip_height: float
    pitch_table: tuple[tuple[float, float], ...] = ()
    roll: float = 0.0
    heading_offset: float = 0.0


@dataclass(frozen=True)
class Workspace:
    """Axis-aligned rectangle on the table, in the base frame (metres)."""

    x: tuple[float, float]
    y: tuple[float, float]


@dataclass(frozen=True)
class Geometry:
    """Simple link shapes used for the generated URDF (metres, kg/m^3, kg).

    ``finger_length`` and ``finger_radius``: the tool's finger, the last part of the tool link,
    a capsule whose round end is the tool point (:mod:`policies.collision`); by default a
    third of the link radius, over a third of the tool link's length."""

    link_radius: float
    density: float
    servo_mass: float
    finger_length: float = 0.0
    finger_radius: float = 0.0


@dataclass(frozen=True)
class Capsule:
    """A collision body: the segment ``a -> b`` (``(3,)``, m, in the frame of link ``frame``:
    0 the base, ``i`` joint ``i``'s frame) swept by a sphere of ``radius`` (m)."""

    name: str
    frame: int
    a: tuple[float, float, float]
    b: tuple[float, float, float]
    radius: float


@dataclass(frozen=True)
class ToolPoint:
    """The point of the tool the task places at the target: its ``name`` (what on the arm it
    is), and its ``offset`` ``(3,)`` (m) in the frame the ``tool`` origins end at. The robot's
    tool frame is that frame moved by ``offset`` (same axes)."""

    name: str = "tool frame origin"
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class DerivedFrom:
    """The robot a derived robot file (e.g. a kinematically calibrated copy) was made from: its
    ``robot`` name and the ``sha256`` of its file text. The file's other provenance entries are
    informational and not kept here."""

    robot: str
    sha256: str


@dataclass(frozen=True)
class RobotModel:
    """A robot description: kinematics, limits, workspace, target rule and servo map.

    The kinematics are a modified D-H table (``dh`` and ``tool``) or, when ``chain`` is set,
    a serial chain read from a URDF; a chain robot has ``dh == ()`` and a ``tool`` row of
    zeros that nothing reads (:attr:`kinematics` says which, :meth:`dh_arrays` refuses a chain
    robot). ``held``: servos that hold still (module docstring).
    """

    name: str
    description: str
    dh: tuple[DHRow, ...]
    tool: DHRow
    joints: tuple[JointSpec, ...]
    home: tuple[float, ...]
    table_height: float
    workspace: Workspace
    block_size: float
    target: TargetRule
    geometry: Geometry
    servos: tuple[ServoSpec, ...]
    source: str
    sha256: str
    derived_from: DerivedFrom | None = None
    chain: Chain | None = None
    held: tuple[HeldServo, ...] = ()
    collision: tuple[Capsule, ...] = ()
    """The file's ``collision:`` capsules; empty: derived from ``geometry`` (:mod:`policies.collision`)."""
    sources: tuple[tuple[str, str], ...] = ()
    """The file's ``sources:``: where a section's values come from, ``(section, text)``."""
    tool_point: ToolPoint = ToolPoint()
    """The file's ``tool_point:`` (already folded into the kinematics' tool frame)."""
    _alpha: FloatArray = field(repr=False, compare=False, default_factory=lambda: np.zeros(0))
    _a: FloatArray = field(repr=False, compare=False, default_factory=lambda: np.zeros(0))
    _d: FloatArray = field(repr=False, compare=False, default_factory=lambda: np.zeros(0))
    _theta: FloatArray = field(repr=False, compare=False, default_factory=lambda: np.zeros(0))
    _fixed: FloatArray = field(repr=False, compare=False, default_factory=lambda: np.zeros(0))
    _axis: FloatArray = field(repr=False, compare=False, default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        if self.chain is not None:
            fixed = [j.origin.matrix() for j in self.chain.joints] + [self.chain.tool_matrix()]
            object.__setattr__(self, "_fixed", np.array(fixed, dtype=np.float64))
            object.__setattr__(self, "_axis", np.array([j.axis for j in self.chain.joints],
                                                       dtype=np.float64).reshape(-1, 3))
            return
        rows = (*self.dh, self.tool)
        object.__setattr__(self, "_alpha", np.array([r.alpha for r in rows], dtype=np.float64))
        object.__setattr__(self, "_a", np.array([r.a for r in rows], dtype=np.float64))
        object.__setattr__(self, "_d", np.array([r.d for r in rows], dtype=np.float64))
        object.__setattr__(self, "_theta", np.array([r.theta for r in rows], dtype=np.float64))

    @property
    def n_joints(self) -> int:
        return len(self.joints)

    @property
    def kinematics(self) -> Literal["dh", "urdf"]:
        """``"dh"``: a modified D-H table; ``"urdf"``: a serial chain read from a URDF."""
        return "dh" if self.chain is None else "urdf"

    @property
    def reach(self) -> float:
        """Upper bound (m) on the distance of any frame from the base: the sum of the D-H
        lengths ``|a|`` and ``|d|``, or of a chain's origin offsets."""
        if self.chain is None:
            return float(np.sum(np.abs(self._a)) + np.sum(np.abs(self._d)))
        offsets = [o.xyz for o in (*(j.origin for j in self.chain.joints), *self.chain.tool)]
        return float(np.sum(np.linalg.norm(np.array(offsets, dtype=np.float64), axis=-1)))

    def chain_arrays(self) -> tuple[FloatArray, FloatArray]:
        """A chain robot's fixed origins ``(n+1, 4, 4)`` (the n joints', then the folded tool
        origin) and joint axes ``(n, 3)``. Raises :class:`RobotModelError` for a D-H robot."""
        if self.chain is None:
            raise RobotModelError(f"robot {self.name!r} is a D-H table, not a URDF chain")
        return self._fixed.copy(), self._axis.copy()

    def with_link_errors(self, da: Sequence[float], dd: Sequence[float]) -> RobotModel:
        """This model with its link lengths off by ``da`` and ``dd`` (m, ``(n+1,)`` each:
        one per joint row plus the tool row), as :class:`policies.realism.Realism` draws
        them. D-H: ``a += da``, ``d += dd`` per row. Chain: each joint's origin moves
        ``da`` along its own offset and ``dd`` along the joint's axis; the tool row's first
        origin likewise, ``dd`` along its z. ``source`` and ``sha256`` are kept (the caller
        says what the copy is)."""
        n = self.n_joints
        if len(da) != n + 1 or len(dd) != n + 1:
            raise ValueError(f"link errors need {n + 1} values each for {self.name}, "
                             f"got {len(da)} and {len(dd)}")
        if self.chain is None:
            rows = [DHRow(r.alpha, r.a + ea, r.d + ed, r.theta)
                    for r, ea, ed in zip((*self.dh, self.tool), da, dd, strict=True)]
            return replace(self, dh=tuple(rows[:n]), tool=rows[n])

        def moved(origin: Origin, ea: float, ed: float, axis: Sequence[float]) -> Origin:
            xyz = np.array(origin.xyz, dtype=np.float64)
            length = float(np.linalg.norm(xyz))
            along = xyz / length if length > 0 else np.zeros(3)
            shifted = xyz + ea * along + ed * (matrix_from_rpy(origin.rpy) @ np.asarray(axis))
            x, y, z = (float(v) for v in shifted)
            return Origin((x, y, z), origin.rpy)

        joints = tuple(replace(j, origin=moved(j.origin, float(ea), float(ed), j.axis))
                       for j, ea, ed in zip(self.chain.joints, da[:n], dd[:n], strict=True))
        tool = self.chain.tool
        if tool:
            tool = (moved(tool[0], float(da[n]), float(dd[n]), (0.0, 0.0, 1.0)), *tool[1:])
        return replace(self, chain=replace(self.chain, joints=joints, tool=tool))

    def is_or_corrects(self, sha256: str) -> bool:
        """This robot file is the one whose text hashes to ``sha256``, or a corrected copy of
        it (``derived_from``, e.g. a kinematic identification): the same arm, so a policy or
        calibration made for that file holds for this one."""
        return bool(sha256) and (self.sha256 == sha256 or (
            self.derived_from is not None and self.derived_from.sha256 == sha256))

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @property
    def lower(self) -> FloatArray:
        """Lower joint limits, shape ``(n,)``, radians."""
        return np.array([j.lower for j in self.joints], dtype=np.float64)

    @property
    def upper(self) -> FloatArray:
        """Upper joint limits, shape ``(n,)``, radians."""
        return np.array([j.upper for j in self.joints], dtype=np.float64)

    @property
    def max_speed(self) -> FloatArray:
        """Joint speed limits, shape ``(n,)``, rad/s."""
        return np.array([j.max_speed for j in self.joints], dtype=np.float64)

    @property
    def home_q(self) -> FloatArray:
        """Home pose, shape ``(n,)``, radians."""
        return np.array(self.home, dtype=np.float64)

    def dh_arrays(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``(alpha, a, d, theta_offset)`` of the n joint rows plus the tool row, each ``(n+1,)``.

        Raises :class:`RobotModelError` for a chain robot (it has no D-H table)."""
        if self.chain is not None:
            raise RobotModelError(f"robot {self.name!r} is a URDF chain ({self.chain.source}); "
                                  "it has no D-H table")
        return self._alpha.copy(), self._a.copy(), self._d.copy(), self._theta.copy()


# --------------------------------------------------------------------------------------------
# Loading and validation
# --------------------------------------------------------------------------------------------

_TOP_KEYS = {
    "format", "name", "description", "units", "dh", "chain", "urdf", "tool", "joints", "home",
    "table_height", "workspace", "block", "target", "geometry", "servos", "derived_from",
    "collision", "sources", "tool_point",
}
_REQUIRED_TOP = {"format", "name", "units", "joints", "home", "workspace"}
_KINEMATICS_KEYS = ("dh", "chain", "urdf")
"""The sections that can describe a robot's kinematics; a robot file has exactly one."""
_ANGLE_UNITS = {"deg": math.pi / 180.0, "rad": 1.0}
_LENGTH_UNITS = {"m": 1.0, "mm": 1e-3}


def builtin_robots() -> list[str]:
    """Names of the robot files shipped in ``policies/robots``."""
    folder = resources.files("policies") / "robots"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".yaml"))


def load_robot(name_or_path: str | Path) -> RobotModel:
    """Load a built-in robot by name (``"arm4"``) or a robot YAML file by path.

    Raises :class:`RobotModelError` naming the bad field for any malformed description.
    """
    text: str
    source: str
    base_dir: Path | None = None
    candidate = Path(name_or_path)
    if str(name_or_path) in builtin_robots():
        res = resources.files("policies") / "robots" / f"{name_or_path}.yaml"
        text = res.read_text(encoding="utf-8")
        source = f"builtin:{name_or_path}"
    elif candidate.suffix in (".yaml", ".yml") or candidate.exists():
        if not candidate.exists():
            raise RobotModelError(f"robot file {str(candidate)!r} does not exist")
        if not candidate.is_file():
            raise RobotModelError(f"robot file {str(candidate)!r} is not a regular file")
        try:
            text = candidate.read_text(encoding="utf-8")
        except UnicodeDecodeError as err:
            raise RobotModelError(f"robot file {str(candidate)!r} is not a text (UTF-8) file: "
                                  f"byte {err.start} is 0x{err.object[err.start]:02x}") from err
        except OSError as err:
            raise RobotModelError(f"robot file {str(candidate)!r} cannot be read: "
                                  f"{err.strerror or err}") from err
        source = str(candidate.resolve())
        base_dir = candidate.resolve().parent
    else:
        raise RobotModelError(
            f"unknown robot {repr(str(name_or_path))[:60]}: expected one of {builtin_robots()} "
            "or a path to a robot .yaml file"
        )
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise RobotModelError(f"{source}: not valid YAML: {err}") from err
    except RecursionError as err:  # the pure-Python parser recurses per level of nesting
        raise RobotModelError(f"{source}: nested too deep to be a robot file") from err
    except ValueError as err:  # YAML builds an int of more than 4,300 digits with int()
        raise RobotModelError(f"{source}: holds a number too long to read") from err
    if not isinstance(data, Mapping):
        raise RobotModelError(f"{source}: not a robot file (expected a YAML mapping of fields, "
                              f"got {type(data).__name__})")
    return robot_from_dict(data, source=source, sha256=hashlib.sha256(text.encode()).hexdigest(),
                           base_dir=base_dir)


def _field(data: Mapping[str, Any], key: str, where: str) -> Any:
    if key not in data:
        raise RobotModelError(f"{where}: missing field '{key}'")
    return data[key]


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise RobotModelError(f"{where}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise RobotModelError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def _check_keys(data: Any, allowed: set[str], required: set[str], where: str) -> Mapping[str, Any]:
    if not isinstance(data, Mapping):
        raise RobotModelError(f"{where}: expected a mapping, got {type(data).__name__}")
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise RobotModelError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(allowed)}")
    missing = sorted(required - set(data))
    if missing:
        raise RobotModelError(f"{where}: missing field(s) {missing}")
    return data


def _dh_row(data: Any, where: str, deg: float, m: float, with_theta: bool) -> DHRow:
    keys = {"alpha", "a", "d", "theta"}
    row = _check_keys(data, keys, {"alpha", "a", "d"} | ({"theta"} if with_theta else set()), where)
    return DHRow(
        alpha=_number(row["alpha"], f"{where}.alpha") * deg,
        a=_number(row["a"], f"{where}.a") * m,
        d=_number(row["d"], f"{where}.d") * m,
        theta=_number(row.get("theta", 0.0), f"{where}.theta") * deg,
    )


def _pair(value: Any, where: str, scale: float = 1.0) -> tuple[float, float]:
    if not isinstance(value, Sequence) or isinstance(value, str) or len(value) != 2:
        raise RobotModelError(f"{where}: expected [min, max], got {value!r}")
    lo, hi = (_number(v, f"{where}[{i}]") * scale for i, v in enumerate(value))
    if lo > hi:
        raise RobotModelError(f"{where}: min {lo:g} > max {hi:g}")
    return lo, hi


def robot_from_dict(data: Any, *, source: str = "<dict>", sha256: str = "",
                    base_dir: str | Path | None = None) -> RobotModel:
    """Validate a parsed robot description and build the :class:`RobotModel` (SI units).

    ``base_dir``: where a ``urdf.file`` given as a relative path is looked for (the robot
    file's folder; default the working directory)."""
    top = _check_keys(data, _TOP_KEYS, _REQUIRED_TOP, source)
    given = [k for k in _KINEMATICS_KEYS if k in top]
    if not given:
        raise RobotModelError(f"{source}: missing field(s) ['dh'] (the kinematics: a 'dh' table, "
                              "a 'chain' from a URDF, or a 'urdf' file to read it from)")
    if len(given) > 1:
        raise RobotModelError(f"{source}: {given} both describe the kinematics; keep one")
    if given[0] == "dh" and "tool" not in top:
        raise RobotModelError(f"{source}: missing field(s) ['tool']")
    if top["format"] != ROBOT_FORMAT:
        raise RobotModelError(
            f"{source}: format is {top['format']!r}, this version reads {ROBOT_FORMAT!r}"
        )
    name = top["name"]
    if not isinstance(name, str) or not name:
        raise RobotModelError(f"{source}: 'name' must be a non-empty string")
    units = _check_keys(top["units"], {"angle", "length"}, {"angle", "length"}, f"{source}: units")
    if units["angle"] not in _ANGLE_UNITS:
        raise RobotModelError(
            f"{source}: units.angle is {units['angle']!r}; use one of {sorted(_ANGLE_UNITS)}"
        )
    if units["length"] not in _LENGTH_UNITS:
        raise RobotModelError(
            f"{source}: units.length is {units['length']!r}; use one of {sorted(_LENGTH_UNITS)}"
        )
    deg = _ANGLE_UNITS[units["angle"]]
    m = _LENGTH_UNITS[units["length"]]

    chain: Chain | None = None
    dh: tuple[DHRow, ...] = ()
    tool = DHRow(0.0, 0.0, 0.0, 0.0)
    if given[0] == "dh":
        dh_data = top["dh"]
        if not isinstance(dh_data, list) or not dh_data:
            raise RobotModelError(f"{source}: 'dh' must be a non-empty list of rows")
        dh = tuple(_dh_row(r, f"{source}: dh[{i}]", deg, m, False) for i, r in enumerate(dh_data))
        tool = _dh_row(top["tool"], f"{source}: tool", deg, m, True)
        n, what = len(dh), f"'dh' has {len(dh)} rows"
    elif given[0] == "chain":
        if "tool" not in top:
            raise RobotModelError(f"{source}: missing field(s) ['tool'] (the origin of the tool "
                                  "frame in the last joint's frame)")
        chain = _chain(top["chain"], top["tool"], source)
        n, what = len(chain.joints), f"'chain' has {len(chain.joints)} joints"
    else:
        chain, urdf_sha = _urdf_chain(top["urdf"], top.get("tool"), source, base_dir)
        if sha256:
            sha256 = hashlib.sha256((sha256 + urdf_sha).encode()).hexdigest()
        n, what = len(chain.joints), f"the URDF chain {chain.source} has {len(chain.joints)} joints"

    joints_data = top["joints"]
    if not isinstance(joints_data, list):
        raise RobotModelError(f"{source}: 'joints' must be a list")
    if len(joints_data) != n:
        raise RobotModelError(f"{source}: 'joints' has {len(joints_data)} entries but {what}")
    joints = []
    for i, j in enumerate(joints_data):
        where = f"{source}: joints[{i}]"
        jd = _check_keys(j, {"name", "lower", "upper", "max_speed", "max_effort"},
                         {"name", "lower", "upper", "max_speed", "max_effort"}, where)
        lo, hi = _pair([jd["lower"], jd["upper"]], f"{where}.lower/upper", deg)
        speed = _number(jd["max_speed"], f"{where}.max_speed") * deg
        effort = _number(jd["max_effort"], f"{where}.max_effort")
        if speed <= 0 or effort <= 0:
            raise RobotModelError(f"{where}: max_speed and max_effort must be positive")
        joints.append(JointSpec(str(jd["name"]), lo, hi, speed, effort))
    names = [j.name for j in joints]
    if len(set(names)) != n:
        raise RobotModelError(f"{source}: joint names must be unique, got {names}")
    if chain is not None:
        chain_names = [j.name for j in chain.joints]
        if names != chain_names:
            raise RobotModelError(f"{source}: 'joints' names {names} must be the chain's joints "
                                  f"in order, {chain_names}")

    home_data = top["home"]
    if not isinstance(home_data, list) or len(home_data) != n:
        raise RobotModelError(f"{source}: 'home' must list {n} joint angles")
    home = tuple(_number(v, f"{source}: home[{i}]") * deg for i, v in enumerate(home_data))
    for i, (q, jnt) in enumerate(zip(home, joints, strict=True)):
        if not jnt.lower <= q <= jnt.upper:
            raise RobotModelError(f"{source}: home[{i}] = {q:.4f} rad is outside joint '{jnt.name}' limits")

    ws = _check_keys(top["workspace"], {"x", "y"}, {"x", "y"}, f"{source}: workspace")
    workspace = Workspace(_pair(ws["x"], f"{source}: workspace.x", m),
                          _pair(ws["y"], f"{source}: workspace.y", m))
    table_height = _number(top.get("table_height", 0.0), f"{source}: table_height") * m
    block = _check_keys(top.get("block", {"size": 0.03}), {"size"}, {"size"}, f"{source}: block")
    block_size = _number(block["size"], f"{source}: block.size") * m
    if block_size <= 0:
        raise RobotModelError(f"{source}: block.size must be positive")

    target = _target_rule(top.get("target", {"rule": "top_down", "tip_height": block_size}),
                          f"{source}: target", deg, m)
    geo = _check_keys(top.get("geometry", {"link_radius": 0.02, "density": 1200, "servo_mass": 0.1}),
                      {"link_radius", "density", "servo_mass", "finger"},
                      {"link_radius", "density", "servo_mass"}, f"{source}: geometry")
    finger = _check_keys(geo.get("finger", {"length": 0, "radius": 0}), {"length", "radius"},
                         {"length", "radius"}, f"{source}: geometry.finger")
    geometry = Geometry(_number(geo["link_radius"], f"{source}: geometry.link_radius") * m,
                        _number(geo["density"], f"{source}: geometry.density"),
                        _number(geo["servo_mass"], f"{source}: geometry.servo_mass"),
                        _number(finger["length"], f"{source}: geometry.finger.length") * m,
                        _number(finger["radius"], f"{source}: geometry.finger.radius") * m)
    for key, value, ok in (("link_radius", geometry.link_radius, geometry.link_radius > 0),
                           ("density", geometry.density, geometry.density > 0),
                           ("servo_mass", geometry.servo_mass, geometry.servo_mass >= 0),
                           ("finger.length", geometry.finger_length, geometry.finger_length >= 0),
                           ("finger.radius", geometry.finger_radius, geometry.finger_radius >= 0)):
        if not ok:
            bound = ">= 0" if key in ("servo_mass", "finger.length", "finger.radius") else "positive"
            raise RobotModelError(f"{source}: geometry.{key} must be {bound}, got {value:g}")
    collision = _collision(top.get("collision", []), names, f"{source}: collision", m)
    tool_point = _tool_point(top.get("tool_point", {}), f"{source}: tool_point", m)
    if tool_point.offset != (0.0, 0.0, 0.0):
        ox, oy, oz = tool_point.offset
        if chain is not None:
            chain = replace(chain, tool=(*chain.tool, Origin((ox, oy, oz), (0.0, 0.0, 0.0))))
        elif ox or oy:
            raise RobotModelError(f"{source}: tool_point.offset {list(tool_point.offset)}: a D-H "
                                  "robot's tool point moves along the tool's z only ([0, 0, d])")
        else:
            tool = replace(tool, d=tool.d + oz)
    sources = _sources(top.get("sources", {}), f"{source}: sources")
    servos, held = _servo_map(top.get("servos", {}), names, f"{source}: servos", deg)
    derived = (_derived_from(top["derived_from"], f"{source}: derived_from")
               if "derived_from" in top else None)
    return RobotModel(
        name=name, description=str(top.get("description", "")), dh=dh, tool=tool,
        joints=tuple(joints), home=home, table_height=table_height, workspace=workspace,
        block_size=block_size, target=target, geometry=geometry, servos=servos,
        source=source, sha256=sha256, derived_from=derived, chain=chain, held=held,
        collision=collision, sources=sources, tool_point=tool_point,
    )


def _collision(data: Any, joint_names: Sequence[str], where: str, m: float) -> tuple[Capsule, ...]:
    """``collision:``: capsules ``{link, a, b, radius[, name]}``; ``link`` is ``base`` or the
    joint whose frame carries the capsule; ``a``, ``b`` and ``radius`` in the file's length unit."""
    if not isinstance(data, list):
        raise RobotModelError(f"{where}: expected a list of capsules {{link, a, b, radius}}")
    out = []
    for k, item in enumerate(data):
        at = f"{where}[{k}]"
        d = _check_keys(item, {"link", "a", "b", "radius", "name"}, {"link", "a", "b", "radius"}, at)
        link = d["link"]
        if link == "base":
            frame = 0
        elif link in joint_names:
            frame = list(joint_names).index(link) + 1
        else:
            raise RobotModelError(f"{at}.link: {link!r} is neither 'base' nor a joint "
                                  f"({', '.join(joint_names)})")
        a = tuple(v * m for v in _vector(d["a"], f"{at}.a"))
        b = tuple(v * m for v in _vector(d["b"], f"{at}.b"))
        radius = _number(d["radius"], f"{at}.radius") * m
        if not radius > 0:
            raise RobotModelError(f"{at}.radius must be positive, got {radius:g}")
        name = str(d.get("name", f"capsule {k}"))
        out.append(Capsule(name, frame, a, b, radius))  # type: ignore[arg-type]
    return tuple(out)


def _tool_point(data: Any, where: str, m: float) -> ToolPoint:
    """``tool_point:``: ``{name, offset}``, the offset (file length unit) in the tool frame."""
    d = _check_keys(data, {"name", "offset"}, set(), where)
    offset = tuple(v * m for v in _vector(d.get("offset", [0, 0, 0]), f"{where}.offset"))
    return ToolPoint(str(d.get("name", ToolPoint.name)), offset)  # type: ignore[arg-type]


def _sources(data: Any, where: str) -> tuple[tuple[str, str], ...]:
    """``sources:``: a mapping from a section of the file to where its values come from."""
    if not isinstance(data, dict):
        raise RobotModelError(f"{where}: expected a mapping of section: text")
    out = []
    for key, text in data.items():
        if key not in _TOP_KEYS:
            raise RobotModelError(f"{where}: {key!r} is not a section of a robot file")
        if not isinstance(text, str):
            raise RobotModelError(f"{where}.{key}: expected text, got {type(text).__name__}")
        out.append((str(key), text))
    return tuple(out)


def _vector(value: Any, where: str) -> tuple[float, float, float]:
    if not isinstance(value, Sequence) or isinstance(value, str) or len(value) != 3:
        raise RobotModelError(f"{where}: expected [x, y, z], got {value!r}")
    x, y, z = (_number(v, f"{where}[{i}]") for i, v in enumerate(value))
    return x, y, z


def _origin_entry(data: Any, where: str, extra: frozenset[str] = frozenset()) -> Origin:
    od = _check_keys(data, {"xyz", "rpy", *extra}, {"xyz"}, where)
    return Origin(_vector(od["xyz"], f"{where}.xyz"), _vector(od.get("rpy", [0, 0, 0]), f"{where}.rpy"))


def _tool_origins(data: Any, where: str) -> tuple[Origin, ...]:
    """``tool``: one ``{xyz, rpy}`` origin or a list of them (fixed joints, folded in order);
    ``link`` may name the URDF link it ends at."""
    items = data if isinstance(data, list) else [data]
    if not items:
        raise RobotModelError(f"{where}: expected an origin {{xyz, rpy}} or a list of them")
    return tuple(_origin_entry(o, f"{where}[{i}]" if isinstance(data, list) else where,
                               frozenset({"link"}))
                 for i, o in enumerate(items))


def unit_axis(value: Any, where: str) -> tuple[float, float, float]:
    """A joint axis ``[x, y, z]`` scaled to unit length (a zero axis is refused)."""
    axis = np.array(_vector(value, where))
    norm = float(np.linalg.norm(axis))
    if norm < 1e-9:
        raise RobotModelError(f"{where}: a revolute joint needs a non-zero axis, got {value!r}")
    x, y, z = (float(v) for v in axis / norm)
    return x, y, z


def _chain(data: Any, tool: Any, source: str) -> Chain:
    if not isinstance(data, list) or not data:
        raise RobotModelError(f"{source}: 'chain' must be a non-empty list of joints")
    joints = []
    for i, entry in enumerate(data):
        where = f"{source}: chain[{i}]"
        jd = _check_keys(entry, {"joint", "xyz", "rpy", "axis"}, {"joint", "xyz", "axis"}, where)
        if not isinstance(jd["joint"], str) or not jd["joint"]:
            raise RobotModelError(f"{where}.joint must be a non-empty string, got {jd['joint']!r}")
        origin = _origin_entry({k: v for k, v in jd.items() if k in ("xyz", "rpy")}, where)
        joints.append(ChainJoint(jd["joint"], origin, unit_axis(jd["axis"], f"{where}.axis")))
    return Chain(tuple(joints), _tool_origins(tool, f"{source}: tool"), f"{source}: chain")


def _urdf_chain(data: Any, tool: Any, source: str,
                base_dir: str | Path | None) -> tuple[Chain, str]:
    """The chain of a robot file's ``urdf`` section and the sha256 of the URDF text."""
    from policies.urdf import UrdfError, chain_from_urdf  # policies.urdf imports this module

    ud = _check_keys(data, {"file", "base_link", "tool_link"}, {"file", "base_link", "tool_link"},
                     f"{source}: urdf")
    for key in ("file", "base_link", "tool_link"):
        if not isinstance(ud[key], str) or not ud[key]:
            raise RobotModelError(f"{source}: urdf.{key} must be a non-empty string, "
                                  f"got {ud[key]!r}")
    path = Path(ud["file"])
    if not path.is_absolute():
        path = Path(base_dir or ".") / path
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise RobotModelError(f"{source}: urdf.file {str(path)!r} cannot be read: {err}") from err
    try:
        chain = chain_from_urdf(text, ud["base_link"], ud["tool_link"], source=str(path))
    except UrdfError as err:
        raise RobotModelError(f"{source}: urdf: {err}") from err
    if tool is not None:
        chain = replace(chain, tool=(*chain.tool, *_tool_origins(tool, f"{source}: tool")))
    return chain, hashlib.sha256(text.encode()).hexdigest()


_SHA256_HEX = frozenset("0123456789abcdef")


def _derived_from(data: Any, where: str) -> DerivedFrom:
    dd = _check_keys(data, {"robot", "sha256", "by", "data", "samples", "date", "residual_mm"},
                     {"robot", "sha256"}, where)
    robot, digest = dd["robot"], dd["sha256"]
    if not isinstance(robot, str) or not robot:
        raise RobotModelError(f"{where}.robot must be a non-empty string, got {robot!r}")
    if not isinstance(digest, str) or len(digest) != 64 or not set(digest) <= _SHA256_HEX:
        raise RobotModelError(f"{where}.sha256 must be 64 lowercase hex digits, got {digest!r}")
    for key in ("by", "data", "date"):
        if key in dd and not isinstance(dd[key], str):
            raise RobotModelError(f"{where}.{key} must be a string, got {dd[key]!r}")
    samples = dd.get("samples", 1)
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise RobotModelError(f"{where}.samples must be a positive integer, got {samples!r}")
    if "residual_mm" in dd and not isinstance(dd["residual_mm"], Mapping):
        raise RobotModelError(f"{where}.residual_mm must be a mapping, got {dd['residual_mm']!r}")
    return DerivedFrom(robot, digest)


def _target_rule(data: Any, where: str, deg: float, m: float) -> TargetRule:
    td = _check_keys(data, {"rule", "tip_height", "pitch_table", "roll", "heading_offset"},
                     {"rule", "tip_height"},
                     where)
    rule = td["rule"]
    if rule not in ("top_down", "toward_block"):
        raise RobotModelError(f"{where}.rule is {rule!r}; use 'top_down' or 'toward_block'")
    table: list[tuple[float, float]] = []
    if rule == "toward_block":
        raw = td.get("pitch_table")
        if not isinstance(raw, list) or len(raw) < 1:
            raise RobotModelError(f"{where}.pitch_table: 'toward_block' needs [[r, pitch], ...]")
        for i, entry in enumerate(raw):
            if not isinstance(entry, list) or len(entry) != 2:
                raise RobotModelError(f"{where}.pitch_table[{i}]: expected [radius, pitch]")
            r = _number(entry[0], f"{where}.pitch_table[{i}][0]") * m
            p = _number(entry[1], f"{where}.pitch_table[{i}][1]") * deg
            table.append((r, p))
        radii = [r for r, _ in table]
        if radii != sorted(radii):
            raise RobotModelError(f"{where}.pitch_table: radii must increase")
    if "heading_offset" in td and rule != "top_down":
        raise RobotModelError(f"{where}.heading_offset: only the 'top_down' rule has a free heading")
    return TargetRule(rule, _number(td["tip_height"], f"{where}.tip_height") * m, tuple(table),
                      _number(td.get("roll", 0.0), f"{where}.roll") * deg,
                      _number(td.get("heading_offset", 0.0), f"{where}.heading_offset") * deg)


SERVO_ID_MAX: Mapping[str, int] = {
    "feetech": feetech.MAX_SERVO_ID,
    "scs": feetech.MAX_SERVO_ID,
    "dynamixel": dynamixel.MAX_SERVO_ID,
    "lx": lx.MAX_SERVO_ID,
}
"""Servo families a servo map may name, and the highest unicast id of each (the rest of the
id byte is broadcast or reserved: Feetech and LX 0..253, Dynamixel 2.0 0..252)."""

SERVO_FIELDS = ("joint", "id", "family", "model", "ticks_per_rev", "direction", "zero_ticks")
"""The fields of one servo map entry (:class:`ServoSpec`), in its order."""


def _integer(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise RobotModelError(f"{where} must be an integer, got {value!r}")
    return value


def servo_spec_from_fields(entry: Any, where: str, joint: str) -> ServoSpec:
    """Validate one servo map entry (a mapping with every field of :data:`SERVO_FIELDS`) for
    the joint named ``joint`` and build its :class:`ServoSpec`.

    The one check of a servo map, shared by the robot file and the calibration file: ``joint``
    as expected (joint order); ``family`` one of :data:`SERVO_ID_MAX`; ``id`` an integer
    within the family's unicast ids; ``model`` a non-empty string; ``ticks_per_rev`` a
    positive integer; ``direction`` 1 or -1; ``zero_ticks`` an integer in
    ``[0, ticks_per_rev)``. Raises :class:`RobotModelError` naming the field
    (``servos.map.base_yaw.direction must be 1 or -1, got 0``); ``where`` names the entry.
    """
    if not isinstance(entry, Mapping):
        raise RobotModelError(f"{where}: expected a mapping, got {type(entry).__name__}")
    missing = [k for k in SERVO_FIELDS if k not in entry]
    if missing:
        raise RobotModelError(f"{where}: missing field(s) {missing}")
    if entry["joint"] != joint:
        raise RobotModelError(f"{where}.joint is {entry['joint']!r}; expected {joint!r} "
                              "(joint order)")
    family = entry["family"]
    if family not in SERVO_ID_MAX:
        raise RobotModelError(f"{where}.family must be one of {sorted(SERVO_ID_MAX)}, "
                              f"got {family!r}")
    model = entry["model"]
    if not isinstance(model, str) or not model:
        raise RobotModelError(f"{where}.model must be a non-empty string, got {model!r}")
    top = SERVO_ID_MAX[family]
    sid = _integer(entry["id"], f"{where}.id")
    if not 0 <= sid <= top:
        raise RobotModelError(f"{where}.id must be an integer 0..{top} ({family} ids), "
                              f"got {sid!r}")
    tpr = _integer(entry["ticks_per_rev"], f"{where}.ticks_per_rev")
    if tpr <= 0:
        raise RobotModelError(f"{where}.ticks_per_rev must be a positive integer, got {tpr!r}")
    direction = entry["direction"]
    if isinstance(direction, bool) or direction not in (1, -1) or not isinstance(direction, int):
        raise RobotModelError(f"{where}.direction must be 1 or -1, got {direction!r}")
    zero = _integer(entry["zero_ticks"], f"{where}.zero_ticks")
    if not 0 <= zero < tpr:
        raise RobotModelError(f"{where}.zero_ticks must be an integer in [0, {tpr}), got "
                              f"{zero!r}")
    return ServoSpec(joint, sid, family, model, tpr, direction, zero)


def check_unique_ids(specs: Sequence[ServoSpec], where: str) -> None:
    """Refuse a servo map that gives two joints the same id (``RobotModelError``)."""
    ids = [s.id for s in specs]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        joints = [s.joint for s in specs if s.id in dup]
        raise RobotModelError(f"{where}: servo ids must be unique, got id(s) {dup} for joints "
                              f"{joints}")


def entry_where(where: str, index: int, entry: Any) -> str:
    """How a message names map entry ``index``: by its joint when it has a readable one
    (``servos.map.elbow``), else by position (``servos.map[2]``)."""
    joint = entry.get("joint") if isinstance(entry, Mapping) else None
    if isinstance(joint, str) and joint.isidentifier():
        return f"{where}.{joint}"
    return f"{where}[{index}]"


def _servo_map(data: Any, names: list[str], where: str,
               deg: float) -> tuple[tuple[ServoSpec, ...], tuple[HeldServo, ...]]:
    sd = _check_keys(data, {"family", "model", "ticks_per_rev", "map", "held"}, set(), where)
    section = {"family": sd.get("family", "feetech"), "model": sd.get("model", "sts3215"),
               "ticks_per_rev": sd.get("ticks_per_rev", 4096)}
    tpr = section["ticks_per_rev"]
    if isinstance(tpr, bool) or not isinstance(tpr, int) or tpr <= 0:
        raise RobotModelError(f"{where}.ticks_per_rev must be a positive integer, got {tpr!r}")
    if section["family"] not in SERVO_ID_MAX:
        raise RobotModelError(f"{where}.family must be one of {sorted(SERVO_ID_MAX)}, got "
                              f"{section['family']!r}")
    entries = sd.get("map")
    if entries is None:
        entries = [{"joint": nm, "id": i + 1} for i, nm in enumerate(names)]
    if not isinstance(entries, list) or len(entries) != len(names):
        raise RobotModelError(f"{where}.map must have one entry per joint ({len(names)})")
    out = []
    for i, e in enumerate(entries):
        w = entry_where(f"{where}.map", i, e)
        ed = _check_keys(e, {"joint", "id", "direction", "zero_ticks"}, {"joint", "id"}, w)
        full = {**section, "direction": 1, "zero_ticks": tpr // 2, **ed}
        out.append(servo_spec_from_fields(full, w, names[i]))
    held = _held_servos(sd.get("held", []), section, where, deg)
    check_unique_ids(out, where)
    taken = {s.id: s.joint for s in out}
    for h in held:
        if h.name in names:
            raise RobotModelError(f"{where}.held.{h.name}: the name is a joint's; a held servo "
                                  "is not one of the reach's joints")
        if h.id in taken:
            raise RobotModelError(f"{where}.held.{h.name}: id {h.id} is already the servo of joint "
                                  f"{taken[h.id]!r}")
        taken[h.id] = h.name
    return tuple(out), held


def _held_servos(data: Any, section: Mapping[str, Any], where: str,
                 deg: float) -> tuple[HeldServo, ...]:
    """``servos.held``: ``[{name, id, angle, lower, upper, direction?, zero_ticks?}]``, angles
    in the file's angle unit, the servo of the map's family and model."""
    if not isinstance(data, list):
        raise RobotModelError(f"{where}.held must be a list of servos")
    tpr = section["ticks_per_rev"]
    out = []
    for i, e in enumerate(data):
        w = entry_where(f"{where}.held", i, {"joint": e.get("name")} if isinstance(e, Mapping)
                        else e)
        ed = _check_keys(e, {"name", "id", "angle", "lower", "upper", "direction", "zero_ticks"},
                         {"name", "id", "angle", "lower", "upper"}, w)
        if not isinstance(ed["name"], str) or not ed["name"]:
            raise RobotModelError(f"{w}.name must be a non-empty string, got {ed['name']!r}")
        spec = servo_spec_from_fields({**section, "joint": ed["name"], "id": ed["id"],
                                       "direction": ed.get("direction", 1),
                                       "zero_ticks": ed.get("zero_ticks", tpr // 2)}, w, ed["name"])
        lo, hi = _pair([ed["lower"], ed["upper"]], f"{w}.lower/upper", deg)
        angle = _number(ed["angle"], f"{w}.angle") * deg
        if not lo <= angle <= hi:
            raise RobotModelError(f"{w}.angle {angle:.4f} rad is outside [{lo:.4f}, {hi:.4f}]")
        out.append(HeldServo(spec.joint, spec.id, angle, lo, hi, spec.direction, spec.zero_ticks))
    names = [h.name for h in out]
    if len(set(names)) != len(names):
        raise RobotModelError(f"{where}.held: names must be unique, got {names}")
    return tuple(out)
