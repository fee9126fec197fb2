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
    Tick,
    episode_schema,
    episode_transitions,
    load_run,
    read_episode,
    record_batch,
)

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
