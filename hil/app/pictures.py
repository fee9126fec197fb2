"""The contact sheet of a run: one picture per episode that shows how close the tool came.

Each episode's tile is the camera's frame taken when the episode ended (the arm at its final
pose, before it goes home), with the located block (green cross), the target (magenta ring)
and the tool (cyan dot: the simulator's true tool on the mock, else the forward kinematics of
the final reading; yellow ring: the tool as the camera saw it) drawn where the calibrated
camera sees them, a zoomed inset at the target (:func:`hil.app.views.draw_marks`: a 10 mm miss
and a 0.5 mm success look alike in the whole frame, not in the inset), and the episode's
labels (index, outcome, errors in mm, steps) in a band below at a readable size.

Pure functions over images (BGR ``uint8``); :class:`ContactSheet` collects the tiles during a
run and writes the sheet at its end.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hil.app.views import (
    _pixel,
    draw_marks,
    inset_half_px_for,
    project_marks,
)

TILE_WIDTH = 480
"""Width (px) of a contact-sheet picture; its caption is drawn at this size, readable."""
COLUMNS = 4
"""Tiles per row of the sheet."""
LINE_PX = 24
"""Height (px) of a caption line (about 14 px letters at :data:`TILE_WIDTH`)."""
KEY = "magenta: target, cyan: tool, yellow: tool seen, green: block"
"""The last caption line: what the marks are."""


def caption(image: Any, lines: Sequence[str]) -> Any:
    """``image`` scaled to :data:`TILE_WIDTH` with ``lines`` of text in a band below it (at
    about 14 px letters, not squeezed over the picture)."""
    import cv2

    h = round(image.shape[0] * TILE_WIDTH / image.shape[1])
    tile = cv2.resize(image, (TILE_WIDTH, h), interpolation=cv2.INTER_AREA)
    band = np.full((LINE_PX * len(lines) + 8, TILE_WIDTH, 3), 255, dtype=np.uint8)
    for i, text in enumerate(lines):
        cv2.putText(band, text, (8, LINE_PX * (i + 1) - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.55,
                    (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([tile, band])


def mark_target(image: Any, calib: Any, target_m: Any, tool_m: Any) -> Any:
    """A copy of ``image`` with the target position (magenta ring and cross) and the tool
    position (cyan dot) drawn where the calibrated camera sees them (base frame, m)."""
    import cv2

    from calibration.camera import project_points

    img = image.copy()
    uv = project_points(calib.camera, calib.T_base_cam, [target_m, tool_m])
    (tu, tv), (pu, pv) = uv
    if all(map(math.isfinite, (tu, tv))):
        cv2.circle(img, (round(tu), round(tv)), 12, (255, 0, 255), 2, cv2.LINE_AA)
        cv2.drawMarker(img, (round(tu), round(tv)), (255, 0, 255), cv2.MARKER_CROSS, 30, 1)
    if all(map(math.isfinite, (pu, pv))):
        cv2.circle(img, (round(pu), round(pv)), 4, (255, 255, 0), -1, cv2.LINE_AA)
    return img


def _mm(value: Any) -> str:
    if value is None or not isinstance(value, float | int) or not math.isfinite(value):
        return "-"
    return f"{value * 1e3:.1f} mm"


def episode_lines(index: int, status: str, success: bool, steps: int, *,
                  judged_m: float | None, judge: str = "fk", true_m: float | None = None,
                  seen_m: float | None = None) -> list[str]:
    """The labels of an episode's tile: its index, outcome and steps; the tool's error to the
    target (m, shown in mm) as judged (``judge``: ``fk`` or ``camera``), as the simulator
    measured it (``true_m``, the mock only) and as the camera saw it (``seen_m``); the key."""
    outcome = "success" if success else status
    head = f"episode {index}: {outcome}, {steps} step{'s' if steps != 1 else ''}"
    errors = []
    if true_m is not None:
        errors.append(f"true {_mm(true_m)}")
    errors.append(f"judged ({judge}) {_mm(judged_m)}")
    if seen_m is not None and judge != "camera":
        errors.append(f"camera {_mm(seen_m)}")
    return [head, "error " + ", ".join(errors), KEY]


def episode_tile(image: Any, calibration: Any, *, target_m: Sequence[float] | None,
                 tool_m: Sequence[float] | None, lines: Sequence[str],
                 seen_m: Sequence[float] | None = None,
                 detection: Mapping[str, Any] | None = None) -> Any:
    """An episode's tile: ``image`` (the final frame) with the block located by
    ``detection``, the target, the tool and the tool seen (base-frame positions, m) marked,
    the zoomed inset at the target, then ``lines`` below (:func:`caption`)."""
    import cv2

    img = np.ascontiguousarray(image).copy()
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    points = {name: list(p[:3]) for name, p in (("target", target_m), ("tool", tool_m),
                                                   ("seen", seen_m))
              if p is not None and len(p) >= 3 and all(math.isfinite(c) for c in p[:3])}
    pixels = project_marks(calibration, points)
    draw_marks(img, pixels, _pixel(detection), inset_half_px=inset_half_px_for(pixels))
    return caption(img, lines)


class ContactSheet:
    """The tiles of a run's episodes, written as one picture (``path``) at the end."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.tiles: list[Any] = []

    def add(self, tile: Any) -> None:
        self.tiles.append(tile)

    def write(self) -> Path | None:
        """Write the sheet (``None``: no tile to write). Raises :class:`OSError` when the
        file cannot be written."""
        if not self.tiles:
            return None
        import cv2

        from hil.recorder import contact_sheet

        self.path.parent.mkdir(parents=True, exist_ok=True)
        # Each tile carries its caption below the picture (caption); none drawn over it.
        sheet = contact_sheet(self.tiles, [], columns=COLUMNS, width=TILE_WIDTH)
        if not cv2.imwrite(str(self.path), sheet):
            raise OSError(f"cannot write {self.path}")
        return self.path
