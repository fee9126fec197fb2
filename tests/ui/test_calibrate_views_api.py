"""The Calibrate page's saved views over HTTP, on the mock: one picture per view the
intrinsics step kept, each served, none else (no other name, no path out of the folder)."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

pytest.importorskip("fastapi", reason="the ui extra is not installed (pip install 'fkdrl-hil[ui]')")
pytest.importorskip("httpx", reason="FastAPI's TestClient needs httpx (the dev extra has it)")
pytest.importorskip("pybullet", reason="the mock needs the sim extra")

from fastapi.testclient import TestClient

from hil.app.calibrate import mock_wizard
from hil.app.calibrate_views import views_folder
from hil.app.controller import RunController
from hil.app.session import MockRig
from hil.ui.server import create_app
from policies.robot import load_robot


def test_the_page_s_wizard_saves_its_views_and_serves_them(tmp_path: Path) -> None:
    model = load_robot("arm4")
    wizard = mock_wizard(model, "feetech", tmp_path)
    app = create_app(RunController(MockRig(model), tmp_path), wizard=wizard)
    with TestClient(app) as client:
        assert client.post("/api/calibrate", json={"steps": ["intrinsics"], "views": 5}
                           ).status_code == 200
        deadline = time.monotonic() + 120
        while (status := client.get("/api/calibrate/status").json())["state"] == "running":
            assert time.monotonic() < deadline, status
            time.sleep(0.1)
        assert status["state"] == "done", status
        used = status["intrinsics"]["views_used"]
        rejected = [r["view"] for r in status["intrinsics"]["views_rejected"]]
        assert sorted(status["views_saved"]) == sorted(f"intrinsics-{v}.jpg" for v in used)
        folder = Path(status["views_dir"])
        assert folder == views_folder(Path(status["calibration"]))
        assert sorted(p.name for p in folder.glob("*.jpg")) == sorted(status["views_saved"])
        assert not any(v in name for v in rejected for name in status["views_saved"])
        for name in status["views_saved"]:
            got = client.get(f"/api/calibrate/views/{name}")
            assert got.status_code == 200 and got.content[:2] == b"\xff\xd8"
        (folder / "other.jpg").write_bytes(b"\xff\xd8")
        for name in ("other.jpg", "..%2Fcalibration.json", "views.json"):
            assert client.get(f"/api/calibrate/views/{name}").status_code == 404
