"""The camera as a sensor at camera rate: the block and the tool marker located in every frame,
off the control thread.

Locating costs milliseconds on an idle core and tens of them on a loaded one; done in a
control tick, that tick overruns its period. A :class:`ToolTracker` runs the localization on
its own thread, on every frame the camera delivers (a free-running camera's every frame; a
triggered one's when someone asks for a capture): the tool marker (``observer``), searching
near where the forward kinematics of the newest joint reading puts the tool, and the block
(``locator``, when given). It publishes the newest result, :class:`Tracked` (the frame with its
capture time, the block detection, the tool observation, what locating cost), in a one-slot
mailbox: the control loop reads it (:meth:`ToolTracker.newest`,
:meth:`ToolTracker.result_after`) without a lock and without touching an image, and judges
its age on the camera's clock (:meth:`Tracked.age`).

The slot is one attribute holding an immutable object: the tracker replaces it with one
store, a reader takes it with one load (atomic in CPython), so a reader sees a whole result or
the previous one, never a mix, and neither side ever waits on the other.

OpenCV releases the GIL while it converts, thresholds, detects and fits, so the loop keeps
its ticks meanwhile; the numpy around it holds the GIL for stretches of tens of microseconds
(``bench/bench_loop.py --camera`` measures what that costs the loop's jitter).

Whatever frame comes while the tracker is still locating the one before is skipped for the
newest (:attr:`ToolTracker.skipped` counts them): on a loaded machine, where the tracker gets
the CPU the loop leaves it, the frames it takes are what locating costs decides, so both are
located as a tracker locates, from the last frame: the marker in a window around its expected
pose, the block (:class:`calibration.localize.BlockLocator`) in a window around the last one.

A camera on a simulated clock (:class:`hil.camera.LockstepCamera`) is read in the control
thread instead (the runner locates there): a thread beside a lock-stepped loop would see the
world at whatever simulated moment the machine's speed let it.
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

from hil.camera import Camera, CameraError, Frame

log = logging.getLogger("hil.tracker")

Observer = Callable[[npt.NDArray[np.uint8], Any], "tuple[Any, str]"]
"""``observe(image_bgr, T_base_tool_expected | None) -> (observation | None, why)``
(:class:`calibration.marker.ToolObserver`)."""

Locator = Callable[[npt.NDArray[np.uint8]], Any]
"""``locate(image_bgr) -> detection`` (:func:`calibration.localize.locate_block`)."""


@dataclass(frozen=True)
class Tracked:
    """The localization of one frame: the frame (its ``seq``, ``timestamp`` on the camera's
    clock), the tool observation (``None``: not seen, or no observer) and why not, the block
    detection (``None``: no locator), and how long locating took (s, thread CPU time of the
    tracker, and wall time from the frame's arrival to the result)."""

    frame: Frame
    observation: Any
    reason: str
    seconds: float
    detection: Any = None
    wall_seconds: float = float("nan")

    def age(self, now: float) -> float:
        """Seconds (camera clock) since the frame was captured."""
        return now - self.frame.timestamp


class ToolTracker:
    """Locates the tool (``observer``, may be ``None``) and the block (``locator``, may be
    ``None``) on every new frame of ``camera`` in a daemon thread (module docstring).
    ``expected()`` gives the tool pose ``(4, 4)`` the marker search starts from, or ``None``.
    An error of the observer or locator ends the thread; :meth:`result_after` and
    :meth:`newest` raise it."""

    def __init__(self, camera: Camera, observer: Observer | None,
                 expected: Callable[[], Any], name: str = "tool tracker", *,
                 locator: Locator | None = None) -> None:
        if observer is None and locator is None:
            raise ValueError("a tracker needs an observer (the tool marker), a locator (the "
                             "block) or both")
        self.camera = camera
        self.observer = observer
        self.locator = locator
        self.expected = expected
        self.name = name
        self._latest: Tracked | None = None  # the slot: replaced whole, never changed
        self._error: tuple[str, BaseException] | None = None  # (which, what it raised)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames = 0
        self.seconds: deque[float] = deque(maxlen=1000)
        """CPU seconds each of the last frames took to locate (the tracker thread's)."""
        self.wall_seconds: deque[float] = deque(maxlen=1000)
        """Wall seconds the same took (longer than the CPU's on a loaded machine)."""
        self.pickup_delays: deque[float] = deque(maxlen=1000)
        """Seconds (camera clock) from each frame's capture to the tracker taking it."""
        self.skipped = 0
        """Frames the camera delivered that the tracker never looked at: a newer one had come
        by the time it was done with the one before."""

    def start(self) -> ToolTracker:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
            self._thread.start()
        return self

    @property
    def running(self) -> bool:
        return self._thread is not None

    def _run(self) -> None:
        _yield_to_the_loop()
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
            self._took(frame, seq)
            seq = frame.seq
            t0, c0 = time.perf_counter(), time.thread_time()
            stage = "observer"
            try:
                obs, why = (None, "") if self.observer is None else \
                    self.observer(frame.image, self.expected())
                stage = "locator"
                det = None if self.locator is None else self.locator(frame.image)
            except BaseException as err:  # kept for the control thread, which stops safely
                self._error = (stage, err)
                return
            cpu, wall = time.thread_time() - c0, time.perf_counter() - t0
            self._latest = Tracked(frame, obs, why, cpu, det, wall)
            self.frames += 1
            self.seconds.append(cpu)
            self.wall_seconds.append(wall)

    def _took(self, frame: Frame, last_seq: int) -> None:
        """Count what taking ``frame`` after the one numbered ``last_seq`` says: frames
        skipped, and how long the frame waited."""
        if last_seq >= 0:
            self.skipped += frame.seq - last_seq - 1
        self.pickup_delays.append(self.camera.clock() - frame.timestamp)

    def _check(self) -> None:
        failed = self._error
        if failed is not None:
            stage, err = failed
            what = str(err) if isinstance(err, _ChildError) else f"{type(err).__name__}: {err}"
            raise RuntimeError(f"{self.name}: the {stage} failed: {what}") from err

    def newest(self) -> Tracked | None:
        """The newest result, however old (``None``: none yet); raises what the observer or
        locator raised."""
        self._check()
        return self._latest

    def result_after(self, t: float) -> Tracked | None:
        """The newest result if its frame was captured at or after ``t`` (camera clock),
        else ``None``; raises what the observer or locator raised."""
        latest = self.newest()
        return latest if latest is not None and latest.frame.timestamp >= t else None

    def median_ms(self, wall: bool = False) -> float:
        """Median milliseconds per frame over the last frames: CPU, or ``wall`` time."""
        values = list(self.wall_seconds if wall else self.seconds)
        return statistics.median(values) * 1e3 if values else float("nan")

    def percentile_ms(self, q: float, of: str = "cpu") -> float:
        """The ``q``-th percentile (0..100) in milliseconds over the last frames of ``of``:
        ``"cpu"`` or ``"wall"`` time locating, or ``"pickup"``, the wait from a frame's
        capture to the tracker taking it."""
        series = {"cpu": self.seconds, "wall": self.wall_seconds, "pickup": self.pickup_delays}
        if of not in series:
            raise ValueError(f"of must be one of {sorted(series)}, got {of!r}")
        values = list(series[of])
        return float(np.percentile(values, q)) * 1e3 if values else float("nan")

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None


NICE = 10
"""How much lower the localization's scheduling priority is than the control loop's (the
thread's or process's nice value is raised by this much): where the CPUs are short, the
loop gets them first and the camera loses frames, not the arm its ticks."""


def _yield_to_the_loop() -> None:
    """Raise the calling thread's nice value by :data:`NICE` (Linux schedules threads
    one by one, so this is the tracker's thread only, or the child process's only thread).
    Where that is not possible (another OS) it stays as it is."""
    import os

    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + NICE)
    except (AttributeError, OSError):
        pass


class _ChildError(Exception):
    """What the localization process raised, as ``"Type: message"`` (the exception itself
    stays there)."""


class ProcessTracker(ToolTracker):
    """A :class:`ToolTracker` whose localization runs in a child process, so that its Python
    never holds this process's interpreter lock (``runner.observe_in: process``).

    A feeder thread here hands each new frame to the child (the image through a pipe, about
    1 MB at 640x480, written by the OS with the lock released) with the expected tool pose,
    and publishes the child's answer in the same one-slot mailbox. ``observer`` and
    ``locator`` are sent to the child, so they must be picklable
    (:class:`calibration.marker.ToolObserver`, :class:`calibration.localize.BlockLocator`);
    what they return is sent back. The child is started with ``spawn`` (this process has
    threads) and takes a few seconds to import OpenCV and numpy: :meth:`start` waits for it.
    """

    def __init__(self, camera: Camera, observer: Observer | None,
                 expected: Callable[[], Any], name: str = "tool tracker", *,
                 locator: Locator | None = None) -> None:
        super().__init__(camera, observer, expected, name, locator=locator)
        import pickle

        try:
            self._payload = pickle.dumps((observer, locator))
        except Exception as err:
            raise ValueError(f"a tracker in a process needs a picklable observer and locator "
                             f"(calibration.marker.ToolObserver, calibration.localize."
                             f"BlockLocator): {type(err).__name__}: {err}") from err
        self._proc: Any = None
        self._conn: Any = None

    def start(self) -> ProcessTracker:
        if self._thread is not None:
            return self
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_locate_worker, args=(child, self._payload),
                                 name=f"fkdrl-{self.name.replace(' ', '-')}", daemon=True)
        self._proc.start()
        child.close()
        if not self._conn.poll(120.0) or self._conn.recv() != "ready":
            self._close_child()
            raise RuntimeError(f"{self.name}: the localization process did not start")
        return super().start()  # type: ignore[return-value]

    def _run(self) -> None:
        _yield_to_the_loop()
        seq = -1
        conn = self._conn
        try:
            while not self._stop.is_set():
                try:
                    frame = self.camera.next_frame(seq, 0.05)
                except CameraError:
                    return
                if frame is None or frame.seq <= seq:
                    if self.camera.stopped:
                        return
                    continue
                self._took(frame, seq)
                seq = frame.seq
                image = np.ascontiguousarray(frame.image)
                t0 = time.perf_counter()
                conn.send((image.shape, str(image.dtype), self.expected()))
                conn.send_bytes(image.reshape(-1).data)
                answer = conn.recv()
                if answer[0] == "error":
                    self._error = (answer[1], _ChildError(answer[2]))
                    return
                _, obs, why, det, cpu = answer
                self._latest = Tracked(frame, obs, why, cpu, det, time.perf_counter() - t0)
                self.frames += 1
                self.seconds.append(cpu)
                self.wall_seconds.append(time.perf_counter() - t0)
        except (EOFError, OSError) as err:  # the child died
            if not self._stop.is_set():
                self._error = ("localization process", err)

    def _close_child(self) -> None:
        import contextlib

        if self._conn is not None:
            with contextlib.suppress(OSError, EOFError, BrokenPipeError):
                self._conn.send(None)
        if self._proc is not None:
            self._proc.join(timeout=5.0)
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join(timeout=5.0)
            self._proc = None
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def stop(self) -> None:
        super().stop()
        self._close_child()


def _locate_worker(conn: Any, payload: bytes) -> None:
    """The child of :class:`ProcessTracker`: locate each frame it is sent, answer with
    ``("ok", observation, why, detection, cpu s)`` or ``("error", stage, text)``."""
    import pickle

    try:
        import cv2

        cv2.setNumThreads(1)  # one core, as the thread tracker's OpenCV calls get
    except ImportError:
        pass
    _yield_to_the_loop()
    observer, locator = pickle.loads(payload)
    conn.send("ready")
    try:
        while True:
            header = conn.recv()
            if header is None:
                return
            shape, dtype, expected = header
            image = np.frombuffer(conn.recv_bytes(), dtype=np.dtype(dtype)).reshape(shape)
            c0 = time.thread_time()
            stage = "observer"
            try:
                obs, why = (None, "") if observer is None else observer(image, expected)
                stage = "locator"
                det = None if locator is None else locator(image)
            except Exception as err:
                conn.send(("error", stage, f"{type(err).__name__}: {err}"))
                return
            conn.send(("ok", obs, why, det, time.thread_time() - c0))
    except (EOFError, OSError):
        return  # the parent went away
