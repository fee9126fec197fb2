"""``fkdrl episodes ls|show`` on damaged recordings: every kind of damage read as far as it
goes, each damaged file named on one line, never a traceback; exit 2 only when nothing can
be read.

The recording: episode 0 complete (6 rows), episode 1 stopped (4 rows), both Parquet and
listed in run.json; episode 2 left open as after a kill (60 rows appended, 50 flushed in
batches of 10).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from hil.cli import main
from hil.recorder import RunRecorder
from policies.episodes import (
    EPISODE_KEY,
    STATUS_COMPLETE,
    STATUS_INTERRUPTED,
    STATUS_STOPPED,
    RecordingError,
    load_run,
)


def _row(k: int, step: int, end: bool = False) -> dict[str, object]:
    return {"step": step, "tick": k, "t": k * 0.01, "ticks": [2048] * 4,
            "q": [0.0, 1.5, -1.5, -0.3], "action_raw": [0.0] * 4, "command": [0.0] * 4,
            "filter_flags": 0, "p_e": [0.0] * 6, "p_g": [0.1] * 6, "d": 0.02,
            "reward": 20.9 if end else np.nan, "step_end": end, "success": end}


def _record(d: Path) -> Path:
    rec = RunRecorder(d, 4, {"robot": {"name": "arm4"},
                             "policy": {"path": "p.onnx", "sha256": "ab" * 32}},
                      flush_every=10, clock=lambda: 0.0)
    ep = rec.episode(0, {"target": [0.17, 0.05, 0.03, 0.29, 0.71, 1.57]})
    for k in range(6):
        ep.append(_row(k, 1, end=k == 5))
    ep.close(STATUS_COMPLETE, {"success": True, "steps": 1, "pos_error": 0.0007,
                               "target": [0.17, 0.05, 0.03, 0.29, 0.71, 1.57]})
    ep = rec.episode(1, {"target": [0.1] * 6})
    for k in range(4):
        ep.append(_row(k, 1))
    ep.close(STATUS_STOPPED, {"success": False, "steps": 0}, cause="SIGINT received")
    ep = rec.episode(2, {"target": [0.2] * 6})  # left open: as after a kill
    for k in range(60):
        ep.append(_row(k, 1))
    return d


@pytest.fixture
def run(tmp_path: Path) -> Path:
    return _record(tmp_path / "runs" / "run-a")


P0, P1, S2 = "episode_0000.parquet", "episode_0001.parquet", "episode_0002.arrows.partial"


def _cut(name: str, keep: Callable[[int], int]) -> Callable[[Path], None]:
    def damage(d: Path) -> None:
        data = (d / name).read_bytes()
        (d / name).write_bytes(data[:keep(len(data))])
    return damage


def _garbage(name: str) -> Callable[[Path], None]:
    def damage(d: Path) -> None:
        (d / name).write_bytes(np.random.default_rng(1).bytes(4096))
    return damage


def _delete(name: str) -> Callable[[Path], None]:
    return lambda d: (d / name).unlink()


def _write(name: str, text: str) -> Callable[[Path], None]:
    return lambda d: (d / name).write_text(text)


def _edit_run_json(**fields: object) -> Callable[[Path], None]:
    def damage(d: Path) -> None:
        meta = json.loads((d / "run.json").read_text())
        meta.update(fields)
        (d / "run.json").write_text(json.dumps(meta))
    return damage


def _episode_meta(name: str, raw: bytes) -> Callable[[Path], None]:
    def damage(d: Path) -> None:
        table = pq.read_table(d / name)
        pq.write_table(table.replace_schema_metadata({EPISODE_KEY: raw}), d / name)
    return damage


def _all(*damages: Callable[[Path], None]) -> Callable[[Path], None]:
    def damage(d: Path) -> None:
        for f in damages:
            f(d)
    return damage


# id: (damage, the file it names, what load_run still gives per episode: (status, rows or
# None when unreadable), exit status of "show <that episode>" (None: not shown)).
CASES: dict[str, tuple[Callable[[Path], None], str,
                       list[tuple[str, int | None]], tuple[int, int] | None]] = {
    "stream-truncated": (_cut(S2, lambda n: n - 100), S2,
                         [(STATUS_COMPLETE, 6), (STATUS_STOPPED, 4),
                          (STATUS_INTERRUPTED, 40)], (2, 0)),
    "stream-garbage": (_garbage(S2), S2,
                       [(STATUS_COMPLETE, 6), (STATUS_STOPPED, 4), ("unknown", None)], (2, 2)),
    "stream-empty": (_cut(S2, lambda n: 0), S2,
                     [(STATUS_COMPLETE, 6), (STATUS_STOPPED, 4), ("unknown", None)], (2, 2)),
    "parquet-truncated": (_cut(P0, lambda n: n // 2), P0,
                          [(STATUS_COMPLETE, None), (STATUS_STOPPED, 4),
                           (STATUS_INTERRUPTED, 50)], (0, 0)),
    "parquet-garbage": (_garbage(P1), P1,
                        [(STATUS_COMPLETE, 6), (STATUS_STOPPED, None),
                         (STATUS_INTERRUPTED, 50)], (1, 0)),
    "episode-missing": (_delete(P1), P1,
                        [(STATUS_COMPLETE, 6), (STATUS_STOPPED, None),
                         (STATUS_INTERRUPTED, 50)], (1, 0)),
    "episode-meta-not-json": (_episode_meta(P0, b"{not json"), P0,
                              [(STATUS_COMPLETE, 6), (STATUS_STOPPED, 4),
                               (STATUS_INTERRUPTED, 50)], (0, 0)),
    "episode-meta-wrong-types": (_episode_meta(P0, b'{"status": 5, "summary": [1], '
                                                   b'"target": "x", "cause": 3}'), P0,
                                 [(STATUS_COMPLETE, 6), (STATUS_STOPPED, 4),
                                  (STATUS_INTERRUPTED, 50)], (0, 0)),
    "run-json-wrong-types": (_edit_run_json(robot="arm4", finished="yes", summary=[1],
                                            episodes=[{"index": "zero"}, 7]), "run.json",
                             [(STATUS_COMPLETE, 6), (STATUS_STOPPED, 4),
                              (STATUS_INTERRUPTED, 50)], (0, 0)),
    "run-json-nested-wrong-types": (_edit_run_json(robot={"name": 4}, policy={"path": []}),
                                    "run.json", [(STATUS_COMPLETE, 6), (STATUS_STOPPED, 4),
                                                 (STATUS_INTERRUPTED, 50)], None),
    "run-json-a-list": (_write("run.json", "[1, 2]"), "run.json",
                        [(STATUS_COMPLETE, 6), (STATUS_STOPPED, 4),
                         (STATUS_INTERRUPTED, 50)], (1, 0)),
    "run-json-not-json": (_write("run.json", '{"format": "fkdrl-run/1", "robot'), "run.json",
                          [(STATUS_COMPLETE, 6), (STATUS_STOPPED, 4),
                           (STATUS_INTERRUPTED, 50)], (2, 0)),
    "run-json-missing": (_delete("run.json"), "run.json",
                         [(STATUS_COMPLETE, 6), (STATUS_STOPPED, 4),
                          (STATUS_INTERRUPTED, 50)], (0, 0)),
}


def _cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, list[str]]:
    rc = main(["episodes", *argv])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.out + cap.err
    return rc, cap.out, cap.err.splitlines()


def _one_line_naming(err: list[str], path: Path, prefix: str) -> None:
    assert len(err) == 1, err
    assert err[0].startswith(prefix) and str(path) in err[0], err


@pytest.mark.parametrize("case", list(CASES))
def test_damaged_recording_read_as_far_as_it_goes(run: Path, case: str,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    damage, name, expected, show = CASES[case]
    damage(run)
    path = run / name
    rec = load_run(run)
    assert [(e.status, e.rows if e.readable else None) for e in rec.episodes] == expected
    assert [str(d.path) for d in rec.all_damage()] == [str(path)]

    for argv in (["ls", str(run)], ["ls", str(run), "--json"], ["show", str(run)],
                 ["show", str(run), "--json"], ["ls", str(run.parent)]):
        rc, out, err = _cli(capsys, *argv)
        assert rc == 0, (argv, err)
        _one_line_naming(err, path, "fkdrl: warning: ")
        assert out
    rc, out, _ = _cli(capsys, "ls", str(run), "--json")
    listed = json.loads(out)["episodes"]
    assert [ln["rows"] if ln["readable"] else None for ln in listed] == \
        [rows for _, rows in expected]
    if show is None:
        return
    index, status = show
    rc, out, err = _cli(capsys, "show", str(run), str(index))
    assert rc == status, err
    _one_line_naming(err, path, "fkdrl: error: " if status else "fkdrl: warning: ")
    if status == 0:
        assert f"episode {index} of {run}" in out


def test_a_damaged_summary_is_named_not_half_printed(run: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    _edit_run_json(summary={"episodes": 2, "successes": "two"})(run)
    rc, out, err = _cli(capsys, "show", str(run))
    assert rc == 0
    _one_line_naming(err, run / "run.json", "fkdrl: warning: ")
    assert "the run summary cannot be shown" in err[0] and "summary:" not in out


def test_nothing_readable_is_one_error(run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _all(_delete("run.json"), _garbage(P0), _garbage(P1), _cut(S2, lambda n: 0))(run)
    with pytest.raises(RecordingError, match="nothing readable"):
        load_run(run)
    for argv in (["ls", str(run)], ["show", str(run)], ["show", str(run), "0"]):
        rc, out, err = _cli(capsys, *argv)
        assert rc == 2 and out == ""
        assert len(err) == 1 and err[0].startswith("fkdrl: error: nothing readable in ")
        assert str(run) in err[0] and "(and 3 more damaged files)" in err[0]
    # In a folder of runs, one unreadable run is named and the others are listed ...
    healthy = _record(run.parent / "run-b")
    rc, out, err = _cli(capsys, "ls", str(run.parent))
    assert rc == 0 and "run-a" in out and "unreadable" in out and healthy.name in out
    assert len(err) == 1 and err[0].startswith("fkdrl: warning: nothing readable in ")
    # ... and when none can be read, that is the error.
    for p in healthy.iterdir():
        p.write_bytes(os.urandom(64)) if p.suffix != ".json" else p.unlink()
    rc, out, err = _cli(capsys, "ls", str(run.parent))
    assert rc == 2 and len(err) == 3 and err[-1].startswith("fkdrl: error: no readable")


def test_another_format_is_refused(run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _edit_run_json(format="fkdrl-run/2")(run)
    rc, _, err = _cli(capsys, "ls", str(run))
    assert rc == 2 and len(err) == 1 and "format 'fkdrl-run/2'" in err[0]
