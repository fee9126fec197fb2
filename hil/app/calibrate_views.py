"""The wizard's views as pictures: each board (or marker) view a step kept, drawn with what was
detected in it (the board's corners, the tool marker, the block) and labelled with its
reprojection error, saved next to the calibration file once the step is saved.

:class:`ViewAlbum` holds the frames a step takes until the step's result is in the
calibration file, then writes the views the result kept (``STEP-VIEW.jpg`` in
``CALIBRATION-views/``, with ``views.json`` giving each one's step, view and error) and none
of those it dropped (outliers, views without a detection):
a person looking at the folder sees the views the calibration rests on, and the error of
each, so a bad one is found by eye. Redoing a step replaces its pictures.

The intrinsics step's views also keep their board corners (:data:`CORNERS`, beside the
pictures), so a view found bad can be dropped (:func:`drop_view`): the intrinsics are
computed again from the others with the step's own calibration, the file rewritten, the
view's picture removed and the others relabelled with their new errors. The poses of the
hand-eye extrinsics and of the marker step keep what their solvers were given the same way
(:data:`POSES`: the board's corners or the marker's, and the joint readings), so a pose can
be dropped too (:func:`drop_pose`). A drop makes stale the steps measured through the one it
changed (:func:`calibration.wizard.mark_stale`).
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from calibration.boards import BoardSpec
from calibration.marker import ToolMarker
from policies.robot import RobotModel

log = logging.getLogger("hil.app")

BAND_PX = 28
"""Height of the label band under a drawn view."""
VIEW_SUFFIX = ".jpg"
INDEX = "views.json"
CORNERS = "intrinsics-corners.npz"
"""The board corners of each view the intrinsics step kept (:func:`save_corners`)."""
POSES = {"extrinsics": "extrinsics-poses.npz", "marker": "marker-poses.npz"}
"""What each pose the hand-eye extrinsics and the marker step kept was solved from
(:func:`save_poses`): the joint readings and the board's (or the marker's) corners."""
DROPPABLE = ("intrinsics", "extrinsics", "marker")
"""The steps whose views (poses) can be dropped from their result."""
DROPPED = "dropped from the page"
"""The reason :func:`drop_view` gives in the report's ``views_rejected``."""
JPEG_QUALITY = 92
STEPS_WITH_VIEWS = ("intrinsics", "extrinsics", "marker", "check")
GREEN, RED, MAGENTA = (0, 200, 0), (0, 0, 255), (255, 0, 255)


def views_folder(calibration_path: Path) -> Path:
    """Where the pictures of ``calibration_path``'s views go: ``NAME-views/`` beside it."""
    p = Path(calibration_path)
    return p.with_name(f"{p.stem}-views")


@dataclass
class Detections:
    """What :func:`draw_detections` found in a view: board corners, marker corners (4, 2) px,
    the block's pixel."""

    board_corners: int = 0
    marker: Any = None
    block_px: tuple[float, float] | None = None


def draw_marks(image: Any, *, board: BoardSpec | None = None,
               marker: ToolMarker | None = None, calibration: Any = None,
               model: RobotModel | None = None) -> tuple[Any, Detections]:
    """A copy of ``image`` (BGR) with the ``board``'s detected corners (chessboard: in order),
    the tool ``marker``'s outline (magenta, its first corner marked) and the block located
    with ``calibration`` (camera and extrinsics) for ``model`` (a green box at its pixel);
    and what was found."""
    import cv2

    img = np.ascontiguousarray(image).copy()
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    found = Detections()
    if board is not None:
        from calibration.intrinsics import detect_board

        view = detect_board(image, board)
        if view is not None:
            pts = view.image_points.reshape(-1, 1, 2).astype(np.float32)
            found.board_corners = len(pts)
            if board.kind == "chessboard":
                cv2.drawChessboardCorners(img, (board.cols, board.rows), pts, True)
            else:
                for p in pts[:, 0]:
                    cv2.circle(img, (round(float(p[0])), round(float(p[1]))), 3, GREEN, -1)
    if marker is not None:
        from calibration.marker import MarkerDetector

        corners, _ = MarkerDetector(marker).detect(image)
        if corners is not None:
            found.marker = corners
            poly = np.round(corners).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(img, [poly], True, MAGENTA, 2, cv2.LINE_AA)
            c0 = corners[0]
            cv2.circle(img, (round(float(c0[0])), round(float(c0[1]))), 4, MAGENTA, -1)
    if calibration is not None and model is not None and \
            getattr(calibration, "camera", None) is not None and \
            getattr(calibration, "T_base_cam", None) is not None:
        from calibration.localize import locate_block

        try:
            det = locate_block(image, calibration, model)
        except ValueError:  # an image of another size than the calibrated camera's
            det = None
        if det is not None and det.found:
            u, v = (float(x) for x in det.pixel)
            found.block_px = (u, v)
            cv2.rectangle(img, (round(u) - 14, round(v) - 14), (round(u) + 14, round(v) + 14),
                          GREEN, 2)
            cv2.putText(img, "block", (round(u) + 16, round(v) + 5), cv2.FONT_HERSHEY_SIMPLEX,
                        0.45, GREEN, 1, cv2.LINE_AA)
    return img, found


def with_label(image: Any, label: str) -> Any:
    """``image`` with ``label`` in a white band of :data:`BAND_PX` below."""
    import cv2

    band = np.full((BAND_PX, image.shape[1], 3), 255, dtype=np.uint8)
    cv2.putText(band, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1,
                cv2.LINE_AA)
    return np.vstack([image, band])


def draw_detections(image: Any, label: str, **what: Any) -> tuple[Any, Detections]:
    """:func:`draw_marks` of ``what`` with ``label`` below (:func:`with_label`)."""
    img, found = draw_marks(image, **what)
    return with_label(img, label), found


@dataclass
class _Taken:
    name: str
    image: Any
    board: BoardSpec | None
    marker: ToolMarker | None
    corners: Any = None  # the BoardView detected in it, where the taker had it already
    q: Any = None  # the joint readings (rad) of a pose, where the step read the arm


class NoSuchView(LookupError):
    """A view to drop that the calibration does not use; the message names it and those it
    does."""


class DropRefused(ValueError):
    """A view that cannot be dropped now (too few would be left, no corners kept, no
    intrinsics); the message says why and what to do."""


def _board_arrays(v: Any) -> dict[str, Any]:
    return {f"{v.name}/image_points": np.asarray(v.image_points, np.float64),
            f"{v.name}/object_points": np.asarray(v.object_points, np.float64),
            f"{v.name}/ids": np.asarray(v.ids, np.int32),
            f"{v.name}/image_size": np.asarray(v.image_size, np.int64)}


def _board_view(z: Any, n: str) -> Any:
    from calibration.intrinsics import BoardView

    return BoardView(n, z[f"{n}/image_points"], z[f"{n}/object_points"], z[f"{n}/ids"],
                     (int(z[f"{n}/image_size"][0]), int(z[f"{n}/image_size"][1])))


def _save_npz(path: Path, arrays: Mapping[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with tmp.open("wb") as f:
        np.savez(f, **arrays)
    tmp.replace(path)


def _names(z: Any) -> list[str]:
    return sorted({k.rsplit("/", 1)[0] for k in z.files})


def save_corners(path: Path, views: Sequence[Any]) -> None:
    """The corners of ``views`` (:class:`~calibration.intrinsics.BoardView` s) in the npz
    ``path``, written atomically: for each view ``NAME/image_points`` (N, 2) px,
    ``NAME/object_points`` (N, 3) m, ``NAME/ids`` and ``NAME/image_size`` (w, h) px."""
    arrays: dict[str, Any] = {}
    for v in views:
        arrays.update(_board_arrays(v))
    _save_npz(path, arrays)


def load_corners(path: Path) -> dict[str, Any]:
    """The views :func:`save_corners` wrote to ``path``, by name."""
    with np.load(path) as z:
        return {n: _board_view(z, n) for n in _names(z)}


@dataclass(frozen=True)
class Pose:
    """One pose a step solved from: its name, the joint readings ``q`` (rad, robot-file
    order) and what the camera saw, the board's corners (a
    :class:`~calibration.intrinsics.BoardView`, hand-eye) or the marker's ``(4, 2)`` px."""

    name: str
    q: Any
    board: Any = None
    marker_corners: Any = None


def save_poses(path: Path, poses: Sequence[Pose]) -> None:
    """``poses`` in the npz ``path``, written atomically: for each ``NAME/q`` (n,) rad and
    either the board's corners as :func:`save_corners` writes them or ``NAME/marker_corners``
    (4, 2) px."""
    arrays: dict[str, Any] = {}
    for p in poses:
        arrays[f"{p.name}/q"] = np.asarray(p.q, np.float64)
        if p.board is not None:
            arrays.update(_board_arrays(replace(p.board, name=p.name)))
        if p.marker_corners is not None:
            arrays[f"{p.name}/marker_corners"] = np.asarray(p.marker_corners, np.float64)
    _save_npz(path, arrays)


def load_poses(path: Path) -> dict[str, Pose]:
    """The poses :func:`save_poses` wrote to ``path``, by name."""
    with np.load(path) as z:
        return {n: Pose(n, z[f"{n}/q"],
                        _board_view(z, n) if f"{n}/image_points" in z.files else None,
                        z[f"{n}/marker_corners"] if f"{n}/marker_corners" in z.files
                        else None)
                for n in _names(z)}


def view_errors(step: str, saved: Mapping[str, Any]) -> dict[str, float]:
    """The views ``step``'s result kept and the reprojection error (px RMS) of each, from the
    calibration file's object ``saved`` (the views it dropped are not among them)."""
    def num(x: Any) -> float:
        return float(x) if isinstance(x, int | float) else math.nan

    def poses(report: Any) -> dict[str, float]:
        items = report.get("poses") if isinstance(report, dict) else None
        return {str(p["view"]): num(p.get("rms_px")) for p in items or []
                if isinstance(p, dict) and "view" in p}

    section = saved.get("marker" if step == "marker" else
                        "camera" if step == "intrinsics" else "extrinsics")
    report = section.get("report") if isinstance(section, dict) else None
    if not isinstance(report, dict):
        return {}
    if step == "intrinsics":
        used = report.get("views_used")
        return {str(k): num(v) for k, v in used.items()} if isinstance(used, dict) else {}
    if step == "marker":
        return poses(report)
    if step == "extrinsics":
        if report.get("method") == "table_board":
            return {"table": num(report.get("rms_px"))}
        return poses(report)
    check = report.get("check")
    return {"check": num(check.get("rms_px"))} if isinstance(check, dict) else {}


@dataclass
class ViewAlbum:
    """The frames each step takes (:meth:`take`), written as drawn views when the step is
    saved (:meth:`step_saved`). ``folder``: :func:`views_folder` of the calibration file."""

    calibration_path: Path
    model: RobotModel
    folder: Path = field(init=False)
    saved: dict[str, list[Path]] = field(default_factory=dict)
    _taken: dict[str, list[_Taken]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.folder = views_folder(self.calibration_path)

    def clear(self) -> None:
        """Remove the pictures of an earlier calibration into the same file (a fresh start)."""
        for step in STEPS_WITH_VIEWS:
            self._remove(step)
        (self.folder / INDEX).unlink(missing_ok=True)

    def _remove(self, step: str) -> None:
        if self.folder.is_dir():
            for p in self.folder.glob(f"{step}-*{VIEW_SUFFIX}"):
                p.unlink(missing_ok=True)
            if step == "intrinsics":
                (self.folder / CORNERS).unlink(missing_ok=True)
            if step in POSES:
                (self.folder / POSES[step]).unlink(missing_ok=True)
        self.saved.pop(step, None)

    def take(self, step: str, name: str, image: Any, *, board: BoardSpec | None = None,
             marker: ToolMarker | None = None, corners: Any = None, q: Any = None) -> None:
        """``step`` took the frame ``image`` as its view ``name`` (the name its result gives
        it); a name taken again replaces the frame. ``corners``: the
        :class:`~calibration.intrinsics.BoardView` of ``board`` in it, when already
        detected (kept for the intrinsics step's views, :data:`CORNERS`); ``q``: the joint
        readings (rad) of a pose of the arm (kept with its corners, :data:`POSES`)."""
        views = [t for t in self._taken.setdefault(step, []) if t.name != name]
        views.append(_Taken(name, image, board, marker, corners, q))
        self._taken[step] = views

    def forget(self, step: str) -> None:
        """``step`` starts (again): the frames taken by an earlier attempt are not its views."""
        self._taken.pop(step, None)

    def step_saved(self, step: str) -> list[Path]:
        """``step`` was saved in the calibration file: write the views its result kept,
        labelled with their errors, replacing the step's earlier pictures; the paths."""
        taken = self._taken.pop(step, [])
        if step not in STEPS_WITH_VIEWS:
            return []
        try:
            saved = json.loads(self.calibration_path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as err:
            log.warning("cannot read %s for the views of %s: %s", self.calibration_path,
                        step, err)
            return []
        if not isinstance(saved, dict) or saved.get("steps", {}).get(step) != "done":
            return []  # skipped (the marker step without a camera): its views prove nothing
        errors = view_errors(step, saved)
        cal = self._calibration()
        self._remove(step)
        self.folder.mkdir(parents=True, exist_ok=True)
        index = {k: v for k, v in self._index().items()
                 if not (isinstance(v, dict) and v.get("step") == step)}
        written = []
        corners = []
        poses = []
        for t in taken:
            if t.name not in errors:
                continue  # dropped by the step's result
            if step == "intrinsics" and t.board is not None:
                found = t.corners if t.corners is not None else _detect(t.image, t.board)
                if found is not None:
                    corners.append(replace(found, name=t.name))
            if step in POSES and t.q is not None:
                pose = _pose(t)
                if pose is not None:
                    poses.append(pose)
            px = errors[t.name]
            label = f"{step} {t.name}: reprojection {px:.3f} px RMS" if math.isfinite(px) \
                else f"{step} {t.name}"
            img, _ = draw_detections(t.image, label, board=t.board, marker=t.marker,
                                     calibration=cal, model=self.model)
            path = self.folder / f"{step}-{t.name}{VIEW_SUFFIX}"
            import cv2

            if not cv2.imwrite(str(path), img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]):
                raise OSError(f"cannot write {path}")
            written.append(path)
            index[path.name] = {"step": step, "view": t.name,
                                "rms_px": px if math.isfinite(px) else None}
        if step == "intrinsics":
            save_corners(self.folder / CORNERS, corners)
        if step in POSES and poses:
            save_poses(self.folder / POSES[step], poses)
        self.saved[step] = written
        self._write_index(index)
        return written

    def _index(self) -> dict[str, Any]:
        return read_index(self.folder)

    def _write_index(self, index: dict[str, Any]) -> None:
        write_index(self.folder, index)

    def _calibration(self) -> Any:
        """The calibration file as saved (the block is located with its camera and
        extrinsics), or ``None`` when it cannot be loaded for the model."""
        from calibration.store import CalibrationFileError, load_calibration

        try:
            return load_calibration(self.calibration_path, self.model)
        except (CalibrationFileError, OSError, ValueError):
            return None

    def pictures(self) -> list[Path]:
        """The pictures in :attr:`folder` now, this album's and those of earlier runs of the
        wizard into the same file (the steps it resumed), sorted by name."""
        if not self.folder.is_dir():
            return []
        return sorted(p for step in STEPS_WITH_VIEWS
                      for p in self.folder.glob(f"{step}-*{VIEW_SUFFIX}"))

    def paths(self) -> list[Path]:
        """Every picture written by this album, step by step."""
        return [p for step in STEPS_WITH_VIEWS for p in self.saved.get(step, [])]


def _detect(image: Any, board: BoardSpec) -> Any:
    from calibration.intrinsics import detect_board

    return detect_board(image, board)


def _pose(t: _Taken) -> Pose | None:
    """The pose ``t`` as its step solved it: the board detected as
    :func:`calibration.handeye.calibrate_hand_eye` detects it, or the marker as the wizard's
    marker step does (the same detectors on the same image)."""
    if t.board is not None:
        from calibration.intrinsics import detect_board

        view = detect_board(t.image, t.board, t.name)
        return None if view is None else Pose(t.name, t.q, board=view)
    if t.marker is not None:
        from calibration.marker import MarkerDetector

        corners, _ = MarkerDetector(t.marker).detect(t.image)
        return None if corners is None else Pose(t.name, t.q, marker_corners=corners)
    return None


def read_index(folder: Path) -> dict[str, Any]:
    """``views.json`` in ``folder``: each picture's step, view and error (px), as its label
    says (``{}`` when there is none)."""
    try:
        got = json.loads((folder / INDEX).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return got if isinstance(got, dict) else {}


def write_index(folder: Path, index: dict[str, Any]) -> None:
    """``index`` as ``views.json`` in ``folder`` (atomically), less the pictures not there."""
    kept = {k: v for k, v in index.items() if (folder / k).is_file()}
    tmp = folder / f".{INDEX}.tmp"
    tmp.write_text(json.dumps(kept, indent=1, sort_keys=True), encoding="utf-8")
    tmp.replace(folder / INDEX)


def _relabel(path: Path, label: str) -> None:
    """The picture ``path`` (a drawn view, its label band below) with ``label`` in its band,
    written atomically."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None or img.shape[0] <= BAND_PX:
        log.warning("cannot relabel %s: not a drawn view", path)
        return
    tmp = path.with_name(f".{path.stem}.tmp{VIEW_SUFFIX}")
    if not cv2.imwrite(str(tmp), with_label(img[:-BAND_PX], label),
                       [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]):
        raise OSError(f"cannot write {tmp}")
    tmp.replace(path)


@dataclass(frozen=True)
class Dropped:
    """What a drop did: the ``step`` and its view (pose) dropped, that view's error (px)
    before, the step's RMS (px) before and after, the views it now rests on (name -> px),
    and the steps the drop made stale (measured through the result it changed)."""

    view: str
    view_rms_px: float
    rms_px_before: float
    rms_px: float
    views_used: dict[str, float]
    step: str = "intrinsics"
    stale: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {"step": self.step, "view": self.view, "view_rms_px": self.view_rms_px,
                "rms_px_before": self.rms_px_before, "rms_px": self.rms_px,
                "views_used": self.views_used, "stale": list(self.stale)}


def _load(path: Path, model: RobotModel) -> Any:
    from calibration.store import CalibrationFileError, load_calibration

    try:
        return load_calibration(path, model)
    except (CalibrationFileError, OSError) as err:
        raise DropRefused(f"cannot read the calibration {path}: {err}") from err


def _written(path: Path, cal: Any, step: str, name: str, errors: Mapping[str, float]
             ) -> tuple[str, ...]:
    """``cal`` (``step``'s result without its view ``name``) saved to ``path`` with the steps
    measured through it marked stale; then, the file written, ``step``'s pictures: the
    dropped one removed from ``views.json`` and the folder, the others relabelled with
    their new ``errors`` (px). The steps made stale."""
    from calibration.store import save_calibration
    from calibration.wizard import mark_stale

    cal, stale = mark_stale(cal, step)
    save_calibration(path, cal)
    folder = views_folder(path)
    index = read_index(folder)
    for pic, entry in list(index.items()):
        if not (isinstance(entry, dict) and entry.get("step") == step):
            continue
        v = str(entry.get("view"))
        if v == name:
            del index[pic]
        elif v in errors:
            px = float(errors[v])
            entry["rms_px"] = px
            _relabel(folder / pic, f"{step} {v}: reprojection {px:.3f} px RMS")
    if folder.is_dir():
        write_index(folder, index)
    (folder / f"{step}-{name}{VIEW_SUFFIX}").unlink(missing_ok=True)
    return tuple(stale)


def drop_view(calibration_path: Path, model: RobotModel, view: str) -> Dropped:
    """Drop the intrinsics view ``view`` (its name, ``frame00003``, or its picture's,
    ``intrinsics-frame00003.jpg``) from the calibration file ``calibration_path``: the
    intrinsics computed again from the views left (their corners, :data:`CORNERS`) with
    :func:`~calibration.intrinsics.calibrate_intrinsics` as the wizard's step calls it but
    without dropping further outliers (the person chooses now), the view listed in the
    report's ``views_rejected`` as :data:`DROPPED`, and the steps measured through the old
    intrinsics (the extrinsics, the marker, the check, where done) stale, as when the wizard
    redoes the intrinsics.

    The file is written first (atomically); only then are the views' pictures changed:
    the dropped one removed from ``views.json`` and the folder, the others relabelled with
    their new errors. :class:`NoSuchView` for a view the intrinsics do not use,
    :class:`DropRefused` when the drop cannot be made (fewer than 4 views would be left:
    the message names the minimum)."""
    from calibration.intrinsics import CalibrationFailed, calibrate_intrinsics

    path = Path(calibration_path)
    name = view.removeprefix("intrinsics-").removesuffix(VIEW_SUFFIX)
    cal = _load(path, model)
    report = dict(cal.camera_report)
    used = report.get("views_used")
    if cal.steps.get("intrinsics") != "done" or cal.camera is None or \
            not isinstance(used, dict):
        raise DropRefused(f"{path} has no intrinsics from the wizard's views: run the "
                          "intrinsics step first")
    if name not in used:
        raise NoSuchView(f"no intrinsics view {view!r} in {path}; its views are "
                         + (", ".join(sorted(used)) or "none"))
    folder = views_folder(path)
    try:
        corners = load_corners(folder / CORNERS)
    except (OSError, ValueError, KeyError) as err:
        raise DropRefused(f"the views' board corners are not in {folder / CORNERS} ({err}): "
                          "redo the intrinsics step to keep them") from err
    left = [k for k in used if k != name]
    missing = [k for k in left if k not in corners]
    if missing:
        raise DropRefused(f"{folder / CORNERS} lacks the corners of {', '.join(missing)}: "
                          "redo the intrinsics step")
    board = BoardSpec.from_dict(report["board"]) if isinstance(report.get("board"), dict) \
        else None
    if board is None:
        raise DropRefused(f"{path}'s intrinsics report names no board: redo the intrinsics "
                          "step")
    try:
        res = calibrate_intrinsics([corners[k] for k in left], board, reject_outliers=False)
    except CalibrationFailed as err:
        raise DropRefused(f"cannot drop {name}: {err}") from err
    new_report = res.to_dict()
    rejected = report.get("views_rejected")
    new_report["views_rejected"] = [*(rejected if isinstance(rejected, list) else []),
                                    {"view": name, "rms_px": round(float(used[name]), 4),
                                     "reason": DROPPED}]
    for key in report:  # what else the step reported (none now), kept
        new_report.setdefault(key, report[key])
    before = float(report.get("rms_px", math.nan))
    new = cal.with_step("intrinsics", "done", camera=res.camera, camera_report=new_report)
    stale = _written(path, new, "intrinsics", name, res.view_errors)
    log.info("dropped intrinsics view %s from %s: RMS %.3f -> %.3f px", name, path, before,
             res.rms)
    return Dropped(name, float(used[name]), before, res.rms, dict(res.view_errors),
                   "intrinsics", stale)


def pose_errors(report: Mapping[str, Any]) -> dict[str, float]:
    """The poses a hand-eye or marker ``report`` rests on, each with its reprojection error
    (px RMS), in the report's order."""
    items = report.get("poses")
    return {str(p["view"]): float(p["rms_px"]) for p in items or []
            if isinstance(p, dict) and "view" in p and isinstance(p.get("rms_px"), int | float)}


def drop_pose(calibration_path: Path, model: RobotModel, step: str, view: str) -> Dropped:
    """Drop the pose ``view`` (``pose03``, or its picture's name ``extrinsics-pose03.jpg``)
    from ``step``'s result in the calibration file ``calibration_path``: ``extrinsics`` (the
    hand-eye extrinsics, solved again with :func:`calibration.handeye.solve_hand_eye` from
    the other poses' board corners and joint readings, :data:`POSES`) or ``marker`` (the
    mount, with :func:`calibration.marker.solve_marker_mount` and no further outlier left
    out), through the calibration's current intrinsics (and extrinsics, for the marker).
    The pose is listed among the report's ``skipped`` as :data:`DROPPED`; the step keeps its
    state (done, or stale), and the steps measured through it are stale (after the
    extrinsics: the marker and the check, whose figures are kept with it). Written as
    :func:`drop_view` writes. :class:`NoSuchView` for a pose the result does not use,
    :class:`DropRefused` when the drop cannot be made (the message names the minimum the
    solver needs where too few would be left)."""
    from calibration.extrinsics import ExtrinsicsError
    from calibration.handeye import MIN_POSES, solve_hand_eye
    from calibration.marker import MIN_MOUNT_VIEWS, MarkerError, solve_marker_mount
    from calibration.wizard import KEPT
    from policies.kinematics import fk

    if step not in POSES:
        raise ValueError(f"no poses to drop in step {step!r}; the steps with views to drop "
                         f"are {', '.join(DROPPABLE)}")
    path = Path(calibration_path)
    name = view.removeprefix(f"{step}-").removesuffix(VIEW_SUFFIX)
    cal = _load(path, model)
    state = cal.steps.get(step, "pending")
    report = dict(cal.extrinsics_report if step == "extrinsics" else cal.marker_report)
    if state not in KEPT or (step == "marker" and cal.marker is None) or \
            (step == "extrinsics" and cal.T_base_cam is None):
        raise DropRefused(f"{path} has no {step} result (the step is {state}): run the {step} "
                          "step first")
    if step == "extrinsics" and report.get("method") != "hand_eye":
        raise DropRefused(f"{path}'s extrinsics come from the board lying on the table, one "
                          "view: there is no pose to drop (redo the extrinsics step, or "
                          "calibrate them hand-eye)")
    used = pose_errors(report)
    if name not in used:
        raise NoSuchView(f"no {step} pose {view!r} in {path}; its poses are "
                         + (", ".join(used) or "none"))
    minimum = MIN_POSES if step == "extrinsics" else MIN_MOUNT_VIEWS
    left = [k for k in used if k != name]
    if len(left) < minimum:
        what = "hand-eye extrinsics need" if step == "extrinsics" else "the marker's mount needs"
        raise DropRefused(f"cannot drop {name}: {len(left)} poses would be left and the {what} "
                          f"at least {minimum}")
    kept_file = views_folder(path) / POSES[step]
    try:
        poses = load_poses(kept_file)
    except (OSError, ValueError, KeyError) as err:
        raise DropRefused(f"the poses' corners and joint readings are not in {kept_file} "
                          f"({err}): redo the {step} step to keep them") from err
    missing = [k for k in left if k not in poses]
    if missing:
        raise DropRefused(f"{kept_file} lacks the poses {', '.join(missing)}: redo the {step} "
                          "step")
    skipped = [list(x) for x in report.get("skipped") or [] if isinstance(x, list | tuple)]
    try:
        if step == "extrinsics":
            board = BoardSpec.from_dict(report["board"])
            he = solve_hand_eye([poses[k].board for k in left], [poses[k].q for k in left],
                                board, model, cal.camera, [tuple(x) for x in skipped])
            new_report, errors, rms = he.report(), dict(zip(he.views, he.view_px,
                                                            strict=True)), he.extrinsics.rms_px
        else:
            mount = solve_marker_mount([(k, fk(model, poses[k].q), poses[k].marker_corners)
                                        for k in left], cal.marker, cal.camera,
                                       cal.T_base_cam, outlier_px=math.inf)
            new_report, errors, rms = mount.report(), dict(zip(mount.views, mount.view_px,
                                                               strict=True)), mount.rms_px
    except (ExtrinsicsError, MarkerError, KeyError, ValueError) as err:
        raise DropRefused(f"cannot drop {name}: {err}") from err
    new_report["skipped"] = [*skipped, [name, DROPPED]]
    for key in report:  # what else was reported (the check's figures, with the extrinsics)
        new_report.setdefault(key, report[key])
    before = float(report.get("rms_px", math.nan))
    if step == "extrinsics":
        new = cal.with_step(step, state, T_base_cam=he.T_base_cam, extrinsics_report=new_report)
    else:
        new = cal.with_step(step, state, marker=mount.marker, marker_report=new_report)
    stale = _written(path, new, step, name, errors)
    log.info("dropped %s pose %s from %s: RMS %.3f -> %.3f px", step, name, path, before, rms)
    return Dropped(name, used[name], before, float(rms), errors, step, stale)


def drop(calibration_path: Path, model: RobotModel, step: str, view: str) -> Dropped:
    """Drop ``view`` from ``step``'s result (:func:`drop_view` for the intrinsics,
    :func:`drop_pose` for the poses of the extrinsics and the marker); ``ValueError`` naming a
    step with nothing to drop."""
    if step == "intrinsics":
        return drop_view(calibration_path, model, view)
    return drop_pose(calibration_path, model, step, view)


def poses_status(step: str, saved: Mapping[str, Any]) -> dict[str, Any] | None:
    """For the page: the poses ``step`` (``extrinsics`` from a board on the arm, or
    ``marker``) rests on with their errors (px), the RMS, those it left out and why, and the
    fewest it needs; ``None`` without such a result in the calibration file's object
    ``saved``."""
    from calibration.handeye import MIN_POSES
    from calibration.marker import MIN_MOUNT_VIEWS

    section = saved.get(step)
    report = section.get("report") if isinstance(section, dict) else None
    if not isinstance(report, dict) or (step == "extrinsics" and
                                        report.get("method") != "hand_eye"):
        return None
    skipped = [{"view": str(x[0]), "reason": str(x[1])} for x in report.get("skipped") or []
               if isinstance(x, list) and len(x) == 2]
    return {"rms_px": report.get("rms_px"), "poses": pose_errors(report), "skipped": skipped,
            "minimum": MIN_POSES if step == "extrinsics" else MIN_MOUNT_VIEWS}
