"""Cameras for the runner: a capture thread that keeps the latest frame, with timestamps.

Sources (all give BGR ``uint8`` images ``(h, w, 3)``):

* :class:`OpenCVSource`: a camera index (``0``) or a capture URL, through ``cv2.VideoCapture``;
* :class:`FileSource`: an image file, a folder of images (cycled in name order) or a video file;
* :class:`CallableSource`: any function returning an image, e.g. the mock world's
  ``VirtualCamera.render`` (the demo's ``mock`` camera).

:class:`ThreadedCamera` runs one source in its own thread at up to ``fps`` frames per second.
The control loop never waits on the camera: :meth:`ThreadedCamera.latest` returns the most
recent :class:`Frame` and refuses one older than ``max_age`` seconds (:class:`StaleFrameError`),
so a frozen camera cannot feed an old block position to the policy.

:class:`LockstepCamera` is the same camera on a simulated clock, for a lock-stepped mock:
frames are taken in the reader's thread when that clock says, stamped with its time and
readable a latency later, so that a run on a busy machine records what it records on an idle
one (:func:`hil.sim.camera.virtual_camera_feed` picks one or the other for a mock).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from hil.timing import Clock

Image = npt.NDArray[np.uint8]
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov")


class CameraError(Exception):
    """The camera cannot be opened or gives no frames."""


class StaleFrameError(CameraError):
    """The newest frame is older than allowed (or there is none yet)."""


@dataclass(frozen=True)
class Frame:
    """One captured image with the monotonic time (s) it was captured and its sequence number."""

    image: Image
    timestamp: float
    seq: int

    def age(self, now: float) -> float:
        return now - self.timestamp


def fresh_frame(frame: Frame | None, now: float, limit: float, name: str) -> Frame:
    """``frame`` if there is one no older than ``limit`` s at ``now``, else
    :class:`StaleFrameError` saying which (the cameras' ``latest``)."""
    if frame is None:
        raise StaleFrameError(f"{name}: no frame yet")
    age = frame.age(now)
    if age > limit:
        raise StaleFrameError(f"{name}: newest frame is {age * 1e3:.0f} ms old "
                              f"(limit {limit * 1e3:.0f} ms)")
    return frame


class FrameSource(Protocol):
    """Anything that yields images; ``read`` blocks until the next image (``None``: none)."""

    def read(self) -> Image | None: ...

    def close(self) -> None: ...


class OpenCVSource:
    """A live camera through ``cv2.VideoCapture`` (device index or stream URL)."""

    def __init__(self, device: int | str, width: int | None = None,
                 height: int | None = None) -> None:
        import cv2

        self._cv2 = cv2
        self.cap = cv2.VideoCapture(device)
        if not self.cap.isOpened():
            raise CameraError(f"cannot open camera {device!r}")
        if width:
            self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        if height:
            self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)

    def read(self) -> Image | None:
        ok, img = self.cap.read()
        return np.asarray(img, dtype=np.uint8) if ok else None

    def close(self) -> None:
        self.cap.release()


class FileSource:
    """Images from a file, a folder (name order, cycled) or a video file (looped)."""

    def __init__(self, path: str | Path) -> None:
        import cv2

        self._cv2 = cv2
        self.path = Path(path)
        self._cap: Any = None
        self._images: list[Path] = []
        self._i = 0
        if self.path.is_dir():
            self._images = sorted(p for p in self.path.iterdir()
                                  if p.suffix.lower() in IMAGE_SUFFIXES)
            if not self._images:
                raise CameraError(f"folder {str(self.path)!r} holds no images "
                                  f"({', '.join(IMAGE_SUFFIXES)})")
        elif self.path.is_file() and self.path.suffix.lower() in VIDEO_SUFFIXES:
            self._cap = cv2.VideoCapture(str(self.path))
            if not self._cap.isOpened():
                raise CameraError(f"cannot open video {str(self.path)!r}")
        elif self.path.is_file():
            self._images = [self.path]
        else:
            raise CameraError(f"camera path {str(self.path)!r} does not exist")

    def read(self) -> Image | None:
        if self._cap is not None:
            ok, img = self._cap.read()
            if not ok:  # loop the video
                self._cap.set(self._cv2.CAP_PROP_POS_FRAMES, 0)
                ok, img = self._cap.read()
            return img if ok else None
        path = self._images[self._i % len(self._images)]
        self._i += 1
        img = self._cv2.imread(str(path), self._cv2.IMREAD_COLOR)
        if img is None:
            raise CameraError(f"cannot read image {str(path)!r}")
        return np.asarray(img, dtype=np.uint8)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()


class CallableSource:
    """Images from a function (the mock world's virtual camera render)."""

    def __init__(self, render: Callable[[], Image], close: Callable[[], None] | None = None) -> None:
        self._render = render
        self._close = close

    def read(self) -> Image | None:
        return self._render()

    def close(self) -> None:
        if self._close is not None:
            self._close()


class ThreadedCamera:
    """Captures from ``source`` in a daemon thread at up to ``fps``; keeps only the latest frame.

    ``max_age`` (s) is the default staleness limit of :meth:`latest`. Errors in the capture
    thread are kept and re-raised by :meth:`latest` (a dead camera is never silent).

    ``triggered=True`` captures only when asked (:meth:`request`, or :meth:`wait_for_frame`):
    for a source whose capture is expensive and blocks other work, such as the mock world's
    CPU renderer, which holds the world lock the simulated servos also need.
    """

    synchronous = False
    """Frames come from a thread of their own, on the wall clock (:class:`LockstepCamera`:
    in the reader's thread, on a simulated clock)."""

    def __init__(self, source: FrameSource, fps: float = 15.0, max_age: float = 0.5,
                 clock: Clock = time.monotonic, name: str = "camera",
                 triggered: bool = False) -> None:
        if fps <= 0:
            raise ValueError(f"fps must be positive, got {fps!r}")
        self.source = source
        self.period = 1.0 / fps
        self.max_age = max_age
        self.clock = clock
        self.name = name
        self._cond = threading.Condition()
        self._frame: Frame | None = None
        self._error: BaseException | None = None
        self._stop = threading.Event()
        self.triggered = triggered
        self._wanted = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames = 0
        self.dropped = 0

    def start(self) -> ThreadedCamera:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        next_t = self.clock()
        while not self._stop.is_set():
            if self.triggered:
                self._wanted.wait(0.05)
                if not self._wanted.is_set():
                    continue
                self._wanted.clear()
            try:
                img = self.source.read()
            except BaseException as err:  # keep it for the reader; the thread ends
                with self._cond:
                    self._error = err
                    self._cond.notify_all()
                return
            t = self.clock()
            if img is None:
                self.dropped += 1
            else:
                with self._cond:
                    self.frames += 1
                    self._frame = Frame(img, t, self.frames)
                    self._cond.notify_all()
            next_t += self.period
            delay = next_t - self.clock()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = self.clock()

    def _check_error(self) -> None:
        if self._error is not None:
            raise CameraError(f"{self.name} failed: {self._error}") from self._error

    def latest(self, max_age: float | None = None) -> Frame:
        """The newest frame; :class:`StaleFrameError` if none or older than ``max_age`` s."""
        with self._cond:
            self._check_error()
            frame = self._frame
        return fresh_frame(frame, self.clock(), self.max_age if max_age is None else max_age,
                           self.name)

    def request(self) -> None:
        """Ask a triggered camera for one capture (no effect on a free-running one)."""
        self._wanted.set()

    def wait_for_frame(self, after: float, timeout: float = 5.0) -> Frame:
        """Block until a frame captured at or after ``after`` (clock s) arrives; the way to
        get a view of the scene as it is now (e.g. after the block was moved)."""
        if self.triggered:
            self.request()
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                self._check_error()
                if self._frame is not None and self._frame.timestamp >= after:
                    return self._frame
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise StaleFrameError(f"{self.name}: no new frame within {timeout:.1f} s")
                self._cond.wait(remaining)

    @property
    def stopped(self) -> bool:
        """Whether :meth:`stop` was called: no frame will come any more."""
        return self._stop.is_set()

    def next_frame(self, after_seq: int, timeout: float) -> Frame | None:
        """The newest frame if its ``seq`` is above ``after_seq``, else wait up to ``timeout``
        s (wall time) for one; ``None`` if none came. Unlike :meth:`wait_for_frame` it never
        asks a triggered camera for a capture: for a reader that takes every frame someone
        else asked for (:class:`hil.tracker.ToolTracker`)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                self._check_error()
                if self._frame is not None and self._frame.seq > after_seq:
                    return self._frame
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._stop.is_set():
                    return None
                self._cond.wait(remaining)

    def peek(self) -> Frame | None:
        """The newest frame, however old (``None`` if none yet); never raises."""
        with self._cond:
            return self._frame

    def stop(self) -> None:
        self._stop.set()
        self._wanted.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self.source.close()

    def __enter__(self) -> ThreadedCamera:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


class LockstepCamera:
    """A camera on a simulated clock: the virtual camera of a lock-stepped mock, whose world
    moves only while the host waits on it (:mod:`hil.mock.robot`).

    The interface of :class:`ThreadedCamera` (what the runner and the tracker use of it), but
    no thread: a frame is captured in the thread that reads the camera, when the simulated
    ``clock`` says one is due, and is stamped with that simulated time; it becomes readable
    ``latency`` simulated seconds later (a real camera's exposure, transfer and decoding). A
    free-running camera has a frame due every ``1 / fps`` s; a triggered one (``triggered``,
    the default, as for the demo's CPU renderer) when :meth:`request` asked for one. Waiting
    for a frame (:meth:`next_frame`, :meth:`wait_for_frame`) lets simulated time pass
    (``sleep``, the mock's), as waiting on a real camera lets the world go on.

    So what the camera sees, when, and which control tick gets it depend on the simulated
    clock alone: a render that takes longer on a busy machine costs wall time, never a tick
    (:class:`ThreadedCamera` on a lock-stepped mock stamps frames with the wall clock, and the
    loop ticks through however many simulated periods a render takes). Frames are taken in one
    thread, the one that started the camera or last asked it for a frame (the runner's, which
    advances the clock); another thread (a web page showing the newest frame) only reads the
    newest frame, never takes one.
    """

    synchronous = True

    def __init__(self, source: FrameSource, clock: Clock, sleep: Callable[[float], None], *,
                 fps: float = 30.0, latency: float | None = None, max_age: float = 0.5,
                 name: str = "camera", triggered: bool = True) -> None:
        if not (fps > 0 and fps < float("inf")):
            raise ValueError(f"fps must be positive and finite, got {fps!r}")
        latency = 1.0 / fps if latency is None else latency
        if not 0 <= latency <= 10:
            raise ValueError(f"latency must be 0..10 s, got {latency!r}")
        self.source = source
        self.clock = clock
        self.sleep = sleep
        self.period = 1.0 / fps
        self.latency = float(latency)
        self.max_age = max_age
        self.name = name
        self.triggered = triggered
        self.frames = 0
        self.dropped = 0
        self._frame: Frame | None = None  # the newest readable frame
        self._pending: Frame | None = None  # captured, readable at timestamp + latency
        self._wanted = False
        self._next_due: float | None = None
        self._started = False
        self._stopped = False
        self._error: BaseException | None = None
        self._owner: int | None = None  # the thread that takes the frames

    def start(self) -> LockstepCamera:
        if not self._started:
            self._started = True
            self._owner = threading.get_ident()
            self._next_due = self.clock()
        return self

    @property
    def stopped(self) -> bool:
        return self._stopped

    def _update(self) -> None:
        """Capture what is due now, and make readable what has arrived by now."""
        if self._error is not None:
            raise CameraError(f"{self.name} failed: {self._error}") from self._error
        if not self._started or self._stopped or threading.get_ident() != self._owner:
            return
        now = self.clock()
        if self._pending is not None and now >= self._pending.timestamp + self.latency:
            self._frame, self._pending = self._pending, None
        due = self._wanted if self.triggered else \
            (self._next_due is not None and now >= self._next_due)
        if not due:
            return
        self._wanted = False
        if not self.triggered:
            assert self._next_due is not None
            # The next frame on the camera's grid after now (frames a slow reader missed are
            # lost, as on a real camera that keeps only the newest).
            periods = math.floor((now - self._next_due) / self.period) + 1
            self.dropped += periods - 1
            self._next_due += periods * self.period
        try:
            img = self.source.read()
        except BaseException as err:  # kept: every later read raises it
            self._error = err
            raise CameraError(f"{self.name} failed: {err}") from err
        if img is None:
            self.dropped += 1
            return
        self.frames += 1
        if self._pending is not None:
            self.dropped += 1  # replaced before it arrived
        self._pending = Frame(img, now, self.frames)
        if self.latency == 0:
            self._frame, self._pending = self._pending, None

    def request(self) -> None:
        """Ask a triggered camera for one capture, made at the next read of the camera (at
        once when called before one); no effect on a free-running one."""
        self._owner = threading.get_ident()
        if self.triggered:
            self._wanted = True

    def peek(self) -> Frame | None:
        """The newest readable frame, however old (``None``: none yet); captures what is
        due. Never lets time pass."""
        self._update()
        return self._frame

    def latest(self, max_age: float | None = None) -> Frame:
        """The newest readable frame; :class:`StaleFrameError` if none or older than
        ``max_age`` (simulated) s."""
        frame = self.peek()
        return fresh_frame(frame, self.clock(), self.max_age if max_age is None else max_age,
                           self.name)

    def _wait(self, ready: Callable[[Frame], bool], timeout: float) -> Frame | None:
        """Let simulated time pass, up to ``timeout`` s of it, until a readable frame is
        ``ready``; ``None`` if none was."""
        end = self.clock() + timeout
        while True:
            frame = self.peek()
            if frame is not None and ready(frame):
                return frame
            if self._stopped or not self._started:
                return None
            if self._pending is not None:
                wake = self._pending.timestamp + self.latency
            elif not self.triggered and self._next_due is not None:
                wake = self._next_due
            else:
                return None  # a triggered camera nobody asked: nothing will come
            now = self.clock()
            if now >= end:
                return None
            self.sleep(max(min(wake, end) - now, 0.0))

    def next_frame(self, after_seq: int, timeout: float) -> Frame | None:
        """The newest frame if its ``seq`` is above ``after_seq``, else let up to ``timeout``
        simulated s pass for one (a frame already asked for, or the next free-running one;
        never asks a triggered camera itself); ``None`` if none came."""
        return self._wait(lambda f: f.seq > after_seq, timeout)

    def wait_for_frame(self, after: float, timeout: float = 5.0) -> Frame:
        """A frame captured at or after ``after`` (simulated s): asked for (triggered), then
        waited for on the simulated clock."""
        self.request()
        frame = self._wait(lambda f: f.timestamp >= after, timeout)
        if frame is None:
            raise StaleFrameError(f"{self.name}: no new frame within {timeout:.1f} s")
        return frame

    def stop(self) -> None:
        if not self._stopped:
            self._stopped = True
            self.source.close()

    def __enter__(self) -> LockstepCamera:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


Camera = ThreadedCamera | LockstepCamera
"""What the runner takes as its camera."""


def open_source(spec: str) -> FrameSource:
    """A source from a ``--camera`` value: an integer is a device index, anything else a path
    (image, folder or video) or a capture URL (``rtsp://``, ``http://``)."""
    if spec.strip().isdigit():
        return OpenCVSource(int(spec))
    if "://" in spec:
        return OpenCVSource(spec)
    return FileSource(spec)
