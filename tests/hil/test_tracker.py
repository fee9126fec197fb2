"""The tool tracker (:mod:`hil.tracker`): it locates the tool in every frame the camera
delivers, on its own thread, hands the control loop only results of frames captured after
the moment asked, and passes an observer's failure on."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from hil.camera import CallableSource, ThreadedCamera
from hil.tracker import ToolTracker


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _wait(predicate, timeout: float = 10.0) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.005)


def test_every_frame_is_observed_off_the_callers_thread() -> None:
    images = iter(np.full((4, 4, 3), k, np.uint8) for k in range(10**6))
    clock = _Clock()
    camera = ThreadedCamera(CallableSource(lambda: next(images)), triggered=True, clock=clock)
    seen: list[tuple[int, str, object]] = []

    def observer(image: np.ndarray, expected: object) -> tuple[object, str]:
        seen.append((int(image[0, 0, 0]), threading.current_thread().name, expected))
        return ("pose", float(image[0, 0, 0])), ""

    tracker = ToolTracker(camera, observer, lambda: "expected pose")
    with camera:
        tracker.start()
        try:
            assert tracker.result_after(0.0) is None
            for k in range(3):
                clock.t = float(k)
                camera.request()
                _wait(lambda k=k: tracker.result_after(float(k)) is not None)
            got = tracker.result_after(2.0)
            assert got is not None and got.observation == ("pose", 2.0)
            assert got.frame.timestamp == 2.0 and got.seconds >= 0.0
            clock.t = 5.0
            assert tracker.result_after(5.0) is None  # no frame captured since
        finally:
            tracker.stop()
    assert [s[0] for s in seen] == [0, 1, 2]  # each frame once, in order
    assert all(name == "tool tracker" and e == "expected pose" for _, name, e in seen)
    assert tracker.frames == 3


def test_an_observer_failure_reaches_the_control_thread() -> None:
    camera = ThreadedCamera(CallableSource(lambda: np.zeros((2, 2, 3), np.uint8)),
                            triggered=True)

    def broken(image: np.ndarray, expected: object) -> tuple[object, str]:
        raise ValueError("corrupt frame")

    tracker = ToolTracker(camera, broken, lambda: None)
    with camera:
        tracker.start()
        camera.request()
        try:
            def failed() -> bool:
                try:
                    tracker.result_after(0.0)
                except RuntimeError:
                    return True
                return False

            _wait(failed)
            with pytest.raises(RuntimeError, match="observer failed: ValueError: corrupt frame"):
                tracker.result_after(0.0)
        finally:
            tracker.stop()


def test_the_tracker_ends_with_its_camera() -> None:
    """A camera stopped under a running tracker (a runner never closed) ends the tracker's
    thread; it does not spin on a camera that will deliver nothing."""
    camera = ThreadedCamera(CallableSource(lambda: np.zeros((2, 2, 3), np.uint8)),
                            triggered=True).start()
    tracker = ToolTracker(camera, lambda image, expected: (None, "not seen"), lambda: None)
    tracker.start()
    thread = tracker._thread
    assert thread is not None and thread.is_alive()
    camera.stop()
    thread.join(timeout=5.0)
    assert not thread.is_alive()


def test_frames_it_never_looked_at_are_counted() -> None:
    """A frame that came while the tracker was still locating the one before is skipped (the
    newest is taken), and counted; so is how long each frame taken waited."""
    images = iter(np.full((4, 4, 3), k, np.uint8) for k in range(10**6))
    clock = _Clock()
    camera = ThreadedCamera(CallableSource(lambda: next(images)), triggered=True, clock=clock)
    busy = threading.Event()
    release = threading.Event()

    def observer(image: np.ndarray, expected: object) -> tuple[object, str]:
        busy.set()
        release.wait(5.0)
        return int(image[0, 0, 0]), ""

    tracker = ToolTracker(camera, observer, lambda: None)
    with camera:
        tracker.start()
        try:
            camera.request()
            _wait(busy.is_set)  # locating frame 1 (the first, value 0)
            for _ in range(3):  # frames 2, 3, 4 come meanwhile
                n = camera.frames
                camera.request()
                _wait(lambda n=n: camera.frames > n)
            clock.t = 0.25
            release.set()
            _wait(lambda: tracker.frames == 2)
        finally:
            tracker.stop()
    newest = tracker.newest()
    assert newest is not None and newest.observation == 3  # frame 4: frames 2 and 3 skipped
    assert tracker.skipped == 2
    assert tracker.percentile_ms(100, "pickup") == pytest.approx(250.0)
    assert tracker.percentile_ms(50, "cpu") >= 0.0
    with pytest.raises(ValueError, match="of must be one of"):
        tracker.percentile_ms(50, "gpu")
