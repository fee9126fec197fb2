"""``fkdrl episodes ls|show`` on a recording, partial episodes marked; argument errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hil.cli import main
from hil.recorder import RunRecorder
from policies.episodes import STATUS_COMPLETE, STATUS_STOPPED


def _row(k: int, step: int, end: bool = False) -> dict[str, object]:
    return {"step": step, "tick": k, "t": k * 0.01, "t_read": 0.0007, "t_write": 0.0002,
            "ticks": [2048] * 4, "q": [0.0, 1.5, -1.5, -0.3], "action_raw": [0.0] * 4,
            "command": [0.0] * 4, "filter_flags": 0, "p_e": [0.0] * 6, "p_g": [0.1] * 6,
            "d": 0.02 if not end else 0.004, "reward": 20.9 if end else np.nan,
            "step_end": end, "success": end, "bus_errors": 0,
            "fault": "read positions: BusTimeoutError" if k == 3 else None,
            "frame_seq": -1, "frame_age": np.nan}


@pytest.fixture
def recording(tmp_path: Path) -> Path:
    d = tmp_path / "runs" / "run-a"
    # A clock that stands still: only the row count (50) makes the writer flush.
    rec = RunRecorder(d, 4, {"robot": {"name": "arm4"}, "policy": {"path": "p.onnx",
                                                                   "sha256": "ab" * 32}},
                      clock=lambda: 0.0)
    ep = rec.episode(0, {"target": [0.17, 0.05, 0.03, 0.29, 0.71, 1.57]})
    for k in range(6):
        ep.append(_row(k, 1, end=k == 5))
    ep.close(STATUS_COMPLETE, {"success": True, "steps": 1, "pos_error": 0.0007})
    ep = rec.episode(1)
    for k in range(4):
        ep.append(_row(k, 1))
    ep.close(STATUS_STOPPED, {"success": False, "steps": 0}, cause="SIGINT received")
    ep = rec.episode(2)  # left open: as after a crash
    for k in range(60):
        ep.append(_row(k, 1))
    return d


def test_ls_marks_partial(recording: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["episodes", "ls", str(recording)]) == 0
    out = capsys.readouterr().out
    assert "complete" in out and "stopped *" in out and "interrupted *" in out
    assert "SIGINT received" in out and "partial" in out
    assert main(["episodes", "ls", str(recording), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert [e["partial"] for e in data["episodes"]] == [False, True, True]
    assert data["episodes"][2]["rows"] == 50  # the batches flushed before the "crash"


def test_ls_folder_of_runs(recording: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["episodes", "ls", str(recording.parent)]) == 0
    out = capsys.readouterr().out
    assert "run-a" in out and "arm4" in out


def test_show_run_and_episode(recording: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["episodes", "show", str(recording)]) == 0
    assert "p.onnx" in capsys.readouterr().out
    assert main(["episodes", "show", str(recording), "0"]) == 0
    out = capsys.readouterr().out
    assert "complete" in out and "20.900" in out and "read 0.70" in out
    assert "tick 3: read positions: BusTimeoutError" in out
    assert main(["episodes", "show", str(recording), "2", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["partial"] and data["status"] == "interrupted"


def test_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["episodes", "ls", str(tmp_path)]) == 2
    assert "no recording" in capsys.readouterr().err
    rec = RunRecorder(tmp_path / "r", 4, {})
    rec.finish({})
    assert main(["episodes", "show", str(tmp_path / "r"), "7"]) == 2
    assert "no episode 7" in capsys.readouterr().err


def test_run_needs_a_target_source(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                   constant_policy) -> None:  # type: ignore[no-untyped-def]
    from policies.robot import load_robot

    arm4 = load_robot("arm4")
    policy = constant_policy(arm4, arm4.home_q)
    rc = main(["run", "--robot", "arm4", "--port", "simservo://arm4?realtime=0",
               "--protocol", "feetech", "--policy", str(policy), "--out", str(tmp_path / "o")])
    assert rc == 2
    assert "--target" in capsys.readouterr().err
