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
view's picture removed and the others relabelled with their new errors.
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


class NoSuchView(LookupError):
    """A view to drop that the calibration does not use; the message names it and those it
    does."""


class DropRefused(ValueError):
    """A view that cannot be dropped now (too few would be left, no corners kept, no
    intrinsics); the message says why and what to do."""


def save_corners(path: Path, views: Sequence[Any]) -> None:
    """The corners of ``views`` (:class:`~calibration.intrinsics.BoardView` s) in the npz
    ``path``, written atomically: for each view ``NAME/image_points`` (N, 2) px,
    ``NAME/object_points`` (N, 3) m, ``NAME/ids`` and ``NAME/image_size`` (w, h) px."""
    arrays: dict[str, Any] = {}
    for v in views:
        arrays[f"{v.name}/image_points"] = np.asarray(v.image_points, np.float64)
        arrays[f"{v.name}/object_points"] = np.asarray(v.object_points, np.float64)
        arrays[f"{v.name}/ids"] = np.asarray(v.ids, np.int32)
        arrays[f"{v.name}/image_size"] = np.asarray(v.image_size, np.int64)
    tmp = path.with_name(f".{path.name}.tmp")
    with tmp.open("wb") as f:
        np.savez(f, **arrays)
    tmp.replace(path)


def load_corners(path: Path) -> dict[str, Any]:
    """The views :func:`save_corners` wrote to ``path``, by name."""
    from calibration.intrinsics import BoardView

    with np.load(path) as z:
        names = sorted({k.rsplit("/", 1)[0] for k in z.files})
        return {n: BoardView(n, z[f"{n}/image_points"], z[f"{n}/object_points"],
                             z[f"{n}/ids"], (int(z[f"{n}/image_size"][0]),
                                             int(z[f"{n}/image_size"][1])))
                for n in names}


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
        self.saved.pop(step, None)

    def take(self, step: str, name: str, image: Any, *, board: BoardSpec | None = None,
             marker: ToolMarker | None = None, corners: Any = None) -> None:
        """``step`` took the frame ``image`` as its view ``name`` (the name its result gives
        it); a name taken again replaces the frame. ``corners``: the
        :class:`~calibration.intrinsics.BoardView` of ``board`` in it, when already
        detected (kept for the intrinsics step's views, :data:`CORNERS`)."""
        views = [t for t in self._taken.setdefault(step, []) if t.name != name]
        views.append(_Taken(name, image, board, marker, corners))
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
        for t in taken:
            if t.name not in errors:
                continue  # dropped by the step's result
            if step == "intrinsics" and t.board is not None:
                found = t.corners if t.corners is not None else _detect(t.image, t.board)
                if found is not None:
                    corners.append(replace(found, name=t.name))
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
    """What :func:`drop_view` did: the view dropped, its error (px) before, the RMS (px)
    before and after, and the views the intrinsics now rest on (name -> px)."""

    view: str
    view_rms_px: float
    rms_px_before: float
    rms_px: float
    views_used: dict[str, float]

    def to_dict(self) -> dict[str, Any]:
        return {"view": self.view, "view_rms_px": self.view_rms_px,
                "rms_px_before": self.rms_px_before, "rms_px": self.rms_px,
                "views_used": self.views_used}


def drop_view(calibration_path: Path, model: RobotModel, view: str) -> Dropped:
    """Drop the intrinsics view ``view`` (its name, ``frame00003``, or its picture's,
    ``intrinsics-frame00003.jpg``) from the calibration file ``calibration_path``: the
    intrinsics computed again from the views left (their corners, :data:`CORNERS`) with
    :func:`~calibration.intrinsics.calibrate_intrinsics` as the wizard's step calls it but
    without dropping further outliers (the person chooses now), the view listed in the
    report's ``views_rejected`` as :data:`DROPPED`, and a marker step done through the old
    intrinsics pending again (as the wizard does when the intrinsics are redone).

    The file is written first (atomically); only then are the views' pictures changed:
    the dropped one removed from ``views.json`` and the folder, the others relabelled with
    their new errors. :class:`NoSuchView` for a view the intrinsics do not use,
    :class:`DropRefused` when the drop cannot be made."""
    from calibration.intrinsics import CalibrationFailed, calibrate_intrinsics
    from calibration.store import CalibrationFileError, load_calibration, save_calibration

    path = Path(calibration_path)
    name = view.removeprefix("intrinsics-").removesuffix(VIEW_SUFFIX)
    try:
        cal = load_calibration(path, model)
    except (CalibrationFileError, OSError) as err:
        raise DropRefused(f"cannot read the calibration {path}: {err}") from err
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
    if new.steps.get("marker") == "done":  # its mount was measured through these intrinsics
        new = new.with_step("marker", "pending")
    save_calibration(path, new)
    # The file is written: now the pictures.
    index = read_index(folder)
    for pic, entry in list(index.items()):
        if not (isinstance(entry, dict) and entry.get("step") == "intrinsics"):
            continue
        v = str(entry.get("view"))
        if v == name:
            del index[pic]
        elif v in res.view_errors:
            px = res.view_errors[v]
            entry["rms_px"] = px
            _relabel(folder / pic, f"intrinsics {v}: reprojection {px:.3f} px RMS")
    write_index(folder, index)
    (folder / f"intrinsics-{name}{VIEW_SUFFIX}").unlink(missing_ok=True)
    log.info("dropped intrinsics view %s from %s: RMS %.3f -> %.3f px", name, path, before,
             res.rms)
    return Dropped(name, float(used[name]), before, res.rms, dict(res.view_errors))
