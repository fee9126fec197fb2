"""Find the coloured target block in a camera image and return its pose in the base frame.

Method
------
1. Threshold the image in HSV (hue may wrap through 0, as red does), then open and close the
   mask to remove speckle and fill small holes.
2. Every connected region is compared with the area a block would cover *at that place*:
   the region's centroid is back-projected to the block-centre plane and the block's
   silhouette is projected there. Regions far smaller are noise; far larger are not a block
   (or several blocks touching). No region left: "no block"; several: "several blocks".
3. Position: under an affine camera the silhouette of a centrally symmetric solid is centrally
   symmetric about the image of its centre, so the ray through the silhouette's centroid is
   intersected with the horizontal plane at the block's *centre* height (table height + half
   the block size; the table plane would be off by centimetres at oblique views). The small
   perspective bias is then removed by iterating: the model silhouette is projected at the
   estimate, and the estimate moves by the plane offset between the observed and the predicted
   centroids.
4. Yaw: the block's projected outline is fitted to the observed one (intersection over union,
   coarse search over a quarter turn, then a fine one). Where the top face is clearly brighter
   than the sides (lit from above), its outline is fitted too, and then straight lines are
   fitted to the top face's four edges; their corners, back-projected to the top face's plane,
   give the yaw to a fraction of a degree. A square block looks the same every quarter turn,
   so yaw is folded into ``[-pi/4, pi/4)``.
5. Confidence: the IoU of the fitted outline (1 = the region is exactly a block at that pose;
   lower when part of it is hidden by the arm, cut by the image border, or not a block).
6. From frame to frame (:class:`BlockLocator`, the runner's locator): after a frame in which
   the block was found, the next is looked at in a window around it and the fit starts from
   the last pose, with the whole image's answer; the whole image again wherever the window
   cannot decide (see the class).

From block pose to the target pose a policy is asked to reach: that rule is per robot and lives
in :func:`policies.targets.target_pose_for_block` (arm7: tool straight down over the block,
heading along its folded yaw; arm4: heading ``atan2(y, x)``, a pitch interpolated over the radial
distance, roll fixed by the geometry). :meth:`BlockDetection.target_pose` applies it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from calibration.camera import (
    CameraIntrinsics,
    FloatArray,
    pixel_to_plane,
    pixels_to_plane,
    project_points,
)
from policies.robot import RobotModel
from policies.targets import fold_quarter_turn, target_pose_for_block


@dataclass(frozen=True)
class HsvRange:
    """An HSV box in OpenCV units (H 0..179, S and V 0..255). ``h_low > h_high`` wraps through
    0 (red)."""

    h_low: int
    h_high: int
    s_low: int = 90
    s_high: int = 255
    v_low: int = 40
    v_high: int = 255

    def mask(self, hsv: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
        if self.h_low <= self.h_high:
            return np.asarray(cv2.inRange(hsv, (self.h_low, self.s_low, self.v_low),
                                          (self.h_high, self.s_high, self.v_high)), np.uint8)
        a = cv2.inRange(hsv, (self.h_low, self.s_low, self.v_low), (179, self.s_high, self.v_high))
        b = cv2.inRange(hsv, (0, self.s_low, self.v_low), (self.h_high, self.s_high, self.v_high))
        return np.asarray(cv2.bitwise_or(a, b), dtype=np.uint8)

    @classmethod
    def parse(cls, text: str) -> HsvRange:
        """``"H0,H1,S0,S1,V0,V1"`` or ``"H0,H1"`` (default S and V bounds)."""
        vals = [int(v) for v in text.split(",")]
        if len(vals) not in (2, 6):
            raise ValueError(f"HSV range needs H0,H1[,S0,S1,V0,V1], got {text!r}")
        return cls(*vals)


RED = HsvRange(170, 10)
"""Default: a saturated red, hue within 10 units of 0 either side."""


@dataclass(frozen=True)
class BlockDetection:
    """Result of :func:`locate_block`.

    ``found``: exactly one block was seen; ``count``: how many block-sized regions were seen;
    ``xy``: block centre ``(2,)`` in the base frame (m), ``nan`` when not found; ``z``: the
    centre height used (m); ``yaw``: rad, folded into ``[-pi/4, pi/4)``; ``confidence``: 0..1;
    ``pixel``: the region's centroid ``(2,)`` (px); ``reason``: why nothing was returned, or
    ``""``; ``candidates``: pixel centroids of every block-sized region.
    """

    found: bool
    count: int
    xy: FloatArray
    z: float
    yaw: float
    confidence: float
    pixel: FloatArray
    reason: str = ""
    candidates: tuple[tuple[float, float], ...] = field(default=())

    @property
    def position(self) -> FloatArray:
        """Block centre ``(3,)`` in the base frame (m)."""
        return np.array([self.xy[0], self.xy[1], self.z])

    def target_pose(self, model: RobotModel) -> FloatArray:
        """The robot's target pose ``(6,)`` for this block (the robot file's target rule)."""
        if not self.found:
            raise ValueError(f"no block to target: {self.reason}")
        return target_pose_for_block(model, self.xy, self.yaw)

    def to_dict(self) -> dict[str, Any]:
        return {"found": self.found, "count": self.count,
                "xy": [float(v) for v in self.xy], "z": self.z, "yaw": self.yaw,
                "confidence": self.confidence, "pixel": [float(v) for v in self.pixel],
                "reason": self.reason, "candidates": [list(c) for c in self.candidates]}


_UNIT_CUBE = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)],
                      dtype=np.float64)
"""The block's eight corners in half sizes; odd rows are the top (``+z``) face's."""


def _cube_corners(xy: FloatArray, z: float, yaw: float | FloatArray, size: float) -> FloatArray:
    """The block's corners ``(8, 3)`` (m, base frame), or ``(G, 8, 3)`` for ``G`` yaws."""
    a = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(a)[..., None], np.sin(a)[..., None]
    local = _UNIT_CUBE * (size / 2.0)
    x = local[:, 0] * c - local[:, 1] * s + xy[0]
    y = local[:, 0] * s + local[:, 1] * c + xy[1]
    zz = np.broadcast_to(local[:, 2] + z, x.shape)
    out: FloatArray = np.stack([x, y, zz], axis=-1)
    return out


class _Fitter:
    """Projects the block's silhouette and compares it with one mask region."""

    def __init__(self, cam: CameraIntrinsics, T_base_cam: FloatArray, z: float, size: float,
                 region: npt.NDArray[np.uint8], bbox: tuple[int, int, int, int],
                 value: npt.NDArray[np.uint8], origin: tuple[int, int] = (0, 0)) -> None:
        """``region`` (the region's pixels non-zero) and ``value`` (the V channel) are the
        image's, or a window of it whose top left pixel is ``origin``; ``bbox`` is in image
        pixels. The fit looks at the region's box padded by half its size (:meth:`patch`)."""
        self.cam, self.T, self.z, self.size = cam, T_base_cam, z, size
        ox, oy = origin
        self.x0, self.y0, x1, y1 = self.patch(bbox, (ox, oy, ox + region.shape[1],
                                                      oy + region.shape[0]))
        self.obs = region[self.y0 - oy : y1 - oy, self.x0 - ox : x1 - ox] > 0
        self.obs_area = int(self.obs.sum())
        # The top face, lit from above, is brighter than the sides: where the brightness inside
        # the region splits clearly in two (Otsu), the bright part is the top face, whose
        # outline pins the yaw far better than the silhouette alone.
        self.obs_top: npt.NDArray[np.bool_] | None = None
        val = value[self.y0 - oy : y1 - oy, self.x0 - ox : x1 - ox]
        v = val[self.obs]
        if v.size >= 20:
            t, _ = cv2.threshold(v.reshape(-1, 1), 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
            hi, lo = v[v > t], v[v <= t]
            if hi.size >= 8 and lo.size >= 8 and float(hi.mean()) - float(lo.mean()) > 25.0:
                self.obs_top = self.obs & (val > t)
        self._obs_mask = (self.obs.astype(np.uint8), self.obs_area)
        self._top_mask = None if self.obs_top is None else (
            self.obs_top.astype(np.uint8), int(self.obs_top.sum()))

    @staticmethod
    def patch(bbox: tuple[int, int, int, int], within: tuple[int, int, int, int]
              ) -> tuple[int, int, int, int]:
        """The pixels ``(x0, y0, x1, y1)`` the fit of a region with box ``bbox`` looks at:
        the box padded by half its larger side (and 4 px), clipped to ``within``."""
        x, y, w, h = bbox
        pad = max(w, h) // 2 + 4
        return (max(x - pad, within[0]), max(y - pad, within[1]),
                min(x + w + pad, within[2]), min(y + h + pad, within[3]))

    def key(self) -> tuple[Any, ...]:
        """What the fit depends on besides the camera and the block: the patch's place and
        the region's and the top face's pixels in it. Two regions with the same key give the
        same detection."""
        top = None if self.obs_top is None else np.packbits(self.obs_top).tobytes()
        return (self.x0, self.y0, self.obs.shape, np.packbits(self.obs).tobytes(), top)

    def hull(self, xy: FloatArray, yaw: float) -> FloatArray:
        uv = project_points(self.cam, self.T, _cube_corners(xy, self.z, yaw, self.size))
        return np.asarray(cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2), dtype=np.float64)

    def _iou(self, poly: FloatArray, obs: tuple[npt.NDArray[np.uint8], int]) -> float:
        """IoU of the convex polygon ``poly`` (px) with a mask ``(bytes, its area)``."""
        mask, area = obs
        pred = np.zeros(mask.shape, dtype=np.uint8)
        # 4 fractional bits: the polygon is rasterized at sub-pixel precision.
        pts = np.rint((poly - [self.x0, self.y0]) * 16).astype(np.int32)
        cv2.fillConvexPoly(pred, pts, 1, cv2.LINE_8, 4)
        # Counted by OpenCV on bytes (the search calls this a few hundred times a frame).
        inter = cv2.countNonZero(cv2.bitwise_and(pred, mask))
        union = cv2.countNonZero(pred) + area - inter
        return float(inter) / union if union else 0.0

    def iou(self, xy: FloatArray, yaw: float) -> float:
        """Silhouette IoU, averaged with the top face's IoU where the top face is seen."""
        return self.ious(xy, np.array([yaw]))[0]

    def ious(self, xy: FloatArray, yaws: FloatArray) -> list[float]:
        """:meth:`iou` at each of ``yaws``, the corners of all projected at once."""
        uv = project_points(self.cam, self.T, _cube_corners(xy, self.z, yaws, self.size)
                            ).reshape(len(yaws), 8, 2).astype(np.float32)
        out = []
        for corners in uv:
            hull = np.asarray(cv2.convexHull(corners).reshape(-1, 2), dtype=np.float64)
            score = self._iou(hull, self._obs_mask)
            if self._top_mask is not None:
                top = np.ascontiguousarray(corners[1::2])  # the four corners with +z
                quad = np.asarray(cv2.convexHull(top).reshape(-1, 2), np.float64)
                score = 0.5 * (score + self._iou(quad, self._top_mask))
            out.append(score)
        return out

    def centroid(self, xy: FloatArray, yaw: float) -> FloatArray:
        m = cv2.moments(self.hull(xy, yaw).astype(np.float32))
        return np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])

    def top_quad(self, xy: FloatArray, yaw: float) -> FloatArray:
        """The top face's four corners ``(4, 2)`` (px) in order around the face."""
        top = _cube_corners(xy, self.z, yaw, self.size)[[1, 5, 7, 3]]  # +z corners, in a loop
        return project_points(self.cam, self.T, top)

    def yaw_from_top_edges(self, xy: FloatArray, yaw0: float) -> float | None:
        """Yaw from straight lines fitted to the top face's outline: contour points are assigned
        to the nearest edge of the predicted face, a line is fitted per edge, the corners where
        neighbouring lines meet are back-projected to the top face's plane, and the directions
        of the four edges there are averaged (modulo a quarter turn). ``None`` when the top
        face is not seen well enough."""
        if self.obs_top is None:
            return None
        contours, _ = cv2.findContours(self.obs_top.astype(np.uint8), cv2.RETR_EXTERNAL,
                                       cv2.CHAIN_APPROX_NONE)
        if not contours:
            return None
        pts = max(contours, key=len).reshape(-1, 2).astype(np.float64) + np.array([self.x0, self.y0])
        quad = self.top_quad(xy, yaw0)
        dists = np.empty((len(pts), 4))
        for k in range(4):
            a, b = quad[k], quad[(k + 1) % 4]
            ab = b - a
            t = np.clip(((pts - a) @ ab) / float(ab @ ab), 0.0, 1.0)
            dists[:, k] = np.linalg.norm(pts - (a + t[:, None] * ab), axis=1)
        side = np.argmin(dists, axis=1)
        near = dists[np.arange(len(pts)), side] < 2.5
        lines = []
        for k in range(4):
            sel = pts[near & (side == k)]
            # Leave out points near the corners, where the outline is rounded by the pixels.
            if len(sel) < 5:
                return None
            a, b = quad[k], quad[(k + 1) % 4]
            t = ((sel - a) @ (b - a)) / float((b - a) @ (b - a))
            sel = sel[(t > 0.15) & (t < 0.85)]
            if len(sel) < 3:
                return None
            vx, vy, x0, y0 = cv2.fitLine(sel.astype(np.float32), cv2.DIST_HUBER, 0, 0.01,
                                         0.01).ravel()
            lines.append((np.array([x0, y0], np.float64), np.array([vx, vy], np.float64)))
        corners = []
        for k in range(4):
            (p1, d1), (p2, d2) = lines[k - 1], lines[k]
            A = np.array([d1, -d2]).T
            if abs(np.linalg.det(A)) < 1e-6:
                return None
            s_ = np.linalg.solve(A, p2 - p1)
            corners.append(p1 + s_[0] * d1)
        world = pixels_to_plane(self.cam, self.T, np.array(corners), self.z + self.size / 2.0)
        if not np.isfinite(world).all():
            return None
        edges = np.roll(world, -1, axis=0) - world
        ang = np.arctan2(edges[:, 1], edges[:, 0])
        # Circular mean on the quarter-turn circle (angles times 4).
        mean4 = np.arctan2(np.sin(4 * ang).sum(), np.cos(4 * ang).sum()) / 4.0
        # Bring it to the branch nearest to the outline fit.
        return float(yaw0 + fold_quarter_turn(mean4 - yaw0))

    def best_yaw(self, xy: FloatArray, around: float | None, span_deg: float = 2.0,
                 step_deg: float = 0.1) -> tuple[float, float]:
        """The yaw (rad) whose outline fits best at ``xy`` and its score: over a quarter turn
        in 3 degree steps (``around=None``), else within ``span_deg`` of ``around`` in
        ``step_deg`` steps, refined between the grid's neighbours."""
        if around is None:
            grid = np.radians(np.arange(-45.0, 45.0, 3.0))
        else:
            grid = around + np.radians(np.arange(-span_deg, span_deg + step_deg / 2, step_deg))
        scores = self.ious(xy, grid)
        k = int(np.argmax(scores))
        best = float(grid[k])
        # Parabolic interpolation between the grid neighbours smooths the IoU's pixel steps.
        if 0 < k < len(grid) - 1:
            s0, s1, s2 = scores[k - 1], scores[k], scores[k + 1]
            den = s0 - 2 * s1 + s2
            if den < 0:
                best += 0.5 * (s0 - s2) / den * float(grid[1] - grid[0])
        return best, scores[k]


def _camera_and_pose(calibration_or_camera: Any,
                     T_base_cam: npt.ArrayLike | None) -> tuple[CameraIntrinsics, FloatArray]:
    if isinstance(calibration_or_camera, CameraIntrinsics):
        if T_base_cam is None:
            raise ValueError("locate_block with a CameraIntrinsics needs T_base_cam")
        return calibration_or_camera, np.asarray(T_base_cam, dtype=np.float64)
    cam = calibration_or_camera.camera
    T = calibration_or_camera.T_base_cam if T_base_cam is None else T_base_cam
    if T is None:
        raise ValueError("the calibration has no extrinsics (T_base_cam); calibrate them first")
    return cam, np.asarray(T, dtype=np.float64)


def _not_found(count: int, z: float, reason: str,
               candidates: tuple[tuple[float, float], ...] = ()) -> BlockDetection:
    nan2 = np.full(2, np.nan)
    return BlockDetection(False, count, nan2, z, float("nan"), 0.0, nan2.copy(), reason,
                          candidates)


def _check_image(image_bgr: npt.NDArray[np.uint8], cam: CameraIntrinsics) -> None:
    if image_bgr.ndim != 3 or image_bgr.shape[2] != 3:
        raise ValueError(f"expected an HxWx3 BGR image, got shape {image_bgr.shape}")
    if (image_bgr.shape[1], image_bgr.shape[0]) != cam.image_size:
        raise ValueError(f"image is {image_bgr.shape[1]}x{image_bgr.shape[0]} but the camera "
                         f"was calibrated at {cam.width}x{cam.height}")


def _ranges(hsv: HsvRange | tuple[HsvRange, ...]) -> tuple[HsvRange, ...]:
    return hsv if isinstance(hsv, tuple) else (hsv,)


def _raw_mask(image_bgr: npt.NDArray[np.uint8], ranges: tuple[HsvRange, ...]
              ) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8]]:
    """The pixels of the block's colour (255) before any cleaning, and the HSV image."""
    hsv_img = np.asarray(cv2.cvtColor(image_bgr, cv2.COLOR_BGR2HSV), dtype=np.uint8)
    raw: npt.NDArray[np.uint8] = np.zeros(hsv_img.shape[:2], np.uint8)
    for r in ranges:
        raw = np.asarray(cv2.bitwise_or(raw, r.mask(hsv_img)), dtype=np.uint8)
    return raw, hsv_img


_KERNEL = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
MASK_REACH = 4
"""Pixels away from which a pixel of the cleaned mask depends on the image (an opening then a
closing with a 3x3 kernel: four passes of one pixel each): a window's mask is the whole
image's wherever it is this far inside the window."""


def _colour_mask(image_bgr: npt.NDArray[np.uint8], ranges: tuple[HsvRange, ...]
                 ) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8]]:
    """The block's colour, opened and closed to remove speckle and fill small holes, and the
    image's V (brightness) channel."""
    raw, hsv_img = _raw_mask(image_bgr, ranges)
    opened = cv2.morphologyEx(raw, cv2.MORPH_OPEN, _KERNEL)
    mask = np.asarray(cv2.morphologyEx(opened, cv2.MORPH_CLOSE, _KERNEL), dtype=np.uint8)
    return mask, hsv_img[..., 2]


def _block_sized(cam: CameraIntrinsics, T: FloatArray, z: float, size: float,
                 area_range: tuple[float, float], stats: npt.NDArray[np.int32],
                 cents: FloatArray) -> tuple[list[tuple[int, FloatArray]], int]:
    """The regions (label, block centre ``(2,)`` m from the centroid) whose area is that of a
    block at their place, and the largest region's area (px)."""
    blocks = []
    largest = 0
    for i in range(1, len(stats)):
        area = int(stats[i, cv2.CC_STAT_AREA])
        largest = max(largest, area)
        xy = pixel_to_plane(cam, T, cents[i], z)[:2]
        if not np.isfinite(xy).all():
            continue
        expected = cv2.contourArea(_hull_of(cam, T, xy, z, size))
        if expected <= 0:
            continue
        if area_range[0] * expected <= area <= area_range[1] * expected:
            blocks.append((i, xy))
    return blocks, largest


def _fit_pose(fit: _Fitter, xy: FloatArray, obs_c: FloatArray, cam: CameraIntrinsics,
              T: FloatArray, z: float, yaw0: float | None = None
              ) -> tuple[FloatArray, float, float]:
    """Position ``(2,)`` (m), yaw (rad, unfolded) and outline IoU of the block whose region
    ``fit`` holds, its centroid at ``obs_c`` (px), starting at ``xy``. ``yaw0``: a start for
    the yaw (the last frame's, when tracking) instead of the search over a quarter turn; the
    position iteration then ends as soon as it moves less than 0.01 mm, and the fine yaw
    search is left to the top face's edges where they are seen."""
    if yaw0 is None:
        yaw, score = fit.best_yaw(xy, None)
    else:
        yaw = yaw0
    # While the position moves, the yaw needs only follow it to a fraction of a degree (a
    # 0.5 degree grid, refined between its points); the last search is the fine one. (A 0.1
    # degree grid at every pass cost 160 outline fits a frame, three times the rest of the
    # localization, for the same answer to 0.1 mm.)
    for _ in range(3):
        yaw, score = fit.best_yaw(xy, yaw, span_deg=2.0, step_deg=0.5)
        pred_c = fit.centroid(xy, yaw)
        shift = pixel_to_plane(cam, T, obs_c, z)[:2] - pixel_to_plane(cam, T, pred_c, z)[:2]
        xy = xy + shift
        if yaw0 is not None and float(np.hypot(*shift)) < 1e-5:
            break
    # The fine search gives the yaw where the top face's edges are not seen, and otherwise
    # only where the edges are looked for (points within 2.5 px of the predicted face): from
    # the last pose, the 0.5 degree search already puts them there (0.25 degree moves a 30 px
    # face's edge by a tenth of a pixel).
    fine = yaw0 is None or fit.obs_top is None
    if fine:
        yaw, score = fit.best_yaw(xy, yaw, span_deg=0.6, step_deg=0.1)
    edge_yaw = fit.yaw_from_top_edges(xy, yaw)
    if edge_yaw is None and not fine:
        yaw, score = fit.best_yaw(xy, yaw, span_deg=0.6, step_deg=0.1)
    elif edge_yaw is not None:
        yaw = edge_yaw
        score = fit.iou(xy, yaw)
    return xy, yaw, score


def _judged(fit_xy: FloatArray, yaw: float, score: float, obs_c: FloatArray, z: float,
            bbox: tuple[int, int, int, int], image_size: tuple[int, int], min_confidence: float,
            cands: tuple[tuple[float, float], ...]) -> BlockDetection:
    x, y, w, h = bbox
    width, height = image_size
    reason = ""
    found = True
    if x <= 0 or y <= 0 or x + w >= width or y + h >= height:
        found, reason = False, "block cut by the image border"
    elif score < min_confidence:
        found, reason = False, (f"block outline fits poorly (IoU {score:.2f} < {min_confidence}): "
                                "partly hidden, or not a block")
    return BlockDetection(found, 1, np.asarray(fit_xy, dtype=np.float64), z,
                          float(fold_quarter_turn(yaw)), float(np.clip(score, 0.0, 1.0)),
                          obs_c, reason, cands)


def _region_mask(shape: tuple[int, ...], labels: tuple[int, int, npt.NDArray[np.int32]],
                 i: int) -> npt.NDArray[np.uint8]:
    """Region ``i`` as a mask of ``shape``, written only inside the labelled box (np.zeros
    maps zeroed pages: no pass over the whole frame while the GIL is held)."""
    lx, ly, lab = labels
    region: npt.NDArray[np.uint8] = np.zeros(shape[:2], np.uint8)
    region[ly:ly + lab.shape[0], lx:lx + lab.shape[1]] = lab == i
    return region


def _bbox(stats: npt.NDArray[np.int32], i: int) -> tuple[int, int, int, int]:
    x, y, w, h = (int(v) for v in stats[i, :4])
    return x, y, w, h


def _locate_full(image_bgr: npt.NDArray[np.uint8], cam: CameraIntrinsics, T: FloatArray,
                 model: RobotModel, ranges: tuple[HsvRange, ...], min_confidence: float,
                 area_range: tuple[float, float]) -> tuple[BlockDetection, _Fitter | None,
                                                           tuple[int, int, int, int]]:
    """:func:`locate_block` on the whole image; also the fit (``None`` when no single block
    was seen) and the block's box (px), for a tracker."""
    size = model.block_size
    z = model.table_height + size / 2.0
    mask, value = _colour_mask(image_bgr, ranges)
    _, labels, stats, cents = _regions(mask)
    blocks, largest = _block_sized(cam, T, z, size, area_range, stats, cents)
    cands = tuple((float(cents[i][0]), float(cents[i][1])) for i, _ in blocks)
    if not blocks:
        why = "no red region" if largest == 0 else \
            f"no region of a block's size (largest coloured region {largest} px)"
        return _not_found(0, z, f"no block: {why}"), None, (0, 0, 0, 0)
    if len(blocks) > 1:
        return _not_found(len(blocks), z, f"several blocks: {len(blocks)} block-sized regions "
                          f"at pixels {', '.join(f'({u:.0f}, {v:.0f})' for u, v in cands)}",
                          cands), None, (0, 0, 0, 0)
    i, xy = blocks[0]
    bbox = _bbox(stats, i)
    fit = _Fitter(cam, T, z, size, _region_mask(mask.shape, labels, i), bbox, value)
    obs_c = np.asarray(cents[i], dtype=np.float64)
    xy, yaw, score = _fit_pose(fit, xy, obs_c, cam, T, z)
    h, w = mask.shape[:2]
    return _judged(xy, yaw, score, obs_c, z, bbox, (w, h), min_confidence, cands), fit, bbox


def locate_block(image_bgr: npt.NDArray[np.uint8], calibration_or_camera: Any,
                 model: RobotModel, T_base_cam: npt.ArrayLike | None = None, *,
                 hsv: HsvRange | tuple[HsvRange, ...] = RED, min_confidence: float = 0.5,
                 area_range: tuple[float, float] = (0.35, 2.5)) -> BlockDetection:
    """Locate the block of ``model.block_size`` in a BGR image (see the module docstring).

    ``calibration_or_camera``: a :class:`calibration.store.Calibration` (its camera and
    ``T_base_cam``), or a :class:`CameraIntrinsics` with ``T_base_cam`` given. ``hsv``: one or
    several colour ranges (their union). ``area_range``: accepted region area as a fraction
    of the area a block would cover at that place. A block found with a fit below
    ``min_confidence`` is reported as not found (``reason`` says why), with the estimate kept.
    Each image on its own; :class:`BlockLocator` follows the block from frame to frame.
    """
    cam, T = _camera_and_pose(calibration_or_camera, T_base_cam)
    _check_image(image_bgr, cam)
    return _locate_full(image_bgr, cam, T, model, _ranges(hsv), min_confidence, area_range)[0]


def _regions(mask: npt.NDArray[np.uint8]) -> tuple[
        int, tuple[int, int, npt.NDArray[np.int32]], npt.NDArray[np.int32], FloatArray]:
    """``cv2.connectedComponentsWithStats(mask, connectivity=8)`` computed inside the bounding
    box of the mask's set pixels only: the same answer, at a fraction of the cost when the
    coloured pixels cover a small part of the image (labelling a whole 640x480 frame costs
    about 3 ms, a block's box a few tens of us). Returns the count, ``(x, y, labels)`` (the
    labels of the box whose top left pixel is ``(x, y)``), stats and centroids (full-image
    pixels)."""
    x, y, w, h = cv2.boundingRect(mask)
    if w == 0 or h == 0:
        return (1, (0, 0, np.zeros((0, 0), np.int32)),
                np.array([[0, 0, *mask.shape[::-1], mask.size]], np.int32), np.zeros((1, 2)))
    n, sub, stats, cents = cv2.connectedComponentsWithStats(
        np.ascontiguousarray(mask[y:y + h, x:x + w]), connectivity=8)
    labels: npt.NDArray[np.int32] = np.asarray(sub, np.int32)
    boxes: npt.NDArray[np.int32] = np.array(stats, dtype=np.int32)
    boxes[1:, cv2.CC_STAT_LEFT] += x
    boxes[1:, cv2.CC_STAT_TOP] += y
    centres: FloatArray = np.asarray(cents, np.float64) + np.array([x, y], np.float64)
    return int(n), (x, y, labels), boxes, centres


REFIT_IOU = 0.008
"""How much lower than its best since the yaw was last searched over the quarter turn the
outline's IoU may come out of the fit that starts from the last pose before the quarter turn
is searched again (sensor noise moves it by a few thousandths from frame to frame; the
neighbouring optimum the search from the last pose can stop at fits about 0.013 worse)."""


@dataclass(frozen=True)
class _Track:
    """What a :class:`BlockLocator` keeps of the last frame in which it found the block."""

    detection: BlockDetection
    bbox: tuple[int, int, int, int]
    area: int
    key: tuple[Any, ...]
    searched_iou: float
    """The outline's best IoU since the yaw was last searched over the quarter turn."""


@dataclass(frozen=True)
class BlockLocator:
    """:func:`locate_block` with its calibration (or camera and ``T_base_cam``) and robot
    bound: ``locate(image) -> BlockDetection``, the runner's locator; picklable, so it can run
    in another process (:class:`hil.tracker.ProcessTracker`).

    It follows the block from frame to frame, as a tracker does (``track=True``, the
    default): after a frame in which the block was found, the next is looked at only in a
    window around it (the block's box widened by its size on every side), and the fit starts
    from the last pose. The answer is the whole image's whenever the window decides it: the
    window's mask equals the image's there (the region and the pixels the fit looks at lie
    :data:`MASK_REACH` pixels inside it), its one block-sized region touches no edge of the
    window inside the image, and the rest of the image (every 4th pixel of every 4th row) holds
    less of the colour than half the smallest block could cover. Otherwise (the block moved
    out, a second coloured thing appeared, the fit from the last pose scores below the
    confidence or clearly below the last frame's) the whole image is looked at again. A region
    whose pixels and top face are those of the last frame gives the last frame's detection
    without a fit. Only a found block is followed: a frame without one starts afresh.
    ``stats`` counts the frames by how they were located (``full``, ``window``, ``same``).
    """

    calibration: Any
    model: RobotModel
    T_base_cam: Any = None
    track: bool = True
    hsv: HsvRange | tuple[HsvRange, ...] = RED
    min_confidence: float = 0.5
    area_range: tuple[float, float] = (0.35, 2.5)
    stats: dict[str, int] = field(default_factory=lambda: {"full": 0, "window": 0, "same": 0},
                                  compare=False, repr=False)
    _track: _Track | None = field(default=None, init=False, compare=False, repr=False)
    _min_area: float = field(default=float("nan"), init=False, compare=False, repr=False)

    def __call__(self, image_bgr: npt.NDArray[np.uint8]) -> BlockDetection:
        cam, T = _camera_and_pose(self.calibration, self.T_base_cam)
        _check_image(image_bgr, cam)
        ranges = _ranges(self.hsv)
        prior = self._track if self.track else None
        if prior is not None:
            det = self._in_window(image_bgr, cam, T, ranges, prior)
            if det is not None:
                return det
        det, fit, bbox = _locate_full(image_bgr, cam, T, self.model, ranges,
                                      self.min_confidence, self.area_range)
        self.stats["full"] += 1
        self._follow(det, fit, bbox, det.confidence)
        return det

    def reset(self) -> None:
        """Forget the block: the next frame is looked at whole."""
        object.__setattr__(self, "_track", None)

    def _follow(self, det: BlockDetection, fit: _Fitter | None,
                bbox: tuple[int, int, int, int], searched_iou: float) -> None:
        track = None
        if self.track and det.found and fit is not None:
            track = _Track(det, bbox, fit.obs_area, fit.key(), searched_iou)
        object.__setattr__(self, "_track", track)

    def _smallest_block_px(self, cam: CameraIntrinsics, T: FloatArray, z: float) -> float:
        """The least area (px) the block covers anywhere in the image (over a 9x7 grid of
        places)."""
        if not np.isnan(self._min_area):
            return self._min_area
        uv = np.stack(np.meshgrid(np.linspace(0, cam.width - 1, 9),
                                  np.linspace(0, cam.height - 1, 7)), -1).reshape(-1, 2)
        areas = [cv2.contourArea(_hull_of(cam, T, p[:2], z, self.model.block_size))
                 for p in pixels_to_plane(cam, T, uv, z) if np.isfinite(p).all()]
        least = min((a for a in areas if a > 0), default=0.0)
        object.__setattr__(self, "_min_area", float(least))
        return float(least)

    def _in_window(self, image: npt.NDArray[np.uint8], cam: CameraIntrinsics, T: FloatArray,
                   ranges: tuple[HsvRange, ...], prior: _Track) -> BlockDetection | None:
        """The detection from a window around the last one, or ``None``: look at the whole
        image (the class docstring says when)."""
        size = self.model.block_size
        z = self.model.table_height + size / 2.0
        height, width = image.shape[:2]
        x, y, w, h = prior.bbox
        m = max(w, h) + MASK_REACH + 4
        win = (max(x - m, 0), max(y - m, 0), min(x + w + m, width), min(y + h + m, height))
        wx0, wy0, wx1, wy1 = win
        mask, value = _colour_mask(image[wy0:wy1, wx0:wx1], ranges)
        n, labels, stats, cents = _regions(mask)
        inner = (wx0 > 0, wy0 > 0, wx1 < width, wy1 < height)
        for i in range(1, n):  # a region at an edge inside the image may go on outside
            rx, ry, rw, rh = _bbox(stats, i)
            if (inner[0] and rx <= 0) or (inner[1] and ry <= 0) or \
                    (inner[2] and rx + rw >= wx1 - wx0) or (inner[3] and ry + rh >= wy1 - wy0):
                return None
        stats[1:, cv2.CC_STAT_LEFT] += wx0
        stats[1:, cv2.CC_STAT_TOP] += wy0
        cents = cents + np.array([wx0, wy0], np.float64)
        blocks, _ = _block_sized(cam, T, z, size, self.area_range, stats, cents)
        if len(blocks) != 1:
            return None
        i, xy = blocks[0]
        bbox = _bbox(stats, i)
        r = MASK_REACH
        px0, py0, px1, py1 = _Fitter.patch(bbox, (0, 0, width, height))
        if (inner[0] and px0 - r < wx0) or (inner[1] and py0 - r < wy0) or \
                (inner[2] and px1 + r > wx1) or (inner[3] and py1 + r > wy1):
            return None
        if self._colour_outside(image, win, ranges) >= \
                0.5 * self.area_range[0] * self._smallest_block_px(cam, T, z):
            return None
        fit = _Fitter(cam, T, z, size, _region_mask(mask.shape, labels, i), bbox, value,
                      origin=(wx0, wy0))
        key = fit.key()
        if key == prior.key:
            self.stats["same"] += 1
            return prior.detection
        obs_c = np.asarray(cents[i], dtype=np.float64)
        last = prior.detection
        moved = float(np.hypot(*(obs_c - last.pixel)))
        yaw0 = last.yaw if moved < 3.0 and abs(fit.obs_area - prior.area) < 0.1 * prior.area \
            else None
        start = xy  # as the whole image's search starts: under the centroid
        if yaw0 is not None:  # the last pose, moved as the centroid moved
            start = last.xy + (pixel_to_plane(cam, T, obs_c, z)[:2] -
                               pixel_to_plane(cam, T, last.pixel, z)[:2])
        searched = prior.searched_iou
        fxy, yaw, score = _fit_pose(fit, start, obs_c, cam, T, z, yaw0)
        if yaw0 is None or score < searched - REFIT_IOU:
            # The outline fits clearly worse than when the yaw was last searched over the
            # quarter turn: the search from the last pose may have stopped at a neighbouring
            # optimum (or the block moved or turned): search the quarter turn.
            if yaw0 is not None:
                fxy, yaw, score = _fit_pose(fit, xy, obs_c, cam, T, z)
            searched = score
        # The best fit seen since the last search over the quarter turn is the mark to keep.
        searched = max(searched, score)
        if score < self.min_confidence:
            return None
        cands = ((float(obs_c[0]), float(obs_c[1])),)
        det = _judged(fxy, yaw, score, obs_c, z, bbox, (width, height), self.min_confidence,
                      cands)
        self.stats["window"] += 1
        self._follow(det, fit, bbox, searched)
        return det if det.found else None

    def _colour_outside(self, image: npt.NDArray[np.uint8], win: tuple[int, int, int, int],
                        ranges: tuple[HsvRange, ...]) -> float:
        """Pixels (estimated) of the block's colour outside the window ``win``, from every 4th
        pixel of every 4th row, before any cleaning (speckle counts: on the safe side)."""
        step = 4
        raw, _ = _raw_mask(np.ascontiguousarray(image[::step, ::step]), ranges)
        x0, y0, x1, y1 = (-(-v // step) for v in win)  # the samples inside the window
        raw[y0:y1, x0:x1] = 0
        return float(cv2.countNonZero(raw) * step * step)


def _hull_of(cam: CameraIntrinsics, T: FloatArray, xy: FloatArray, z: float,
             size: float) -> npt.NDArray[np.float32]:
    uv = project_points(cam, T, _cube_corners(xy, z, 0.0, size))
    return np.asarray(cv2.convexHull(uv.astype(np.float32)), dtype=np.float32)
