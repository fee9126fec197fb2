"""A run in a process of its own (hil.app.run_process), what ``fkdrl ui`` starts: the same
events, status, frames and safe stop as a run on a thread; a child that dies is a failed
run, named; the loop's real-time priority asked for and given back."""

from __future__ import annotations

import os
import pickle
import signal
import threading
import time
from pathlib import Path

import pytest

from hil.app.controller import RunController
from hil.app.events import EventLog
from hil.app.run_process import RunProcess
from hil.app.session import FAILED, FINISHED, STOPPED, RunPlan, SessionError
from hil.timing import normal_priority, real_time_priority

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def _mock_rig() -> object:
    pytest.importorskip("pybullet", reason="the mock needs the sim extra")
    from hil.app.session import MockRig
    from policies.robot import load_robot

    return MockRig(load_robot("arm4"), realtime=False)  # lock-stepped: any machine's speed


def _wait(cond: object, what: str, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():  # type: ignore[operator]
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def _ticking(tmp_path: Path) -> tuple[RunProcess, EventLog]:
    """A 20-episode run in its own process, once its loop ticks."""
    events = EventLog()
    session = RunProcess(_mock_rig(), RunPlan(episodes=20), tmp_path / "rec",  # type: ignore[arg-type]
                         events=events)
    session.start()
    _wait(lambda: any(e.kind == "tick" for e in events.since(0)[0]), "a tick")
    return session, events


def test_a_run_in_its_own_process_tells_what_a_run_on_a_thread_tells(tmp_path: Path) -> None:
    from policies.episodes import load_run

    controller = RunController(_mock_rig(), tmp_path, run_in="process",  # type: ignore[arg-type]
                               loop_priority=10)
    session = controller.start(2)
    assert isinstance(session, RunProcess)
    views = []
    while not session.ended:
        got = session.run_view()
        if got is not None:
            views.append(got)
        time.sleep(0.1)
    assert session.join(60)
    status = controller.status()
    assert status["state"] == FINISHED, status
    assert status["episodes_done"] == 2 and status["summary"]["episodes"] == 2
    events = controller.events.since(0)[0]
    kinds = [e.kind for e in events]
    assert {"episode_started", "episode_finished", "tick"} <= set(kinds)
    states = [e.data["state"] for e in events if e.kind == "state"]
    assert states[0] == "starting" and states[-1] == FINISHED and states.count(FINISHED) == 1
    assert [e["index"] for e in session.episodes()] == [0, 1]
    # The frames were drawn here, from the child's newest frame and its marks.
    assert views, "no camera frame came from the run's process"
    seq, image = views[-1]
    assert seq >= 0 and image.ndim == 3 and image.shape[2] == 3
    rec = load_run(Path(status["recording"]))
    assert rec.meta["finished"] is True and len(rec.episodes) == 2
    assert all(e.sound for e in rec.episodes)
    # The priority asked for, granted or refused, said in the status and in run.json.
    assert status["notes"] == [rec.meta["loop_priority"]]
    assert rec.meta["loop_priority"] in (
        "the loop runs at real-time priority 10 (SCHED_FIFO), with fkdrl-run-relay",
        "the loop runs at normal priority (real-time priority 10 refused: [Errno 1] "
        "Operation not permitted)")


def test_stop_is_the_childs_safe_stop_and_the_recording_stays_whole(tmp_path: Path) -> None:
    from policies.episodes import load_run

    session, _ = _ticking(tmp_path)
    try:
        session.stop("stopped by the test")
        assert session.status()["stop_requested"] == "stopped by the test"
        assert session.join(120)
    finally:
        session.stop("the test ended")
        session.join(60)
    status = session.status()
    assert status["state"] == STOPPED, status
    assert [s["cause"] for s in status["safe_stops"]] == ["stopped by the test"]
    rec = load_run(tmp_path / "rec")
    assert rec.meta["finished"] is True
    assert rec.meta["summary"]["safe_stops"][0]["cause"] == "stopped by the test"
    assert rec.episodes and all(e.sound for e in rec.episodes)
    assert len(rec.episodes) < 20


def test_sigint_to_the_child_is_its_stop_request(tmp_path: Path) -> None:
    session, _ = _ticking(tmp_path)
    try:
        os.kill(session._proc.pid, signal.SIGINT)  # Ctrl-C reaches the child too
        assert session.join(120)
    finally:
        session.stop("the test ended")
        session.join(60)
    status = session.status()
    assert status["state"] == STOPPED, status
    assert [s["cause"] for s in status["safe_stops"]] == ["SIGINT received"]


def test_a_child_that_dies_leaves_a_failed_run_with_its_exit_code(tmp_path: Path) -> None:
    session, events = _ticking(tmp_path)
    os.kill(session._proc.pid, signal.SIGKILL)
    assert session.join(60)
    assert session.state == FAILED
    assert session.status()["error"] == "the run's process ended unexpectedly (exit code -9)"
    assert session.run_view() is None
    assert [e.data["state"] for e in events.since(0)[0] if e.kind == "state"][-1] == FAILED


class _Unpicklable:
    name = "local"

    def __reduce__(self) -> object:
        raise TypeError("cannot pickle a lock")


def test_a_rig_that_cannot_go_to_a_process_is_refused_by_name(tmp_path: Path) -> None:
    session = RunProcess(_Unpicklable(), RunPlan(episodes=1), tmp_path / "rec",  # type: ignore[arg-type]
                         events=EventLog())
    with pytest.raises(SessionError, match="needs a rig that pickles: TypeError: cannot pickle"):
        session.start()
    with pytest.raises(ValueError, match="run_in must be 'thread' or 'process', got 'fork'"):
        RunController(_Unpicklable(), tmp_path, run_in="fork")  # type: ignore[arg-type]


def test_the_plan_and_rig_pickle_as_the_child_gets_them() -> None:
    rig = _mock_rig()
    back = pickle.loads(pickle.dumps((rig, RunPlan(episodes=3))))
    assert back[0] == rig and back[1] == RunPlan(episodes=3)


def test_real_time_priority_is_asked_for_named_and_given_back() -> None:
    with pytest.raises(ValueError, match="a real-time priority is 1-99, got 0"):
        real_time_priority(0)
    got: list[object] = []
    release = threading.Event()
    physics = threading.Thread(target=release.wait, name="mock1-physics")
    physics.start()

    def worker() -> None:  # a thread of its own: the test's thread keeps its policy
        said = real_time_priority(10, [physics])
        got.append(said)
        got.append(os.sched_getscheduler(0))
        got.append(os.sched_getscheduler(physics.native_id))  # type: ignore[arg-type]
        normal_priority()
        got.append(os.sched_getscheduler(0))

    t = threading.Thread(target=worker)
    t.start()
    t.join(10)
    release.set()
    physics.join(10)
    said, during, beside, after = got
    if "refused" in str(said):  # not root and no CAP_SYS_NICE: said so, nothing changed
        assert str(said).startswith("the loop runs at normal priority (real-time priority 10 "
                                    "refused: ") and during == beside == os.SCHED_OTHER
    else:
        assert said == ("the loop runs at real-time priority 10 (SCHED_FIFO), with "
                        "mock1-physics")
        assert during == beside == os.SCHED_FIFO
    assert after == os.SCHED_OTHER


def test_a_real_time_loop_locates_in_a_process_unless_the_config_file_says(
        tmp_path: Path) -> None:
    from dataclasses import replace

    from hil.app.session import real_time_rig

    rig = _mock_rig()
    given = tmp_path / "thread.yaml"
    given.write_text("runner:\n  observe_in: thread\n")
    for r, expected in ((real_time_rig(rig), "process"),
                        (real_time_rig(replace(rig, config_path=given)), "thread"),  # type: ignore[type-var]
                        (rig, "thread")):
        parts = r.open(0)  # type: ignore[attr-defined]
        try:
            assert parts.config.observe_in == expected
        finally:
            parts.camera.stop()
            parts.bus.close()
            parts.close()
