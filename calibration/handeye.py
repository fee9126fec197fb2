"""Hand-eye extrinsics: a board carried by the arm, seen by the fixed camera at several poses.

Each pose gives one :class:`HandEyeSample`: the camera image and the joint readings ``q`` (rad,
robot-file order). :func:`calibrate_hand_eye` detects the board in each image, turns the
readings into tool poses with :func:`policies.kinematics.fk` and hands both to
:func:`calibration.extrinsics.extrinsics_from_hand_eye`, which solves for the camera pose in
the base frame and the board's mount on the tool.

Samples come from a folder of images with a joints file (:func:`samples_from_folder`, format
in :func:`read_joints_file`), from a person moving the limp arm
(:meth:`hil.wizard_hardware.HardwareEnv.hand_eye_samples`) or from the mock world
(:meth:`hil.sim.wizard_mock.MockEnv.hand_eye_samples`).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from calibration.boards import BoardSpec
from calibration.camera import CameraIntrinsics, FloatArray, project_points
from calibration.extrinsics import ExtrinsicsError, ExtrinsicsResult, extrinsics_from_hand_eye
from calibration.intrinsics import BoardView, detect_board
from policies.kinematics import fk
from policies.robot import RobotModel

MIN_CORNERS = 6
"""Corners a view needs to count: fewer give a poorly conditioned board pose."""
RADIANS_LIMIT = 2.0 * math.pi
"""A joint reading beyond this magnitude is not an angle in radians (degrees, or ticks)."""
LIMIT_SLACK = math.radians(5.0)
"""How far outside the robot file's limits a reading may lie before it is reported."""
MIN_AXIS_SPREAD_DEG = 10.0
"""Smallest angle between the tool's rotation axes for the poses to constrain the solution."""


class HandEyeInputError(ValueError):
    """A joints file (or its pairing with the images) is not usable; the message names the
    file and the row."""


@dataclass(frozen=True)
class HandEyeSample:
    """One pose: ``image`` (BGR ``uint8``) taken while the joints read ``q`` (rad, ``(n,)``,
    robot-file order)."""

    name: str
    image: npt.NDArray[np.uint8]
    q: FloatArray


# --------------------------------------------------------------------------------------------
# Joints files
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class JointRow:
    """One row of a joints file: the image it names (or ``None``) and ``q`` (rad)."""

    row: int
    image: str | None
    q: FloatArray


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _angles(values: Sequence[Any], model: RobotModel, where: str) -> FloatArray:
    n = model.n_joints
    if len(values) != n:
        raise HandEyeInputError(f"{where}: {len(values)} joint angles, {model.name} has {n} "
                                f"({', '.join(model.joint_names)})")
    out = np.empty(n)
    for k, v in enumerate(values):
        try:
            out[k] = float(v)
        except (TypeError, ValueError):
            raise HandEyeInputError(f"{where}: joint {model.joint_names[k]!r}: {v!r} is not a "
                                    "number") from None
        if not math.isfinite(out[k]) or abs(out[k]) > RADIANS_LIMIT:
            raise HandEyeInputError(f"{where}: joint {model.joint_names[k]!r} = {v}: not an "
                                    "angle in radians (degrees?)")
    return out


def _check_header(names: Sequence[str], model: RobotModel, where: str) -> None:
    if tuple(names) != model.joint_names:
        raise HandEyeInputError(f"{where}: the columns are {', '.join(names)}; {model.name}'s "
                                f"joints are {', '.join(model.joint_names)} (in this order)")


def read_joints_file(path: str | Path, model: RobotModel) -> list[JointRow]:
    """Joint readings, one row per image, angles in radians in the robot file's joint order.

    CSV (any suffix but ``.json``): one row of ``n`` angles per image. An optional header row
    names the columns: the joint names in order, optionally preceded by ``image``; with an
    ``image`` column each row names its image file. Blank lines and lines starting with ``#``
    are ignored. JSON: a list with one entry per image, each a list of ``n`` angles or an
    object ``{"image": "pose03.png", "q": [...]}``; or an object ``{"joints": [names],
    "poses": [entries]}``, whose joint names are checked. Rows are numbered from 1 in errors.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as err:
        raise HandEyeInputError(f"cannot read joints file {p}: {err}") from err
    if p.suffix.lower() == ".json":
        return _read_json(text, model, p)
    return _read_csv(text, model, p)


def _read_csv(text: str, model: RobotModel, p: Path) -> list[JointRow]:
    rows: list[JointRow] = []
    has_image = False
    header_seen = False
    for line_no, cells in enumerate(csv.reader(text.splitlines()), 1):
        cells = [c.strip() for c in cells]
        if not any(cells) or cells[0].startswith("#"):
            continue
        if not header_seen and not rows and not _is_number(cells[0]):
            header_seen = True
            has_image = cells[0].lower() == "image"
            _check_header(cells[1:] if has_image else cells, model, f"{p}: header (line "
                          f"{line_no})")
            continue
        where = f"{p}: row {len(rows) + 1} (line {line_no})"
        image = None
        if has_image:
            image, cells = cells[0], cells[1:]
        rows.append(JointRow(len(rows) + 1, image, _angles(cells, model, where)))
    return rows


def _read_json(text: str, model: RobotModel, p: Path) -> list[JointRow]:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise HandEyeInputError(f"{p}: not valid JSON ({err})") from err
    if isinstance(data, dict):
        if "joints" in data:
            names = data["joints"]
            if not isinstance(names, list):
                raise HandEyeInputError(f"{p}: 'joints' must be a list of joint names")
            _check_header([str(n) for n in names], model, f"{p}: 'joints'")
        data = data.get("poses")
    if not isinstance(data, list):
        raise HandEyeInputError(f"{p}: expected a list of poses (or {{'poses': [...]}})")
    rows = []
    for k, entry in enumerate(data, 1):
        where = f"{p}: row {k}"
        image = None
        if isinstance(entry, dict):
            if "q" not in entry:
                raise HandEyeInputError(f"{where}: no 'q' (joint angles)")
            image = None if entry.get("image") is None else str(entry["image"])
            entry = entry["q"]
        if not isinstance(entry, list):
            raise HandEyeInputError(f"{where}: expected a list of joint angles, got {entry!r}")
        rows.append(JointRow(k, image, _angles(entry, model, where)))
    return rows


def pair_images(images: Sequence[Path], rows: Sequence[JointRow], joints_file: str | Path
                ) -> list[tuple[Path, JointRow]]:
    """Each image with its row: by name where the rows name images, else in order (the
    images sorted by name)."""
    named = [r for r in rows if r.image is not None]
    if named and len(named) != len(rows):
        bad = next(r for r in rows if r.image is None)
        raise HandEyeInputError(f"{joints_file}: row {bad.row} names no image, others do")
    if named:
        by_name = {p.name: p for p in images}
        out = []
        for r in rows:
            assert r.image is not None
            if Path(r.image).name not in by_name:
                raise HandEyeInputError(f"{joints_file}: row {r.row}: image {r.image!r} is not "
                                        "in the image folder")
            out.append((by_name[Path(r.image).name], r))
        missing = sorted(set(by_name) - {Path(r.image or "").name for r in rows})
        if missing:
            raise HandEyeInputError(f"{joints_file} has {len(rows)} rows but the folder has "
                                    f"{len(images)} images: no row for {', '.join(missing)}")
        return out
    if len(rows) != len(images):
        first = f" ({images[0].name} .. {images[-1].name})" if images else ""
        raise HandEyeInputError(
            f"{joints_file} has {len(rows)} rows but the folder has {len(images)} images"
            f"{first}: one row per image, in the images' sorted order"
            + (f"; row {len(images) + 1} has no image" if len(rows) > len(images) else ""))
    return list(zip(images, rows, strict=True))


def samples_from_folder(images: Sequence[Path], joints_file: str | Path, model: RobotModel
                        ) -> Iterator[HandEyeSample]:
    """The samples of an offline calibration: image files paired with a joints file.

    The file is read and paired with the images before any image is loaded, so a joints file
    that does not fit fails at once."""
    pairs = pair_images(images, read_joints_file(joints_file, model), joints_file)

    def gen() -> Iterator[HandEyeSample]:
        for path, row in pairs:
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is None:
                raise HandEyeInputError(f"cannot read image {path}")
            yield HandEyeSample(path.name, np.asarray(img, np.uint8), row.q)

    return gen()


def limit_warnings(model: RobotModel, samples: Iterable[tuple[str, FloatArray]]) -> list[str]:
    """Readings outside the robot file's limits (by more than :data:`LIMIT_SLACK`): a wrong
    zero offset or direction, so the forward kinematics would not be the arm's pose."""
    out = []
    for name, q in samples:
        for j, (v, lo, hi) in enumerate(zip(q, model.lower, model.upper, strict=True)):
            if v < lo - LIMIT_SLACK or v > hi + LIMIT_SLACK:
                out.append(f"{name}: joint {model.joint_names[j]!r} reads {math.degrees(v):+.1f}"
                           f" deg, outside its limits ({math.degrees(lo):+.1f} .. "
                           f"{math.degrees(hi):+.1f}): are the servos calibrated?")
    return out


# --------------------------------------------------------------------------------------------
# Calibration
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class HandEyeResult:
    """The solution (:attr:`extrinsics`, with ``T_base_cam`` and ``T_ee_board``), the views
    used with their reprojection RMS (px), the joint readings, the views skipped and why, and
    warnings about the poses."""

    extrinsics: ExtrinsicsResult
    board: BoardSpec
    views: tuple[str, ...]
    view_px: tuple[float, ...]
    q: tuple[FloatArray, ...]
    skipped: tuple[tuple[str, str], ...]
    warnings: tuple[str, ...]

    @property
    def T_base_cam(self) -> FloatArray:
        return self.extrinsics.T_base_cam

    @property
    def T_ee_board(self) -> FloatArray:
        assert self.extrinsics.T_ee_board is not None
        return self.extrinsics.T_ee_board

    def report(self) -> dict[str, Any]:
        """What goes into the calibration file's ``extrinsics.report``."""
        return {**self.extrinsics.to_dict(), "board": self.board.to_dict(),
                "poses": [{"view": n, "rms_px": e, "q": [float(v) for v in q]}
                          for n, e, q in zip(self.views, self.view_px, self.q, strict=True)],
                "skipped": [list(s) for s in self.skipped], "warnings": list(self.warnings)}

    def text(self) -> str:
        """Camera pose, board mount and residuals, for a person."""
        e = self.extrinsics
        T, M = self.T_base_cam, self.T_ee_board
        t, axis = T[:3, 3], T[:3, 2]
        with np.printoptions(precision=5, suppress=True):
            lines = [
                f"hand-eye from {len(self.views)} poses",
                "camera pose T_base_cam =", str(T),
                f"  camera at ({t[0]:.4f}, {t[1]:.4f}, {t[2]:.4f}) m in the base frame, looking "
                f"along ({axis[0]:+.3f}, {axis[1]:+.3f}, {axis[2]:+.3f})",
                "board on the tool T_ee_board =", str(M),
                f"  board origin at ({M[0, 3] * 1000:.1f}, {M[1, 3] * 1000:.1f}, "
                f"{M[2, 3] * 1000:.1f}) mm in the tool frame",
                f"residuals: {e.mean_mm:.3f} mm mean, {e.max_mm:.3f} mm max ({e.residual_mm:.3f}"
                f" mm RMS; board corners through the arm vs. through the camera), "
                f"{e.rms_px:.3f} px RMS",
                "per-view RMS (px): " + ", ".join(f"{n} {v:.3f}"
                                                  for n, v in zip(self.views, self.view_px,
                                                                  strict=True)),
            ]
        lines += [f"  skipped {n}: {why}" for n, why in self.skipped]
        lines += [f"warning: {w}" for w in self.warnings]
        return "\n".join(lines)


def rotation_spread_deg(T_base_ees: Sequence[FloatArray]) -> float:
    """How far apart (deg) the axes of the tool's rotations between poses are: 0 when every
    rotation turns about one axis (then the camera pose is not determined)."""
    R0 = np.asarray(T_base_ees[0])[:3, :3]
    axes = []
    for T in T_base_ees[1:]:
        rv, _ = cv2.Rodrigues(R0.T @ np.asarray(T)[:3, :3])
        angle = float(np.linalg.norm(rv))
        if angle > math.radians(3.0):
            axes.append(rv.ravel() / angle)
    if len(axes) < 2:
        return 0.0
    s = np.linalg.svd(np.array(axes), compute_uv=False)
    return float(np.degrees(np.arctan2(s[1], s[0])))


def _collect(source: Iterator[HandEyeSample], board: BoardSpec, cam: CameraIntrinsics,
             max_views: int | None, say: Callable[[str], None], views: list[BoardView],
             qs: list[FloatArray], skipped: list[tuple[str, str]]) -> None:
    for s in source:
        if s.image.shape[:2] != (cam.height, cam.width):
            why = (f"image is {s.image.shape[1]}x{s.image.shape[0]}, the intrinsics are for "
                   f"{cam.width}x{cam.height}")
            skipped.append((s.name, why))
            say(f"  {s.name}: skipped, {why}")
            continue
        view = detect_board(s.image, board, s.name)
        n = 0 if view is None else len(view.image_points)
        if view is None or n < MIN_CORNERS:
            why = "board not found" if view is None else f"only {n} corners"
            skipped.append((s.name, why))
            say(f"  {s.name}: skipped, {why} (is the whole board in view?)")
            continue
        views.append(view)
        qs.append(np.asarray(s.q, dtype=np.float64))
        say(f"  {s.name}: {n} corners, joints "
            + " ".join(f"{math.degrees(v):+.1f}" for v in qs[-1]) + " deg")
        if max_views is not None and len(views) >= max_views:
            return


def calibrate_hand_eye(samples: Iterable[HandEyeSample], board: BoardSpec, model: RobotModel,
                       cam: CameraIntrinsics, *, max_views: int | None = None,
                       on_view: Callable[[str], None] | None = None) -> HandEyeResult:
    """Camera pose in the base frame from ``samples`` of ``board`` carried by the arm.

    Samples whose image does not show the board with at least :data:`MIN_CORNERS` corners are
    skipped (and reported). Stops after ``max_views`` usable views (the samples are drawn
    lazily, so a live or mock source takes no more poses than needed, and closed at the end).
    ``on_view`` is told about every sample. Raises
    :class:`~calibration.extrinsics.ExtrinsicsError` when fewer than 3 views remain.
    """
    views: list[BoardView] = []
    qs: list[FloatArray] = []
    skipped: list[tuple[str, str]] = []
    say = on_view or (lambda s: None)
    source = iter(samples)
    try:
        _collect(source, board, cam, max_views, say, views, qs, skipped)
    finally:
        close = getattr(source, "close", None)
        if close is not None:
            close()  # a live or mock source releases its bus now
    return solve_hand_eye(views, qs, board, model, cam, skipped)


MIN_POSES = 3
"""Poses hand-eye needs at the least (8 or more, turning different joints, are advised)."""


def solve_hand_eye(views: Sequence[BoardView], qs: Sequence[FloatArray], board: BoardSpec,
                   model: RobotModel, cam: CameraIntrinsics,
                   skipped: Sequence[tuple[str, str]] = ()) -> HandEyeResult:
    """The camera pose from the board's ``views`` (corners detected, px) and the joint
    readings ``qs`` (rad, ``(n,)`` each) they were taken at: what :func:`calibrate_hand_eye`
    does once it has collected them, and what a pose dropped afterwards is solved again with
    (``skipped``: the samples left out and why, reported). :class:`ExtrinsicsError` with
    fewer than :data:`MIN_POSES` views or when the tool turned about one axis only."""
    if len(views) < MIN_POSES:
        raise ExtrinsicsError(
            f"{len(views)} views show the board ({len(skipped)} skipped"
            + "".join(f"; {n}: {why}" for n, why in skipped[:5]) + f"): hand-eye needs at "
            f"least {MIN_POSES}, and 8 or more turning different joints are recommended")
    qs = [np.asarray(q, dtype=np.float64) for q in qs]
    T_base_ees = [fk(model, q) for q in qs]
    warnings = limit_warnings(model, zip((v.name for v in views), qs, strict=True))
    spread = rotation_spread_deg(T_base_ees)
    if spread < MIN_AXIS_SPREAD_DEG:
        msg = (f"the tool turned about nearly one axis only (axes within {spread:.1f} deg): "
               "move joints with other axes between poses")
        if spread < 1.0:
            raise ExtrinsicsError(msg)
        warnings.append(msg)
    res = extrinsics_from_hand_eye(views, T_base_ees, cam)
    assert res.T_ee_board is not None
    view_px = []
    for v, T_be in zip(views, T_base_ees, strict=True):
        T_bb = T_be @ res.T_ee_board
        uv = project_points(cam, res.T_base_cam, v.object_points @ T_bb[:3, :3].T + T_bb[:3, 3])
        view_px.append(float(np.sqrt(((uv - v.image_points) ** 2).sum(axis=1).mean())))
    return HandEyeResult(res, board, tuple(v.name for v in views), tuple(view_px), tuple(qs),
                         tuple(skipped), tuple(warnings))
