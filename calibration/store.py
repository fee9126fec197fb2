"""One versioned calibration file per robot: camera, camera pose, servos.

File format (JSON, ``format: fkdrl-calibration``, ``version: 1``)::

    {
      "format": "fkdrl-calibration", "version": 1,
      "created": "2026-01-01T12:00:00+00:00",
      "robot": {"name": "arm4", "joints": ["base_yaw", ...],
                "servo_models": ["feetech/sts3215", ...], "model_sha256": "..."},
      "camera": {"width": 640, "height": 480, "fx": ..., "fy": ..., "cx": ..., "cy": ...,
                 "dist": [k1, k2, p1, p2, k3], "report": {rms_px, views_used, ...}} | null,
      "extrinsics": {"T_base_cam": [[4x4]], "report": {method, rms_px, residual_mm, ...},
                     "table_board": {"board": {...}, "T_base_board": [[4x4]]} | null} | null,
      "servos": {"map": [{"joint", "id", "family", "model", "ticks_per_rev", "direction",
                          "zero_ticks"}, ...], "report": {...}} | null,
      "marker": {"dictionary": "4X4_50", "id": 42, "size": 0.03, "T_tool_marker": [[4x4]],
                 "report": {views, rms_px, position_sigma_mm, ...}} | null | absent,
      "steps": {"servos": "done", "intrinsics": "skipped", "marker": "done", ...},
      "checksum": "sha256:<hex>"
    }

Units: metres, radians, pixels; ``T_base_cam`` is the camera pose in the robot base frame.
``checksum`` is the SHA-256 of the canonical JSON (sorted keys, no spaces) of every other
field, so a hand edit or a truncated copy is caught. A section that was not calibrated is
``null``; nothing is filled in with a default.

``marker`` is the tool marker (:class:`calibration.marker.ToolMarker`: ArUco dictionary, id,
side of the black square in metres, and its pose on the tool), written by the wizard's
``marker`` step. It came after the first files of version 1: a file without the key (or
without ``steps.marker``) reads as "no marker" and keeps its checksum, so the version did not
change; an older fkdrl reading a newer file ignores the section.

Loading checks the robot: name, joint names and servo models must match the robot model the
caller runs (a calibration for another arm, or for the same arm with other servos, is refused);
a robot file that changed since (different ``model_sha256``, and not a corrected copy of that
file: :meth:`policies.robot.RobotModel.is_or_corrects`) is reported in
:attr:`Calibration.warnings`.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from calibration.boards import BoardSpec
from calibration.camera import CameraIntrinsics, FloatArray
from calibration.marker import MarkerError, ToolMarker
from policies.robot import (
    RobotModel,
    RobotModelError,
    ServoSpec,
    check_unique_ids,
    entry_where,
    servo_spec_from_fields,
)

CALIBRATION_FORMAT = "fkdrl-calibration"
CALIBRATION_VERSION = 1
STEPS = ("servos", "intrinsics", "extrinsics", "marker", "check")
STEP_STATUSES = ("done", "skipped", "pending", "stale")
"""``stale``: done, but through a step done again since (:data:`calibration.wizard.DEPENDS_ON`);
its result is kept until the step is run again."""


class CalibrationFileError(ValueError):
    """A calibration file cannot be used; subclasses say why."""


class CalibrationCorruptError(CalibrationFileError):
    """Not JSON, a field missing or malformed, or the checksum does not match."""


class CalibrationVersionError(CalibrationFileError):
    """Written by another version of the format, and no migration applies."""


class CalibrationMismatchError(CalibrationFileError):
    """The file is for another robot (name, joints or servo models)."""


@dataclass(frozen=True)
class TableBoard:
    """The board used for the extrinsics, lying at ``T_base_board`` (4x4, base frame), kept
    so that ``fkdrl calibrate check`` can look for it again."""

    board: BoardSpec
    T_base_board: FloatArray


@dataclass(frozen=True)
class Calibration:
    """Everything calibrated for one robot and its camera.

    ``camera``: intrinsics or ``None``; ``T_base_cam``: ``(4, 4)`` camera pose in the base
    frame or ``None``; ``servo_map``: one :class:`ServoSpec` per joint (joint order) or
    ``None``; ``marker``: the tool marker with its mount on the tool, or ``None``;
    ``*_report``: what each step measured (JSON-able); ``steps``: step name ->
    ``"done" | "skipped" | "pending" | "stale"``.
    """

    robot: str
    joints: tuple[str, ...]
    servo_models: tuple[str, ...]
    model_sha256: str = ""
    camera: CameraIntrinsics | None = None
    camera_report: Mapping[str, Any] = field(default_factory=dict)
    T_base_cam: FloatArray | None = None
    extrinsics_report: Mapping[str, Any] = field(default_factory=dict)
    table_board: TableBoard | None = None
    servo_map: tuple[ServoSpec, ...] | None = None
    servo_report: Mapping[str, Any] = field(default_factory=dict)
    marker: ToolMarker | None = None
    marker_report: Mapping[str, Any] = field(default_factory=dict)
    steps: Mapping[str, str] = field(default_factory=dict)
    created: str = ""
    warnings: tuple[str, ...] = ()

    @classmethod
    def empty(cls, model: RobotModel) -> Calibration:
        """A calibration with nothing measured yet, for ``model``."""
        return cls(robot=model.name, joints=model.joint_names,
                   servo_models=_servo_models(model.servos), model_sha256=model.sha256,
                   steps={s: "pending" for s in STEPS})

    def with_step(self, step: str, status: str, **changes: Any) -> Calibration:
        if step not in STEPS:
            raise ValueError(f"unknown step {step!r}; steps are {STEPS}")
        steps = dict(self.steps)
        steps[step] = status
        return replace(self, steps=steps, **changes)

    def require_camera(self) -> tuple[CameraIntrinsics, FloatArray]:
        """``(camera, T_base_cam)``, or a clear error naming the missing step."""
        if self.camera is None:
            raise CalibrationFileError("this calibration has no camera intrinsics: run "
                                       "`fkdrl calibrate intrinsics` or the wizard")
        if self.T_base_cam is None:
            raise CalibrationFileError("this calibration has no camera pose (extrinsics): run "
                                       "`fkdrl calibrate extrinsics` or the wizard")
        return self.camera, self.T_base_cam

    def require_marker(self) -> ToolMarker:
        """The tool marker, or a clear error naming the missing step."""
        if self.marker is None:
            raise CalibrationFileError("this calibration has no tool marker: run the wizard's "
                                       "marker step (`fkdrl calibrate wizard --redo marker`)")
        return self.marker


def _servo_models(servos: tuple[ServoSpec, ...]) -> tuple[str, ...]:
    return tuple(f"{s.family}/{s.model}" for s in servos)


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


def _canonical(body: Mapping[str, Any]) -> bytes:
    return json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def _matrix(T: FloatArray) -> list[list[float]]:
    return [[float(v) for v in row] for row in np.asarray(T, dtype=np.float64)]


def calibration_to_dict(cal: Calibration) -> dict[str, Any]:
    """The file's JSON object, checksum included."""
    camera = None
    if cal.camera is not None:
        camera = {**cal.camera.to_dict(), "report": dict(cal.camera_report)}
    extr = None
    if cal.T_base_cam is not None:
        tb = None
        if cal.table_board is not None:
            tb = {"board": cal.table_board.board.to_dict(),
                  "T_base_board": _matrix(cal.table_board.T_base_board)}
        extr = {"T_base_cam": _matrix(cal.T_base_cam), "report": dict(cal.extrinsics_report),
                "table_board": tb}
    servos = None
    if cal.servo_map is not None:
        servos = {"map": [{"joint": s.joint, "id": s.id, "family": s.family, "model": s.model,
                           "ticks_per_rev": s.ticks_per_rev, "direction": s.direction,
                           "zero_ticks": s.zero_ticks} for s in cal.servo_map],
                  "report": dict(cal.servo_report)}
    body: dict[str, Any] = {
        "format": CALIBRATION_FORMAT, "version": CALIBRATION_VERSION,
        "created": cal.created or datetime.now(UTC).isoformat(timespec="seconds"),
        "robot": {"name": cal.robot, "joints": list(cal.joints),
                  "servo_models": list(cal.servo_models), "model_sha256": cal.model_sha256},
        "camera": camera, "extrinsics": extr, "servos": servos,
        "steps": dict(cal.steps),
    }
    if cal.marker is not None:
        body["marker"] = {**cal.marker.to_dict(), "report": dict(cal.marker_report)}
    body = json.loads(json.dumps(body, default=_json_default))  # numpy scalars -> plain
    body["checksum"] = "sha256:" + hashlib.sha256(_canonical(body)).hexdigest()
    return body


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON-serializable: {type(o).__name__}")


def save_calibration(path: str | Path, cal: Calibration) -> Path:
    """Write ``cal`` to ``path`` atomically (a temporary file renamed over it)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(calibration_to_dict(cal), indent=2) + "\n"
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, p)
    return p


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------

# Old layouts -> current, keyed by the version they read. None exist yet: version 1 is the
# first release of the format. A file with a version not here is refused, never guessed at.
MIGRATIONS: dict[int, Callable[[dict[str, Any]], dict[str, Any]]] = {}


def _get(d: Any, key: str, where: str) -> Any:
    if not isinstance(d, Mapping) or key not in d:
        raise CalibrationCorruptError(f"{where}: missing field '{key}'")
    return d[key]


def _mapping(v: Any, where: str) -> Mapping[str, Any]:
    if not isinstance(v, Mapping):
        raise CalibrationCorruptError(f"{where}: expected an object, got {_kind(v)}")
    return v


def _kind(v: Any) -> str:
    return "null" if v is None else type(v).__name__


def _string(v: Any, where: str) -> str:
    if not isinstance(v, str):
        raise CalibrationCorruptError(f"{where}: expected a string, got {_kind(v)}")
    return v


def _strings(v: Any, where: str) -> tuple[str, ...]:
    if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
        raise CalibrationCorruptError(f"{where}: expected a list of strings, got {v!r:.80}")
    return tuple(v)


def _real(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise CalibrationCorruptError(f"{where}: expected a finite number, got {v!r}")
    return float(v)


def _report(d: Mapping[str, Any], where: str) -> Mapping[str, Any]:
    """A step's report: an object, or absent (``{}``)."""
    return {} if d.get("report") is None else _mapping(d["report"], f"{where}.report")


def _float_matrix(v: Any, shape: tuple[int, int], where: str) -> FloatArray:
    try:
        a = np.array(v, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise CalibrationCorruptError(f"{where}: not a numeric matrix") from err
    if a.shape != shape or not np.isfinite(a).all():
        raise CalibrationCorruptError(f"{where}: expected a finite {shape[0]}x{shape[1]} matrix")
    return a


def camera_from_dict(c: Any, where: str) -> CameraIntrinsics:
    """Validated intrinsics from their JSON object: ``fx``, ``fy`` positive, ``cx``, ``cy``
    finite (pixels), ``width``, ``height`` positive integers, ``dist`` at most 14 finite
    coefficients (OpenCV's largest model)."""
    c = _mapping(c, where)
    fx, fy, cx, cy = (_real(_get(c, k, where), f"{where}.{k}") for k in ("fx", "fy", "cx", "cy"))
    for k, v in (("fx", fx), ("fy", fy)):
        if v <= 0:
            raise CalibrationCorruptError(f"{where}.{k}: focal length must be positive, got {v!r}")
    size = []
    for k in ("width", "height"):
        v = _get(c, k, where)
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise CalibrationCorruptError(f"{where}.{k}: expected a positive integer (pixels), "
                                          f"got {v!r}")
        size.append(v)
    dist = _get(c, "dist", where)
    if not isinstance(dist, list) or len(dist) > 14:
        raise CalibrationCorruptError(f"{where}.dist: expected a list of at most 14 distortion "
                                      f"coefficients, got {dist!r:.80}")
    coeffs = tuple(_real(v, f"{where}.dist[{i}]") for i, v in enumerate(dist))
    return CameraIntrinsics(fx, fy, cx, cy, size[0], size[1], coeffs)


def servo_map_from_list(entries: Any, joints: tuple[str, ...], where: str
                        ) -> tuple[ServoSpec, ...]:
    """The calibrated servo map, one entry per joint of ``joints`` in that order, each checked
    by the robot file's own rule (:func:`policies.robot.servo_spec_from_fields`: direction 1
    or -1, ticks per turn positive, ids within the family's range, integer fields)."""
    if not isinstance(entries, list) or len(entries) != len(joints):
        raise CalibrationCorruptError(f"{where}: expected a list of one entry per joint "
                                      f"({len(joints)}: {list(joints)}), got {entries!r:.80}")
    try:
        specs = tuple(servo_spec_from_fields(e, entry_where(where, i, e), joints[i])
                      for i, e in enumerate(entries))
        check_unique_ids(specs, where)
    except RobotModelError as err:
        raise CalibrationCorruptError(str(err)) from err
    return specs


def calibration_from_dict(data: Any, where: str = "<calibration>") -> Calibration:
    """Validate a parsed file (checksum, version, fields) and build the :class:`Calibration`.

    Every field is checked for its type and range, and a bad one is refused by name
    (:class:`CalibrationCorruptError`: ``servos.map.base_yaw.direction must be 1 or -1, got
    0``): a checksum proves only that the file is as it was written, not that whatever wrote
    it wrote sense.
    """
    if not isinstance(data, dict):
        raise CalibrationCorruptError(f"{where}: expected a JSON object, got {_kind(data)}")
    if data.get("format") != CALIBRATION_FORMAT:
        raise CalibrationCorruptError(f"{where}: 'format' is {data.get('format')!r:.60}, "
                                      f"expected {CALIBRATION_FORMAT!r}: not a calibration file")
    version = data.get("version")
    if isinstance(version, bool) or not isinstance(version, int):
        raise CalibrationCorruptError(f"{where}: 'version' missing or not an integer")
    body = {k: v for k, v in data.items() if k != "checksum"}
    checksum = data.get("checksum")
    expected = "sha256:" + hashlib.sha256(_canonical(body)).hexdigest()
    if checksum != expected:
        raise CalibrationCorruptError(
            f"{where}: checksum mismatch (file {checksum!r:.80}): the file was edited or damaged "
            "after it was written; re-run the calibration (or the step you edited)")
    while version != CALIBRATION_VERSION:
        if version > CALIBRATION_VERSION:
            raise CalibrationVersionError(
                f"{where}: calibration format version {version} is newer than this fkdrl "
                f"reads ({CALIBRATION_VERSION}); upgrade fkdrl")
        if version not in MIGRATIONS:
            raise CalibrationVersionError(
                f"{where}: calibration format version {version} is older than "
                f"{CALIBRATION_VERSION} and cannot be migrated; re-run `fkdrl calibrate wizard`")
        body = MIGRATIONS[version](body)
        version = int(body["version"])

    robot = _mapping(_get(body, "robot", where), f"{where}: robot")
    name = _string(_get(robot, "name", f"{where}: robot"), f"{where}: robot.name")
    joints = _strings(_get(robot, "joints", f"{where}: robot"), f"{where}: robot.joints")
    models = _strings(_get(robot, "servo_models", f"{where}: robot"),
                      f"{where}: robot.servo_models")
    sha = _string(robot.get("model_sha256", ""), f"{where}: robot.model_sha256")

    camera = None
    cam_report: Mapping[str, Any] = {}
    cam_d = _get(body, "camera", where)
    if cam_d is not None:
        camera = camera_from_dict(cam_d, f"{where}: camera")
        cam_report = _report(cam_d, f"{where}: camera")

    T_base_cam = None
    extr_report: Mapping[str, Any] = {}
    table_board = None
    ex_d = _get(body, "extrinsics", where)
    if ex_d is not None:
        w = f"{where}: extrinsics"
        ex_d = _mapping(ex_d, w)
        T_base_cam = _float_matrix(_get(ex_d, "T_base_cam", w), (4, 4), f"{w}.T_base_cam")
        extr_report = _report(ex_d, w)
        tb = ex_d.get("table_board")
        if tb is not None:
            try:
                board = BoardSpec.from_dict(_get(tb, "board", f"{w}.table_board"))
            except (KeyError, TypeError, ValueError, AttributeError) as err:
                if isinstance(err, CalibrationCorruptError):
                    raise
                raise CalibrationCorruptError(f"{w}.table_board.board: {err}") from err
            table_board = TableBoard(board, _float_matrix(
                _get(tb, "T_base_board", f"{w}.table_board"), (4, 4),
                f"{w}.table_board.T_base_board"))

    servo_map = None
    servo_report: Mapping[str, Any] = {}
    sv = _get(body, "servos", where)
    if sv is not None:
        w = f"{where}: servos"
        sv = _mapping(sv, w)
        servo_map = servo_map_from_list(_get(sv, "map", w), joints, f"{w}.map")
        servo_report = _report(sv, w)

    marker = None
    marker_report: Mapping[str, Any] = {}
    mk = body.get("marker")
    if mk is not None:
        w = f"{where}: marker"
        mk = _mapping(mk, w)
        try:
            marker = ToolMarker.from_dict({k: v for k, v in mk.items() if k != "report"})
        except MarkerError as err:
            raise CalibrationCorruptError(f"{w}: {err}") from err
        marker_report = _report(mk, w)

    steps_d = _mapping(body.get("steps", {}), f"{where}: steps")
    for step, status in steps_d.items():
        if step not in STEPS or status not in STEP_STATUSES:
            raise CalibrationCorruptError(
                f"{where}: steps.{step} is {status!r:.40}; steps are {list(STEPS)}, each one "
                f"of {list(STEP_STATUSES)}")
    return Calibration(robot=name, joints=joints, servo_models=models, model_sha256=sha,
                       camera=camera, camera_report=cam_report, T_base_cam=T_base_cam,
                       extrinsics_report=extr_report, table_board=table_board,
                       servo_map=servo_map, servo_report=servo_report, marker=marker,
                       marker_report=marker_report, steps=dict(steps_d),
                       created=str(body.get("created", "")))


def check_matches(cal: Calibration, model: RobotModel, where: str = "<calibration>"
                  ) -> Calibration:
    """Refuse a calibration for another robot; return it with warnings for softer changes."""
    if cal.robot != model.name:
        raise CalibrationMismatchError(f"{where}: calibration is for robot {cal.robot!r}, not "
                                       f"{model.name!r}")
    if cal.joints != model.joint_names:
        raise CalibrationMismatchError(f"{where}: calibration joints {list(cal.joints)} differ "
                                       f"from robot {model.name!r} joints "
                                       f"{list(model.joint_names)}")
    models = _servo_models(model.servos)
    if cal.servo_models != models:
        raise CalibrationMismatchError(f"{where}: calibration was made with servos "
                                       f"{sorted(set(cal.servo_models))}, robot {model.name!r} "
                                       f"has {sorted(set(models))}")
    if cal.servo_map is not None:
        for spec, joint in zip(cal.servo_map, model.joint_names, strict=True):
            if spec.joint != joint:
                raise CalibrationMismatchError(f"{where}: servo map joint {spec.joint!r} where "
                                               f"{joint!r} was expected")
    warnings = list(cal.warnings)
    if cal.model_sha256 and model.sha256 and not model.is_or_corrects(cal.model_sha256):
        warnings.append(f"robot file {model.source} changed since this calibration was made "
                        "(its geometry or limits may differ); re-check the calibration")
    return replace(cal, warnings=tuple(warnings))


def _reject_constant(name: str) -> Any:
    # JSON has no NaN or Infinity; Python's json module reads them anyway. A calibration
    # never holds one (they are written with allow_nan=False), so one is damage.
    raise CalibrationCorruptError(f"holds {name}, which is not JSON (and not a number a "
                                  "calibration can use)")


def read_json_file(path: Path, what: str) -> Any:
    """Parse the JSON file ``path`` (a ``what``: "calibration file", ...), or a
    :class:`CalibrationFileError` saying why not: missing, a folder, unreadable, not UTF-8
    text, not JSON, or JSON with NaN/Infinity in it."""
    if path.exists() and not path.is_dir() and not path.is_file():
        # A FIFO or a device: reading it could block, or never end.
        raise CalibrationFileError(f"{what} {path} is not a regular file")
    try:
        raw = path.read_bytes()
    except FileNotFoundError as err:
        raise CalibrationFileError(f"{what} {path} does not exist") from err
    except IsADirectoryError as err:
        raise CalibrationFileError(f"{what} {path} is a folder, not a file") from err
    except OSError as err:
        raise CalibrationFileError(f"{what} {path} cannot be read: "
                                   f"{err.strerror or err}") from err
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise CalibrationCorruptError(f"{path}: not a JSON text file (byte {err.start} is "
                                      f"0x{raw[err.start]:02x}, not UTF-8)") from err
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except CalibrationCorruptError as err:
        raise CalibrationCorruptError(f"{path}: {err}") from None
    except json.JSONDecodeError as err:
        raise CalibrationCorruptError(f"{path}: not valid JSON ({err})") from err
    except RecursionError as err:
        raise CalibrationCorruptError(f"{path}: JSON nested too deeply") from err
    except ValueError as err:  # a number of more than 4,300 digits: no JSONDecodeError
        raise CalibrationCorruptError(f"{path}: holds a number too long to read") from err


def load_calibration(path: str | Path, model: RobotModel) -> Calibration:
    """Read, verify and check a calibration file against the robot ``model``.

    Raises :class:`CalibrationCorruptError`, :class:`CalibrationVersionError` or
    :class:`CalibrationMismatchError` (all :class:`CalibrationFileError`) with the reason.
    """
    p = Path(path)
    data = read_json_file(p, "calibration file")
    return check_matches(calibration_from_dict(data, str(p)), model, str(p))


# --------------------------------------------------------------------------------------------
# Intrinsics-only files (``fkdrl calibrate intrinsics --out``), before a robot is involved
# --------------------------------------------------------------------------------------------

INTRINSICS_FORMAT = "fkdrl-intrinsics"
INTRINSICS_VERSION = 1


def save_intrinsics(path: str | Path, camera: CameraIntrinsics,
                    report: Mapping[str, Any]) -> Path:
    """Write a camera's intrinsics and the calibration report (RMS, views used and rejected,
    coverage) as a versioned JSON file with a checksum."""
    body: dict[str, Any] = {"format": INTRINSICS_FORMAT, "version": INTRINSICS_VERSION,
                            "created": datetime.now(UTC).isoformat(timespec="seconds"),
                            "camera": camera.to_dict(), "report": dict(report)}
    body = json.loads(json.dumps(body, default=_json_default))
    body["checksum"] = "sha256:" + hashlib.sha256(_canonical(body)).hexdigest()
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(body, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, p)
    return p


def load_intrinsics(path: str | Path) -> tuple[CameraIntrinsics, Mapping[str, Any]]:
    """Intrinsics (and their report) from an intrinsics file or from a full calibration file
    (robot checks are not applied: the camera does not depend on the robot)."""
    p = Path(path)
    data = read_json_file(p, "file")
    if isinstance(data, dict) and data.get("format") == CALIBRATION_FORMAT:
        cal = calibration_from_dict(data, str(p))
        if cal.camera is None:
            raise CalibrationFileError(f"{p}: this calibration has no camera intrinsics")
        return cal.camera, cal.camera_report
    if not isinstance(data, dict) or data.get("format") != INTRINSICS_FORMAT:
        raise CalibrationCorruptError(f"{p}: neither an intrinsics nor a calibration file")
    body = {k: v for k, v in data.items() if k != "checksum"}
    if data.get("checksum") != "sha256:" + hashlib.sha256(_canonical(body)).hexdigest():
        raise CalibrationCorruptError(f"{p}: checksum mismatch: edited or damaged")
    if data.get("version") != INTRINSICS_VERSION:
        raise CalibrationVersionError(f"{p}: intrinsics format version {data.get('version')!r}"
                                      f", this fkdrl reads {INTRINSICS_VERSION}")
    cam = camera_from_dict(_get(data, "camera", str(p)), f"{p}: camera")
    return cam, _report(data, str(p))


# --------------------------------------------------------------------------------------------
# Shipped calibrations
# --------------------------------------------------------------------------------------------


def shipped_calibration_path(name: str) -> Path:
    """Path of a calibration shipped in ``calibration/shipped`` (``"arm4-mock"``: the mock
    arm4 world's camera, :func:`hil.sim.camera.default_virtual_camera`, and its nominal
    servos, as made by ``fkdrl calibrate wizard --mock --mock-nominal-servos``)."""
    from importlib import resources

    res = resources.files("calibration") / "shipped" / f"{name}.json"
    with resources.as_file(res) as p:
        if not p.is_file():
            raise CalibrationFileError(f"no shipped calibration {name!r}")
        return Path(p)


def load_shipped_calibration(name: str, model: RobotModel) -> Calibration:
    """:func:`load_calibration` of a shipped calibration (checked against ``model``)."""
    return load_calibration(shipped_calibration_path(name), model)
