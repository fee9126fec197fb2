"""The tracker whose localization runs in a child process (:class:`hil.tracker.ProcessTracker`):
each frame reaches the child whole, its answer comes back to the same mailbox, a failure
there reaches the control thread, and what cannot be sent is refused up front.

The locator and observer are TEST FIXTURES (module level, so the child can unpickle them)
that report the frame's number and the process they ran in."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from hil.camera import CallableSource, ThreadedCamera
from hil.tracker import NICE, ProcessTracker

WAIT_S = 120.0
"""Generous: the child imports numpy and OpenCV first, seconds on a loaded machine."""


@dataclass(frozen=True)
class _Found:
    number: int
    pid: int
    checksum: int
    nice: int


class _Locate:
    def __call__(self, image: np.ndarray) -> _Found:
        return _Found(int(image[0, 0, 0]), os.getpid(), int(image.astype(np.int64).sum()),
                      os.getpriority(os.PRIO_PROCESS, 0))


class _Observe:
    def __call__(self, image: np.ndarray, expected: Any) -> tuple[Any, str]:
        return (None, f"not seen near {expected}")


class _Broken:
    def __call__(self, image: np.ndarray) -> _Found:
        raise ValueError("corrupt frame")


def _numbered() -> Callable[[], np.ndarray]:
    count = {"n": 0}

    def capture() -> np.ndarray:
        count["n"] += 1
        image = np.zeros((48, 64, 3), np.uint8)
        image[0, 0, 0] = count["n"] % 256
        image[1:, :, 1] = 7
        return image

    return capture


def _until(predicate: Callable[[], Any]) -> Any:
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError("nothing came")


def test_frames_are_located_in_another_process() -> None:
    camera = ThreadedCamera(CallableSource(_numbered()), fps=30.0).start()
    tracker = ProcessTracker(camera, _Observe(), lambda: "the FK pose", locator=_Locate())
    try:
        tracker.start()
        first = _until(tracker.newest)
        later = _until(lambda: tracker.result_after(first.frame.timestamp + 1e-9))
    finally:
        tracker.stop()
        camera.stop()
    for tracked in (first, later):
        found = tracked.detection
        assert found.pid != os.getpid()
        # The loop first: the child's nice value is above this process's.
        assert found.nice == min(os.getpriority(os.PRIO_PROCESS, 0) + NICE, 19)
        assert found.number == tracked.frame.seq % 256  # the frame it was handed, whole
        assert found.checksum == int(tracked.frame.image.astype(np.int64).sum())
        assert tracked.observation is None and tracked.reason == "not seen near the FK pose"
        assert tracked.seconds >= 0.0
    assert later.frame.seq > first.frame.seq and tracker.frames >= 2


def test_a_failure_in_the_child_reaches_the_control_thread() -> None:
    camera = ThreadedCamera(CallableSource(_numbered()), fps=30.0).start()
    tracker = ProcessTracker(camera, None, lambda: None, locator=_Broken())
    try:
        tracker.start()

        def failed() -> bool:
            try:
                tracker.newest()
            except RuntimeError:
                return True
            return False

        _until(failed)
        with pytest.raises(RuntimeError, match="the locator failed: ValueError: corrupt frame"):
            tracker.newest()
    finally:
        tracker.stop()
        camera.stop()


def test_what_cannot_be_sent_is_refused_up_front() -> None:
    camera = ThreadedCamera(CallableSource(_numbered()), fps=30.0)
    with pytest.raises(ValueError, match="picklable observer and locator"):
        ProcessTracker(camera, None, lambda: None, locator=lambda image: None)


def test_the_real_observer_and_locator_survive_the_trip() -> None:
    """What the runner sends to the child: the marker observer (rebuilt there, OpenCV's
    detector is not picklable) and the block locator, answering as the originals do."""
    import pickle

    import cv2

    from calibration.camera import CameraIntrinsics, look_at
    from calibration.localize import BlockLocator
    from calibration.marker import ToolMarker, ToolObserver
    from policies.robot import load_robot

    model = load_robot("arm4")
    cam = CameraIntrinsics.from_fov(640, 480, 60.0)
    T_base_cam = look_at(np.array([0.2, -0.3, 0.4]), np.array([0.2, 0.0, 0.0]))
    marker = ToolMarker()
    printed, _ = marker.image(px_per_cell=12)
    image = np.full((480, 640, 3), 200, np.uint8)
    image[150:150 + printed.shape[0], 250:250 + printed.shape[1]] = \
        cv2.cvtColor(printed, cv2.COLOR_GRAY2BGR)
    image[300:330, 100:130] = (0, 0, 220)  # something red
    observer = ToolObserver(marker, cam, T_base_cam)
    locator = BlockLocator(cam, model, T_base_cam)
    copy_obs, copy_loc = pickle.loads(pickle.dumps((observer, locator)))
    seen, why = observer(image)
    seen2, why2 = copy_obs(image)
    assert why2 == why and (seen is None) == (seen2 is None)
    if seen is not None:
        np.testing.assert_allclose(seen2.pose, seen.pose)
    assert copy_loc(image).to_dict() == locator(image).to_dict()
