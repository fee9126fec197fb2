"""The Calibrate page's wizard on an arm (``fkdrl ui --port-device PORT --camera CAM``): the
hardware env on a servo port, the person's questions asked through the page and answered
there, the joints read live. On ``fkdrl mock serve``'s pty (a device path, as an arm's), and
on the in-process mock's port with the test turning the limp joints as a person would."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from hil.app.calibrate import WizardController, hardware_wizard
from policies.robot import load_robot

pytest.importorskip("pybullet", reason="the mock needs the sim extra")


def _until(what: Callable[[], Any], timeout: float = 60.0) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = what()
        if got:
            return got
        time.sleep(0.02)
    raise AssertionError(f"not within {timeout} s")


def _next_question(wizard: WizardController, after: int | None) -> dict[str, Any] | None:
    q = wizard.status()["question"]
    return q if q is not None and q["seq"] != after else None


@pytest.mark.fkdrl_robot("arm4")
def test_the_page_asks_the_servo_step_s_questions_on_a_served_mock_and_shows_the_joints(
        fkdrl_pty: str, tmp_path: Path) -> None:
    import cv2
    import numpy as np

    model = load_robot("arm4")
    camera = tmp_path / "camera"
    camera.mkdir()
    for k in range(2):
        cv2.imwrite(str(camera / f"f{k}.png"), np.full((48, 64, 3), 60 * k, np.uint8))
    wizard = hardware_wizard(model, fkdrl_pty, "feetech", str(camera), tmp_path)
    assert wizard.status()["rig"] == "hardware"
    session = wizard.start(["servos"])
    try:
        q = _until(lambda: _next_question(wizard, None))
        assert "reference pose" in q["text"] and q["choices"] == [""]
        # The camera is shown live while the person answers.
        seen = _until(lambda: wizard.status()["frame_seq"])
        _until(lambda: wizard.status()["frame_seq"] > seen + 2)
        # The joints are read while the person holds the pose: several readings, live.
        first = _until(lambda: wizard.status()["joints"])
        assert first["joints"] == [j.name for j in model.joints]
        assert all(isinstance(t, int) and 0 <= t < 4096 for t in first["ticks"])
        _until(lambda: wizard.status()["joints"]["seq"] > first["seq"] + 2)
        with pytest.raises(ValueError, match="not waiting"):
            wizard.answer(q["seq"] + 100, "")
        wizard.answer(q["seq"], "")
        with pytest.raises(ValueError, match="not waiting"):
            wizard.answer(q["seq"], "")  # answered already
        while "POSITIVE" not in q["text"]:
            q = _until(lambda q=q: _next_question(wizard, q["seq"]))
            if "POSITIVE" not in q["text"]:
                wizard.answer(q["seq"], "")
        assert f"Turn joint {model.joints[0].name!r}" in q["text"]
        # While the person turns the joint, the step samples it (50 Hz), shown on the page.
        seq = wizard.status()["joints"]["seq"]
        _until(lambda: wizard.status()["joints"]["seq"] > seq + 10)
        assert any("? Turn joint" in m for m in wizard.status()["messages"])
        assert wizard.stop()
        assert session.join(30)
        status = wizard.status()
        assert status["state"] == "stopped" and status["question"] is None
        assert status["steps"]["servos"] != "done"
    finally:
        wizard.shutdown()
    # The port was closed: a second session opens it and asks again.
    again = wizard.start(["servos"])
    try:
        assert "reference pose" in _until(lambda: _next_question(wizard, None))["text"]
    finally:
        wizard.shutdown()
    assert again.ended


def test_the_servo_step_done_through_the_page_finds_the_mounting(tmp_path: Path) -> None:
    """The mock's servos with zero offsets and one reversed (as ``calibrate wizard --mock``);
    the test is the person: at each question it moves the limp arm (the mock world's
    operator) and presses Continue. The step finds the mounting the mock has."""
    from calibration.servos import reference_pose
    from calibration.store import load_calibration
    from hil.sim.wizard_mock import MockEnv

    model = load_robot("arm4")
    names = [j.name for j in model.joints]
    world = MockEnv(model, seed=3, print_fn=lambda s: None)
    try:
        wizard = hardware_wizard(model, world.mock.url, "feetech", None, tmp_path)
        session = wizard.start(["servos"])

        def moving() -> None:
            time.sleep(0.01)  # the person's hand: 2 degrees per 10 ms

        seq: int | None = None
        try:
            while not session.ended:
                q = _next_question(wizard, seq)
                if q is None:
                    time.sleep(0.02)
                    continue
                text, seq = q["text"], q["seq"]
                if "reference pose" in text:
                    world.operator.hold_reference_pose(reference_pose(model))
                else:
                    name = text.split("'")[1]
                    j = names.index(name)
                    if "POSITIVE" in text:
                        world.operator.turn_positive(j, name, moving)
                    else:
                        lim = model.joints[j]
                        world.operator.sweep(j, name, lim.lower, lim.upper, moving)
                wizard.answer(seq, "")
            assert session.join(10)
        finally:
            wizard.shutdown()
        status = wizard.status()
        assert status["state"] == "done", status
        assert status["steps"]["servos"] == "done"
        assert load_calibration(session.out, model).servo_map == world.true_servo_map
        assert any("reference pose reads within" in m for m in status["messages"])
    finally:
        world.close()


def test_fkdrl_ui_on_a_port_and_a_camera_calibrates_from_the_page(
        fkdrl_pty: str, tmp_path: Path) -> None:
    """``fkdrl ui --port-device PTY --camera FOLDER`` with no calibration yet: the page's
    wizard takes the intrinsics views from that camera (a folder of the mock's board views,
    each held for three frames), saves them drawn, and serves them."""
    import json
    import urllib.request

    import cv2

    from calibration.boards import default_intrinsics_board
    from hil.sim.wizard_mock import MockEnv

    from .conftest import get_json

    pytest.importorskip("fastapi", reason="the ui extra is not installed")
    model = load_robot("arm4")
    camera = tmp_path / "camera"
    camera.mkdir()
    world = MockEnv(model, seed=0, print_fn=lambda s: None)
    try:
        for k, image in enumerate(world.intrinsics_frames(default_intrinsics_board())):
            cv2.imwrite(str(camera / f"f{k:03d}.png"), image)
            if k >= 3 * 12 - 1:
                break
    finally:
        world.close()
    runs = tmp_path / "runs"
    server = _ui_server(runs, ["--port-device", fkdrl_pty, "--camera", str(camera)])
    try:
        status = get_json(server.url + "/api/calibrate/status")
        assert status["rig"] == "hardware" and status["state"] == "idle"
        body = json.dumps({"steps": ["intrinsics"], "views": 5}).encode()
        req = urllib.request.Request(server.url + "/api/calibrate", body,
                                     {"Content-Type": "application/json"})
        urllib.request.urlopen(req, timeout=10).read()
        status = _until(lambda: (s := get_json(server.url + "/api/calibrate/status"))["state"]
                        != "running" and s, timeout=120)
        assert status["state"] == "done", status
        saved = status["views_saved"]
        used = status["intrinsics"]["views_used"]
        assert sorted(saved) == sorted(f"intrinsics-{v}.jpg" for v in used)
        with urllib.request.urlopen(server.url + "/api/calibrate/views/" + saved[0],
                                    timeout=10) as r:
            assert r.headers["content-type"] == "image/jpeg" and r.read(2) == b"\xff\xd8"
        assert Path(status["views_dir"]).is_dir()
    finally:
        server.close()


def _ui_server(runs: Path, args: list[str]) -> Any:
    """``fkdrl ui`` with ``args`` instead of ``--mock`` (the conftest's :class:`UiServer`
    runs ``--mock``)."""
    from .conftest import UiServer

    class OnAPort(UiServer):
        def __init__(self) -> None:
            import subprocess
            import sys

            from .conftest import free_port, get_json

            self.port = free_port()
            self.runs = runs
            self.url = f"http://127.0.0.1:{self.port}"
            self.log = runs.parent / f"ui-{self.port}.log"
            self._log = open(self.log, "w")  # noqa: SIM115 - closed in close()
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "hil", "ui", *args, "--robot", "arm4", "--port",
                 str(self.port), "--runs", str(runs)], stdout=self._log,
                stderr=subprocess.STDOUT)
            deadline = time.monotonic() + 60
            while True:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"fkdrl ui exited: {self.log.read_text()}")
                try:
                    get_json(self.url + "/api/status", timeout=1.0)
                    return
                except OSError as err:
                    if time.monotonic() > deadline:
                        self.close()
                        raise RuntimeError(f"fkdrl ui did not answer: {self.log.read_text()}"
                                           ) from err
                    time.sleep(0.2)

    return OnAPort()
