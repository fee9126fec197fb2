"""The camera on a simulated clock (:class:`hil.camera.LockstepCamera`): frames captured when
the clock says, stamped with its time, readable one latency later, and waiting lets simulated
time pass. The clock here is a counter; nothing reads the wall clock."""

from __future__ import annotations

import numpy as np
import pytest

from hil.camera import CallableSource, CameraError, LockstepCamera, StaleFrameError


class _Clock:
    def __init__(self) -> None:
        self.now = 0.0
        self.slept: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.slept.append(seconds)
        self.now += seconds


def _camera(clock: _Clock, **kw: object) -> tuple[LockstepCamera, list[float]]:
    shots: list[float] = []  # the simulated times the source was read at

    def render() -> np.ndarray:
        shots.append(clock.now)
        return np.full((2, 2, 3), len(shots), np.uint8)

    cam = LockstepCamera(CallableSource(render), clock, clock.sleep, **kw)  # type: ignore[arg-type]
    return cam.start(), shots


def test_a_triggered_frame_is_taken_at_the_request_and_readable_a_latency_later() -> None:
    clock = _Clock()
    cam, shots = _camera(clock, fps=30.0, latency=0.05)
    clock.now = 1.0
    assert cam.peek() is None and shots == []  # nobody asked
    cam.request()
    assert cam.peek() is None  # taken now, not readable yet
    assert shots == [1.0]
    clock.now = 1.04
    assert cam.peek() is None
    clock.now = 1.05
    frame = cam.peek()
    assert frame is not None and frame.timestamp == 1.0 and frame.seq == 1
    assert frame.age(clock()) == pytest.approx(0.05)
    assert shots == [1.0]  # one request, one capture


def test_waiting_for_a_frame_lets_simulated_time_pass() -> None:
    clock = _Clock()
    cam, shots = _camera(clock, latency=0.03)
    clock.now = 2.0
    frame = cam.wait_for_frame(after=2.0)
    assert frame.timestamp == 2.0 and clock.now == pytest.approx(2.03)
    assert shots == [2.0] and sum(clock.slept) == pytest.approx(0.03)
    # Nobody asked since: next_frame returns at once with nothing rather than waiting.
    assert cam.next_frame(frame.seq, timeout=1.0) is None and clock.now == pytest.approx(2.03)


def test_a_free_running_camera_keeps_its_grid_and_counts_what_a_slow_reader_missed() -> None:
    clock = _Clock()
    cam, shots = _camera(clock, fps=10.0, latency=0.0, triggered=False)
    assert cam.peek() is not None and shots == [0.0]  # due at start
    clock.now = 0.05
    assert cam.peek().seq == 1  # type: ignore[union-attr]
    clock.now = 0.35  # frames due at 0.1, 0.2, 0.3: the reader comes at 0.35
    frame = cam.peek()
    assert frame is not None and frame.seq == 2 and frame.timestamp == 0.35
    assert cam.dropped == 2
    nxt = cam.next_frame(frame.seq, timeout=1.0)  # the next one on the grid, at 0.4
    assert nxt is not None and nxt.timestamp == pytest.approx(0.4) and nxt.seq == 3
    assert cam.next_frame(nxt.seq, timeout=0.05) is None  # 0.5 is past the timeout
    assert clock.now == pytest.approx(0.45)


def test_staleness_and_failures_are_reported() -> None:
    clock = _Clock()
    cam, _ = _camera(clock, latency=0.0, max_age=0.5)
    with pytest.raises(StaleFrameError, match="no frame yet"):
        cam.latest()
    cam.wait_for_frame(after=0.0)
    clock.now = 0.6
    with pytest.raises(StaleFrameError, match="600 ms old"):
        cam.latest()

    def broken() -> np.ndarray:
        raise OSError("renderer gone")

    bad = LockstepCamera(CallableSource(broken), clock, clock.sleep).start()
    bad.request()
    with pytest.raises(CameraError, match="renderer gone"):
        bad.peek()
    with pytest.raises(CameraError, match="renderer gone"):  # and every read after
        bad.peek()
    with pytest.raises(ValueError, match="fps"):
        LockstepCamera(CallableSource(broken), clock, clock.sleep, fps=0.0)
    with pytest.raises(ValueError, match="latency"):
        LockstepCamera(CallableSource(broken), clock, clock.sleep, latency=-1.0)


def test_only_the_thread_that_asks_takes_frames() -> None:
    """A page showing the newest frame from its own thread reads it, and never takes one at a
    moment of its choosing."""
    import threading

    clock = _Clock()
    cam, shots = _camera(clock, latency=0.0)
    cam.request()
    seen: list[object] = []
    reader = threading.Thread(target=lambda: seen.append(cam.peek()))
    reader.start()
    reader.join()
    assert seen == [None] and shots == []
    frame = cam.peek()  # the asking thread takes it
    assert frame is not None and shots == [0.0]
    reader = threading.Thread(target=lambda: seen.append(cam.peek()))
    reader.start()
    reader.join()
    assert seen[-1] is frame
