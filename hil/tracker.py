"""The tool marker located in every camera frame, off the control thread.

The runner looks at the tool after every step (:mod:`hil.runner`, "Seeing the tool"). Locating
the marker costs milliseconds on an idle core and tens of them on a loaded one; done in a
control tick, that tick overruns its period. A :class:`ToolTracker` runs the observer on its
own thread, on every frame the camera delivers (a free-running camera's every frame; a
triggered one's when someone asks for a capture), searching near where the forward
kinematics of the newest joint reading puts the tool, and keeps the newest result with its
frame's time. The control loop only asks for it (:meth:`ToolTracker.result_after`): a dict
lookup under a lock, never an image.

OpenCV releases the GIL while it detects and fits, so the loop keeps its ticks meanwhile; the
numpy around it holds the GIL for short stretches (``bench/bench_loop.py --camera`` measures
what that costs the loop).
"""

from __future__ import annotations

import logging
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from hil.camera import CameraError, Frame, ThreadedCamera

log = logging.getLogger("hil.tracker")

Observer = Callable[[npt.NDArray[np.uint8], Any], "tuple[Any, str]"]
"""``observe(image_bgr, T_base_tool_expected | None) -> (observation | None, why)``
(:class:`calibration.marker.ToolObserver`)."""


@dataclass(frozen=True)
class Tracked:
    """The observer's result on one frame: the frame (its ``seq``, ``timestamp`` on the
    camera's clock), the observation (``None``: not seen) and why not, and how long locating
    took (s, wall time)."""

    frame: Frame
    observation: Any
    reason: str
    seconds: float


class ToolTracker:
    """Runs ``observer`` on every new frame of ``camera`` in a daemon thread (module
    docstring). ``expected()`` gives the tool pose ``(4, 4)`` the search starts from, or
    ``None``. Errors of the observer are kept and raised by :meth:`result_after`."""

    def __init__(self, camera: ThreadedCamera, observer: Observer,
                 expected: Callable[[], Any], name: str = "tool tracker") -> None:
        self.camera = camera
        self.observer = observer
        self.expected = expected
        self.name = name
        self._lock = threading.Lock()
        self._latest: Tracked | None = None
        self._error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames = 0
        self.seconds: deque[float] = deque(maxlen=1000)
        """Seconds each of the last frames took to locate (wall time)."""

    def start(self) -> ToolTracker:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        seq = -1
        while not self._stop.is_set():
            try:
                frame = self.camera.next_frame(seq, 0.05)
            except CameraError:
                return  # the runner sees the camera's error itself
            if frame is None or frame.seq <= seq:
                if self.camera.stopped:
                    return  # no frame will come: the thread ends with its camera
                continue
            seq = frame.seq
            t0 = time.perf_counter()
            try:
                obs, why = self.observer(frame.image, self.expected())
            except BaseException as err:  # kept for the control thread, which stops safely
                with self._lock:
                    self._error = err
                return
            dt = time.perf_counter() - t0
            with self._lock:
                self._latest = Tracked(frame, obs, why, dt)
                self.frames += 1
                self.seconds.append(dt)

    def result_after(self, t: float) -> Tracked | None:
        """The newest result if its frame was captured at or after ``t`` (camera clock),
        else ``None``; raises what the observer raised."""
        with self._lock:
            if self._error is not None:
                raise RuntimeError(f"{self.name}: the observer failed: "
                                   f"{type(self._error).__name__}: {self._error}") from self._error
            latest = self._latest
        return latest if latest is not None and latest.frame.timestamp >= t else None

    def median_ms(self) -> float:
        with self._lock:
            values = list(self.seconds)
        return statistics.median(values) * 1e3 if values else float("nan")

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
