"""The application layer of a run (hil.app): the event log, the tap on the recording, the
pictures, the recordings' names; and one run on the mock, stopped, its recording intact."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil.app.calibrate import WizardController, draw_wizard_view
from hil.app.events import EventLog, LatestSlot
from hil.app.recordings import RecordingNotFound, list_recordings, resolve
from hil.app.session import RunPlan, TickTap
from hil.app.views import draw_run_view, encode_jpeg, tool_error_m


def test_event_log_numbers_events_and_says_when_some_were_dropped() -> None:
    log = EventLog(size=3)
    for i in range(5):
        log.publish("tick", {"i": i})
    events, dropped = log.since(0)
    assert [e.seq for e in events] == [3, 4, 5] and dropped
    events, dropped = log.since(4)
    assert [e.data["i"] for e in events] == [4] and not dropped
    assert log.since(5, timeout=0.0) == ([], False)
    assert [e.seq for e in log.since(99)[0]] == [3, 4, 5]  # a follower of an older log


def test_event_log_wakes_a_waiting_reader() -> None:
    import threading

    log = EventLog()
    threading.Timer(0.05, lambda: log.publish("state", {"state": "running"})).start()
    events, _ = log.since(0, timeout=10.0)
    assert [e.kind for e in events] == ["state"]


def test_latest_slot_keeps_only_the_newest() -> None:
    slot: LatestSlot[int] = LatestSlot()
    assert slot.get() is None
    slot.put(1)
    slot.put(2)
    assert slot.get() == 2


def test_tap_publishes_ticks_at_a_bounded_rate_and_keeps_every_latest() -> None:
    now = [0.0]
    log = EventLog()
    tap = TickTap(log, every_s=0.1, clock=lambda: now[0])
    tap.episode_started(0, {"target": [0.0] * 6})
    for i in range(100):  # one second of a 100 Hz loop
        now[0] = i * 0.01
        tap.tick(0, {"t": i * 0.01, "tick": i}, None)
    ticks = [e for e in log.since(0)[0] if e.kind == "tick"]
    assert 9 <= len(ticks) <= 11
    latest = tap.latest.get()
    assert latest is not None and latest.row["tick"] == 99
    assert len(tap.periods()) == 99 and np.allclose(tap.periods(), 0.01)
    tap.episode_finished(0, "complete", {"success": True}, None, 100)
    assert tap.finished[0]["summary"]["success"] is True


def test_run_plan_refuses_a_bad_episode_count() -> None:
    with pytest.raises(ValueError, match="episodes"):
        RunPlan(episodes=0)


def test_run_view_draws_and_encodes_without_a_calibration() -> None:
    image = np.zeros((120, 160, 3), np.uint8)
    row = {"p_e": [0.1, 0.0, 0.05, 0, 0, 0], "p_g": [0.1, 0.003, 0.05, 0, 0, 0], "step": 2}
    assert tool_error_m(row) == pytest.approx(0.003)
    out = draw_run_view(image, None, row, {"pixel": [80.0, 60.0]})
    assert out.shape == (148, 160, 3) and out[60, 80].any()  # the block's cross, the band
    assert encode_jpeg(out)[:2] == b"\xff\xd8"
    assert tool_error_m({"p_e": [float("nan")] * 6, "p_g": [0.0] * 6}) is None


def test_run_view_projects_target_and_tool_with_the_shipped_calibration() -> None:
    from calibration.store import load_calibration
    from policies.assets import shipped_calibration_for
    from policies.robot import load_robot

    model = load_robot("arm4")
    calib = load_calibration(shipped_calibration_for("arm4"), model)
    h, w = calib.camera.height, calib.camera.width
    x = float(np.mean(model.workspace.x))
    y = float(np.mean(model.workspace.y))
    row = {"p_e": [x, y, 0.03, 0, 0, 0], "p_g": [x + 0.01, y, 0.03, 0, 0, 0]}
    plain = np.full((h, w, 3), 128, np.uint8)
    out = draw_run_view(plain, calib, row, None)
    assert (out[:h] != 128).any(axis=2).sum() > 100  # rings, dot and the inset


def test_recording_names_stay_under_the_root(tmp_path: Path) -> None:
    (tmp_path / "runs" / "a").mkdir(parents=True)
    (tmp_path / "runs" / "a" / "run.json").write_text('{"episodes": [], "finished": true}')
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / "run.json").write_text("{}")
    root = tmp_path / "runs"
    assert resolve(root, "a") == (root / "a").resolve()
    for name in ("../elsewhere", "/etc", "nothing", ""):
        with pytest.raises(RecordingNotFound):
            resolve(root, name)
    assert [r["name"] for r in list_recordings(root)] == ["a"]
    assert list_recordings(tmp_path / "missing") == []


@pytest.mark.parametrize("module", ["hil.app.session", "hil.app.controller", "hil.app.calibrate",
                                    "hil.app.recordings", "hil.app.views", "hil.cli.ui"])
def test_the_run_path_imports_no_torch_or_pybullet(module: str) -> None:
    code = (f"import sys, importlib; importlib.import_module({module!r}); "
            "print(','.join(m for m in ('torch', 'pybullet', 'fastapi') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True)
    assert out.stdout.strip() == ""


def test_a_stopped_mock_run_ends_in_a_safe_stop_with_its_recording_intact(
        tmp_path: Path) -> None:
    pytest.importorskip("pybullet", reason="the mock needs the sim extra")
    from hil.app.session import STOPPED, MockRig, RunSession
    from policies.episodes import load_run
    from policies.robot import load_robot

    session = RunSession(MockRig(load_robot("arm4")), RunPlan(episodes=5), tmp_path / "rec")
    session.start()
    try:
        deadline = time.monotonic() + 60
        while not session.episodes() and time.monotonic() < deadline:
            assert not session.ended, session.status()
            time.sleep(0.05)
        session.stop("stopped by the test")
        assert session.join(60)
    finally:
        session.stop("the test ended")
        session.join(60)
    status = session.status()
    assert status["state"] == STOPPED, status
    assert [s["cause"] for s in status["safe_stops"]] == ["stopped by the test"]
    kinds = [e.kind for e in session.events.since(0)[0]]
    assert {"episode_started", "episode_finished", "tick", "state"} <= set(kinds)
    rec = load_run(tmp_path / "rec")
    assert rec.meta["finished"] is True and rec.meta["verb"] == "ui"
    assert rec.meta["summary"]["safe_stops"][0]["cause"] == "stopped by the test"
    assert rec.episodes and all(e.sound for e in rec.episodes)
    assert rec.episodes[0].table().num_rows == rec.episodes[0].rows > 0


def _mock_wizard(tmp_path: Path) -> WizardController:
    pytest.importorskip("pybullet", reason="the mock needs the sim extra")
    from hil.sim.wizard_mock import MockEnv
    from policies.robot import load_robot

    model = load_robot("arm4")
    return WizardController(
        model, lambda say: MockEnv(model, "feetech", print_fn=say, servo_faults=False),
        tmp_path)


def test_the_wizard_on_the_mock_shows_its_frames_steps_and_coverage(tmp_path: Path) -> None:
    from calibration.store import load_calibration

    wizard = _mock_wizard(tmp_path)
    with pytest.raises(ValueError, match="unknown steps"):
        wizard.start(["intrinsic"])
    session = wizard.start(["intrinsics"], views=4)
    assert session.join(120), session.status()
    status = session.status()
    assert status["state"] == "done", status
    assert status["steps"] == {"servos": "skipped", "intrinsics": "done",
                               "extrinsics": "skipped", "marker": "skipped",
                               "check": "skipped"}
    assert status["coverage"]["views"] == 4 and 0 < status["coverage"]["fraction"] <= 1
    assert any("captured view 4/4" in m for m in status["messages"])
    assert status["intrinsics"]["rms_px"] > 0 and len(status["intrinsics"]["views_used"]) + \
        len(status["intrinsics"]["views_rejected"]) == 4
    frame = session.env.latest.get()
    assert frame is not None and frame.board is not None and frame.step == "intrinsics"
    assert draw_wizard_view(frame).shape[0] == frame.image.shape[0] + 28
    cal = load_calibration(session.out, session.model)
    assert cal.camera is not None and cal.steps["intrinsics"] == "done"


def test_a_stopped_wizard_ends_stopped(tmp_path: Path) -> None:
    wizard = _mock_wizard(tmp_path)
    session = wizard.start(["intrinsics"], views=30)
    deadline = time.monotonic() + 60
    while session.status()["frame_seq"] is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert wizard.stop()
    assert session.join(60)
    assert session.status()["state"] == "stopped"
    assert session.steps()["intrinsics"] != "done"


def test_a_run_on_a_servo_port_with_a_fixed_target(tmp_path: Path) -> None:
    """The hardware rig, on the in-process mock's port (as ``fkdrl run --port simservo://``)."""
    pytest.importorskip("pybullet", reason="the simservo:// port is the mock's")
    from hil.app.session import FINISHED, HardwareRig, RunSession
    from policies.assets import shipped_policy_for
    from policies.episodes import load_run
    from policies.robot import load_robot
    from policies.targets import target_pose_for_block

    model = load_robot("arm4")
    target = tuple(target_pose_for_block(model, np.array([0.17, 0.02]), 0.3).tolist())
    rig = HardwareRig(model, port="simservo://arm4?realtime=0", protocol="feetech",
                      policy_path=shipped_policy_for("arm4"), target=target)
    rig.check()
    status = RunSession(rig, RunPlan(episodes=1), tmp_path / "rec").run()
    assert status["state"] == FINISHED, status
    assert status["summary"]["successes"] == 1
    rec = load_run(tmp_path / "rec")
    assert rec.meta["rig"] == "hardware" and rec.meta["port"].startswith("simservo://")
    assert [e.status for e in rec.episodes] == ["complete"]


def test_a_stop_while_the_rig_opens_enables_nothing(tmp_path: Path) -> None:
    import threading

    from hil.app.session import STOPPED, Rig, RigParts, RunSession
    from hil.runner import RunnerConfig
    from hil.safety import SafetyConfig
    from policies.robot import load_robot

    opening, go_on = threading.Event(), threading.Event()
    closed: list[str] = []

    class Port:
        def close(self) -> None:
            closed.append("port")

    class SlowRig(Rig):
        def open(self, seed: int) -> RigParts:
            opening.set()
            go_on.wait(10)
            return RigParts(model=load_robot("arm4"), policy=None, bus=Port(),
                            config=RunnerConfig(), safety=SafetyConfig(),
                            close=lambda: closed.append("rig"))

    session = RunSession(SlowRig(), RunPlan(episodes=1), tmp_path / "rec")
    session.start()
    assert opening.wait(10)
    session.stop("stopped at once")
    go_on.set()
    assert session.join(10)
    assert session.state == STOPPED and "before the arm was enabled" in session.error
    assert closed == ["port", "rig"] and not (tmp_path / "rec").exists()
