"""Dropping an intrinsics view and redoing a step over the Calibrate page's JSON API, on the
mock: the intrinsics computed again without the view (RMS changed, the view gone from the
file, from views.json and from the folder, the file still read by ``fkdrl calibrate show``),
a bad view or step named in a 4xx, both refused while the wizard runs, a redo that reruns
the step into the same file."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("fastapi", reason="the ui extra is not installed (pip install 'fkdrl-hil[ui]')")
pytest.importorskip("httpx", reason="FastAPI's TestClient needs httpx (the dev extra has it)")
pytest.importorskip("pybullet", reason="the mock needs the sim extra")

from fastapi.testclient import TestClient
from ui.conftest import wait_wizard

from hil.app.calibrate import mock_wizard
from hil.app.calibrate_views import CORNERS, DROPPED, INDEX, load_corners
from hil.app.controller import RunController
from hil.app.session import MockRig
from hil.cli import main
from policies.robot import load_robot


def test_drop_a_view_then_redo_the_step(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                        ) -> None:
    model = load_robot("arm4")
    wizard = mock_wizard(model, "feetech", tmp_path)
    app = create_app_for(model, wizard, tmp_path)
    with TestClient(app) as client:
        got = client.post("/api/calibrate/drop", json={"view": "frame00001"})
        assert got.status_code == 409 and "calibrate first" in got.json()["detail"]
        got = client.post("/api/calibrate/redo", json={"step": "intrinsics"})
        assert got.status_code == 409 and "calibrate first" in got.json()["detail"]
        assert client.post("/api/calibrate", json={"steps": ["intrinsics"], "views": 6}
                           ).status_code == 200
        status = wait_wizard(client)
        assert status["state"] == "done", status
        cal_path, folder = Path(status["calibration"]), Path(status["views_dir"])
        before = status["intrinsics"]
        used = before["views_used"]
        assert len(used) >= 5, before
        assert sorted(load_corners(folder / CORNERS)) == sorted(used)

        got = client.post("/api/calibrate/drop", json={"view": "frame99999"})
        assert got.status_code == 404
        assert "frame99999" in got.json()["detail"]
        assert all(v in got.json()["detail"] for v in used)  # and says which there are

        worst = max(used, key=used.get)
        got = client.post("/api/calibrate/drop", json={"view": worst})
        assert got.status_code == 200, got.json()
        body = got.json()
        assert body["dropped"]["view"] == worst
        assert body["dropped"]["rms_px_before"] == pytest.approx(before["rms_px"])
        after = body["intrinsics"]
        assert after["rms_px"] == pytest.approx(body["dropped"]["rms_px"])
        assert after["rms_px"] != pytest.approx(before["rms_px"], rel=1e-6, abs=1e-9)
        assert sorted(after["views_used"]) == sorted(v for v in used if v != worst)
        assert {"view": worst, "rms_px": round(used[worst], 4), "reason": DROPPED} in \
            after["views_rejected"]
        saved = json.loads(cal_path.read_text(encoding="utf-8"))
        assert worst not in saved["camera"]["report"]["views_used"]
        assert saved["camera"]["report"]["rms_px"] == pytest.approx(after["rms_px"])
        index = json.loads((folder / INDEX).read_text(encoding="utf-8"))
        assert sorted(e["view"] for e in index.values()) == sorted(after["views_used"])
        for e in index.values():
            assert e["rms_px"] == pytest.approx(after["views_used"][e["view"]], abs=1e-4)
        assert not (folder / f"intrinsics-{worst}.jpg").exists()
        assert sorted(body["views_saved"]) == sorted(index)
        assert client.get(f"/api/calibrate/views/intrinsics-{worst}.jpg").status_code == 404
        capsys.readouterr()
        assert main(["calibrate", "show", str(cal_path), "--robot", "arm4"]) == 0
        assert f"{after['rms_px']:.3f}" in capsys.readouterr().out

        got = client.post("/api/calibrate/drop", json={"view": worst})  # dropped already
        assert got.status_code == 404 and worst in got.json()["detail"]

        got = client.post("/api/calibrate/redo", json={"step": "nope"})
        assert got.status_code == 422 and "'nope'" in got.json()["detail"]
        got = client.post("/api/calibrate/redo", json={"step": "intrinsics"})
        assert got.status_code == 200, got.json()
        assert got.json()["calibration"] == str(cal_path)
        assert got.json()["state"] == "running"
        if client.get("/api/calibrate/status").json()["state"] == "running":
            refused = client.post("/api/calibrate/drop", json={"view": "frame00001"})
            assert refused.status_code == 409 and "running" in refused.json()["detail"]
            refused = client.post("/api/calibrate/redo", json={"step": "intrinsics"})
            assert refused.status_code == 409 and "running" in refused.json()["detail"]
        status = wait_wizard(client)
        assert status["state"] == "done", status
        assert status["calibration"] == str(cal_path)
        assert status["steps"]["intrinsics"] == "done"
        assert any("[2/5] intrinsics: done" in m for m in status["messages"])
        redone = status["intrinsics"]
        assert DROPPED not in [r["reason"] for r in redone["views_rejected"]]
        assert sorted(load_corners(folder / CORNERS)) == sorted(redone["views_used"])
        assert sorted(status["views_saved"]) == sorted(f"intrinsics-{v}.jpg"
                                                       for v in redone["views_used"])

        # Without the corners nothing can be dropped, and the file is left as it was.
        (folder / CORNERS).unlink()
        text = cal_path.read_text(encoding="utf-8")
        got = client.post("/api/calibrate/drop", json={"view": next(iter(redone["views_used"]))})
        assert got.status_code == 409 and CORNERS in got.json()["detail"]
        assert cal_path.read_text(encoding="utf-8") == text


def create_app_for(model: Any, wizard: Any, root: Path) -> Any:
    from hil.ui.server import create_app

    return create_app(RunController(MockRig(model), root), wizard=wizard)


def _projected_views(count: int) -> tuple[Any, list[Any]]:
    """``count`` views of the default board projected by a known camera (corners with a
    little noise, px), as the intrinsics step keeps them."""
    import cv2
    import numpy as np

    from calibration.boards import default_intrinsics_board
    from calibration.intrinsics import BoardView

    board = default_intrinsics_board()
    obj = board.corner_points()
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    rng = np.random.default_rng(3)
    views = []
    for k in range(count):
        rvec = rng.uniform(-0.5, 0.5, 3)
        tvec = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 0.45])
        tvec -= cv2.Rodrigues(rvec)[0] @ obj.mean(axis=0)
        img, _ = cv2.projectPoints(obj, rvec, tvec, K, np.zeros(5))
        img = img.reshape(-1, 2) + rng.normal(0, 0.1 + 0.3 * (k == 0), (len(obj), 2))
        views.append(BoardView(f"frame{k + 1:05d}", img, obj, np.arange(len(obj), dtype=np.int32),
                               (640, 480)))
    return board, views


def test_a_drop_that_would_leave_too_few_views_is_refused_and_the_file_kept(
        tmp_path: Path) -> None:
    from calibration.intrinsics import calibrate_intrinsics
    from calibration.store import Calibration, load_calibration, save_calibration
    from hil.app.calibrate_views import (
        DropRefused,
        NoSuchView,
        drop_view,
        save_corners,
        views_folder,
    )

    model = load_robot("arm4")
    board, views = _projected_views(5)
    res = calibrate_intrinsics(views, board, reject_outliers=False)
    path = tmp_path / "calibration-arm4.json"
    save_calibration(path, Calibration.empty(model).with_step(
        "intrinsics", "done", camera=res.camera, camera_report=res.to_dict()))
    views_folder(path).mkdir()
    save_corners(views_folder(path) / CORNERS, views)
    with pytest.raises(NoSuchView, match=r"'frame00009'.*frame00001, frame00002"):
        drop_view(path, model, "frame00009")
    dropped = drop_view(path, model, "intrinsics-frame00001.jpg")  # the noisiest
    assert dropped.view == "frame00001" and dropped.rms_px < dropped.rms_px_before
    cal = load_calibration(path, model)
    assert sorted(cal.camera_report["views_used"]) == [f"frame{k:05d}" for k in (2, 3, 4, 5)]
    assert abs(cal.camera.K[0, 0] - 600.0) < 5.0
    text = path.read_text(encoding="utf-8")
    with pytest.raises(DropRefused, match="cannot drop frame00002: 3 usable view"):
        drop_view(path, model, "frame00002")
    assert path.read_text(encoding="utf-8") == text
