"""The episode format: a run directory, one recorded tick, the readers, and MDP transitions.

pyarrow and numpy only: fine-tuning reads recordings through this module without importing
``hil`` (which writes them: :mod:`hil.recorder`).

Layout of a run directory::

    run.json                     format, robot / calibration / policy hashes, versions, config,
                                 and one summary per finished episode (rewritten atomically)
    episode_0000.parquet         a finished episode: one row per servo tick (:class:`Tick`), its
                                 metadata (status, cause, target, detection, summary) as JSON
                                 under the schema metadata key ``fkdrl.episode``
    episode_0001.arrows.partial  an episode being written, or cut off by a kill or a power cut:
                                 an Arrow IPC stream whose schema metadata holds the episode's
                                 header (target, detection, rate, ...) and whose record batches
                                 hold the rows flushed so far
    episode_0000.video.mkv       the camera frames the episode's ticks noted (FFV1, lossless;
                                 absent without a camera or with --no-video); each row's
                                 ``video_frame`` is its frame's index there

Statuses: ``complete`` (ended by success or the step limit), ``stopped`` (ended by a safe stop:
its rows are intact, the episode was cut short), ``interrupted`` (the process died while
writing it: what was flushed is read back from the stream), ``unknown`` (the file's metadata is
lost and ``run.json`` does not list it). The last three are *partial*.

Damage: :func:`load_run` reads whatever a damaged recording still holds and names what it cannot,
per file (:class:`Damage`): a stream cut off mid-batch gives its complete batches; a Parquet file
without its footer, a garbage file or a missing one gives no rows (its summary, if ``run.json``
lists it, is still shown); ``run.json`` or episode metadata that is not JSON, or whose fields
have the wrong types, loses those fields only. :class:`RecordingError` is raised only when
nothing at all can be read, or for a recording of another format version.

Rows that are there but wrong are damage too, of a kind a learner must not guess around
(:attr:`EpisodeRecord.unsound`): a value that is not finite where a reading must be
(:data:`FINITE_ALWAYS`, :data:`FINITE_WITH_READING`; a failed joint read leaves ``q`` null and
``p_e`` NaN, as the runner writes it), or a file holding other rows than ``run.json`` lists.
The readers that learn or export (:func:`episode_tables`, :func:`check_sound`,
:func:`episode_transitions`) refuse those, an episode file that ``run.json`` lists and that is
gone, and a ``run.json`` that is missing or damaged, with :class:`DamagedRecordingError`
naming the file and the row; the readers that show (``load_run``, ``EpisodeRecord.table``)
name them and give what is there.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.ipc as ipc
import pyarrow.parquet as pq

RUN_FORMAT = "fkdrl-run/1"
EPISODE_KEY = b"fkdrl.episode"
RUN_FILE = "run.json"
PARQUET_SUFFIX = ".parquet"
PARTIAL_SUFFIX = ".arrows.partial"

STATUS_COMPLETE = "complete"
STATUS_STOPPED = "stopped"          # ended by a safe stop: data intact, episode cut short
STATUS_INTERRUPTED = "interrupted"  # the process died while writing: recovered from the stream
STATUS_UNKNOWN = "unknown"          # metadata lost and not listed in run.json
PARTIAL_STATUSES = (STATUS_STOPPED, STATUS_INTERRUPTED, STATUS_UNKNOWN)

PHASES = ("read", "fk", "camera", "inference", "filter", "write", "health")
"""Loop phases timed per tick; column ``t_<phase>`` of :class:`Tick`."""

FINITE_ALWAYS = ("action_raw", "command", "p_g")
"""Columns finite on every tick: the runner stops before it records a non-finite policy
target (the safety filter flags it), the command is what was written, the target is fixed."""
FINITE_WITH_READING = ("q", "p_e")
"""Columns finite on every tick whose joint read succeeded; a failed read leaves ``q`` null
and ``p_e`` NaN (``hil.runner``), which is no damage."""


class RecordingError(Exception):
    """A recording cannot be written or read (the message names the file)."""


class DamagedRecordingError(RecordingError):
    """A recording a learner or an exporter must not read: a reading that is not finite, rows
    that differ from what ``run.json`` lists, a listed episode file that is gone, a missing
    or damaged ``run.json`` (the message names the file, and the row)."""


def episode_file_name(index: int) -> str:
    return f"episode_{index:04d}{PARQUET_SUFFIX}"


def partial_file_name(index: int) -> str:
    return f"episode_{index:04d}{PARTIAL_SUFFIX}"


VIDEO_SUFFIX = ".video.mkv"


def video_file_name(index: int) -> str:
    """The episode's camera video: every distinct frame the runner noted, in order, losslessly
    (FFV1 in Matroska, written by :mod:`hil.recorder`); a tick's ``video_frame`` indexes it."""
    return f"episode_{index:04d}{VIDEO_SUFFIX}"


# -- one tick ---------------------------------------------------------------------------------

# Arrow type of a column, from the number of joints n.
_ARROW_TYPES: dict[str, Callable[[int], pa.DataType]] = {
    "int32": lambda n: pa.int32(),
    "float64": lambda n: pa.float64(),
    "bool": lambda n: pa.bool_(),
    "string": lambda n: pa.string(),
    "int32[n]": lambda n: pa.list_(pa.int32(), n),
    "float64[n]": lambda n: pa.list_(pa.float64(), n),
    "float64[6]": lambda n: pa.list_(pa.float64(), 6),
}


def _arrow(kind: str, nullable: bool = False) -> dict[str, Any]:
    """Field metadata of a :class:`Tick` column: its Arrow type (a key of ``_ARROW_TYPES``)
    and whether it may hold nulls."""
    if kind not in _ARROW_TYPES:
        raise ValueError(f"unknown column type {kind!r}")
    return {"arrow": kind, "nullable": nullable}


@dataclass(frozen=True, kw_only=True)
class Tick:
    """One servo tick as recorded: one row of an episode table.

    The episode's Arrow schema is built from these fields (:func:`episode_schema`), so a
    column exists exactly when a field does; each field states its Arrow type and whether it
    may be null. ``t``: monotonic seconds since the run started. ``t_<phase>``: duration (s)
    of each phase in this tick, NaN when the phase did not run. ``ticks``: raw servo
    positions, ``q``: measured joint angles (rad, robot joint order), both null when the read
    failed; ``action_raw``: the policy's joint targets (rad) before the safety filter,
    ``command``: what was written after it; ``filter_flags``: ``hil.safety.Flag`` bits.
    ``p_e``/``p_g``: FK tool pose of ``q`` and target pose (m, rad; ``p_e`` NaN when the read
    failed). ``d``: pose distance; on the tick that ends an MDP step (``step_end``) it is the
    step's final distance, and ``reward``/``success`` are the step's (``reward`` NaN
    elsewhere). ``step``: MDP step, 0 for the ticks before the first inference.
    ``bus_errors``: failed bus calls so far in the run; ``fault``: text of a fault on this
    tick. ``frame_seq``/``frame_age``: camera frame noted (-1/NaN when none).
    ``p_obs``: the tool pose observed by the camera (the tool marker), in the base frame and
    the layout of ``p_e``, null when no marker was seen; orientation NaN where the marker gives
    position only. ``obs_err_px``: the marker's reprojection error (RMS px), NaN when none.
    ``video_frame``: index, in the episode's video (:func:`video_file_name`), of the camera
    frame this tick noted; -1 when none was stored (no camera, no frame yet, or no video).
    """

    episode: int = field(metadata=_arrow("int32"))
    step: int = field(metadata=_arrow("int32"))
    tick: int = field(metadata=_arrow("int32"))
    t: float = field(metadata=_arrow("float64"))
    t_read: float = field(default=math.nan, metadata=_arrow("float64"))
    t_fk: float = field(default=math.nan, metadata=_arrow("float64"))
    t_camera: float = field(default=math.nan, metadata=_arrow("float64"))
    t_inference: float = field(default=math.nan, metadata=_arrow("float64"))
    t_filter: float = field(default=math.nan, metadata=_arrow("float64"))
    t_write: float = field(default=math.nan, metadata=_arrow("float64"))
    t_health: float = field(default=math.nan, metadata=_arrow("float64"))
    ticks: list[int] | None = field(metadata=_arrow("int32[n]", nullable=True))
    q: list[float] | None = field(metadata=_arrow("float64[n]", nullable=True))
    action_raw: list[float] = field(metadata=_arrow("float64[n]"))
    command: list[float] = field(metadata=_arrow("float64[n]"))
    filter_flags: int = field(metadata=_arrow("int32"))
    p_e: list[float] = field(metadata=_arrow("float64[6]"))
    p_g: list[float] = field(metadata=_arrow("float64[6]"))
    d: float = field(metadata=_arrow("float64"))
    reward: float = field(default=math.nan, metadata=_arrow("float64"))
    step_end: bool = field(default=False, metadata=_arrow("bool"))
    success: bool = field(default=False, metadata=_arrow("bool"))
    bus_errors: int = field(default=0, metadata=_arrow("int32"))
    fault: str | None = field(default=None, metadata=_arrow("string", nullable=True))
    frame_seq: int = field(default=-1, metadata=_arrow("int32"))
    frame_age: float = field(default=math.nan, metadata=_arrow("float64"))
    p_obs: list[float] | None = field(default=None, metadata=_arrow("float64[6]", nullable=True))
    obs_err_px: float = field(default=math.nan, metadata=_arrow("float64"))
    video_frame: int = field(default=-1, metadata=_arrow("int32"))

    COLUMNS: ClassVar[tuple[str, ...]]

    @classmethod
    def from_mapping(cls, row: Mapping[str, Any]) -> Tick:
        """A tick from a row mapping; :class:`RecordingError` names unknown or missing keys."""
        unknown = sorted(set(row) - set(cls.COLUMNS))
        if unknown:
            raise RecordingError(f"unknown episode column(s) {unknown}; the columns are "
                                 f"{list(cls.COLUMNS)}")
        missing = [f.name for f in fields(cls) if f.name not in row and _required(f)]
        if missing:
            raise RecordingError(f"episode row lacks required column(s) {missing}")
        return cls(**row)


def _required(f: Any) -> bool:
    return f.default is MISSING and f.default_factory is MISSING


Tick.COLUMNS = tuple(f.name for f in fields(Tick))

ADDED_COLUMNS = ("p_obs", "obs_err_px", "video_frame")
"""Columns added after the format's first recordings: a recording without them reads with
their defaults (no observation), not as damaged."""


def episode_schema(n_joints: int) -> pa.Schema:
    """Arrow schema of an episode table for an ``n_joints`` arm: one column per :class:`Tick`
    field, in field order."""
    if n_joints < 1:
        raise ValueError(f"n_joints must be >= 1, got {n_joints!r}")
    return pa.schema([pa.field(f.name, _ARROW_TYPES[f.metadata["arrow"]](n_joints),
                               nullable=f.metadata["nullable"]) for f in fields(Tick)])


def record_batch(ticks: Sequence[Tick], schema: pa.Schema) -> pa.RecordBatch:
    """``ticks`` as one record batch of ``schema``; refuses (naming the column) a null in a
    column that may not hold one, or a list of the wrong length."""
    cols = {name: [getattr(t, name) for t in ticks] for name in schema.names}
    try:
        batch = pa.RecordBatch.from_pydict(cols, schema=schema)
    except (pa.ArrowException, ValueError, TypeError) as err:
        raise RecordingError(f"episode rows do not fit the schema: {_one_line(err)}") from err
    for i, f in enumerate(schema):
        if not f.nullable and batch.column(i).null_count:
            raise RecordingError(f"episode column {f.name!r} may not be null")
    return batch


# -- damage -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Damage:
    """What is wrong with one file of a recording: ``problems``, each one short sentence."""

    path: Path
    problems: tuple[str, ...]

    def __str__(self) -> str:
        return f"{str(self.path)!r}: {'; '.join(self.problems)}"


def _one_line(err: object) -> str:
    return " ".join(str(err).split())


_NONE: type = type(None)
_NUM = (int, float)
Spec = Mapping[str, "tuple[type, ...] | Spec"]

_RESULT_FIELDS: Spec = {
    "index": (int,), "status": (str,), "success": (bool,), "steps": (int,), "ticks": (int,),
    "distance": (*_NUM, _NONE), "pos_error": (*_NUM, _NONE), "rot_error": (*_NUM, _NONE),
    "target": (list,), "final_q": (list,), "duration_s": (*_NUM, _NONE), "faults": (dict,),
    "stop_cause": (str, _NONE), "detection": (dict, _NONE), "extra": (dict,),
}
_EPISODE_FIELDS: Spec = {
    "index": (int,), "status": (str,), "cause": (str, _NONE), "rows": (int,),
    "summary": _RESULT_FIELDS, "target": (list,), "detection": (dict, _NONE),
    "rate_hz": _NUM, "max_steps": (int,), "eps": _NUM, "frame_seq": (int, _NONE),
}
_RUN_FIELDS: Spec = {
    "format": (str,), "created_unix": _NUM, "versions": (dict,),
    "robot": {"name": (str,), "sha256": (str,)},
    "policy": {"path": (str,), "sha256": (str, _NONE)},
    "calibration": (dict, _NONE), "runner": (dict,), "safety": (dict,),
    "episodes": (list,), "finished": (bool,), "summary": (dict, _NONE),
}
_ENTRY_FIELDS: Spec = {"file": (str,), "index": (int,), "status": (str,),
                       "cause": (str, _NONE), "rows": (int,), "summary": _RESULT_FIELDS}

_KIND = {dict: "an object", list: "a list", str: "a string", bool: "a boolean", int: "an integer",
         float: "a number", _NONE: "null"}


def _kind(v: object) -> str:
    return _KIND.get(type(v), type(v).__name__)


def _is(v: object, want: tuple[type, ...]) -> bool:
    if isinstance(v, bool):
        return bool in want
    return isinstance(v, want)


def _checked(obj: dict[str, Any], spec: Spec, problems: list[str],
             prefix: str = "") -> dict[str, Any]:
    """``obj`` without the fields of ``spec`` that have the wrong type (each one noted)."""
    out = dict(obj)
    for key, want in spec.items():
        if key not in out:
            continue
        v = out[key]
        name = f"{prefix}{key}"
        if isinstance(want, Mapping):
            if isinstance(v, dict):
                out[key] = _checked(v, want, problems, f"{name}.")
                continue
            expected = "an object"
        elif _is(v, want):
            continue
        else:
            expected = " or ".join(dict.fromkeys(_KIND.get(t, t.__name__) for t in want))
        problems.append(f"field {name!r} is {_kind(v)}, expected {expected}")
        del out[key]
    return out


def _json_object(raw: bytes | str | None, what: str, problems: list[str]) -> dict[str, Any] | None:
    if raw is None:
        problems.append(f"no {what}")
        return None
    from policies.jsonfile import JSONFileError, loads

    try:
        # NaN as older recordings may hold it; a key twice, a number of 5,000 digits or a
        # file of brackets is damage, named (policies.jsonfile).
        obj = loads(raw, allow_nan=True)
    except JSONFileError as err:
        if "nested" in str(err):
            problems.append(f"{what} is nested too deep to be read (not as the recorder "
                            "writes it)")
        else:
            problems.append(f"{what} is not JSON ({_one_line(err)})")
        return None
    if not isinstance(obj, dict):
        problems.append(f"{what} is {_kind(obj)}, expected an object")
        return None
    return obj


# -- rows that must be finite -----------------------------------------------------------------


def _list_values(column: pa.ChunkedArray) -> tuple[npt.NDArray[np.float64],
                                                   npt.NDArray[np.bool_]] | None:
    """``(values (rows, width), null (rows,))`` of a fixed-size list column of numbers (a null
    inside a list reads as NaN), ``None`` for a column of another type (named elsewhere)."""
    if not (isinstance(column.type, pa.FixedSizeListType)
            and pa.types.is_floating(column.type.value_type)):
        return None
    arr = column.combine_chunks()
    assert isinstance(arr, pa.FixedSizeListArray)
    w = column.type.list_size
    flat = arr.values.slice(arr.offset * w, len(arr) * w).to_numpy(zero_copy_only=False)
    null = arr.is_null().to_numpy(zero_copy_only=False)
    return (np.asarray(flat, dtype=np.float64).reshape(len(arr), w),
            np.asarray(null, dtype=bool))


def _text(values: npt.NDArray[np.float64]) -> str:
    return "[" + ", ".join(f"{v:.6g}" for v in values) + "]"


def nonfinite_rows(table: pa.Table) -> str | None:
    """Where ``table`` holds a value that must be finite and is not (:data:`FINITE_ALWAYS` on
    every row, :data:`FINITE_WITH_READING` where ``q`` is not null): one sentence naming the
    first such row (0-based), its step and tick, the columns and their values, and how many
    rows hold one; ``None`` when there is none."""
    rows = table.num_rows
    names = set(table.column_names)
    null_q = np.zeros(rows, bool)
    if "q" in names and (q := _list_values(table.column("q"))) is not None:
        null_q = q[1]
    bad: dict[str, npt.NDArray[np.bool_]] = {}
    values: dict[str, tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]] = {}
    for name in (*FINITE_WITH_READING, *FINITE_ALWAYS):
        got = _list_values(table.column(name)) if name in names else None
        if got is None:
            continue
        v, null = got
        wrong = ~np.all(np.isfinite(v), axis=1) & ~null
        if name in FINITE_WITH_READING:
            wrong &= ~null_q
        else:
            wrong |= null  # (a null here is refused by the schema; a foreign file may hold one)
        if wrong.any():
            bad[name], values[name] = wrong, (v, null)
    if not bad:
        return None
    any_bad = np.logical_or.reduce(list(bad.values()))
    i = int(np.flatnonzero(any_bad)[0])
    where = [f"{k} {'null' if values[k][1][i] else _text(values[k][0][i])}"
             for k, w in bad.items() if w[i]]
    step = table.column("step")[i].as_py() if "step" in names else None
    tick = table.column("tick")[i].as_py() if "tick" in names else None
    count = int(any_bad.sum())
    return (f"row {i} (step {step}, tick {tick}) holds a non-finite reading: "
            f"{', '.join(where)}"
            + (f" ({count} rows hold one)" if count > 1 else "")
            + "; a recorded reading must be finite")


# -- reading one episode file -----------------------------------------------------------------


def _episode_meta(schema: pa.Schema, problems: list[str]) -> dict[str, Any]:
    raw = (schema.metadata or {}).get(EPISODE_KEY)
    meta = _json_object(raw, f"episode metadata ({EPISODE_KEY.decode()})", problems)
    return {} if meta is None else _checked(meta, _EPISODE_FIELDS, problems)


def _schema_problems(schema: pa.Schema) -> list[str]:
    missing = [c for c in Tick.COLUMNS if c not in schema.names and c not in ADDED_COLUMNS]
    extra = [c for c in schema.names if c not in Tick.COLUMNS]
    out = []
    if missing:
        out.append(f"columns {missing} missing")
    if extra:
        out.append(f"unknown columns {extra}")
    return out


def _completed(table: pa.Table) -> pa.Table:
    """``table`` with the :data:`ADDED_COLUMNS` it lacks, filled with their defaults."""
    if "q" not in table.schema.names:
        return table
    n = _joints_of(table.schema)
    for f in fields(Tick):
        if f.name in ADDED_COLUMNS and f.name not in table.schema.names:
            kind = _ARROW_TYPES[f.metadata["arrow"]](n)
            table = table.append_column(pa.field(f.name, kind, nullable=f.metadata["nullable"]),
                                        pa.array([f.default] * table.num_rows, type=kind))
    return table


class _Unreadable(Exception):
    """No rows of an episode file can be read; ``reason`` says why (without the file name)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def _read_stream(path: Path) -> tuple[pa.Table, dict[str, Any], list[str]]:
    """Every complete record batch of an IPC stream, even one cut off mid-write."""
    problems: list[str] = []
    try:
        size = path.stat().st_size
        f = open(path, "rb")  # noqa: SIM115 - closed below, after the reader is done
    except OSError as err:
        raise _Unreadable(f"cannot be opened ({_one_line(err)})") from err
    with f:
        try:
            reader = ipc.open_stream(f)
        except (pa.ArrowException, OSError, ValueError) as err:
            if size == 0:
                raise _Unreadable("empty (0 bytes): the episode's header never reached the "
                                  "disk") from err
            raise _Unreadable(f"not an Arrow stream: its header is unreadable "
                              f"({_one_line(err)})") from err
        schema = reader.schema
        end = f.tell()
        batches: list[pa.RecordBatch] = []
        while True:
            try:
                batches.append(reader.read_next_batch())
            except StopIteration:
                end = f.tell()
                break
            except (pa.ArrowException, OSError, ValueError):  # a batch cut off mid-write
                break
            end = f.tell()
    if end < size:
        problems.append(f"{size - end} bytes after the last complete record batch skipped "
                        "(a batch cut off mid-write)")
    meta = _episode_meta(schema, problems)
    problems += _schema_problems(schema)
    table = _completed(pa.Table.from_batches(batches, schema=schema))
    meta.update(status=STATUS_INTERRUPTED, rows=table.num_rows,
                cause=meta.get("cause") or "the process ended while writing this episode")
    return table, meta, problems


def _open_parquet(path: Path) -> pq.ParquetFile:
    try:
        return pq.ParquetFile(path)
    except (pa.ArrowException, OSError, ValueError) as err:
        raise _Unreadable(f"not a readable Parquet file ({_one_line(err)})") from err


_CHECKED = ("step", "tick", *FINITE_WITH_READING, *FINITE_ALWAYS)
"""The columns :func:`nonfinite_rows` reads."""


def _read_file(path: Path, rows_only: bool = False
               ) -> tuple[pa.Table | None, int, dict[str, Any], list[str], str | None]:
    """``(table, rows, meta, problems, nonfinite)`` of one episode file: ``nonfinite`` is
    :func:`nonfinite_rows` of its rows. ``table`` is ``None`` with ``rows_only`` (a Parquet
    file then has only its footer and the checked columns read). Raises :class:`_Unreadable`
    when no rows can be read."""
    if path.name.endswith(PARTIAL_SUFFIX):
        table, meta, stream_problems = _read_stream(path)
        return table, table.num_rows, meta, stream_problems, nonfinite_rows(table)
    pf = _open_parquet(path)
    problems: list[str] = []
    schema = pf.schema_arrow
    meta = _episode_meta(schema, problems)
    problems += _schema_problems(schema)
    try:
        if rows_only:
            checked = pf.read(columns=[c for c in _CHECKED if c in schema.names])
            return None, pf.metadata.num_rows, meta, problems, nonfinite_rows(checked)
        table = _completed(pf.read())
    except (pa.ArrowException, OSError, ValueError) as err:
        raise _Unreadable(f"the rows cannot be read ({_one_line(err)})") from err
    return table, table.num_rows, meta, problems, nonfinite_rows(table)


def read_episode(path: str | Path) -> tuple[pa.Table, dict[str, Any]]:
    """The table and metadata of one episode file: a Parquet file, or a left-over stream
    (whose metadata then says ``status = "interrupted"``; a batch cut off mid-write is
    skipped). Metadata that is not JSON reads as ``{}``. Raises :class:`RecordingError`,
    naming the file, when no rows can be read."""
    p = Path(path)
    try:
        table, _, meta, _, _ = _read_file(p)
    except _Unreadable as err:
        raise RecordingError(str(Damage(p, (err.reason,)))) from err
    assert table is not None
    return table, meta


# -- reading a run ----------------------------------------------------------------------------


@dataclass
class EpisodeRecord:
    """One episode of a recording as found on disk.

    ``rows``: rows that can be read (0 when the file is unreadable or missing: ``readable``
    is then false). ``meta``: the file's metadata, completed by what ``run.json`` says about
    the episode. ``damage``: what is wrong with its files. ``unsound``: the part of it that
    makes the rows wrong rather than short (a non-finite reading, other rows than ``run.json``
    lists, its listed file gone), each naming the file: a learner refuses the episode.
    """

    index: int
    path: Path
    status: str
    meta: dict[str, Any] = field(default_factory=dict)
    rows: int = 0
    damage: list[Damage] = field(default_factory=list)
    readable: bool = True
    unsound: list[str] = field(default_factory=list)

    @property
    def partial(self) -> bool:
        return self.status in PARTIAL_STATUSES

    @property
    def damaged(self) -> bool:
        return bool(self.damage)

    @property
    def sound(self) -> bool:
        """Whether a learner may read the episode: readable, its rows as recorded."""
        return self.readable and not self.unsound

    def table(self, *, check: bool = False) -> pa.Table:
        """The episode's rows; :class:`RecordingError` (naming the file) when unreadable.
        ``check``: refuse (:class:`DamagedRecordingError`, naming the file and the row) an
        episode that is not :attr:`sound`, and rows read now that hold a non-finite reading."""
        if not self.readable:
            raise RecordingError(str(self.damage[0]) if self.damage else
                                 f"{str(self.path)!r} cannot be read")
        if check and self.unsound:
            raise DamagedRecordingError(self.unsound[0])
        table = read_episode(self.path)[0]
        if check and (bad := nonfinite_rows(table)) is not None:
            raise DamagedRecordingError(str(Damage(self.path, (bad,))))
        return table


@dataclass
class Recording:
    """A run directory as loaded: its ``run.json`` and its episodes in index order.

    ``damage``: what is wrong with ``run.json`` (episode damage is on each episode)."""

    directory: Path
    meta: dict[str, Any]
    episodes: list[EpisodeRecord]
    damage: list[Damage] = field(default_factory=list)

    def all_damage(self) -> list[Damage]:
        return self.damage + [d for e in self.episodes for d in e.damage]

    def unsound(self) -> list[str]:
        """What a learner or an exporter must not read past, each naming the file: a missing
        or damaged ``run.json`` (the robot, the episodes and their rows cannot be checked
        against it), then each episode's :attr:`EpisodeRecord.unsound`."""
        return [f"{d} (the recording's metadata: its robot and its episodes cannot be checked)"
                for d in self.damage] + [x for e in self.episodes for x in e.unsound]


def check_sound(rec: Recording) -> None:
    """Refuse (:class:`DamagedRecordingError`, one line naming the first file and, for a
    non-finite reading, its row) a recording that is not sound for learning or export
    (:meth:`Recording.unsound`)."""
    problems = rec.unsound()
    if problems:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        if rec.damage:
            fix = "put run.json back as the recorder wrote it"
        elif problems[0].endswith(_MISSING):
            fix = "put the file back, or take its entry out of run.json, to use the rest"
        else:
            fix = ("repair the episode, or move its file out of the recording and its entry "
                   "out of run.json, to use the rest")
        raise DamagedRecordingError(f"damaged recording {str(rec.directory)!r}: "
                                    f"{problems[0]}{more}: {fix}")


def _read_run_file(run_file: Path) -> tuple[dict[str, Any] | None, list[str]]:
    problems: list[str] = []
    try:
        raw = run_file.read_bytes()
    except OSError as err:
        return None, [f"cannot be read ({_one_line(err)})"]
    meta = _json_object(raw, "the run metadata", problems)
    if meta is None:
        return None, problems
    fmt = meta.get("format")
    if isinstance(fmt, str) and fmt != RUN_FORMAT:
        raise RecordingError(f"{str(run_file)!r}: format {fmt!r}, this version reads "
                             f"{RUN_FORMAT!r}")
    if "format" not in meta:
        problems.append("no 'format' field")
    meta = _checked(meta, _RUN_FIELDS, problems)
    entries = []
    for i, entry in enumerate(meta.get("episodes", [])):
        if not isinstance(entry, dict):
            problems.append(f"episodes[{i}] is {_kind(entry)}, expected an object")
            continue
        had_index = "index" in entry
        entry = _checked(entry, _ENTRY_FIELDS, problems, f"episodes[{i}].")
        if "index" not in entry:
            if not had_index:  # a wrong-typed one is noted already
                problems.append(f"episodes[{i}] has no index")
            continue
        entries.append(entry)
    meta["episodes"] = entries
    return meta, problems


def _index_of(path: Path) -> int | None:
    stem = path.name[len("episode_"):].split(".", 1)[0]
    return int(stem) if stem.isdigit() else None


_MISSING = "missing (run.json lists this episode)"


def _listed_file(index: int, entry: Mapping[str, Any] | None, directory: Path) -> Path | None:
    """The file ``run.json`` lists for the episode (``None`` when it lists none)."""
    if entry is None:
        return None
    name = entry.get("file")
    # The recorder lists an episode once its Parquet file is in place (hil.recorder).
    return directory / (name if isinstance(name, str) and name else episode_file_name(index))


def _episode_record(index: int, files: list[Path], entry: Mapping[str, Any] | None,
                    directory: Path) -> EpisodeRecord:
    """The first readable of ``files`` (Parquet before stream), else an unreadable record;
    checked against ``run.json``'s ``entry`` (its file there, its rows as listed)."""
    damage: list[Damage] = []
    unsound: list[str] = []
    listed = _listed_file(index, entry, directory)
    if listed is not None and listed not in files:
        gone = Damage(listed, (_MISSING,))
        damage.append(gone)
        unsound.append(str(gone))
    for p in files:
        try:
            _, rows, meta, problems, nonfinite = _read_file(p, rows_only=True)
        except _Unreadable as err:
            damage.append(Damage(p, (err.reason,)))
            continue
        wrong = [] if nonfinite is None else [nonfinite]
        listed_rows = (entry or {}).get("rows")
        if p == listed and isinstance(listed_rows, int) and listed_rows != rows:
            wrong.append(f"holds {rows} rows, run.json lists {listed_rows}")
        if problems or wrong:
            damage.append(Damage(p, (*problems, *wrong)))
        unsound += [str(Damage(p, (w,))) for w in wrong]
        merged = {**(entry or {}), **meta, "rows": rows}
        if p.name.endswith(PARTIAL_SUFFIX):
            status = STATUS_INTERRUPTED
        else:
            status = str(meta.get("status") or (entry or {}).get("status") or STATUS_UNKNOWN)
        merged["status"] = status
        return EpisodeRecord(index, p, status, merged, rows, damage, unsound=unsound)
    meta = dict(entry or {})
    path = files[0] if files else listed if listed is not None else \
        directory / episode_file_name(index)
    status = str(meta.get("status") or STATUS_UNKNOWN)
    return EpisodeRecord(index, path, status, meta, 0, damage, readable=False, unsound=unsound)


def load_run(directory: str | Path) -> Recording:
    """Load a run directory written by ``hil.recorder.RunRecorder``: partial episodes
    included, damage noted per file (see the module docstring). Raises
    :class:`RecordingError` when nothing in it can be read, or for another format."""
    d = Path(directory)
    if not d.is_dir():
        raise RecordingError(f"{str(d)!r} is not a directory")
    files: dict[int, list[Path]] = {}
    for suffix in (PARQUET_SUFFIX, PARTIAL_SUFFIX):  # a finished Parquet file first
        for p in sorted(d.glob(f"episode_*{suffix}")):
            index = _index_of(p)
            if index is not None:
                files.setdefault(index, []).append(p)
    run_file = d / RUN_FILE
    run_damage: list[Damage] = []
    meta: dict[str, Any] | None = None
    if run_file.is_file():
        meta, problems = _read_run_file(run_file)
        if problems:
            run_damage.append(Damage(run_file, tuple(problems)))
    elif not files:
        raise RecordingError(f"{str(d)!r} has no {RUN_FILE}: not a recording")
    else:
        run_damage.append(Damage(run_file, ("missing: the run's metadata is lost; the "
                                            "episode files are read on their own",)))
    entries = {int(e["index"]): e for e in (meta or {}).get("episodes", [])}
    episodes = [_episode_record(i, files.get(i, []), entries.get(i), d)
                for i in sorted(set(files) | set(entries))]
    if meta is None and not any(e.readable for e in episodes):
        dmg = run_damage + [x for e in episodes for x in e.damage]
        more = f" (and {len(dmg) - 1} more damaged files)" if len(dmg) > 1 else ""
        raise RecordingError(f"nothing readable in {str(d)!r}: {dmg[0]}{more}")
    return Recording(d, meta or {}, episodes, run_damage)


# -- MDP transitions --------------------------------------------------------------------------


@dataclass(frozen=True)
class Transitions:
    """MDP transitions ``(s, a, r, s', terminated, truncated)``, one per recorded step.

    ``obs``, ``next_obs``: ``(N, n + 12)`` observations ``[q, p_e, p_g]`` as the policy saw
    them (the layout of :mod:`policies.task`: rad, m); ``action``: ``(N, n)`` the policy's
    absolute joint targets (rad, as exported policies output them;
    ``ReachTask.action_from_joints`` gives the normalised action); ``reward``: ``(N,)``;
    ``terminated``: the step reached the target (``d < eps``); ``truncated``: the last step of
    a complete episode that hit the step limit. An episode cut short (stopped, interrupted)
    gives its recorded steps, none of them ending it. ``episode``, ``step``: ``(N,)`` where
    each transition comes from. ``command``: ``(N, n)`` the joint goals written (after the
    safety filter) on the step's last tick; ``next_p_obs``: ``(N, 6)`` the last camera-observed
    tool pose of the step (``Tick.p_obs``), NaN where the step has none.
    """

    obs: npt.NDArray[np.float64]
    action: npt.NDArray[np.float64]
    reward: npt.NDArray[np.float64]
    next_obs: npt.NDArray[np.float64]
    terminated: npt.NDArray[np.bool_]
    truncated: npt.NDArray[np.bool_]
    episode: npt.NDArray[np.int64]
    step: npt.NDArray[np.int64]
    command: npt.NDArray[np.float64]
    next_p_obs: npt.NDArray[np.float64]

    @property
    def done(self) -> npt.NDArray[np.bool_]:
        out: npt.NDArray[np.bool_] = self.terminated | self.truncated
        return out

    def __len__(self) -> int:
        return len(self.reward)

    @staticmethod
    def empty(n_joints: int) -> Transitions:
        z = np.zeros
        return Transitions(z((0, n_joints + 12)), z((0, n_joints)), z(0),
                           z((0, n_joints + 12)), z(0, bool), z(0, bool), z(0, np.int64),
                           z(0, np.int64), z((0, n_joints)), z((0, 6)))

    @staticmethod
    def concatenate(parts: Sequence[Transitions], n_joints: int) -> Transitions:
        if not parts:
            return Transitions.empty(n_joints)
        return Transitions(*(np.concatenate([getattr(p, f.name) for p in parts])
                             for f in fields(Transitions)))


def _joints_of(schema: pa.Schema) -> int:
    t = schema.field("q").type
    if not isinstance(t, pa.FixedSizeListType):
        raise RecordingError(f"column 'q' is {t}, expected a fixed-size list")
    return int(t.list_size)


def episode_transitions(table: pa.Table, status: str = STATUS_COMPLETE, *,
                        source: str | Path | None = None) -> Transitions:
    """The transitions of one episode table (see :class:`Transitions`).

    As the runner does: the observation before step ``k`` is built from the last tick before
    the step's first tick whose joint read succeeded, the one after it from the last such tick
    up to the tick that ends the step (``step_end``); the action, reward and success are that
    tick's. ``status`` is the episode's (only a ``complete`` episode can be truncated).
    Refuses (:class:`DamagedRecordingError`) a table holding a non-finite reading
    (:func:`nonfinite_rows`), naming ``source`` (the file), else the episode, and the row."""
    n = _joints_of(table.schema)
    bad = nonfinite_rows(table)
    if bad is not None:
        raise DamagedRecordingError(f"{_table_name(table, source)}: {bad}")
    cols = table.select(["episode", "step", "q", "p_e", "p_g", "action_raw", "reward",
                         "step_end", "success", "command", "p_obs"]).to_pydict()
    rows = len(cols["step"])
    obs = np.full((rows, n + 12), np.nan)
    valid = np.zeros(rows, bool)
    for i in range(rows):
        q = cols["q"][i]
        if q is not None:
            obs[i] = np.concatenate([q, cols["p_e"][i], cols["p_g"][i]])
            valid[i] = True
    ends = [i for i in range(rows) if cols["step_end"][i]]
    last_valid = np.maximum.accumulate(np.where(valid, np.arange(rows), -1)) if rows else \
        np.zeros(0, int)
    parts: dict[str, list[Any]] = {f.name: [] for f in fields(Transitions)}
    for i in ends:
        step = cols["step"][i]
        first = next(j for j in range(i, -1, -1) if j == 0 or cols["step"][j - 1] != step)
        before = last_valid[first - 1] if first > 0 else -1
        after = last_valid[i]
        if before < 0 or after < 0 or cols["action_raw"][i] is None:
            continue  # no reading before the step (not a runner recording): no transition
        parts["obs"].append(obs[before])
        parts["next_obs"].append(obs[after])
        parts["action"].append(np.asarray(cols["action_raw"][i], dtype=np.float64))
        reward = cols["reward"][i]
        parts["reward"].append(math.nan if reward is None else reward)
        parts["terminated"].append(bool(cols["success"][i]))
        parts["truncated"].append(False)
        parts["episode"].append(cols["episode"][i])
        parts["step"].append(step)
        parts["command"].append(np.asarray(cols["command"][i], dtype=np.float64))
        seen = [cols["p_obs"][j] for j in range(first, i + 1) if cols["p_obs"][j] is not None]
        parts["next_p_obs"].append(np.asarray(seen[-1], dtype=np.float64) if seen
                                   else np.full(6, np.nan))
    if not parts["reward"]:
        return Transitions.empty(n)
    if status == STATUS_COMPLETE and not parts["terminated"][-1]:
        parts["truncated"][-1] = True
    return Transitions(
        obs=np.array(parts["obs"]), action=np.array(parts["action"]),
        reward=np.array(parts["reward"], dtype=np.float64), next_obs=np.array(parts["next_obs"]),
        terminated=np.array(parts["terminated"], bool), truncated=np.array(parts["truncated"], bool),
        episode=np.array(parts["episode"], np.int64), step=np.array(parts["step"], np.int64),
        command=np.array(parts["command"]), next_p_obs=np.array(parts["next_p_obs"]))


def _table_name(table: pa.Table, source: str | Path | None) -> str:
    if source is not None:
        return repr(str(source))
    try:
        index = json.loads((table.schema.metadata or {}).get(EPISODE_KEY, b"")).get("index")
    except (ValueError, AttributeError):
        index = None
    return f"episode {index}" if isinstance(index, int) else "the episode table"


def episode_tables(directory: str | Path, *, robot: str | None = None, strict: bool = False
                   ) -> Iterator[tuple[EpisodeRecord, pa.Table]]:
    """The episodes of a run directory with their tables, in episode order, for a learner.
    ``robot``: refuse (:class:`RecordingError`) a recording that ``run.json`` says is of
    another robot. Always refused (:class:`DamagedRecordingError`, before any table is
    given): a recording that is not sound (:func:`check_sound`: ``run.json`` missing or
    damaged, a listed episode gone, a non-finite reading, rows other than listed).
    ``strict``: refuse an episode file that exists and cannot be read, naming it (by default
    it is skipped)."""
    d = Path(directory)
    rec = load_run(d)
    meta_robot = rec.meta.get("robot")
    name = meta_robot.get("name") if isinstance(meta_robot, dict) else None
    if robot is not None and isinstance(name, str) and name != robot:
        raise RecordingError(f"{str(d)!r} is a recording of robot {name!r}, not {robot!r}")
    check_sound(rec)
    for e in rec.episodes:
        if not e.readable:
            if strict and e.path.exists():
                why = "; ".join(str(x) for x in e.damage) or f"{str(e.path)!r} is unreadable"
                raise RecordingError(f"a recorded episode cannot be read: {why}")
            continue
        try:
            table = e.table(check=True)
        except DamagedRecordingError:
            raise
        except RecordingError:
            if strict:
                raise
            continue
        yield e, table


def load_transitions(directory: str | Path) -> Transitions:
    """The transitions of every readable episode of a run, in episode order (an unreadable
    one gives nothing; a recording that is not sound is refused: :func:`episode_tables`)."""
    rec = load_run(directory)
    parts = []
    n: int | None = None
    for e, table in episode_tables(directory):
        n = _joints_of(table.schema)
        parts.append(episode_transitions(table, e.status, source=e.path))
    if n is None:
        joints = (rec.meta.get("robot") or {}).get("joints")
        n = len(joints) if isinstance(joints, list) and joints else 0
        if not n:
            raise RecordingError(f"no readable episode in {str(rec.directory)!r}")
    return Transitions.concatenate(parts, n)


# -- time: the rate the loop achieved, and a recording on a fixed frame grid ----------------

RATE_TOLERANCE = 0.02
"""How far (fraction) an episode's achieved tick rate may be from a dataset's fps before the
export warns."""


@dataclass(frozen=True)
class TickTiming:
    """How an episode's ticks fell in time, from their measured ``t`` (s since the run began):
    ``rate_hz`` the achieved rate, ``(ticks - 1) / duration_s``, None for fewer than 2 ticks
    or no time between them; ``period_p50_s`` / ``period_max_s`` of the gaps between ticks."""

    ticks: int
    duration_s: float
    rate_hz: float | None
    period_p50_s: float | None
    period_max_s: float | None

    def off_by(self, fps: float) -> float | None:
        """The achieved rate's relative distance from ``fps`` (0.36: 36 % slower or faster)."""
        return None if self.rate_hz is None else abs(self.rate_hz - fps) / fps


def tick_timing(t: Sequence[float] | npt.ArrayLike) -> TickTiming:
    """:class:`TickTiming` of measured tick times ``t`` (s, increasing)."""
    ts = np.asarray(t, dtype=np.float64).reshape(-1)
    if len(ts) < 2:
        return TickTiming(len(ts), 0.0, None, None, None)
    gaps = np.diff(ts)
    duration = float(ts[-1] - ts[0])
    rate = (len(ts) - 1) / duration if duration > 0 else None
    return TickTiming(len(ts), duration, rate, float(np.median(gaps)), float(gaps.max()))


@dataclass(frozen=True)
class FrameGrid:
    """An episode on a grid of ``len(tick)`` frames at ``fps``: frame ``j``, at ``j / fps`` s
    after the first tick, carries the row of tick ``tick[j]``, the tick measured nearest that
    time (the last frame carries the last tick). ``first[j]`` is the first tick that frame
    stands for, ``tick[j - 1] + 1``: a frame stands for ``tick[j] - first[j] + 1`` ticks, none
    where it repeats the tick before (the loop fell behind the grid) and more than one where
    ticks fell between two frames (the loop ran ahead of it)."""

    fps: float
    tick: npt.NDArray[np.int64]
    first: npt.NDArray[np.int64]

    @property
    def repeated(self) -> int:
        """Frames that repeat the tick of the frame before."""
        return int(np.count_nonzero(self.tick[1:] == self.tick[:-1]))

    @property
    def dropped(self) -> int:
        """Ticks that no frame carries."""
        return int(self.tick[-1] + 1 - len(np.unique(self.tick)))


def frame_grid(t: Sequence[float] | npt.ArrayLike, fps: float) -> FrameGrid:
    """The frame grid at ``fps`` of an episode whose ticks were measured at ``t`` (s,
    non-decreasing): ``round(duration * fps) + 1`` frames, so that the grid spans the
    episode's measured duration to within half a frame, each carrying its nearest tick (the
    earlier of two equally near)."""
    ts = np.asarray(t, dtype=np.float64).reshape(-1)
    if len(ts) == 0:
        raise ValueError("an episode without ticks has no frames")
    if not np.all(np.isfinite(ts)) or np.any(np.diff(ts) < 0):
        raise ValueError("tick times must be finite and non-decreasing")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    rel = ts - ts[0]
    n = math.floor(float(rel[-1]) * fps + 0.5) + 1
    grid = np.arange(n) / fps
    after = np.clip(np.searchsorted(rel, grid, side="left"), 0, len(ts) - 1)
    before = np.clip(after - 1, 0, len(ts) - 1)
    nearer_before = np.abs(grid - rel[before]) <= np.abs(rel[after] - grid)
    tick = np.where(nearer_before, before, after).astype(np.int64)
    tick = np.maximum.accumulate(tick)
    tick[-1] = len(ts) - 1
    first = np.concatenate([[0], tick[:-1] + 1]).astype(np.int64)
    return FrameGrid(float(fps), tick, first)


def episode_line(e: Any) -> dict[str, Any]:
    """One episode of a recording as plain data (``fkdrl episodes ls --json``, the page's
    recordings): index, status, rows, steps, success, final position error (mm), cause, file,
    and whether it is readable and sound, with its damage."""
    s = e.meta.get("summary") or {}
    pos = s.get("pos_error")
    return {"index": e.index, "status": e.status, "partial": e.partial, "rows": e.rows,
            "steps": s.get("steps"), "success": s.get("success"),
            "pos_error_mm": None if pos is None else pos * 1e3,
            "cause": e.meta.get("cause"), "file": e.path.name, "readable": e.readable,
            "sound": e.sound, "damage": [str(d) for d in e.damage]}
