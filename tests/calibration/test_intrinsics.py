"""Intrinsics from rendered views (known truth) and from real photographs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calibration.boards import BoardSpec, default_intrinsics_board
from calibration.camera import CameraIntrinsics
from calibration.intrinsics import (
    BoardView,
    CalibrationFailed,
    calibrate_intrinsics,
    capture_views,
    detect_board,
    detect_in_files,
    list_images,
    outlier_threshold,
)
from policies.robot import RobotModel

from .conftest import REAL_PHOTOS, TRUE_DIST, TRUE_K, render_views

BOARD = default_intrinsics_board()


def _views(images: list[np.ndarray], board: BoardSpec = BOARD) -> list[BoardView]:
    views = [detect_board(img, board, f"v{i:02d}") for i, img in enumerate(images)]
    return [v for v in views if v is not None]


def _distortion_field(cam: CameraIntrinsics, dist: tuple[float, ...],
                      inset: float = 0.1) -> np.ndarray:
    """Pixels where a grid of ideal (pinhole) image points lands with ``dist``; the grid spans
    the image less ``inset`` of its size on each side (where the views put corners)."""
    u, v = np.meshgrid(np.linspace(inset * cam.width, (1 - inset) * cam.width, 12),
                       np.linspace(inset * cam.height, (1 - inset) * cam.height, 9))
    xy = np.stack([(u.ravel() - cam.cx) / cam.fx, (v.ravel() - cam.cy) / cam.fy,
                   np.ones(u.size)], axis=1)
    out, _ = cv2.projectPoints(xy, np.zeros(3), np.zeros(3), cam.K, np.array(dist))
    return out.reshape(-1, 2)


def test_rendered_views_recover_the_camera(chessboard_views: tuple) -> None:
    images, truth = chessboard_views
    views = _views(images)
    assert len(views) >= 10
    res = calibrate_intrinsics(views, BOARD)
    cam = res.camera
    assert res.rms < 0.3
    assert abs(cam.fx / truth.fx - 1) < 0.005
    assert abs(cam.fy / truth.fy - 1) < 0.005
    assert abs(cam.cx - truth.cx) < 3 and abs(cam.cy - truth.cy) < 3
    assert res.rejected == []
    assert set(res.view_errors) == {v.name for v in views}
    assert all(e < 0.3 for e in res.view_errors.values())
    d = res.to_dict()
    assert d["image_size"] == [640, 480] and len(d["views_used"]) == len(views)
    assert res.coverage.fraction > 0.4
    assert np.abs(res.coverage.tilts_deg).max() > 20


def test_distortion_is_recovered(distorted_views: tuple) -> None:
    images, truth = distorted_views
    res = calibrate_intrinsics(_views(images), BOARD)
    assert res.rms < 0.3
    assert abs(res.camera.fx / TRUE_K.fx - 1) < 0.005
    assert abs(res.camera.fy / TRUE_K.fy - 1) < 0.005
    assert res.camera.dist[0] == pytest.approx(TRUE_DIST[0], abs=0.03)
    # The coefficients trade off against each other; the displacement they cause must agree
    # where the views have corners (the extreme image corners are extrapolation).
    field_true = _distortion_field(truth, TRUE_DIST)
    field_est = _distortion_field(truth, res.camera.dist)
    assert np.abs(field_true - field_est).max() < 1.0
    no_dist = _distortion_field(truth, (0.0,) * 5)
    assert np.abs(field_true - no_dist).max() > 8  # the distortion was there to find


def test_outlier_views_are_rejected_and_reported(chessboard_views: tuple) -> None:
    images, _ = chessboard_views
    views = _views(images)
    rng = np.random.default_rng(0)
    bad = views[3]
    # A misdetected or blurred view: corners off by about 2 px.
    noisy = BoardView("blurred", bad.image_points + rng.normal(0, 2.0, bad.image_points.shape),
                      bad.object_points, bad.ids, bad.image_size)
    res = calibrate_intrinsics([*views, noisy], BOARD)
    assert [r[0] for r in res.rejected] == ["blurred"]
    assert "outlier limit" in res.rejected[0][2]
    assert res.rms < 0.3
    kept = calibrate_intrinsics([*views, noisy], BOARD, reject_outliers=False)
    assert kept.rms > res.rms


def test_outlier_threshold_is_robust() -> None:
    assert outlier_threshold([0.1, 0.11, 0.12, 0.1]) == pytest.approx(0.25)  # the floor
    assert outlier_threshold([1.0, 1.1, 0.9, 1.0]) >= 2.0


def test_too_few_views_is_a_clear_error(chessboard_views: tuple) -> None:
    images, _ = chessboard_views
    with pytest.raises(CalibrationFailed, match="at least 4"):
        calibrate_intrinsics(_views(images[:2]), BOARD)


def test_charuco_views_calibrate(arm4: RobotModel) -> None:
    board = BoardSpec("charuco", 7, 5, 0.035, 0.026, "5X5_100")
    images, truth = render_views(arm4, board, None, 8, seed=3)
    views = _views(images, board)
    assert len(views) >= 6
    res = calibrate_intrinsics(views, board)
    assert res.rms < 0.3
    assert abs(res.camera.fx / truth.fx - 1) < 0.005


def test_capture_keeps_still_and_new_views(chessboard_views: tuple) -> None:
    images, _ = chessboard_views
    blank = np.full_like(images[0], 200)
    stream = []
    for img in images[:5]:
        stream += [blank, img, img, img, img]  # board appears, held still
    stream += [images[0]] * 4  # the same view again: not new
    got = list(capture_views(iter(stream), BOARD, target_views=10))
    state = got[-1][0]
    assert len(state.views) == 5
    assert any("too close" in msg for _, _, msg in got)


@pytest.mark.skipif(not (REAL_PHOTOS / "left01.jpg").exists(),
                    reason="real chessboard photos come with Debian's opencv-doc package")
def test_real_photographs_calibrate() -> None:
    board = BoardSpec("chessboard", 9, 6, 0.025)
    paths = [p for p in list_images(REAL_PHOTOS) if p.name[:4] == "left" and p.name[4:6].isdigit()]
    views, skipped = detect_in_files(paths, board)
    assert len(views) >= 12, skipped
    res = calibrate_intrinsics(views, board)
    assert res.rms < 0.5
    # OpenCV's own sample calibration of these photos finds fx ~ 533 px, k1 ~ -0.28.
    assert 520 < res.camera.fx < 545 and 520 < res.camera.fy < 545
    assert -0.35 < res.camera.dist[0] < -0.2
