"""The tool marker: one ArUco marker mounted on the last link, and the tool pose the fixed
camera sees through it (numpy + OpenCV only).

Marker frame (OpenCV's, that of ``SOLVEPNP_IPPE_SQUARE``): origin at the centre of the black
square, ``x`` to the right and ``y`` up along the printed image, ``z`` out of the printed face
towards a viewer; the corners ``(-s/2, s/2, 0)``, ``(s/2, s/2, 0)``, ``(s/2, -s/2, 0)``,
``(-s/2, -s/2, 0)`` in the order ``cv2.aruco`` reports them (clockwise from the top left).
``s`` (:attr:`ToolMarker.size`) is the side of the black square, border included, in metres.
``T_tool_marker`` is the marker's pose in the tool frame (the frame of
:func:`policies.kinematics.fk`); the tool pose the camera sees is then

    T_base_tool = T_base_cam @ T_cam_marker @ inv(T_tool_marker).

A frame gives *no observation* (``None``, with the reason) rather than a pose when the marker
is not found, found more than once, partly hidden (its outline then no longer fits a square:
the reprojection error exceeds :attr:`MarkerLimits.max_err_px`), too small, seen too nearly
edge-on, or (given the expected tool pose, the forward kinematics of the readings) farther from
it than a real arm can be from its model. Where the marker's two mirror-image poses (the
ambiguity of a planar square, resolved by ``IPPE_SQUARE`` only up to this pair) both fit the
corners and both are plausible, the orientation is not known: the observation then gives the
position only (orientation ``NaN``), and only if the two candidate tool positions agree.

:func:`solve_marker_mount` finds ``T_tool_marker`` from views of the marker at several arm
poses (the wizard's ``marker`` step), minimising the corners' reprojection error over all views.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from calibration.boards import ARUCO_DICTIONARIES
from calibration.camera import (
    CameraIntrinsics,
    FloatArray,
    invert_transform,
    transform_from_rt,
)
from policies.kinematics import (
    euler_from_matrix,
    matrix_from_rotation_vector,
    rotation_angle_between,
)

DEFAULT_DICTIONARY = "4X4_50"
"""The fewest bits, so the largest cells for a given size: the most robust code for a marker
that covers 20-40 pixels. Another dictionary than the boards' (the table board uses 5X5_100)."""
DEFAULT_ID = 42
"""Not one of the ids of the ChArUco boards (the tool board of 4X4_50 uses 0-7)."""
DEFAULT_SIZE = 0.04
"""Side of the black square (m): fits the top of a 25 mm servo horn or link."""


class MarkerError(ValueError):
    """A marker specification or a set of marker views cannot be used; the message says why."""


def _rigid(T: npt.ArrayLike, what: str) -> FloatArray:
    a = np.asarray(T, dtype=np.float64)
    if a.shape != (4, 4) or not np.isfinite(a).all():
        raise MarkerError(f"{what} must be a finite 4x4 matrix")
    R = a[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0 or \
            np.abs(a[3] - [0, 0, 0, 1]).max() > 1e-12:
        raise MarkerError(f"{what} is not a rigid transform (rotation and translation)")
    return a.copy()


@dataclass(frozen=True, eq=False)
class ToolMarker:
    """One printed ArUco marker and where it sits on the tool.

    ``dictionary``: ArUco dictionary name (``"4X4_50"``); ``id``: the marker's id in it;
    ``size``: side of its black square (m); ``T_tool_marker``: ``(4, 4)`` marker pose in the
    tool frame (identity until the wizard's ``marker`` step measured it).
    """

    dictionary: str = DEFAULT_DICTIONARY
    id: int = DEFAULT_ID
    size: float = DEFAULT_SIZE
    T_tool_marker: FloatArray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        name = self.dictionary.upper()
        if name not in ARUCO_DICTIONARIES:
            raise MarkerError(f"unknown ArUco dictionary {self.dictionary!r}; use one of "
                              f"{sorted(ARUCO_DICTIONARIES)}")
        n = self.aruco_dictionary().bytesList.shape[0]
        if isinstance(self.id, bool) or not isinstance(self.id, int | np.integer) or \
                not 0 <= int(self.id) < n:
            raise MarkerError(f"marker id must be an integer 0..{n - 1} of {name}, got "
                              f"{self.id!r}")
        if not (isinstance(self.size, int | float) and math.isfinite(self.size)
                and 0.002 <= self.size <= 1.0):
            raise MarkerError(f"marker size must be 0.002..1 m (the black square's side), got "
                              f"{self.size!r}")
        object.__setattr__(self, "dictionary", name)
        object.__setattr__(self, "id", int(self.id))
        object.__setattr__(self, "size", float(self.size))
        object.__setattr__(self, "T_tool_marker", _rigid(self.T_tool_marker, "T_tool_marker"))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ToolMarker):
            return NotImplemented
        return (self.dictionary, self.id, self.size) == (other.dictionary, other.id,
                                                         other.size) and \
            bool(np.array_equal(self.T_tool_marker, other.T_tool_marker))

    def __hash__(self) -> int:
        return hash((self.dictionary, self.id, self.size))

    def with_mount(self, T_tool_marker: npt.ArrayLike) -> ToolMarker:
        """The same marker mounted at ``T_tool_marker``."""
        return ToolMarker(self.dictionary, self.id, self.size, np.asarray(T_tool_marker))

    def aruco_dictionary(self) -> cv2.aruco.Dictionary:
        return cv2.aruco.getPredefinedDictionary(ARUCO_DICTIONARIES[self.dictionary.upper()])

    @property
    def bits(self) -> int:
        """Cells along a side of the code, without the one-cell black border."""
        return int(self.aruco_dictionary().markerSize)

    def corner_points(self) -> FloatArray:
        """The four corners ``(4, 3)`` (m) in the marker frame, in detector order."""
        h = self.size / 2.0
        return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])

    def image(self, px_per_cell: int = 16, quiet_cells: int = 1) -> tuple[
            npt.NDArray[np.uint8], float]:
        """A grey printable image: the marker inside a white quiet zone of ``quiet_cells``
        cells, and the half side (m) of the whole printed square (centred on the marker)."""
        cells = self.bits + 2
        side = cells * px_per_cell
        img = cv2.aruco.generateImageMarker(self.aruco_dictionary(), self.id, side,
                                            borderBits=1)
        q = quiet_cells * px_per_cell
        out = np.full((side + 2 * q, side + 2 * q), 255, np.uint8)
        out[q:q + side, q:q + side] = img
        return out, self.size / 2.0 * (cells + 2 * quiet_cells) / cells

    def to_dict(self) -> dict[str, Any]:
        return {"dictionary": self.dictionary, "id": self.id, "size": self.size,
                "T_tool_marker": [[float(v) for v in row] for row in self.T_tool_marker]}

    @classmethod
    def from_dict(cls, d: Any) -> ToolMarker:
        """From :meth:`to_dict`'s object; :class:`MarkerError` names a bad field."""
        if not isinstance(d, dict):
            raise MarkerError(f"expected an object, got {type(d).__name__}")
        for key in ("dictionary", "id", "size", "T_tool_marker"):
            if key not in d:
                raise MarkerError(f"missing field '{key}'")
        if not isinstance(d["dictionary"], str):
            raise MarkerError(f"dictionary: expected a string, got {d['dictionary']!r}")
        if isinstance(d["size"], bool) or not isinstance(d["size"], int | float):
            raise MarkerError(f"size: expected a number (m), got {d['size']!r}")
        try:
            T = np.array(d["T_tool_marker"], dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise MarkerError("T_tool_marker: not a numeric 4x4 matrix") from err
        return cls(d["dictionary"], d["id"], float(d["size"]), T)


@dataclass(frozen=True)
class MarkerLimits:
    """When a detection is no observation.

    ``max_err_px``: RMS reprojection error of the four corners (px) above which the outline is
    not the square it should be (partly hidden, blurred, a false detection).
    ``min_side_px``: shortest side (px) below which the corners are too few pixels apart to
    fix a pose. ``max_view_angle_deg``: the most the marker's normal may turn away from the
    line of sight. ``max_offset_m`` / ``max_angle_deg``: how far the observed tool may lie
    from the expected one (when given): a real arm is millimetres and degrees off its model,
    not centimetres and tens of degrees. ``agree_m``: how close the two mirror-image
    solutions' tool positions must be for a position-only observation.
    ``ambiguity_px``: the second solution is ruled out when its error exceeds twice the
    first's plus this. ``resolve_deg``: when both fit, the expected pose picks the one nearer
    its orientation if the other is at least this much farther.
    """

    max_err_px: float = 1.0
    min_side_px: float = 12.0
    max_view_angle_deg: float = 75.0
    max_offset_m: float = 0.05
    max_angle_deg: float = 30.0
    agree_m: float = 0.002
    ambiguity_px: float = 0.3
    resolve_deg: float = 8.0


@dataclass(frozen=True)
class ToolObservation:
    """The tool as the camera saw it through the marker.

    ``pose``: ``(6,)`` tool pose in the base frame, the layout of
    :func:`policies.kinematics.pose_from_transform` (m, rad), orientation ``NaN`` when not
    known; ``T_base_tool``: ``(4, 4)`` (its rotation meaningless when the orientation is not
    known); ``err_px``: RMS reprojection error of the marker corners; ``side_px``: the
    marker's shortest side in the image; ``view_angle_deg``: angle between its normal and the
    line of sight; ``corners``: ``(4, 2)`` px as detected.
    """

    pose: FloatArray
    T_base_tool: FloatArray
    err_px: float
    side_px: float
    view_angle_deg: float
    orientation_known: bool
    corners: FloatArray

    @property
    def position(self) -> FloatArray:
        return self.pose[:3]

    def to_dict(self) -> dict[str, Any]:
        return {"pose": self.pose.tolist(), "err_px": self.err_px, "side_px": self.side_px,
                "view_angle_deg": self.view_angle_deg,
                "orientation_known": self.orientation_known, "corners": self.corners.tolist()}


class MarkerDetector:
    """Finds one marker's corners in images (the ArUco detector built once, with sub-pixel
    corner refinement)."""

    def __init__(self, marker: ToolMarker) -> None:
        self.marker = marker
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        params.cornerRefinementWinSize = 3
        params.cornerRefinementMinAccuracy = 0.01
        params.cornerRefinementMaxIterations = 50
        # A marker of 20-40 px in a 640 px image: the default minimum perimeter (3 % of the
        # image's larger side, about 19 px) would already drop a 5 px one; keep small ones.
        params.minMarkerPerimeterRate = 0.02
        self._detector = cv2.aruco.ArucoDetector(marker.aruco_dictionary(), params)

    def detect(self, image: npt.NDArray[np.uint8],
               roi: tuple[int, int, int, int] | None = None) -> tuple[FloatArray | None, str]:
        """Corners ``(4, 2)`` px of the marker in a BGR or grey image, or ``None`` and why.
        ``roi = (x0, y0, x1, y1)`` (px) looks only there (much faster on a small window)."""
        x0 = y0 = 0
        if roi is not None:
            h, w = image.shape[:2]
            x0, y0 = max(0, int(roi[0])), max(0, int(roi[1]))
            x1, y1 = min(w, int(roi[2])), min(h, int(roi[3]))
            if x1 - x0 < 8 or y1 - y0 < 8:
                return None, "marker expected outside the image"
            image = image[y0:y1, x0:x1]
        img = np.asarray(image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY),
                         np.uint8)
        corners, ids, _ = self._detector.detectMarkers(img)
        if ids is None:
            return None, "marker not found"
        hits = [c for c, i in zip(corners, ids.ravel(), strict=True) if i == self.marker.id]
        if not hits:
            return None, f"marker {self.marker.id} not found (saw ids {sorted(ids.ravel())})"
        if len(hits) > 1:
            return None, f"marker {self.marker.id} seen {len(hits)} times"
        rough = np.asarray(hits[0], np.float64).reshape(4, 2)
        fine = refine_corners(img, rough, self.marker.bits + 2)
        if fine is None:
            return None, "marker outline not found along its edges: partly hidden?"
        return fine + np.array([x0, y0], np.float64), ""


def refine_corners(gray: npt.NDArray[np.uint8], corners: FloatArray, cells: int = 6, *,
                   reach: float = 0.8, step: float = 0.05, min_contrast: float = 20.0
                   ) -> FloatArray | None:
    """The marker's corners ``(4, 2)`` px as the intersections of its four outer edges.

    ``cv2.aruco``'s corner refinement (``SUBPIX``) looks at a window around each corner, which
    on a marker of 20-30 px also takes in the code's cells next to the one-cell border: the
    corners come out about 1 % inside the true square (measured on the mock's rendered
    marker), which at 0.6 m puts the marker 6 mm too far away. Here each side is sampled
    between 20 % and 80 % of its length: along the outward normal, from ``reach`` of a cell
    within the black border to ``reach`` of a cell into the white quiet zone (a cell is the
    square's width across that side over ``cells``, the code's cells plus the border: a
    foreshortened side has narrow cells, and a fixed reach would cross the one-cell quiet zone
    into whatever lies behind it), the edge is where the intensity crosses halfway between the
    darkest level inside and the brightest outside (exact for a blurred step); a line fitted
    through these points per side, and adjacent lines intersected. ``None`` when a side has
    fewer than 3 edge points of at least ``min_contrast`` grey levels (hidden or smeared).
    """
    g = gray.astype(np.float32)
    c = np.asarray(corners, np.float64).reshape(4, 2)
    centre = c.mean(axis=0)
    lines = []
    for k in range(4):
        a, b = c[k], c[(k + 1) % 4]
        length = float(np.linalg.norm(b - a))
        if length < 4.0:
            return None
        d = (b - a) / length
        n = np.array([d[1], -d[0]])
        if n @ (a - centre) < 0:
            n = -n  # outward
        # Width across: from this side to the midpoint of the opposite one, along n.
        opposite = (c[(k + 2) % 4] + c[(k + 3) % 4]) / 2.0
        cell = float(n @ (a - opposite)) / cells
        if cell < 1.0:
            return None
        offs = np.arange(-reach * cell, reach * cell + 1e-9, step)
        ts = np.linspace(0.2, 0.8, max(5, int(length * 0.6)))
        base = a + (ts * length)[:, None] * d
        xy = base[:, None, :] + offs[None, :, None] * n
        prof = cv2.remap(g, xy[..., 0].astype(np.float32), xy[..., 1].astype(np.float32),
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        half_n = len(offs) // 2
        lo = prof[:, :half_n].min(axis=1)
        hi = prof[:, -half_n:].max(axis=1)
        mid = ((lo + hi) / 2.0)[:, None]
        up = (prof[:, :-1] < mid) & (prof[:, 1:] >= mid)  # dark to bright, going out
        ok = up.any(axis=1) & (hi - lo >= min_contrast)
        if ok.sum() < 3:
            return None
        rows = np.nonzero(ok)[0]
        j = up[rows].argmax(axis=1)  # the first crossing from inside
        p0, p1 = prof[rows, j], prof[rows, j + 1]
        f = (mid[rows, 0] - p0) / (p1 - p0)
        pts = base[rows] + ((offs[j] + f * step)[:, None]) * n
        vx, vy, x0, y0 = cv2.fitLine(pts.astype(np.float32), cv2.DIST_L2, 0, 0.01,
                                     0.01).ravel()
        lines.append((np.array([x0, y0], np.float64), np.array([vx, vy], np.float64)))
    out = np.empty((4, 2))
    for k in range(4):
        (p1, d1), (p2, d2) = lines[(k - 1) % 4], lines[k]
        A = np.array([d1, -d2]).T
        if abs(np.linalg.det(A)) < 1e-6:
            return None
        s = np.linalg.solve(A, p2 - p1)
        out[k] = p1 + s[0] * d1
    if np.abs(out - c).max() > 3.0:
        return None  # the edges say something else than the outline: not a clean view
    return out


def _rms(cam: CameraIntrinsics, obj: FloatArray, rvec: FloatArray, tvec: FloatArray,
         uv: FloatArray) -> float:
    proj, _ = cv2.projectPoints(obj.reshape(-1, 1, 3), rvec, tvec, cam.K, cam.dist_array)
    return float(np.sqrt(((proj.reshape(-1, 2) - uv) ** 2).sum(axis=1).mean()))


def marker_poses(corners: FloatArray, marker: ToolMarker, cam: CameraIntrinsics
                 ) -> list[tuple[FloatArray, float]]:
    """Both ``IPPE_SQUARE`` solutions for the corners ``(4, 2)`` px, each refined by
    Levenberg-Marquardt: ``[(T_cam_marker (4, 4), RMS px), ...]``, best fit first."""
    obj = marker.corner_points()
    uv = np.asarray(corners, np.float64).reshape(4, 2)
    n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, uv, cam.K, cam.dist_array,
                                             flags=cv2.SOLVEPNP_IPPE_SQUARE)
    out = []
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)
    for k in range(int(n)):
        r_, t_ = cv2.solvePnPRefineLM(obj, uv, cam.K, cam.dist_array, rvecs[k].copy(),
                                      tvecs[k].copy(), crit)
        r, t = np.asarray(r_, np.float64), np.asarray(t_, np.float64)
        out.append((transform_from_rt(r, t), _rms(cam, obj, r, t, uv)))
    return sorted(out, key=lambda s: s[1])


def _side_px(c: FloatArray) -> float:
    return float(min(np.linalg.norm(c[(k + 1) % 4] - c[k]) for k in range(4)))


def predicted_corners(marker: ToolMarker, cam: CameraIntrinsics, T_base_cam: npt.ArrayLike,
                      T_base_tool: npt.ArrayLike) -> FloatArray:
    """Where the marker's corners ``(4, 2)`` px should appear for the tool at ``T_base_tool``
    (``NaN`` behind the camera)."""
    from calibration.camera import project_points

    T = np.asarray(T_base_tool, np.float64) @ marker.T_tool_marker
    pts = marker.corner_points() @ T[:3, :3].T + T[:3, 3]
    return project_points(cam, T_base_cam, pts)


class ToolObserver:
    """The observed tool pose from camera images: ``observer(image, expected)`` ->
    ``(ToolObservation | None, reason)``.

    ``cam``/``T_base_cam``: the calibrated camera; ``marker``: with its measured mount.
    ``expected``: ``(4, 4)`` tool pose predicted by forward kinematics, or ``None``: when
    given, only a window around where the marker should appear is searched (``roi_margin_px``
    around its predicted corners) and an implausible observation is refused
    (:class:`MarkerLimits`)."""

    def __init__(self, marker: ToolMarker, cam: CameraIntrinsics, T_base_cam: npt.ArrayLike,
                 limits: MarkerLimits | None = None, roi_margin_px: float = 60.0) -> None:
        self.marker = marker
        self.cam = cam
        self.T_base_cam = np.asarray(T_base_cam, np.float64).copy()
        self.limits = limits or MarkerLimits()
        self.roi_margin_px = roi_margin_px
        self.detector = MarkerDetector(marker)
        self._T_marker_tool = invert_transform(marker.T_tool_marker)

    def __reduce__(self) -> tuple[Any, ...]:
        # Pickled by its settings (OpenCV's detector cannot be): an observer sent to another
        # process builds its detector there (hil.tracker.ProcessTracker).
        return (ToolObserver, (self.marker, self.cam, self.T_base_cam, self.limits,
                               self.roi_margin_px))

    def __call__(self, image: npt.NDArray[np.uint8], expected: npt.ArrayLike | None = None
                 ) -> tuple[ToolObservation | None, str]:
        roi = None
        exp = None if expected is None else np.asarray(expected, np.float64)
        if exp is not None:
            uv = predicted_corners(self.marker, self.cam, self.T_base_cam, exp)
            if not np.isfinite(uv).all():
                return None, "marker expected behind the camera"
            m = self.roi_margin_px
            lo, hi = uv.min(axis=0) - m, uv.max(axis=0) + m
            roi = (math.floor(lo[0]), math.floor(lo[1]), math.ceil(hi[0]) + 1,
                   math.ceil(hi[1]) + 1)
        corners, why = self.detector.detect(image, roi)
        if corners is None:
            return None, why
        return self.from_corners(corners, exp)

    def from_corners(self, corners: FloatArray, expected: FloatArray | None = None
                     ) -> tuple[ToolObservation | None, str]:
        """The observation from detected corners ``(4, 2)`` px (see the class docstring)."""
        lim = self.limits
        side = _side_px(corners)
        if side < lim.min_side_px:
            return None, f"marker too small ({side:.1f} px < {lim.min_side_px:g} px)"
        candidates = []
        for T_cm, err in marker_poses(corners, self.marker, self.cam):
            T_bt = self.T_base_cam @ T_cm @ self._T_marker_tool
            to_cam = -T_cm[:3, 3] / np.linalg.norm(T_cm[:3, 3])
            angle = math.degrees(math.acos(float(np.clip(T_cm[:3, 2] @ to_cam, -1.0, 1.0))))
            candidates.append((T_bt, err, angle))
        best_err = candidates[0][1]
        if best_err > lim.max_err_px:
            return None, (f"marker outline does not fit a square ({best_err:.2f} px RMS > "
                          f"{lim.max_err_px:g} px): partly hidden?")
        fits = [c for c in candidates if c[1] <= 2.0 * best_err + lim.ambiguity_px]
        why = ""
        if expected is not None:
            plausible = []
            for c in fits:
                off = float(np.linalg.norm(c[0][:3, 3] - expected[:3, 3]))
                rot = math.degrees(float(rotation_angle_between(c[0][:3, :3], expected[:3, :3])))
                if off <= lim.max_offset_m and rot <= lim.max_angle_deg:
                    plausible.append(c)
                else:
                    why = (f"implausible: the marker puts the tool {off * 1e3:.0f} mm and "
                           f"{rot:.0f} deg from its expected pose (limits "
                           f"{lim.max_offset_m * 1e3:.0f} mm, {lim.max_angle_deg:.0f} deg)")
            fits = plausible
            if len(fits) == 2:
                # Both mirror images fit the corners: the one whose orientation is nearer the
                # expected one, if the other is clearly farther (a worn arm is a few degrees
                # off its model; the mirror image usually tens).
                ang = [float(rotation_angle_between(c[0][:3, :3], expected[:3, :3]))
                       for c in fits]
                near = int(np.argmin(ang))
                if abs(ang[1] - ang[0]) >= math.radians(lim.resolve_deg):
                    fits = [fits[near]]
        if not fits:
            return None, why or "no plausible marker pose"
        T_bt, err, angle = fits[0]
        if angle > lim.max_view_angle_deg:
            return None, (f"marker seen too nearly edge-on ({angle:.0f} deg > "
                          f"{lim.max_view_angle_deg:g} deg)")
        known = len(fits) == 1
        pose = np.concatenate([T_bt[:3, 3], euler_from_matrix(T_bt[:3, :3])])
        if not known:
            spread = float(np.linalg.norm(fits[0][0][:3, 3] - fits[1][0][:3, 3]))
            if spread > lim.agree_m:
                return None, (f"marker pose ambiguous: its two mirror-image solutions put the "
                              f"tool {spread * 1e3:.1f} mm apart")
            pose[:3] = (fits[0][0][:3, 3] + fits[1][0][:3, 3]) / 2.0
            pose[3:] = np.nan
        return ToolObservation(pose, T_bt, float(err), side, float(angle), known,
                               np.asarray(corners, np.float64)), ""


# --------------------------------------------------------------------------------------------
# The mount: T_tool_marker from views at several arm poses
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MountResult:
    """The solved mount (``T_tool_marker`` in :attr:`marker`), the views used and their
    residuals, the views left out and why, and the 1-sigma uncertainty of the mount's
    position (mm, tool frame) and rotation (deg, about the tool axes)."""

    marker: ToolMarker
    views: tuple[str, ...]
    view_px: tuple[float, ...]
    rms_px: float
    position_sigma_mm: tuple[float, float, float]
    rotation_sigma_deg: tuple[float, float, float]
    skipped: tuple[tuple[str, str], ...]

    def report(self) -> dict[str, Any]:
        return {"views": len(self.views), "rms_px": self.rms_px,
                "position_sigma_mm": list(self.position_sigma_mm),
                "rotation_sigma_deg": list(self.rotation_sigma_deg),
                "poses": [{"view": n, "rms_px": e} for n, e in
                          zip(self.views, self.view_px, strict=True)],
                "skipped": [list(s) for s in self.skipped]}

    def text(self) -> str:
        T = self.marker.T_tool_marker
        t, n = T[:3, 3] * 1e3, T[:3, 2]
        ps, rs = self.position_sigma_mm, self.rotation_sigma_deg
        lines = [f"marker {self.marker.dictionary} id {self.marker.id} "
                 f"({self.marker.size * 1e3:.0f} mm) from {len(self.views)} poses",
                 f"  at ({t[0]:.1f}, {t[1]:.1f}, {t[2]:.1f}) mm in the tool frame "
                 f"(+- {ps[0]:.2f}, {ps[1]:.2f}, {ps[2]:.2f} mm), facing "
                 f"({n[0]:+.3f}, {n[1]:+.3f}, {n[2]:+.3f}) (+- {max(rs):.2f} deg)",
                 f"  reprojection {self.rms_px:.3f} px RMS over all corners"]
        lines += [f"  skipped {name}: {why}" for name, why in self.skipped]
        return "\n".join(lines)


def _mean_rotation(Rs: Sequence[FloatArray]) -> FloatArray:
    U, _, Vt = np.linalg.svd(np.sum(Rs, axis=0))
    R: FloatArray = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return R


MIN_MOUNT_VIEWS = 4
"""Views of the marker its mount needs at the least (:func:`solve_marker_mount`)."""


def solve_marker_mount(views: Sequence[tuple[str, FloatArray, FloatArray]], marker: ToolMarker,
                       cam: CameraIntrinsics, T_base_cam: npt.ArrayLike, *,
                       min_views: int = MIN_MOUNT_VIEWS, outlier_px: float = 1.5
                       ) -> MountResult:
    """``T_tool_marker`` from ``views`` ``(name, T_base_tool (4, 4), corners (4, 2) px)``:
    the tool poses from the forward kinematics of the joint readings, the corners as
    detected, the camera at ``T_base_cam``.

    Each view alone gives a mount ``inv(T_base_tool) @ T_base_cam @ T_cam_marker`` (of the
    marker's two mirror-image poses, the one that agrees with the other views); their mean
    starts a Gauss-Newton fit of the six mount parameters to every corner of every view
    (reprojection error, px). Views whose RMS exceeds ``outlier_px`` after the fit are left
    out and the fit repeated. :class:`MarkerError` with fewer than ``min_views`` views left.
    """
    Tbc = np.asarray(T_base_cam, np.float64)
    Tcb = invert_transform(Tbc)
    obj = marker.corner_points()
    data = []
    for name, T_bt, c in views:
        sols = marker_poses(np.asarray(c, np.float64), marker, cam)
        mounts = [invert_transform(np.asarray(T_bt, np.float64)) @ Tbc @ T for T, _ in sols]
        data.append((name, np.asarray(T_bt, np.float64), np.asarray(c, np.float64), mounts,
                     [e for _, e in sols]))
    if len(data) < min_views:
        raise MarkerError(f"{len(data)} views of the marker; the mount needs at least "
                          f"{min_views}, from poses that turn the tool different ways")
    # Start: the views whose best solution is clearly better than its mirror image vote.
    clear = [d[3][0] for d in data if len(d[4]) < 2 or d[4][1] > 3.0 * d[4][0] + 0.3]
    seeds = clear if len(clear) >= 2 else [d[3][0] for d in data]
    R0 = _mean_rotation([M[:3, :3] for M in seeds])
    chosen = []
    for d in data:
        M = min(d[3], key=lambda M: float(rotation_angle_between(M[:3, :3], R0)))
        chosen.append(M)
    R0 = _mean_rotation([M[:3, :3] for M in chosen])
    t0 = np.median(np.array([M[:3, 3] for M in chosen]), axis=0)

    def residuals(x: FloatArray, idx: Sequence[int]) -> FloatArray:
        M = np.eye(4)
        M[:3, :3] = matrix_from_rotation_vector(x[:3]) @ R0
        M[:3, 3] = t0 + x[3:]
        out = []
        for i in idx:
            T_cm = Tcb @ data[i][1] @ M
            r, t = cv2.Rodrigues(T_cm[:3, :3])[0], T_cm[:3, 3]
            uv, _ = cv2.projectPoints(obj.reshape(-1, 1, 3), r, t, cam.K, cam.dist_array)
            out.append((uv.reshape(-1, 2) - data[i][2]).ravel())
        return np.concatenate(out)

    def fit(idx: Sequence[int]) -> tuple[FloatArray, FloatArray]:
        x = np.zeros(6)
        J = np.zeros((8 * len(idx), 6))
        for _ in range(20):
            r = residuals(x, idx)
            for k in range(6):
                h = 1e-6
                dx = np.zeros(6)
                dx[k] = h
                J[:, k] = (residuals(x + dx, idx) - r) / h
            step = np.linalg.lstsq(J, -r, rcond=None)[0]
            x = x + step
            if np.abs(step).max() < 1e-10:
                break
        return x, J

    idx = list(range(len(data)))
    skipped: list[tuple[str, str]] = []
    for _ in range(3):
        x, J = fit(idx)
        per_view = np.sqrt((residuals(x, idx).reshape(len(idx), 4, 2) ** 2).sum(-1).mean(-1))
        bad = [i for i, e in zip(idx, per_view, strict=True) if e > outlier_px]
        if not bad:
            break
        for i, e in zip(idx, per_view, strict=True):
            if e > outlier_px:
                skipped.append((data[i][0], f"reprojection {e:.2f} px > {outlier_px:g} px "
                                            "after the fit (marker or joints not as read?)"))
        idx = [i for i in idx if i not in bad]
        if len(idx) < min_views:
            raise MarkerError(f"only {len(idx)} views agree on the marker's mount; skipped: "
                              + "; ".join(f"{n}: {w}" for n, w in skipped))
    r = residuals(x, idx)
    dof = max(1, len(r) - 6)
    sigma2 = float(r @ r) / dof
    cov = sigma2 * np.linalg.pinv(J.T @ J)
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    M = np.eye(4)
    M[:3, :3] = matrix_from_rotation_vector(x[:3]) @ R0
    M[:3, 3] = t0 + x[3:]
    per_view = np.sqrt((r.reshape(len(idx), 4, 2) ** 2).sum(-1).mean(-1))
    return MountResult(marker.with_mount(M), tuple(data[i][0] for i in idx),
                       tuple(float(e) for e in per_view),
                       float(np.sqrt((r.reshape(-1, 2) ** 2).sum(-1).mean())),
                       (float(sd[3] * 1e3), float(sd[4] * 1e3), float(sd[5] * 1e3)),
                       tuple(float(np.degrees(s)) for s in sd[:3]),  # type: ignore[arg-type]
                       tuple(skipped))


__all__ = ["DEFAULT_DICTIONARY", "DEFAULT_ID", "DEFAULT_SIZE", "MIN_MOUNT_VIEWS", "MarkerDetector",
           "MarkerError", "MarkerLimits", "MountResult", "ToolMarker", "ToolObservation",
           "ToolObserver", "marker_poses", "predicted_corners", "solve_marker_mount"]
