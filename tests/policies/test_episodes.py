"""The episode format on its own (no ``hil``): the typed row and the Arrow schema agree, and
recorded ticks become MDP transitions the way the runner stepped."""

from __future__ import annotations

import subprocess
import sys
import typing
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from policies.episodes import (
    ADDED_COLUMNS,
    PHASES,
    STATUS_COMPLETE,
    STATUS_STOPPED,
    DamagedRecordingError,
    Tick,
    check_sound,
    episode_schema,
    episode_tables,
    episode_transitions,
    load_run,
    read_episode,
    record_batch,
)
from tests.policies.conftest import set_parquet_cell

_ARROW_OF = {int: pa.int32(), float: pa.float64(), bool: pa.bool_(), str: pa.string()}


def test_typed_row_and_schema_agree() -> None:
    n = 5
    schema = episode_schema(n)
    hints = typing.get_type_hints(Tick)
    assert schema.names == [f.name for f in fields(Tick)] == list(Tick.COLUMNS)
    for f in fields(Tick):
        col = schema.field(f.name)
        hint = hints[f.name]
        args = typing.get_args(hint)
        nullable = type(None) in args
        assert col.nullable == nullable, f.name
        base = next(a for a in args if a is not type(None)) if nullable else hint
        if typing.get_origin(base) is list:
            (item,) = typing.get_args(base)
            assert isinstance(col.type, pa.FixedSizeListType), f.name
            assert col.type.value_type == _ARROW_OF[item], f.name
            assert col.type.list_size == (6 if f.name in ("p_e", "p_g", "p_obs") else n), f.name
        else:
            assert col.type == _ARROW_OF[base], f.name
    # Every phase the runner times has its column.
    assert [c for c in Tick.COLUMNS if c.startswith("t_")] == [f"t_{p}" for p in PHASES]


def test_the_format_imports_nothing_of_hil() -> None:
    code = ("import sys, policies.episodes; print(','.join(sorted(m for m in sys.modules if "
            "m.split('.')[0] in ('hil', 'calibration', 'torch', 'pybullet'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True)
    assert out.stdout.strip() == ""


N = 2
P_G = [0.2, 0.0, 0.05, 0.0, 1.0, 0.0]


def _tick(k: int, step: int, q: list[float] | None, *, end: bool = False,
          reward: float = np.nan, success: bool = False, action: float = 0.0) -> Tick:
    p_e = [float(np.sum(q)), 0, 0, 0, 0, 0] if q is not None else [np.nan] * 6
    return Tick(episode=0, step=step, tick=k, t=0.01 * k, ticks=None if q is None else [0, 0],
                q=q, action_raw=[action, -action], command=[0.0, 0.0], filter_flags=0,
                p_e=p_e, p_g=P_G, d=0.1, reward=reward, step_end=end, success=success)


def _table(ticks: list[Tick]) -> pa.Table:
    return pa.Table.from_batches([record_batch(ticks, episode_schema(N))])


def _obs(q: list[float]) -> list[float]:
    return [*q, float(np.sum(q)), 0, 0, 0, 0, 0, *P_G]


A, B, C, D, E = [0.0, 0.0], [0.1, 0.0], [0.2, 0.1], [0.3, 0.1], [0.4, 0.2]
STEPS = [
    _tick(0, 0, A),                                          # the episode's first reading
    _tick(1, 1, B, action=1.0),                              # the arm was pushed meanwhile
    _tick(2, 1, C, action=1.0, end=True, reward=0.5),
    _tick(3, 2, None, action=2.0),                           # reads fail ...
    _tick(4, 2, None, action=2.0, end=True, reward=-0.1),    # ... up to the step's end
    _tick(5, 3, D, action=3.0),
    _tick(6, 3, E, action=3.0, end=True, reward=20.5, success=True),
]


def test_transitions_follow_the_runner_readings() -> None:
    tr = episode_transitions(_table(STEPS), STATUS_COMPLETE)
    # s: the last good reading before the step's first tick; s': the last one up to its end.
    np.testing.assert_array_equal(tr.obs, [_obs(A), _obs(C), _obs(C)])
    np.testing.assert_array_equal(tr.next_obs, [_obs(C), _obs(C), _obs(E)])
    np.testing.assert_array_equal(tr.action, [[1, -1], [2, -2], [3, -3]])
    np.testing.assert_array_equal(tr.reward, [0.5, -0.1, 20.5])
    np.testing.assert_array_equal(tr.step, [1, 2, 3])
    np.testing.assert_array_equal(tr.terminated, [False, False, True])
    assert not tr.truncated.any()


@pytest.mark.parametrize(("status", "truncated"), [(STATUS_COMPLETE, True),
                                                   (STATUS_STOPPED, False)])
def test_only_a_complete_episode_is_truncated(status: str, truncated: bool) -> None:
    tr = episode_transitions(_table(STEPS[:5]), status)
    np.testing.assert_array_equal(tr.truncated, [False, truncated])
    assert not tr.terminated.any()


@pytest.mark.parametrize("rows", [[], STEPS[:2], STEPS[1:3]],
                         ids=["no-rows", "no-step-end", "no-reading-before"])
def test_no_transition_without_a_whole_step(rows: list[Any]) -> None:
    tr = episode_transitions(_table(rows))
    assert len(tr) == 0
    assert tr.obs.shape == tr.next_obs.shape == (0, N + 12) and tr.action.shape == (0, N)


def test_a_recording_from_before_the_observed_pose_reads_without_it(tmp_path: Path) -> None:
    # A file written before the p_obs / obs_err_px columns existed: not damage, no observation.
    old = _table(STEPS).drop_columns(list(ADDED_COLUMNS))
    pq.write_table(old, tmp_path / "episode_0000.parquet")
    table, _ = read_episode(tmp_path / "episode_0000.parquet")
    assert table.schema.names == list(Tick.COLUMNS)
    assert table.column("p_obs").null_count == table.num_rows
    assert np.isnan(table.column("obs_err_px").to_numpy()).all()
    # (this bare file has no run.json and no episode metadata: only that is damage)
    problems = [p for d in load_run(tmp_path).all_damage() for p in d.problems]
    assert problems and not [p for p in problems if "column" in p]


# -- damaged rows and recordings that do not match their run.json ------------------------------


def _record(d: Path) -> Path:
    """A recording as the recorder writes it: episode 0 complete (7 rows, reads failing on
    ticks 3 and 4, which leaves q null and p_e NaN), episode 1 complete (3 rows)."""
    from hil.recorder import RunRecorder

    rec = RunRecorder(d, N, {"robot": {"name": "arm2", "sha256": "ab" * 32,
                                       "joints": ["a", "b"]}}, clock=lambda: 0.0)
    for e, rows in enumerate((STEPS, STEPS[:3])):
        w = rec.episode(e, {"target": P_G})
        for t in rows:
            w.append(t)
        w.close(STATUS_COMPLETE, {"success": e == 0, "steps": 3})
    rec.finish({})
    return d


P0 = "episode_0000.parquet"


def test_a_recording_with_failed_reads_is_sound(tmp_path: Path) -> None:
    run = _record(tmp_path / "run")
    rec = load_run(run)
    assert rec.unsound() == [] and all(e.sound for e in rec.episodes)
    assert [len(episode_transitions(t, e.status)) for e, t in episode_tables(run)] == [3, 1]


@pytest.mark.parametrize(("column", "row", "value", "shown"), [
    ("q", 5, [np.nan, 0.1], "q [nan, 0.1]"),
    ("q", 2, [0.2, np.inf], "q [0.2, inf]"),
    ("p_e", 1, [np.nan] * 6, "p_e [nan, nan, nan, nan, nan, nan]"),  # its read succeeded
    ("command", 3, [0.0, -np.inf], "command [0, -inf]"),  # on a failed read too
    ("p_g", 4, [np.nan, *P_G[1:]], "p_g [nan, 0, 0.05, 0, 1, 0]"),
    ("action_raw", 6, [np.nan, -3.0], "action_raw [nan, -3]"),
], ids=["q-nan", "q-inf", "p_e-with-reading", "command", "p_g", "action_raw"])
def test_a_non_finite_reading_is_damage_naming_file_and_row(
        tmp_path: Path, column: str, row: int, value: Any, shown: str) -> None:
    run = _record(tmp_path / "run")
    set_parquet_cell(run / P0, row, column, value)
    where = f"{str(run / P0)!r}: row {row} (step {STEPS[row].step}, tick {row}) holds a " \
            f"non-finite reading: {shown}; a recorded reading must be finite"
    rec = load_run(run)
    ep = rec.episodes[0]
    assert not ep.sound and ep.readable and rec.episodes[1].sound
    assert ep.unsound == [where] and [str(d) for d in rec.all_damage()] == [where]
    # the viewers get the rows as they are; the learners and exporters are refused
    assert ep.table().num_rows == len(STEPS)
    with pytest.raises(DamagedRecordingError, match="non-finite reading"):
        ep.table(check=True)
    for strict in (False, True):
        with pytest.raises(DamagedRecordingError) as err:
            list(episode_tables(run, strict=strict))
        assert str(err.value).startswith(f"damaged recording {str(run)!r}: {where}: repair")
        assert "\n" not in str(err.value)
    with pytest.raises(DamagedRecordingError, match=r"^episode 0: row \d"):
        episode_transitions(ep.table())
    with pytest.raises(DamagedRecordingError, match=rf"^{str(run / P0)!r}: row {row} "):
        episode_transitions(ep.table(), source=run / P0)


def test_a_non_finite_reading_in_a_left_over_stream_is_damage(tmp_path: Path) -> None:
    from hil.recorder import RunRecorder

    rec = RunRecorder(tmp_path / "run", N, {"robot": {"name": "arm2", "sha256": "ab" * 32}},
                      flush_every=1, clock=lambda: 0.0)
    w = rec.episode(0)
    for t in [*STEPS[:2], _tick(2, 1, [0.3, np.nan], end=True)]:
        w.append(t)
    w.flush()  # left open, as a killed process leaves it
    ep = load_run(tmp_path / "run").episodes[0]
    assert ep.status == "interrupted" and not ep.sound
    assert ep.unsound[0].endswith("row 2 (step 1, tick 2) holds a non-finite reading: "
                                  "q [0.3, nan], p_e [nan, 0, 0, 0, 0, 0]; a recorded "
                                  "reading must be finite")


def _cut_run_json(d: Path) -> None:
    text = (d / "run.json").read_text()
    (d / "run.json").write_text(text[:len(text) // 2])


def _fewer_rows(d: Path) -> None:
    table = pq.read_table(d / P0)
    pq.write_table(table.slice(0, 4), d / P0)


@pytest.mark.parametrize(("damage", "named", "says"), [
    (lambda d: (d / "episode_0001.parquet").unlink(), "episode_0001.parquet",
     "missing (run.json lists this episode): put the file back, or take its entry out"),
    (_cut_run_json, "run.json", "the run metadata is not JSON"),
    (lambda d: (d / "run.json").unlink(), "run.json", "missing: the run's metadata is lost"),
    (_fewer_rows, P0, "holds 4 rows, run.json lists 7"),
    (lambda d: (d / "run.json").write_text("[" * 200_000 + "]" * 200_000), "run.json",
     "the run metadata is nested too deep to be read"),
], ids=["episode-deleted", "run-json-cut", "run-json-deleted", "rows-not-as-listed",
        "run-json-deep"])
def test_a_recording_is_checked_against_its_run_json(tmp_path: Path, damage: Any, named: str,
                                                     says: str) -> None:
    run = _record(tmp_path / "run")
    damage(run)
    rec = load_run(run)  # shown as far as it goes ...
    assert [str(d.path) for d in rec.all_damage()] == [str(run / named)]
    for strict in (False, True):  # ... never learnt from
        with pytest.raises(DamagedRecordingError) as err:
            list(episode_tables(run, strict=strict))
        msg = str(err.value)
        assert "\n" not in msg and str(run / named) in msg and says in msg, msg
    with pytest.raises(DamagedRecordingError):
        check_sound(rec)
