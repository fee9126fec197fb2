"""Damaged recordings at the verbs that read them: a recording written by the recorder, then
damaged (a NaN joint reading in a valid Parquet file, an episode file deleted, run.json cut).

The learners (fine-tuning's transitions, improve's identification samples) and the exporter
(``episodes export-lerobot``) refuse it in one line naming the file (and the row); the viewers
(``episodes ls|show``, ``episodes diagnose``) name the damage on one warning line and never
call a damaged episode a success; nothing diagnosable is one ``fkdrl: error:`` line (exit 2).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from hil.cli import main
from hil.recorder import RunRecorder
from policies.episodes import STATUS_COMPLETE, Tick
from policies.robot import load_robot
from policies.task import ReachTask

ARM4 = load_robot("arm4")
TASK = ReachTask(ARM4)


def _record(d: Path) -> Path:
    """Two complete episodes of arm4 (3 steps of 4 ticks each, one failed read in episode 0,
    recorded as the runner records it: q null, p_e NaN), whose last step says success."""
    rec = RunRecorder(d, 4, {"robot": {"name": "arm4", "sha256": ARM4.sha256,
                                       "joints": list(ARM4.joint_names)},
                             "runner": {"rate_hz": 50.0}}, clock=lambda: 0.0)
    goal = TASK.tool_pose(ARM4.home_q + 0.3)
    for e in range(2):
        w = rec.episode(e, {"target": goal.tolist()})
        q = ARM4.home_q.copy()
        tick = 0
        w.append(Tick(episode=e, step=0, tick=0, t=0.0, ticks=[2048] * 4, q=q.tolist(),
                      action_raw=q.tolist(), command=q.tolist(), filter_flags=0,
                      p_e=TASK.tool_pose(q).tolist(), p_g=goal.tolist(), d=0.1))
        for k in range(1, 4):
            target = ARM4.home_q + 0.1 * k
            for j in range(4):
                tick += 1
                q = q + (target - q) * 0.5
                read = not (e == 0 and tick == 6)
                w.append(Tick(episode=e, step=k, tick=tick, t=0.02 * tick,
                              ticks=[2048] * 4 if read else None,
                              q=q.tolist() if read else None, action_raw=target.tolist(),
                              command=target.tolist(), filter_flags=0,
                              p_e=TASK.tool_pose(q).tolist() if read else [math.nan] * 6,
                              p_g=goal.tolist(), d=0.05, step_end=j == 3,
                              reward=-0.05 if j == 3 else math.nan,
                              success=j == 3 and k == 3))
        w.close(STATUS_COMPLETE, {"success": True, "steps": 3, "target": goal.tolist()})
    rec.finish({})
    return d


P0 = "episode_0000.parquet"


def _nan_q(d: Path) -> None:
    """Row 2 (step 1, tick 2) of episode 0 gets a NaN joint reading; the file stays valid."""
    table = pq.read_table(d / P0)
    i = table.schema.get_field_index("q")
    q = table.column("q").to_pylist()
    q[2] = [math.nan, *q[2][1:]]
    table = table.set_column(i, table.schema.field(i), pa.array(q, table.schema.field(i).type))
    pq.write_table(table, d / P0)


def _cut_run_json(d: Path) -> None:
    text = (d / "run.json").read_text()
    (d / "run.json").write_text(text[:len(text) // 2])


# id: (damage, the file named, what the refusal says)
DAMAGE: dict[str, tuple[Callable[[Path], None], str, str]] = {
    "nan-q": (_nan_q, P0, "row 2 (step 1, tick 2) holds a non-finite reading: q [nan,"),
    "episode-deleted": (lambda d: (d / "episode_0001.parquet").unlink(),
                        "episode_0001.parquet", "missing (run.json lists this episode)"),
    "run-json-cut": (_cut_run_json, "run.json", "the run metadata is not JSON"),
    "run-json-deep": (lambda d: (d / "run.json").write_text("[" * 200_000 + "]" * 200_000),
                      "run.json", "the run metadata is nested too deep to be read"),
}


@pytest.fixture
def run(tmp_path: Path) -> Path:
    return _record(tmp_path / "run")


def _cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, list[str]]:
    rc = main(list(argv))
    cap = capsys.readouterr()
    assert "Traceback" not in cap.out + cap.err
    return rc, cap.out, cap.err.splitlines()


def test_the_undamaged_recording_is_learnt_from_and_exported(
        run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from policies.finetune import real_transitions

    assert len(real_transitions(TASK, [run], "fk")) == 6
    rc, _, err = _cli(capsys, "episodes", "export-lerobot", str(run), "--out",
                      str(tmp_path / "ds"))
    assert rc == 0 and err == []


@pytest.mark.parametrize("case", list(DAMAGE))
def test_learners_refuse_a_damaged_recording_naming_the_file(run: Path, case: str) -> None:
    from calibration.recorded_poses import RecordedPosesError, poses_from_recordings
    from policies.finetune import FinetuneError, real_transitions

    damage, name, says = DAMAGE[case]
    damage(run)
    for error, read in ((FinetuneError, lambda: real_transitions(TASK, [run], "fk")),
                        (RecordedPosesError, lambda: poses_from_recordings(ARM4, [run]))):
        with pytest.raises(error) as err:
            read()
        msg = str(err.value)
        assert "\n" not in msg and str(run / name) in msg and says in msg, msg


@pytest.mark.parametrize("case", list(DAMAGE))
def test_export_lerobot_refuses_a_damaged_recording_in_one_line(
        run: Path, tmp_path: Path, case: str, capsys: pytest.CaptureFixture[str]) -> None:
    damage, name, says = DAMAGE[case]
    damage(run)
    ds = tmp_path / "ds"
    rc, out, err = _cli(capsys, "episodes", "export-lerobot", str(run), "--out", str(ds))
    assert rc == 2 and out == "" and len(err) == 1, err
    assert err[0].startswith("fkdrl: error: damaged recording ") and str(run / name) in err[0]
    assert says in err[0] and not ds.exists()


def test_viewers_name_a_nan_reading_and_never_call_it_a_success(
        run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _nan_q(run)
    where = f"{str(run / P0)!r}: row 2 (step 1, tick 2) holds a non-finite reading"
    for argv in (["ls", str(run)], ["show", str(run)], ["show", str(run), "0"]):
        rc, out, err = _cli(capsys, "episodes", *argv)
        assert rc == 0 and out and len(err) == 1, (argv, err)
        assert err[0].startswith(f"fkdrl: warning: {where}"), err
    rc, out, err = _cli(capsys, "episodes", "ls", str(run), "--json")
    assert rc == 0 and [e["sound"] for e in json.loads(out)["episodes"]] == [False, True]
    rc, out, err = _cli(capsys, "episodes", "diagnose", str(run), "--json")
    assert rc == 0 and len(err) == 1 and err[0].startswith(f"fkdrl: warning: {where}")
    episodes = json.loads(out)["episodes"]
    assert [e["success"] for e in episodes] == [None, True]
    # with the other episode damaged too, nothing is diagnosed: one error line
    (run / "episode_0001.parquet").unlink()
    rc, out, err = _cli(capsys, "episodes", "diagnose", str(run))
    assert rc == 2 and out == "" and len(err) == 1, err
    assert err[0].startswith("fkdrl: error: nothing to diagnose in ") and where in err[0]


@pytest.mark.parametrize("case", list(DAMAGE))
def test_viewers_name_each_damage_on_one_warning_line(
        run: Path, case: str, capsys: pytest.CaptureFixture[str]) -> None:
    damage, name, says = DAMAGE[case]
    damage(run)
    for argv in (["ls", str(run)], ["show", str(run)], ["diagnose", str(run)]):
        rc, out, err = _cli(capsys, "episodes", *argv)
        assert rc == 0 and out and len(err) == 1, (argv, err)
        assert err[0].startswith(f"fkdrl: warning: {str(run / name)!r}: ") and says in err[0]
