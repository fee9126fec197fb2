"""The contact sheet's tiles (hil.app.pictures): the zoomed inset at the target tells a 10 mm
miss from a 0.5 mm success, and the labels are drawn below the picture at a readable size."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from calibration.camera import project_points
from calibration.store import load_calibration
from hil.app.pictures import TILE_WIDTH, ContactSheet, episode_lines, episode_tile
from hil.app.views import INSET_HALF_PX, INSET_SCALE
from policies.assets import resolve_calibration
from policies.robot import load_robot

TARGET = np.array([0.17, 0.02, 0.03])
FRAME = (480, 640)


@pytest.fixture(scope="module")
def calib() -> Any:
    return load_calibration(resolve_calibration("shipped:arm4"), load_robot("arm4"))


def _tile(calib: Any, miss_m: float, lines: list[str] | None = None) -> np.ndarray:
    image = np.full((*FRAME, 3), 128, dtype=np.uint8)
    return episode_tile(image, calib, target_m=TARGET, tool_m=TARGET + np.array([miss_m, 0.0, 0.0]),
                        lines=lines or ["episode 0"])


def _inset_box() -> tuple[slice, slice]:
    """Where the inset lies in a tile (the frame scaled to TILE_WIDTH)."""
    k = TILE_WIDTH / FRAME[1]
    side = 2 * INSET_HALF_PX * INSET_SCALE
    x0, y0 = FRAME[1] - side - 4, 4
    return slice(int(y0 * k) + 2, int((y0 + side) * k) - 2), \
        slice(int(x0 * k) + 2, int((x0 + side) * k) - 2)


def _cyan(img: np.ndarray) -> np.ndarray:
    b, g, r = (img[..., i].astype(int) for i in range(3))
    return (b > 200) & (g > 200) & (r < 90)


def _tool_in_inset(tile: np.ndarray) -> np.ndarray:
    """The centre (x, y, px) of the cyan tool dot inside the inset."""
    ys, xs = np.nonzero(_cyan(tile[_inset_box()]))
    assert xs.size, "no tool in the inset"
    return np.array([xs.mean(), ys.mean()])


def test_the_inset_shows_a_10_mm_miss_apart_from_a_half_mm_success(calib: Any) -> None:
    hit, miss = _tile(calib, 0.0005), _tile(calib, 0.010)
    box = _inset_box()
    assert (hit[box] != miss[box]).any()
    # Where the tool lies in the inset: at its centre (the target) for the success; for the
    # miss, as many inset pixels away as 10 mm are camera pixels, times the zoom.
    k = TILE_WIDTH / FRAME[1]
    (tu, _), (mu, _) = project_points(calib.camera, calib.T_base_cam,
                                      [TARGET, TARGET + np.array([0.010, 0.0, 0.0])])
    frame_px = abs(mu - tu)
    assert frame_px > 3  # the whole frame shows the miss as a few pixels only
    shift = np.linalg.norm(_tool_in_inset(miss) - _tool_in_inset(hit))
    assert shift == pytest.approx(frame_px * INSET_SCALE * k, rel=0.25)
    assert shift > 4 * frame_px * k * 0.75


def test_a_tool_far_off_the_target_still_shows_in_the_inset(calib: Any) -> None:
    """The inset grows (less zoom) to hold a tool up to 64 px away."""
    far = _tile(calib, 0.030)
    assert _cyan(far[_inset_box()]).any()


def test_the_labels_are_drawn_below_the_picture_in_readable_lines(calib: Any) -> None:
    lines = episode_lines(3, "timeout", False, 40, judged_m=0.0101, true_m=0.0123,
                          seen_m=0.011)
    assert lines[0] == "episode 3: timeout, 40 steps"
    assert lines[1] == "error true 12.3 mm, judged (fk) 10.1 mm, camera 11.0 mm"
    assert episode_lines(0, "complete", True, 1, judged_m=0.0004, judge="camera",
                         seen_m=0.0004)[:2] == ["episode 0: success, 1 step",
                                                "error judged (camera) 0.4 mm"]
    tile = _tile(calib, 0.0005, lines)
    h = round(FRAME[0] * TILE_WIDTH / FRAME[1])
    assert tile.shape[1] == TILE_WIDTH and tile.shape[0] > h + 3 * 20
    band = tile[h:]
    ink = (band < 100).all(axis=2)
    rows = np.flatnonzero(ink.any(axis=1))
    # Three lines of ink, each at least 10 px tall (about 14 px letters), none over the frame.
    groups = np.split(rows, np.flatnonzero(np.diff(rows) > 3) + 1)
    assert len(groups) == len(lines)
    assert all(np.ptp(g) >= 9 for g in groups), [np.ptp(g) for g in groups]
    for g in groups:  # each line written across the tile, inside it
        cols = np.flatnonzero(ink[g].any(axis=0))
        assert cols.min() >= 4 and cols.max() < TILE_WIDTH - 4 and np.ptp(cols) > 150


def test_the_sheet_is_written_with_every_tile(calib: Any, tmp_path: Path) -> None:
    sheet = ContactSheet(tmp_path / "contact_sheet.png")
    assert sheet.write() is None  # no episode, no picture
    for miss in (0.0005, 0.010, 0.002, 0.0, 0.004):
        sheet.add(_tile(calib, miss))
    path = sheet.write()
    assert path is not None
    picture = cv2.imread(str(path))
    assert picture.shape[1] == 4 * TILE_WIDTH and picture.shape[0] == 2 * _tile(calib, 0).shape[0]
