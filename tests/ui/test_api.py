"""The page's JSON API through FastAPI's TestClient: the access rule, a run started, followed
and stopped over HTTP on the mock, and the recordings served back."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("fastapi", reason="the ui extra is not installed (pip install 'fkdrl-hil[ui]')")
pytest.importorskip("httpx", reason="FastAPI's TestClient needs httpx (the dev extra has it)")

from fastapi.testclient import TestClient

from hil.app.controller import RunController
from hil.app.session import MockRig, Rig, RigParts, SessionError
from hil.ui.server import create_app
from policies.robot import load_robot


class UnopenableRig(Rig):
    """A rig whose port will not open: the run is refused before anything moves."""

    name = "nowhere"

    def open(self, seed: int) -> RigParts:
        raise SessionError("cannot open '/dev/ttyNONE': no such port")


def _wait(client: TestClient, until: Any, timeout: float = 60.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while True:
        status = client.get("/api/status").json()
        if until(status):
            return status
        assert time.monotonic() < deadline, status
        time.sleep(0.05)


def test_pages_and_static_files_are_served(tmp_path: Path) -> None:
    with TestClient(create_app(RunController(UnopenableRig(), tmp_path))) as client:
        assert client.get("/", follow_redirects=False).headers["location"] == "/run"
        for path in ("/run", "/recordings", "/static/run.js", "/static/common.js",
                     "/static/recordings.js", "/static/style.css"):
            assert client.get(path).status_code == 200, path
        assert 'id="stop"' in client.get("/run").text
        assert client.get("/api/status").json()["state"] == "idle"
        assert client.get("/api/snapshot").status_code == 404
        assert client.get("/api/frame.jpg").status_code == 404
        assert client.get("/api/recordings").json() == []


def test_without_a_token_only_the_local_host_is_answered(tmp_path: Path) -> None:
    with TestClient(create_app(RunController(UnopenableRig(), tmp_path))) as client:
        assert client.get("/api/status", headers={"Host": "127.0.0.1:8765"}).status_code == 200
        assert client.get("/api/status", headers={"Host": "localhost"}).status_code == 200
        got = client.get("/api/status", headers={"Host": "attacker.example:8765"})
        assert got.status_code == 403


def test_with_a_token_every_request_must_carry_it(tmp_path: Path) -> None:
    app = create_app(RunController(UnopenableRig(), tmp_path), token="s3cret")
    with TestClient(app) as client:
        assert client.get("/api/status").status_code == 401
        assert client.get("/run").status_code == 401
        assert client.get("/api/status?token=wrong").status_code == 401
        assert client.get("/api/status",
                          headers={"Authorization": "Bearer s3cret"}).status_code == 200
        assert client.get("/api/status", headers={"X-Fkdrl-Token": "s3cret"}).status_code == 200
        page = client.get("/run?token=s3cret")  # the printed address: sets the cookie
        assert page.status_code == 200
        assert client.get("/static/run.js").status_code == 200  # the cookie carries it


def test_a_change_must_come_as_json(tmp_path: Path) -> None:
    """A form on another site cannot send JSON without a preflight: it cannot start a run."""
    with TestClient(create_app(RunController(UnopenableRig(), tmp_path))) as client:
        got = client.post("/api/run", content="episodes=3",
                          headers={"Content-Type": "application/x-www-form-urlencoded"})
        assert got.status_code == 415
        assert client.get("/api/status").json()["state"] == "idle"
        assert client.post("/api/run", json={"episodes": 0}).status_code == 422


def test_a_rig_that_will_not_open_is_a_refused_run(tmp_path: Path) -> None:
    with TestClient(create_app(RunController(UnopenableRig(), tmp_path))) as client:
        assert client.post("/api/run", json={"episodes": 2}).status_code == 200
        status = _wait(client, lambda s: s["state"] == "refused")
        assert "no such port" in status["error"]
        kinds = [e["kind"] for e in client.get("/api/events").json()["events"]]
        assert kinds == ["state", "state"]


def test_a_run_on_the_mock_followed_and_stopped_over_http(tmp_path: Path) -> None:
    pytest.importorskip("pybullet", reason="the mock needs the sim extra")
    from policies.episodes import load_run

    runs = tmp_path / "runs"
    controller = RunController(MockRig(load_robot("arm4")), runs)
    with TestClient(create_app(controller)) as client:
        started = client.post("/api/run", json={"episodes": 5}).json()
        assert started["state"] in ("starting", "running")
        assert client.post("/api/run", json={"episodes": 1}).status_code == 409  # one at a time
        _wait(client, lambda s: s["tick"] is not None and s["frame_seq"] is not None)
        snap = client.get("/api/snapshot").json()
        assert snap["joints"] == ["base_yaw", "shoulder", "elbow", "wrist"]
        assert len(snap["q"]) == len(snap["command"]) == 4
        assert snap["tool_error_m"] is None or snap["tool_error_m"] >= 0
        frame = client.get("/api/frame.jpg")
        assert frame.headers["content-type"] == "image/jpeg" and frame.content[:2] == b"\xff\xd8"
        _wait(client, lambda s: s["episodes_done"] >= 1)
        assert client.post("/api/run/stop", json={}).json()["stopping"] is True
        status = _wait(client, lambda s: s["state"] in ("stopped", "finished", "failed"))
        assert status["state"] == "stopped", status
        assert status["safe_stops"][0]["cause"] == "Stop pressed on the page"
        episodes = client.get("/api/episodes").json()
        assert episodes and episodes[0]["index"] == 0
        events = client.get("/api/events?since=0").json()
        assert {"state", "episode_started", "episode_finished", "tick"} <= {
            e["kind"] for e in events["events"]}
        assert client.get(f"/api/events?since={events['last']}&wait=0.01").json()["events"] == []

        listed = client.get("/api/recordings").json()
        assert len(listed) == 1 and listed[0]["finished"] is True
        name = listed[0]["name"]
        rec = client.get(f"/api/recordings/{name}").json()
        assert rec["summary"]["safe_stops"] and rec["episodes"][0]["readable"]
        assert client.get(f"/api/recordings/{name}/diagnose").json()["robot"] == "arm4"
        assert client.get("/api/recordings/..%2F..%2Fetc").status_code == 404
        assert client.get(f"/api/recordings/{name}/episodes/99/plot.png").status_code == 404
        pytest.importorskip("matplotlib", reason="episode plots need the plot extra")
        plot = client.get(f"/api/recordings/{name}/episodes/0/plot.png")
        assert plot.status_code == 200 and plot.content[:4] == b"\x89PNG"
    rec_dir = runs / name
    loaded = load_run(rec_dir)
    assert loaded.meta["finished"] and all(e.sound for e in loaded.episodes)


def test_the_calibrate_api_without_a_wizard_says_where_to_go(tmp_path: Path) -> None:
    with TestClient(create_app(RunController(UnopenableRig(), tmp_path))) as client:
        assert client.get("/calibrate").status_code == 200
        status = client.get("/api/calibrate/status").json()
        assert status["state"] == "unavailable" and "fkdrl calibrate wizard" in status["error"]
        assert client.post("/api/calibrate", json={}).status_code == 501
        assert client.get("/api/calibrate/frame.jpg").status_code == 501


def test_the_wizard_over_http(tmp_path: Path) -> None:
    pytest.importorskip("pybullet", reason="the mock needs the sim extra")
    from hil.app.calibrate import WizardController
    from hil.sim.wizard_mock import MockEnv

    model = load_robot("arm4")
    wizard = WizardController(
        model, lambda say: MockEnv(model, "feetech", print_fn=say, servo_faults=False),
        tmp_path)
    app = create_app(RunController(MockRig(model), tmp_path), wizard=wizard)
    with TestClient(app) as client:
        assert client.post("/api/calibrate", json={"steps": ["nope"]}).status_code == 422
        assert client.post("/api/calibrate", json={"views": 2}).status_code == 422
        got = client.post("/api/calibrate", json={"steps": ["intrinsics"], "views": 4})
        assert got.status_code == 200, got.text
        assert client.post("/api/calibrate", json={}).status_code == 409  # one at a time
        deadline = time.monotonic() + 120
        while (status := client.get("/api/calibrate/status").json())["state"] == "running":
            assert time.monotonic() < deadline, status
            time.sleep(0.1)
        assert status["state"] == "done", status
        assert status["steps"]["intrinsics"] == "done"
        frame = client.get("/api/calibrate/frame.jpg")
        assert frame.status_code == 200 and frame.content[:2] == b"\xff\xd8"
        # The run takes the file the page made, and refuses it whole: intrinsics only.
        got = client.post("/api/run", json={"episodes": 1, "wizard_calibration": True})
        assert got.status_code == 409 and "calibration refused" in got.json()["detail"]
        assert "extrinsics" in got.json()["detail"]


def test_a_run_with_the_wizard_calibration_needs_one(tmp_path: Path) -> None:
    with TestClient(create_app(RunController(UnopenableRig(), tmp_path))) as client:
        got = client.post("/api/run", json={"episodes": 1, "wizard_calibration": True})
        assert got.status_code == 409 and "Calibrate page" in got.json()["detail"]


def test_the_pages_load_nothing_from_the_network() -> None:
    import re

    from hil.ui.server import STATIC

    files = sorted(STATIC.iterdir())
    assert {p.suffix for p in files} == {".html", ".js", ".css"}
    for path in files:
        text = path.read_text(encoding="utf-8")
        assert not re.search(r"(https?:)?//[\w.-]+\.[a-z]{2,}/", text), path.name
        for src in re.findall(r'(?:src|href)="([^"]+)"', text):
            assert src.startswith("/"), (path.name, src)
