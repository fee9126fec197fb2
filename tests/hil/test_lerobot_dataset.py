"""``fkdrl episodes export-lerobot``: a recording as a LeRobotDataset v3.0, checked against the
layout, schema and metadata of that format (lerobot/datasets/utils.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from lerobot_v3 import check_v3_layout

from hil.cli import main
from hil.recorder import RunRecorder
from policies.episodes import STATUS_COMPLETE, STATUS_STOPPED, Tick

JOINTS = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll"]
P_G = [0.02, -0.18, 0.03, 0.1, 0.0, 3.14]


def _tick(episode: int, k: int, q: list[float] | None, *, end: bool = False,
          success: bool = False) -> Tick:
    p_e = [0.01 * k, -0.2, 0.05, 0.0, 0.0, 3.0] if q is not None else [np.nan] * 6
    return Tick(episode=episode, step=k // 3, tick=k, t=0.0101 * k,
                ticks=None if q is None else [2048] * 5, q=q, action_raw=[0.1 * k] * 5,
                command=[0.1 * k, 0.0, 0.0, 0.0, -0.1 * k], filter_flags=0, p_e=p_e, p_g=P_G,
                d=0.05, step_end=end, success=success)


def _recording(root: Path) -> Path:
    run = RunRecorder(root, 5, {"robot": {"name": "so101", "joints": JOINTS, "sha256": "0" * 64},
                                "runner": {"rate_hz": 100.0}})
    w = run.episode(0)
    for k in range(6):
        q = None if k == 2 else [0.01 * k, 0.2, 0.3, 1.0, -0.01 * k]  # one read failed
        w.append(_tick(0, k, q, end=k == 5, success=k == 5))
    w.close(STATUS_COMPLETE)
    w = run.episode(1)
    for k in range(3):
        w.append(_tick(1, k, [0.5, 0.1, 0.1, 0.5, 0.0]))
    w.close(STATUS_STOPPED, cause="SIGINT received")
    w = run.episode(2)
    for k in range(4):
        w.append(_tick(2, k, [-0.1 * k, 0.0, 0.5, 0.9, 0.2], end=k == 3))
    w.close(STATUS_COMPLETE)
    run.finish({})
    return root


def test_export_layout_and_contents(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = _recording(tmp_path / "run")
    ds = tmp_path / "ds"
    assert main(["episodes", "export-lerobot", str(run), "--out", str(ds)]) == 0
    out = capsys.readouterr().out
    assert "2 episodes, 10 frames at 100 fps" in out and "left out episode 1: stopped" in out
    assert "1 ticks without a reading" in out
    check_v3_layout(ds, [6, 4], JOINTS, 100)
    d = pq.read_table(ds / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    # state = measured joints (the failed read repeats the one before), action = commanded
    np.testing.assert_allclose(d["observation.state"][2], d["observation.state"][1])
    np.testing.assert_allclose(d["observation.state"][3], [0.03, 0.2, 0.3, 1.0, -0.03], atol=1e-6)
    np.testing.assert_allclose(d["action"][4], [0.4, 0, 0, 0, -0.4], atol=1e-6)
    assert d["next.success"][:6] == [False] * 5 + [True]
    # a dataset is never written over, and partial episodes come in when asked
    assert main(["episodes", "export-lerobot", str(run), "--out", str(ds)]) == 2
    assert "exists" in capsys.readouterr().err
    assert main(["episodes", "export-lerobot", str(run), "--out", str(tmp_path / "all"),
                 "--include-partial", "--task", "touch the cube"]) == 0
    check_v3_layout(tmp_path / "all", [6, 3, 4], JOINTS, 100)
    tasks = pq.read_table(tmp_path / "all" / "meta" / "tasks.parquet").to_pydict()
    assert tasks["task"] == ["touch the cube"]
