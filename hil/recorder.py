"""Episode recording: the writers of the episode format of :mod:`policies.episodes`.

:class:`RunRecorder` owns a run directory (``run.json``, rewritten atomically); each episode is
an :class:`EpisodeWriter`. The layout, the columns (:class:`policies.episodes.Tick`) and the
readers are in :mod:`policies.episodes`.

What is on disk when (every write below is flushed and fsynced, so it survives a kill and a
power cut):

* **Episode open**: ``episode_NNNN.arrows.partial``, an Arrow IPC stream holding the schema
  and the episode's header (target, detection, rate, ...) as schema metadata, written to a
  temporary name, fsynced and renamed into place, so the header is whole or absent. pyarrow
  writes a stream's schema only with its first batch, so the header goes out with an empty
  batch.
* **Rows**: appended to the stream as record batches, flushed (and fsynced) at the end of every
  MDP step (:meth:`EpisodeWriter.end_step`) and, within a step, before a row is added once
  ``flush_interval`` seconds of the writer's clock (the runner's) have passed since the last
  flush, or ``flush_every`` rows are pending. The newest row stays in memory until then, so
  the end-of-step reward can amend it. A stream needs no footer: after a kill every batch
  written before it is read back, and a kill loses at most the rows of the step in progress
  that came in the last ``flush_interval`` seconds. The runner's recordings write and fsync
  on a thread of their own (``background``), so the loop never waits on the disk; a kill
  then loses also a batch whose write was under way (milliseconds of rows).
* **Episode end** (success, step limit, or a safe stop): the rows are written to
  ``episode_NNNN.parquet.tmp``, fsynced and renamed to ``episode_NNNN.parquet`` (atomic on
  POSIX), the stream is removed, and ``run.json`` gets the episode's summary.
* **Camera frames** (when the runner has a camera and the recorder records video, its
  default): every distinct frame a tick noted goes, in order, to ``episode_NNNN.video.mkv``
  (:class:`EpisodeVideo`: FFV1, lossless, in Matroska, which a reader can follow up to the last
  whole frame when a kill cuts it short), encoded on a thread of its own so that the loop only
  hands the image over; the tick's ``video_frame`` is the frame's index there. The file is
  closed, and the episode's metadata says what it holds (``video``), when the episode ends.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import platform
import queue
import threading
import time
from collections.abc import Callable, Generator, Iterable, Mapping, Sequence
from dataclasses import replace
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.ipc as ipc
import pyarrow.parquet as pq

from hil.camera import Frame
from hil.timing import normal_priority
from policies.episodes import (
    EPISODE_KEY,
    RUN_FILE,
    RUN_FORMAT,
    RecordingError,
    Tick,
    episode_file_name,
    episode_schema,
    partial_file_name,
    record_batch,
    video_file_name,
)

FLUSH_INTERVAL_S = 0.25
"""Most seconds (of the writer's clock) that recorded rows wait in memory within a step."""
FLUSH_EVERY_ROWS = 50
"""Most rows that wait in memory (a bound when the clock stands still)."""


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def versions() -> dict[str, str]:
    """Versions of Python and of the packages the runner depends on."""
    out = {"python": platform.python_version()}
    for dist in ("fkdrl-hil", "numpy", "onnxruntime", "pyarrow", "pyserial",
                 "opencv-python-headless"):
        with contextlib.suppress(importlib_metadata.PackageNotFoundError):
            out[dist] = importlib_metadata.version(dist)
    return out


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _clean(obj: Any) -> Any:
    """JSON-ready copy with NaN/inf turned into None (strict JSON has neither)."""
    if isinstance(obj, Mapping):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def dumps(obj: Any) -> str:
    return json.dumps(_clean(obj), default=_json_default, indent=2, sort_keys=True)


def _fsync_dir(path: Path) -> None:
    # Make the rename itself durable; not every platform can open a directory.
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary name, fsync, and rename over it."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


VIDEO_FOURCC = "FFV1"
"""The recording's video codec: FFV1, lossless, which the FFmpeg inside opencv-python-headless
writes and reads back frame for frame (the lossy codec it writes, MPEG-4 Part 2, keeps rendered
frames only near 35 dB PSNR; H.264 and AV1 it cannot write). docs/robots.md has the figures."""
VIDEO_CODEC = "ffv1"
VIDEO_QUEUE_FRAMES = 64
"""Most frames waiting for the encoder (64 VGA frames: 59 MB). FFV1 takes 10 to 70 ms a VGA
frame on a busy two-core machine, more for a noisy picture, so a 30 fps camera can outrun it:
a frame that finds the queue full is not stored (counted, its tick's ``video_frame`` -1) rather
than let the queue, and the memory, grow."""
VIDEO_FPS_NOMINAL = 30.0
"""The frame rate written into the recording's video header. It means nothing: the camera's
frames come when they come, and each tick's ``video_frame`` says which frame it saw."""


class VideoError(RecordingError):
    """A video file that cannot be written or read; the message names it."""


def open_video_writer(path: Path, width: int, height: int, fps: float) -> Any:
    """An OpenCV FFmpeg writer of FFV1 video at ``path`` (Matroska or MP4 by the suffix)."""
    import cv2

    writer = cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, cv2.VideoWriter.fourcc(*VIDEO_FOURCC),
                             float(fps), (int(width), int(height)))
    if not writer.isOpened():
        raise VideoError(f"{path}: OpenCV cannot write {VIDEO_FOURCC} video here")
    return writer


def _bgr(image: np.ndarray) -> np.ndarray:
    """A camera image as the 3-channel BGR uint8 array the video writer takes."""
    import cv2

    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise VideoError(f"camera images must be uint8, got {img.dtype}")
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.ndim == 3 and img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if img.ndim != 3 or img.shape[2] != 3:
        raise VideoError(f"camera images must be (H, W), (H, W, 3) or (H, W, 4), got {img.shape}")
    return np.ascontiguousarray(img).copy()  # the camera may reuse its buffer


class EpisodeVideo:
    """The camera frames of one episode, each distinct one (by sequence number) once, in the
    order they come, encoded by a thread of its own (module docstring).

    :meth:`add` returns the frame's index in the file at once; a frame that cannot be taken
    (a size other than the first frame's, or the writer failed) gets -1 and the reason is kept
    (:attr:`error`); one that finds ``queue_frames`` frames waiting for the encoder gets -1
    too, and is counted (:attr:`dropped`; a later tick noting it tries again)."""

    def __init__(self, path: Path, queue_frames: int = VIDEO_QUEUE_FRAMES) -> None:
        self.path = path
        self.frames = 0
        self.dropped = 0
        self.size: tuple[int, int] | None = None  # (width, height)
        self.error: str | None = None
        self._last_seq: int | None = None
        self._queue: queue.Queue[np.ndarray | None] = queue.Queue(maxsize=queue_frames)
        self._thread: threading.Thread | None = None

    def add(self, seq: int, image: np.ndarray) -> int:
        if self.error is not None:
            return -1
        if seq == self._last_seq:
            return self.frames - 1
        try:
            img = _bgr(image)
        except VideoError as err:
            self.error = str(err)
            return -1
        size = (img.shape[1], img.shape[0])
        if self.size is None:
            self.size = size
            self._thread = threading.Thread(target=self._encode, name=f"video {self.path.name}",
                                            daemon=True)
            self._thread.start()
        elif size != self.size:
            self.error = (f"frame {seq} is {size[0]}x{size[1]}, the episode's first was "
                          f"{self.size[0]}x{self.size[1]}; later frames are not stored")
            return -1
        try:
            self._queue.put_nowait(img)
        except queue.Full:
            self.dropped += 1
            return -1
        self._last_seq = seq
        self.frames += 1
        return self.frames - 1

    def _encode(self) -> None:
        assert self.size is not None
        normal_priority()  # started by the loop, which may run at real-time priority
        writer = None
        try:
            writer = open_video_writer(self.path, *self.size, VIDEO_FPS_NOMINAL)
        except VideoError as err:
            self.error = str(err)
        while (img := self._queue.get()) is not None:
            if writer is not None:
                writer.write(img)
        if writer is not None:
            writer.release()

    def close(self) -> dict[str, Any] | None:
        """Finish the file (the frames still queued are written first); what it holds, for the
        episode's metadata, or None when no frame came."""
        if self._thread is None:
            return None if self.error is None else {"error": self.error}
        self._queue.put(None)
        self._thread.join()
        self._thread = None
        out: dict[str, Any] = {"file": self.path.name, "codec": VIDEO_CODEC, "frames": self.frames,
                               "width": self.size[0] if self.size else None,
                               "height": self.size[1] if self.size else None}
        if self.dropped:
            out["dropped"] = self.dropped
        if self.error is not None:
            out["error"] = self.error
        return out


def read_video(path: str | Path) -> Generator[np.ndarray, None, None]:
    """The frames of a video, in order, as BGR uint8 arrays (:class:`VideoError` when it cannot
    be opened)."""
    import cv2

    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    if not cap.isOpened():
        raise VideoError(f"{path}: cannot be opened as a video")
    try:
        while True:
            ok, img = cap.read()
            if not ok:
                return
            yield img
    finally:
        cap.release()


def read_video_frame(path: str | Path, index: int) -> np.ndarray:
    """Frame ``index`` of a video (read from the start: FFV1 frames are each whole)."""
    if index < 0:
        raise VideoError(f"{path}: no frame {index}")
    for i, img in enumerate(read_video(path)):
        if i == index:
            return img
    raise VideoError(f"{path}: has no frame {index}")


class _BackgroundSync:
    """Writes an episode's flushed rows and pushes them to disk on a thread of its own, in
    the order they were flushed, so the loop never waits on the disk (an ``fsync`` takes
    milliseconds, tens under load). A write's error is raised again, as it was, by the next
    :meth:`put` or by :meth:`wait`."""

    def __init__(self, write: Callable[[list[Tick]], None], name: str) -> None:
        self._write = write
        self._queue: queue.Queue[list[Tick] | None] = queue.Queue()
        self.error: BaseException | None = None
        self._lock = threading.Lock()
        self.in_flight = 0
        """Rows put and not yet on disk."""
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        normal_priority()  # started by the loop, which may run at real-time priority
        while True:
            rows = self._queue.get()
            try:
                if rows is None:
                    return
                if self.error is None:
                    self._write(rows)
            except BaseException as err:  # kept for the writer's thread to raise
                self.error = err
            finally:
                if rows is not None:
                    with self._lock:
                        self.in_flight -= len(rows)
                self._queue.task_done()

    def _raise(self) -> None:
        if self.error is not None:
            raise self.error

    def put(self, rows: list[Tick]) -> None:
        self._raise()
        with self._lock:
            self.in_flight += len(rows)
        self._queue.put(rows)

    def wait(self) -> None:
        """Until every row put is on disk."""
        self._queue.join()
        self._raise()

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join()


class EpisodeWriter:
    """Rows of one episode: streamed to the ``.arrows.partial`` file, then Parquet on close.

    ``clock``: monotonic seconds, for ``flush_interval`` (the runner passes its own).
    ``background``: each flush hands its rows to a thread that writes them and pushes them to
    disk (the runner's recordings), instead of doing it before :meth:`flush` returns; a kill
    then loses also the rows whose write was under way, and :meth:`sync` waits for them."""

    def __init__(self, run: RunRecorder, index: int, info: Mapping[str, Any], *,
                 flush_every: int = FLUSH_EVERY_ROWS, flush_interval: float = FLUSH_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic, video: bool = True,
                 background: bool = False) -> None:
        if flush_every < 1:
            raise ValueError(f"flush_every must be >= 1, got {flush_every!r}")
        if not flush_interval > 0:
            raise ValueError(f"flush_interval must be positive, got {flush_interval!r}")
        self.run = run
        self.index = index
        self.info = dict(info)
        self.schema = run.schema
        self.flush_every = flush_every
        self.flush_interval = flush_interval
        self.clock = clock
        self.path = run.directory / episode_file_name(index)
        self.partial_path = run.directory / partial_file_name(index)
        self._rows: list[Tick] = []
        self._pending: list[Tick] = []
        self.video = EpisodeVideo(run.directory / video_file_name(index)) if video else None
        self.closed = False
        header = {EPISODE_KEY: json.dumps(_clean({"index": index, **self.info}),
                                          default=_json_default).encode()}
        tmp = self.partial_path.with_name(self.partial_path.name + ".tmp")
        self._file = open(tmp, "wb")  # noqa: SIM115 - kept open for the episode
        try:
            self._stream = ipc.new_stream(self._file, self.schema.with_metadata(header))
            self._stream.write_batch(record_batch([], self.schema))
            self._sync()
            os.replace(tmp, self.partial_path)  # the open file follows the rename
            _fsync_dir(self.partial_path.parent)
        except BaseException:
            self._file.close()
            tmp.unlink(missing_ok=True)
            raise
        self._last_flush = clock()
        self._background = _BackgroundSync(self._write, f"rows {self.path.name}") \
            if background else None

    def _sync(self) -> None:
        self._file.flush()
        os.fsync(self._file.fileno())

    def _write(self, rows: list[Tick]) -> None:
        self._stream.write_batch(record_batch(rows, self.schema))
        self._sync()

    def append(self, row: Tick | Mapping[str, Any], frame: Frame | None = None) -> None:
        """Add one tick's row: a :class:`~policies.episodes.Tick` or a mapping of its fields
        (``episode`` is filled in; :class:`RecordingError` names an unknown or missing
        column). ``frame``: the camera frame the tick noted, stored in the episode's video
        (when recording video) and indexed by the row's ``video_frame``."""
        if self.closed:
            raise RecordingError(f"episode {self.index} is already closed")
        tick = replace(row, episode=self.index) if isinstance(row, Tick) else \
            Tick.from_mapping({"episode": self.index, **row})
        if frame is not None and self.video is not None:
            tick = replace(tick, video_frame=self.video.add(frame.seq, frame.image))
        # Flush before appending, so the newest row stays in memory and update_last can
        # still amend it (the end-of-step reward is known only after the tick was recorded).
        if len(self._pending) >= self.flush_every or \
                self.clock() - self._last_flush >= self.flush_interval:
            self.flush()
        self._rows.append(tick)
        self._pending.append(tick)

    def update_last(self, **fields: Any) -> None:
        """Amend the newest row (not yet flushed) with ``fields``."""
        if not self._pending:
            raise RecordingError("the newest row was already flushed")
        unknown = sorted(set(fields) - set(Tick.COLUMNS))
        if unknown:
            raise RecordingError(f"unknown episode column(s) {unknown}")
        tick = replace(self._pending[-1], **fields)
        self._pending[-1] = self._rows[-1] = tick

    def end_step(self, **fields: Any) -> None:
        """The newest row ends an MDP step: amend it with ``fields`` (the step's ``d``,
        ``reward``, ``success``), mark it ``step_end`` and flush the step to disk."""
        self.update_last(**fields, step_end=True)
        self.flush()

    def flush(self) -> None:
        """Write the pending rows as one record batch and push them to disk (in the
        background, when the writer was made so: :meth:`sync` waits for it)."""
        if self._pending:
            if self._background is not None:
                self._background.put(self._pending)
            else:
                self._write(self._pending)
            self._pending = []
        self._last_flush = self.clock()

    def sync(self) -> None:
        """Flush, and wait until every row flushed is on disk."""
        self.flush()
        if self._background is not None:
            self._background.wait()

    @property
    def rows(self) -> int:
        return len(self._rows)

    @property
    def pending(self) -> int:
        """Rows recorded and still in memory (not yet flushed)."""
        return len(self._pending)

    @property
    def in_flight(self) -> int:
        """Rows flushed to the background writer and not yet on disk (0 without one)."""
        return 0 if self._background is None else self._background.in_flight

    def close(self, status: str, summary: Mapping[str, Any] | None = None,
              cause: str | None = None) -> Path:
        """Finish the episode: Parquet written atomically, stream removed, run.json updated.

        ``status``: :data:`~policies.episodes.STATUS_COMPLETE` or
        :data:`~policies.episodes.STATUS_STOPPED`; ``cause`` says why a stopped episode
        stopped. An episode stopped before its first tick is written with 0 rows and its
        header.
        """
        if self.closed:
            return self.path
        with contextlib.suppress(Exception):  # best effort: the Parquet file is what counts
            self.flush()
        if self._background is not None:
            self._background.close()
        with contextlib.suppress(Exception):
            self._stream.close()
        self._file.close()
        video = self.video.close() if self.video is not None else None
        meta = {"index": self.index, **self.info, "status": status, "cause": cause,
                "rows": len(self._rows), "summary": dict(summary or {})}
        if video is not None:
            meta["video"] = video
        table = pa.Table.from_batches([record_batch(self._rows, self.schema)])
        table = table.replace_schema_metadata(
            {EPISODE_KEY: json.dumps(_clean(meta), default=_json_default).encode()})
        tmp = self.path.with_name(self.path.name + ".tmp")
        pq.write_table(table, tmp, compression="zstd")
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
        _fsync_dir(self.path.parent)
        self.partial_path.unlink(missing_ok=True)
        self.closed = True
        self.run._episode_closed(meta, self.path)
        return self.path


def _left_empty(directory: Path) -> bool:
    """Whether ``directory`` holds only the ``run.json`` of a run that finished without
    recording an episode (refused before its first one: a target out of reach, a pose it
    would not enable from). Running again into it replaces that file: nothing recorded is
    lost. An unfinished ``run.json`` may belong to a run still going, and is kept."""
    if any(p.name not in (RUN_FILE, RUN_FILE + ".tmp") for p in directory.iterdir()):
        return False
    try:
        meta = json.loads((directory / RUN_FILE).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError):
        return False
    return isinstance(meta, dict) and meta.get("episodes") == [] and meta.get("finished") is True


class RunRecorder:
    """A run directory: ``run.json`` plus one episode file per episode."""

    def __init__(self, directory: str | Path, n_joints: int, metadata: Mapping[str, Any], *,
                 flush_every: int = FLUSH_EVERY_ROWS, flush_interval: float = FLUSH_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic, video: bool = True,
                 background: bool = False) -> None:
        """``video``: store the camera frames the ticks note (the default; the runner hands
        them over only when it has a camera). ``background``: the episodes' rows go to disk
        on a thread of their own (:class:`EpisodeWriter`)."""
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        if (self.directory / RUN_FILE).exists() and not _left_empty(self.directory):
            raise RecordingError(f"{str(self.directory)!r} already holds a recording; "
                                 "choose a new directory")
        self.schema = episode_schema(n_joints)
        self.flush_every = flush_every
        self.flush_interval = flush_interval
        self.clock = clock
        self.video = video
        self.background = background
        self.meta: dict[str, Any] = {
            "format": RUN_FORMAT, "created_unix": time.time(), "versions": versions(),
            **dict(metadata), "episodes": [], "finished": False,
        }
        self._save()

    def _save(self) -> None:
        write_atomic(self.directory / RUN_FILE, dumps(self.meta).encode())

    def episode(self, index: int, info: Mapping[str, Any] | None = None, *,
                clock: Callable[[], float] | None = None) -> EpisodeWriter:
        """Open episode ``index`` (its header ``info`` is on disk when this returns);
        ``clock``: the caller's monotonic clock for the flush interval (default the
        recorder's)."""
        return EpisodeWriter(self, index, info or {}, flush_every=self.flush_every,
                             flush_interval=self.flush_interval, clock=clock or self.clock,
                             video=self.video, background=self.background)

    def _episode_closed(self, meta: Mapping[str, Any], path: Path) -> None:
        self.meta["episodes"].append({"file": path.name, **{k: meta[k] for k in
                                      ("index", "status", "cause", "rows", "summary")}})
        self._save()

    def update(self, **fields: Any) -> None:
        """Add or replace top-level fields of ``run.json`` (e.g. the run summary)."""
        self.meta.update(fields)
        self._save()

    def finish(self, summary: Mapping[str, Any]) -> None:
        self.update(summary=dict(summary), finished=True)


def contact_sheet(images: Sequence[np.ndarray], labels: Iterable[str] = (),
                  columns: int = 5, width: int = 320) -> np.ndarray:
    """Tile BGR images (each resized to ``width`` px wide) into one image, with a label each."""
    import cv2

    if not images:
        raise ValueError("no images for the contact sheet")
    labels = list(labels)
    tiles = []
    for i, img in enumerate(images):
        h = round(img.shape[0] * width / img.shape[1])
        tile = cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA)
        if i < len(labels):
            cv2.rectangle(tile, (0, 0), (width, 20), (0, 0, 0), -1)
            cv2.putText(tile, labels[i], (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                        (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(tile)
    h = max(t.shape[0] for t in tiles)
    tiles = [np.pad(t, ((0, h - t.shape[0]), (0, 0), (0, 0))) for t in tiles]
    cols = min(columns, len(tiles))
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[r * cols:(r + 1) * cols]) for r in range(len(tiles) // cols)]
    return np.vstack(rows)
