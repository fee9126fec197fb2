"""The recorder: Parquet per episode, run.json, the header on disk at open, rows flushed every
step and every 0.25 s of the writer's clock, crash safety, partial episodes recognised."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from hil.recorder import FLUSH_EVERY_ROWS, FLUSH_INTERVAL_S, RunRecorder, contact_sheet
from hil.timing import FakeClock
from policies.episodes import (
    PARTIAL_SUFFIX,
    STATUS_COMPLETE,
    STATUS_INTERRUPTED,
    STATUS_STOPPED,
    RecordingError,
    Tick,
    load_run,
    read_episode,
)


def _row(k: int, n: int = 4) -> dict[str, object]:
    return {"step": k // 10, "tick": k, "t": k * 0.01, "t_read": 0.001, "ticks": [2048] * n,
            "q": [0.1 * k] * n, "action_raw": [0.0] * n, "command": [0.0] * n,
            "filter_flags": 0, "p_e": [0.0] * 6, "p_g": [1.0] * 6, "d": 0.5, "reward": np.nan,
            "step_end": False, "success": False, "bus_errors": 0, "fault": None,
            "frame_seq": -1, "frame_age": np.nan}


def _still() -> float:
    """A clock that stands still: only the row count makes the writer flush."""
    return 0.0


def test_complete_and_stopped_episodes(tmp_path: Path) -> None:
    rec = RunRecorder(tmp_path / "run", 4, {"robot": {"name": "arm4"}}, flush_every=7,
                      clock=_still)
    ep = rec.episode(0, {"target": [0.1, 0, 0.03, 0, 1, 1.57]})
    for k in range(25):
        ep.append(_row(k))
    assert (tmp_path / "run" / f"episode_0000{PARTIAL_SUFFIX}").exists()
    ep.close(STATUS_COMPLETE, {"success": True, "steps": 3})
    assert not (tmp_path / "run" / f"episode_0000{PARTIAL_SUFFIX}").exists()
    ep = rec.episode(1)
    for k in range(5):
        ep.append(_row(k))
    ep.close(STATUS_STOPPED, {"success": False}, cause="bus: port closed")
    rec.finish({"episodes": 2})

    run = load_run(tmp_path / "run")
    assert run.meta["robot"]["name"] == "arm4" and run.meta["finished"]
    assert [e.status for e in run.episodes] == [STATUS_COMPLETE, STATUS_STOPPED]
    assert not run.episodes[0].partial and run.episodes[1].partial
    assert run.episodes[1].meta["cause"] == "bus: port closed"
    assert run.all_damage() == []
    table = run.episodes[0].table()
    assert table.num_rows == 25
    np.testing.assert_allclose(table.column("q").to_pylist()[3], [0.3] * 4)
    assert np.isnan(table.column("reward").to_pylist()[0])
    meta = json.loads((tmp_path / "run" / "run.json").read_text())
    assert [e["status"] for e in meta["episodes"]] == ["complete", "stopped"]


def test_existing_recording_not_overwritten(tmp_path: Path) -> None:
    RunRecorder(tmp_path, 4, {})
    with pytest.raises(RecordingError, match="already holds"):
        RunRecorder(tmp_path, 4, {})


def test_header_on_disk_when_the_episode_opens(tmp_path: Path) -> None:
    rec = RunRecorder(tmp_path / "run", 4, {}, clock=_still)
    target = [0.17, 0.05, 0.03, 0.29, 0.71, 1.57]
    ep = rec.episode(3, {"target": target, "rate_hz": 100.0})
    # No row yet, and the writer still open: the header is already whole on disk.
    table, meta = read_episode(ep.partial_path)
    assert table.num_rows == 0 and table.schema.names == list(Tick.COLUMNS)
    assert meta["target"] == target and meta["index"] == 3
    assert meta["status"] == STATUS_INTERRUPTED
    assert not list((tmp_path / "run").glob("*.tmp"))  # written aside, renamed into place
    (e,) = load_run(tmp_path / "run").episodes
    assert (e.index, e.rows, e.status, e.damage) == (3, 0, STATUS_INTERRUPTED, [])


def test_stop_before_the_first_tick_keeps_a_zero_row_episode(tmp_path: Path) -> None:
    rec = RunRecorder(tmp_path / "run", 4, {})
    ep = rec.episode(0, {"target": [1, 2, 3, 4, 5, 6]})
    ep.close(STATUS_STOPPED, {"steps": 0, "success": False}, cause="SIGINT received")
    (e,) = load_run(tmp_path / "run").episodes
    assert (e.status, e.rows, e.partial, e.damage) == (STATUS_STOPPED, 0, True, [])
    assert e.table().num_rows == 0 and e.meta["target"] == [1, 2, 3, 4, 5, 6]
    assert e.meta["cause"] == "SIGINT received"


def _disk_rows(path: Path) -> list[int]:
    return read_episode(path)[0].column("tick").to_pylist()


def test_rows_flushed_every_interval_of_the_writer_clock(tmp_path: Path) -> None:
    # Ticks 1/64 s apart (exact in binary): the 0.25 s interval is 16 ticks.
    clock = FakeClock()
    rec = RunRecorder(tmp_path / "run", 4, {}, clock=clock)
    ep = rec.episode(0)
    dt = 1 / 64
    most_pending = 0
    for k in range(100):
        clock.advance(dt)
        ep.append(_row(k))
        on_disk = _disk_rows(ep.partial_path)
        assert on_disk == list(range(len(on_disk)))  # a prefix of what was appended
        assert len(on_disk) + ep.pending == k + 1
        most_pending = max(most_pending, ep.pending)
    # What a kill can lose: the rows of under 0.25 s (16 ticks here), not FLUSH_EVERY_ROWS.
    assert most_pending == round(FLUSH_INTERVAL_S / dt) == 16 < FLUSH_EVERY_ROWS


def test_rows_flushed_every_step(tmp_path: Path) -> None:
    rec = RunRecorder(tmp_path / "run", 4, {}, clock=_still)
    ep = rec.episode(0)
    for k in range(5):
        ep.append(_row(k))
    ep.end_step(d=0.004, reward=20.9, success=True)
    assert ep.pending == 0
    table, _ = read_episode(ep.partial_path)
    assert table.num_rows == 5
    last = table.slice(4).to_pylist()[0]
    assert (last["step_end"], last["reward"], last["success"], last["d"]) == \
        (True, 20.9, True, 0.004)
    with pytest.raises(RecordingError, match="already flushed"):
        ep.update_last(reward=1.0)


def test_row_count_bounds_the_pending_rows_when_the_clock_stands_still(tmp_path: Path) -> None:
    rec = RunRecorder(tmp_path / "run", 4, {}, flush_every=10, clock=_still)
    ep = rec.episode(0)
    for k in range(35):
        ep.append(_row(k))
        assert ep.pending <= 10
    assert len(_disk_rows(ep.partial_path)) == 30


@pytest.mark.parametrize(("change", "message"), [
    ({"bogus": 1}, r"unknown episode column\(s\) \['bogus'\]"),
    ({"q": ...}, r"lacks required column\(s\) \['q'\]"),
    ({"command": None}, r"column 'command' may not be null"),
    ({"p_e": [0.0] * 5}, r"do not fit the schema"),
], ids=["unknown", "missing", "null", "wrong-length"])
def test_bad_rows_refused_naming_the_column(tmp_path: Path, change: dict[str, object],
                                            message: str) -> None:
    ep = RunRecorder(tmp_path / "run", 4, {}, clock=_still).episode(0)
    row = {**_row(0), **change}
    row = {k: v for k, v in row.items() if v is not ...}
    with pytest.raises(RecordingError, match=message):
        ep.append(row)
        ep.flush()


def test_a_tick_round_trips(tmp_path: Path) -> None:
    rec = RunRecorder(tmp_path / "run", 4, {}, clock=_still)
    ep = rec.episode(2)
    tick = Tick(episode=-1, step=1, tick=7, t=0.07, t_read=0.001, ticks=None, q=None,
                action_raw=[0.1, 0.2, 0.3, 0.4], command=[0.0] * 4, filter_flags=3,
                p_e=[np.nan] * 6, p_g=[1.0] * 6, d=np.nan, fault="read failed")
    ep.append(tick)
    ep.close(STATUS_COMPLETE)
    (row,) = load_run(tmp_path / "run").episodes[0].table().to_pylist()
    assert row["episode"] == 2  # the writer's index
    expected = {f.name: getattr(tick, f.name) for f in fields(Tick)} | {"episode": 2}
    for name, value in expected.items():
        got = row[name]
        if isinstance(value, float) and np.isnan(value):
            assert np.isnan(got), name
        elif name == "p_e":
            assert np.all(np.isnan(got))
        else:
            assert got == value, name


CRASH = """
import os, sys
import numpy as np
sys.path.insert(0, {tests!r})
from test_runner_recorder import _row
from hil.recorder import RunRecorder
from policies.episodes import STATUS_COMPLETE
rec = RunRecorder({out!r}, 4, {{"robot": {{"name": "arm4"}}}}, flush_every=10,
                  clock=lambda: 0.0)
ep = rec.episode(0)
for k in range(12):
    ep.append(_row(k))
ep.close(STATUS_COMPLETE, {{"success": True}})
ep = rec.episode(1, {{"target": [1, 2, 3, 4, 5, 6]}})
for k in range(37):
    ep.append(_row(k))
os._exit(9)   # dies without closing anything: as a crash or a power cut would
"""


def test_crash_loses_at_most_the_episode_in_progress(tmp_path: Path) -> None:
    out = tmp_path / "run"
    code = CRASH.format(tests=str(Path(__file__).parent), out=str(out))
    proc = subprocess.run([sys.executable, "-c", code], timeout=60)
    assert proc.returncode == 9
    run = load_run(out)
    assert [e.status for e in run.episodes] == [STATUS_COMPLETE, STATUS_INTERRUPTED]
    assert run.episodes[0].table().num_rows == 12
    crashed = run.episodes[1]
    assert crashed.partial
    # 37 rows appended, flushed every 10 (the clock stands still): 30 are on disk.
    assert crashed.table().num_rows == 30
    assert crashed.meta["target"] == [1, 2, 3, 4, 5, 6]
    # A torn last batch (power cut mid-write) still leaves the earlier batches readable.
    data = crashed.path.read_bytes()
    crashed.path.write_bytes(data[:-100])
    table, meta = read_episode(crashed.path)
    assert table.num_rows == 20 and meta["status"] == STATUS_INTERRUPTED
    (torn,) = load_run(out).episodes[1].damage
    assert torn.path == crashed.path and "cut off mid-write" in str(torn)


def test_load_run_errors(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="not a recording"):
        load_run(tmp_path)
    (tmp_path / "run.json").write_text('{"format": "other"}')
    with pytest.raises(RecordingError, match="format"):
        load_run(tmp_path)


def test_contact_sheet_shape() -> None:
    imgs = [np.full((240, 320, 3), i * 20, np.uint8) for i in range(7)]
    sheet = contact_sheet(imgs, [f"ep {i}" for i in range(7)], columns=4, width=160)
    assert sheet.shape == (2 * 120, 4 * 160, 3)


def test_a_background_writer_puts_the_same_rows_on_disk(tmp_path: Path) -> None:
    """The runner's recordings write and fsync on a thread of their own: the same stream,
    the same Parquet file, the rows on disk once :meth:`sync` returns."""
    tables = {}
    for background in (False, True):
        rec = RunRecorder(tmp_path / f"run-{background}", 4, {}, flush_every=7, clock=_still,
                          background=background)
        ep = rec.episode(0, {"target": [0.1, 0, 0.03, 0, 1, 1.57]})
        for k in range(25):
            ep.append(_row(k))
            if k == 9:
                ep.end_step(d=0.01, reward=1.0, success=False)
                ep.sync()
                assert _disk_rows(ep.partial_path) == list(range(10))
        ep.sync()
        assert _disk_rows(ep.partial_path) == list(range(25))
        tables[background] = read_episode(ep.close(STATUS_COMPLETE, {"success": False}))[0]
    # NaN is never equal to itself: compare the rows as JSON writes them (NaN as NaN).
    assert json.dumps(tables[True].to_pylist()) == json.dumps(tables[False].to_pylist())


def test_a_background_write_error_is_raised_by_the_next_flush(tmp_path: Path) -> None:
    rec = RunRecorder(tmp_path / "run", 4, {}, flush_every=2, clock=_still, background=True)
    ep = rec.episode(0)
    full = OSError(28, "No space left on device")

    def no_space(batch: object) -> None:
        raise full

    ep._stream.write_batch = no_space  # type: ignore[method-assign]
    for k in range(3):  # the third append flushes two rows: their write fails on the thread
        ep.append(_row(k))
    with pytest.raises(OSError, match="No space left on device") as raised:
        ep.sync()
    assert raised.value is full
    with pytest.raises(OSError, match="No space left on device"):
        for k in range(3, 6):
            ep.append(_row(k))
    path = ep.close(STATUS_STOPPED, {}, cause="disk full")  # the Parquet file still written
    assert read_episode(path)[0].num_rows >= 3
