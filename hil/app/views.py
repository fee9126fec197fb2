"""Pictures of a run for a person: the camera's frame with the block, the target and the tool
drawn where the calibrated camera sees them, and a zoomed inset at the target so a miss of a
few millimetres shows (a whole frame shows a 10 mm miss like a 0.5 mm success).

Pure functions over images (BGR ``uint8``) and the runner's tick rows; they run on the
reader's thread, never on the control loop's.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

GREEN, MAGENTA, CYAN, YELLOW = (0, 200, 0), (255, 0, 255), (255, 255, 0), (0, 220, 255)
INSET_HALF_PX = 24
"""Half the side (px) of the frame's square around the target that the inset enlarges."""
INSET_SCALE = 4
"""How many times the inset enlarges that square (the live view's)."""
INSET_HALF_MAX_PX = 64
"""The largest half side (px) an inset grows to, to hold a tool far from the target."""


def _pixel(det: Mapping[str, Any] | None) -> tuple[float, float] | None:
    """The block's pixel in a detection dict (the locators name it differently)."""
    if not det:
        return None
    uv = det.get("pixel") or det.get("center_px") or det.get("uv")
    if uv is None and "u" in det and "v" in det:
        uv = (det["u"], det["v"])
    if uv is None or len(uv) < 2:
        return None
    u, v = float(uv[0]), float(uv[1])
    return (u, v) if math.isfinite(u) and math.isfinite(v) else None


def _points(row: Mapping[str, Any] | None) -> dict[str, Sequence[float]]:
    """The base-frame positions (m) a tick row holds: target, tool by FK, tool seen."""
    out: dict[str, Sequence[float]] = {}
    for key, name in (("p_g", "target"), ("p_e", "tool"), ("p_obs", "seen")):
        value = None if row is None else row.get(key)
        if value is not None and len(value) >= 3 and all(
                isinstance(c, float | int) and math.isfinite(c) for c in value[:3]):
            out[name] = value[:3]
    return out


def tool_error_m(row: Mapping[str, Any] | None) -> float | None:
    """Distance (m) from the tool (forward kinematics of the reading) to the target."""
    pts = _points(row)
    if "tool" not in pts or "target" not in pts:
        return None
    return float(np.linalg.norm(np.subtract(pts["tool"], pts["target"])))


def project_marks(calibration: Any, points: Mapping[str, Sequence[float]]
                  ) -> dict[str, tuple[int, int]]:
    """The pixels of base-frame ``points`` (name -> position, m) where the calibrated camera
    sees them; a point behind the camera, off any sensible pixel or without a calibration is
    left out."""
    cam = getattr(calibration, "camera", None)
    T_base_cam = getattr(calibration, "T_base_cam", None)
    if not points or cam is None or T_base_cam is None:
        return {}
    from calibration.camera import project_points

    names = list(points)
    uv = project_points(cam, T_base_cam, [points[n] for n in names])
    pixels: dict[str, tuple[int, int]] = {}
    for name, (pu, pv) in zip(names, uv, strict=True):
        if math.isfinite(pu) and math.isfinite(pv) and abs(pu) < 1e5 and abs(pv) < 1e5:
            pixels[name] = (round(pu), round(pv))
    return pixels


def draw_marks(img: Any, pixels: Mapping[str, tuple[int, int]],
               block_px: tuple[float, float] | None = None, *,
               inset_half_px: int = INSET_HALF_PX) -> None:
    """Draw on ``img`` (in place) the located block (green cross), the target (magenta
    ring), the tool (cyan dot) and the tool seen (yellow ring) at their ``pixels``, and the
    zoomed inset at the target (:func:`_inset`, ``inset_half_px``: half the side of the
    square it enlarges)."""
    import cv2

    plain = img.copy()  # the inset enlarges the scene, with only its own thin marks
    block = None if block_px is None else (round(block_px[0]), round(block_px[1]))
    if block is not None:
        cv2.drawMarker(img, block, GREEN, cv2.MARKER_CROSS, 24, 2)
    if "target" in pixels:
        cv2.circle(img, pixels["target"], 12, MAGENTA, 2, cv2.LINE_AA)
    if "seen" in pixels:
        cv2.circle(img, pixels["seen"], 7, YELLOW, 2, cv2.LINE_AA)
    if "tool" in pixels:
        cv2.circle(img, pixels["tool"], 4, CYAN, -1, cv2.LINE_AA)
    if "target" in pixels:
        _inset(img, plain, pixels if block is None else {**pixels, "block": block},
               inset_half_px)


def draw_run_view(image: Any, calibration: Any, row: Mapping[str, Any] | None,
                  detection: Mapping[str, Any] | None) -> Any:
    """A copy of ``image`` with the located block (green cross), the target (magenta ring),
    the tool by forward kinematics (cyan dot) and as the camera saw it (yellow ring), a
    zoomed inset at the target, and the tool's error in a band below. ``row``: the runner's
    tick row of this frame (``None``: no tick saw it: no target or tool to draw)."""
    import cv2

    img = np.ascontiguousarray(image).copy()
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    draw_marks(img, project_marks(calibration, _points(row)), _pixel(detection))
    err = tool_error_m(row)
    text = "tool " + ("-" if err is None else f"{err * 1e3:.1f} mm") + " from target"
    if row is None:
        text = "between episodes (no tick on this frame)"
    elif row.get("episode") is not None:
        text = f"episode {row['episode']}, step {row.get('step', '-')}: {text}"
    band = np.full((28, img.shape[1], 3), 255, dtype=np.uint8)
    cv2.putText(band, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1,
                cv2.LINE_AA)
    return np.vstack([img, band])


def inset_half_px_for(pixels: Mapping[str, tuple[int, int]]) -> int:
    """Half the side (px) of an inset square that holds the target and the tools marked
    near it: :data:`INSET_HALF_PX`, grown to take in a tool up to
    :data:`INSET_HALF_MAX_PX` from the target (a farther one is shown by the whole frame)."""
    if "target" not in pixels:
        return INSET_HALF_PX
    tu, tv = pixels["target"]
    reach = max((max(abs(p[0] - tu), abs(p[1] - tv)) for name, p in pixels.items()
                 if name in ("tool", "seen")), default=0)
    return int(min(max(INSET_HALF_PX, reach + 8), INSET_HALF_MAX_PX))


def _inset(img: Any, plain: Any, pixels: Mapping[str, tuple[int, int]],
           half_px: int = INSET_HALF_PX) -> None:
    """Paste, in the top-right corner of ``img``, the square of ``2 * half_px`` around the
    target enlarged to ``2 * INSET_HALF_PX * INSET_SCALE`` px, with the target and the tools
    marked at that scale."""
    import cv2

    h, w = plain.shape[:2]
    r = half_px
    tu, tv = pixels["target"]
    if not (r <= tu < w - r and r <= tv < h - r):
        return
    side = 2 * INSET_HALF_PX * INSET_SCALE
    scale = side / (2 * r)
    if side + 8 > min(w, h):
        return
    crop = cv2.resize(plain[tv - r:tv + r, tu - r:tu + r], (side, side),
                      interpolation=cv2.INTER_NEAREST)

    def at(p: tuple[int, int]) -> tuple[int, int]:
        return (round((p[0] - tu + r) * scale), round((p[1] - tv + r) * scale))

    if "block" in pixels:
        cv2.drawMarker(crop, at(pixels["block"]), GREEN, cv2.MARKER_TILTED_CROSS, 16, 1)
    cv2.drawMarker(crop, at(pixels["target"]), MAGENTA, cv2.MARKER_CROSS, 40, 1)
    if "seen" in pixels:
        cv2.circle(crop, at(pixels["seen"]), 10, YELLOW, 2, cv2.LINE_AA)
    if "tool" in pixels:
        cv2.circle(crop, at(pixels["tool"]), 5, CYAN, -1, cv2.LINE_AA)
    x0, y0 = w - side - 4, 4
    img[y0:y0 + side, x0:x0 + side] = crop
    cv2.rectangle(img, (x0 - 1, y0 - 1), (x0 + side, y0 + side), MAGENTA, 1)
    cv2.putText(img, f"x{scale:.0f}" if scale >= 1.95 else f"x{scale:.1f}", (x0 + 4, y0 + 16),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, MAGENTA, 1, cv2.LINE_AA)


def encode_jpeg(image: Any, quality: int = 80) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("the frame could not be encoded as JPEG")
    return bytes(buf)
