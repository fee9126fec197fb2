"""Dropping a hand-eye pose and a marker pose over the Calibrate page's JSON API, on the mock,
and a redo leaving the other steps' states true: the wizard's intrinsics, hand-eye
extrinsics, marker and check done from the page; each pose's error in the status; a pose
dropped and its step solved again from the poses kept (the file rewritten, the pose in its
``skipped``, its picture gone, the others relabelled, the steps measured through it stale);
an unknown pose 404, a step without poses 422, too few left 409 naming the minimum (the file
left as it was), any drop 409 while a step runs; the intrinsics redone with the marker and
the check shown stale, never skipped."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("fastapi", reason="the ui extra is not installed (pip install 'fkdrl-hil[ui]')")
pytest.importorskip("httpx", reason="FastAPI's TestClient needs httpx (the dev extra has it)")
pytest.importorskip("pybullet", reason="the mock needs the sim extra")

from fastapi.testclient import TestClient
from ui.conftest import wait_wizard

from calibration.store import load_calibration
from hil.app.calibrate import mock_wizard
from hil.app.calibrate_views import DROPPED, INDEX, POSES, load_poses
from hil.app.controller import RunController
from hil.app.session import MockRig
from hil.cli import main
from hil.ui.server import create_app
from policies.robot import load_robot


def _drop(client: TestClient, step: str, view: str) -> Any:
    return client.post("/api/calibrate/drop", json={"step": step, "view": view})


def test_hand_eye_and_marker_poses_dropped_and_a_redo_leaves_the_states_true(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    model = load_robot("arm4")
    wizard = mock_wizard(model, "feetech", tmp_path)
    app = create_app(RunController(MockRig(model), tmp_path), wizard=wizard)
    with TestClient(app) as client:
        got = client.post("/api/calibrate", json={
            "steps": ["intrinsics", "extrinsics", "marker", "check"], "views": 6,
            "extrinsics": "hand-eye"})
        assert got.status_code == 200, got.json()
        status = wait_wizard(client)
        assert status["state"] == "done", status
        assert status["steps"] == {"servos": "skipped", "intrinsics": "done",
                                   "extrinsics": "done", "marker": "done", "check": "done"}
        cal_path, folder = Path(status["calibration"]), Path(status["views_dir"])
        saved = json.loads(cal_path.read_text(encoding="utf-8"))
        he, mk = status["poses"]["extrinsics"], status["poses"]["marker"]
        assert he["minimum"] == 3 and mk["minimum"] == 4
        assert he["poses"] == {p["view"]: pytest.approx(p["rms_px"])
                               for p in saved["extrinsics"]["report"]["poses"]}
        assert len(he["poses"]) == 10 and len(mk["poses"]) >= 8, (he, mk)
        # What each step solved from is kept, pose by pose.
        for step, shown in (("extrinsics", he), ("marker", mk)):
            assert sorted(load_poses(folder / POSES[step])) == sorted(shown["poses"])

        got = _drop(client, "extrinsics", "pose99")
        assert got.status_code == 404
        assert "pose99" in got.json()["detail"] and "pose00" in got.json()["detail"]
        got = _drop(client, "servos", "pose00")
        assert got.status_code == 422 and "'servos'" in got.json()["detail"]

        # A hand-eye pose dropped: the camera pose solved again, the marker and check stale.
        before = load_calibration(cal_path, model)
        worst = max(he["poses"], key=he["poses"].get)
        got = _drop(client, "extrinsics", f"extrinsics-{worst}.jpg")  # by its picture's name
        assert got.status_code == 200, got.json()
        body = got.json()
        d = body["dropped"]
        assert (d["step"], d["view"], d["stale"]) == ("extrinsics", worst, ["marker", "check"])
        assert d["rms_px_before"] == pytest.approx(he["rms_px"])
        assert d["view_rms_px"] == pytest.approx(he["poses"][worst])
        assert d["rms_px"] != pytest.approx(d["rms_px_before"], rel=1e-6)
        assert body["steps"] == {"servos": "skipped", "intrinsics": "done",
                                 "extrinsics": "done", "marker": "stale", "check": "stale"}
        assert sorted(body["poses"]["extrinsics"]["poses"]) == sorted(
            v for v in he["poses"] if v != worst)
        assert {"view": worst, "reason": DROPPED} in body["poses"]["extrinsics"]["skipped"]
        after = load_calibration(cal_path, model)
        moved_mm = np.linalg.norm(after.T_base_cam[:3, 3] - before.T_base_cam[:3, 3]) * 1e3
        assert 0 < moved_mm < 5, moved_mm  # solved again, and still the same camera
        assert after.extrinsics_report["rms_px"] == pytest.approx(d["rms_px"])
        assert after.extrinsics_report["check"] == before.extrinsics_report["check"]  # kept
        assert not (folder / f"extrinsics-{worst}.jpg").exists()
        index = json.loads((folder / INDEX).read_text(encoding="utf-8"))
        shown = {e["view"]: e["rms_px"] for e in index.values() if e["step"] == "extrinsics"}
        assert shown == pytest.approx(d["views_used"])
        assert body["rests_on"]["marker"] == ["servos", "intrinsics", "extrinsics"]
        capsys.readouterr()
        assert main(["calibrate", "show", str(cal_path), "--robot", "arm4"]) == 0
        shown_text = capsys.readouterr().out
        assert "marker stale, check stale" in shown_text
        assert "(marker step stale: measured through a step done again since" in shown_text
        got = _drop(client, "extrinsics", worst)  # dropped already
        assert got.status_code == 404 and worst in got.json()["detail"]

        # A marker pose dropped: the mount solved again, through the new camera pose.
        mk = body["poses"]["marker"]
        worst_m = max(mk["poses"], key=mk["poses"].get)
        got = _drop(client, "marker", worst_m)
        assert got.status_code == 200, got.json()
        d = got.json()["dropped"]
        assert (d["step"], d["view"], d["stale"]) == ("marker", worst_m, [])
        assert d["rms_px"] < d["rms_px_before"]  # the worst pose gone
        assert got.json()["steps"]["marker"] == "stale"  # a drop keeps the step's state
        assert not (folder / f"marker-{worst_m}.jpg").exists()
        mount = load_calibration(cal_path, model).marker_report
        assert worst_m not in [p["view"] for p in mount["poses"]]
        assert [worst_m, DROPPED] in mount["skipped"]

        # Too few left: refused naming the minimum, the file as it was.
        for step, least in (("extrinsics", 3), ("marker", 4)):
            kept = list(client.get("/api/calibrate/status").json()["poses"][step]["poses"])
            for view in kept[:len(kept) - least]:
                assert _drop(client, step, view).status_code == 200
            text = cal_path.read_text(encoding="utf-8")
            got = _drop(client, step, kept[-1])
            assert got.status_code == 409, got.json()
            assert f"{least - 1} poses would be left" in got.json()["detail"]
            assert f"at least {least}" in got.json()["detail"]
            assert cal_path.read_text(encoding="utf-8") == text

        # The intrinsics redone: the extrinsics measured through them stale, the marker and
        # the check still stale (not skipped), the servos still skipped; any drop refused
        # while the step runs.
        got = client.post("/api/calibrate/redo", json={"step": "intrinsics"})
        assert got.status_code == 200 and got.json()["state"] == "running"
        for step, view in (("extrinsics", "pose00"), ("marker", "marker00"),
                           ("intrinsics", "frame00001")):
            refused = _drop(client, step, view)
            assert refused.status_code == 409 and "running" in refused.json()["detail"]
        status = wait_wizard(client)
        assert status["state"] == "done", status
        assert status["steps"] == {"servos": "skipped", "intrinsics": "done",
                                   "extrinsics": "stale", "marker": "stale", "check": "stale"}
        said = "\n".join(status["messages"])
        assert "extrinsics: stale now, it was measured through the intrinsics done again" in said
        assert "[4/5] marker: skipped, left stale" in said
        assert load_calibration(cal_path, model).steps == status["steps"]
        # A stale step's poses still drop (the hand-eye kept them).
        kept = list(status["poses"]["extrinsics"]["poses"])
        got = _drop(client, "extrinsics", kept[0])
        assert got.status_code == 409 and "at least 3" in got.json()["detail"]

        # The extrinsics redone: done again, the marker and the check still stale.
        got = client.post("/api/calibrate/redo", json={"step": "extrinsics"})
        assert got.status_code == 200
        status = wait_wizard(client)
        assert status["state"] == "done", status
        assert status["steps"] == {"servos": "skipped", "intrinsics": "done",
                                   "extrinsics": "done", "marker": "stale", "check": "stale"}
        assert status["poses"]["extrinsics"]["skipped"] == []  # a fresh set of poses
        assert sorted(load_poses(folder / POSES["extrinsics"])) == sorted(
            status["poses"]["extrinsics"]["poses"])


def test_table_board_extrinsics_have_no_pose_to_drop(tmp_path: Path) -> None:
    from calibration.store import Calibration, save_calibration
    from hil.app.calibrate_views import DropRefused, drop_pose

    model = load_robot("arm4")
    path = tmp_path / "calibration-arm4.json"
    save_calibration(path, Calibration.empty(model).with_step(
        "extrinsics", "done", T_base_cam=np.eye(4),
        extrinsics_report={"method": "table_board", "rms_px": 0.2}))
    with pytest.raises(DropRefused, match="board lying on the table, one view"):
        drop_pose(path, model, "extrinsics", "table")
    with pytest.raises(DropRefused, match="no marker result"):
        drop_pose(path, model, "marker", "marker00")


def test_an_unknown_extrinsics_method_is_refused_by_name(tmp_path: Path) -> None:
    model = load_robot("arm4")
    app = create_app(RunController(MockRig(model), tmp_path),
                     wizard=mock_wizard(model, "feetech", tmp_path))
    with TestClient(app) as client:
        got = client.post("/api/calibrate", json={"extrinsics": "tripod"})
        assert got.status_code == 422
        assert "'tripod'" in got.json()["detail"] and "hand-eye" in got.json()["detail"]
        assert client.get("/api/calibrate/status").json()["state"] == "idle"
