"""What a run says of its setting, on stderr and in run.json. ``--loop-priority N`` (``fkdrl
run``, ``fkdrl demo``): the loop asks for real-time priority once the rig's threads run, the
tracker goes to a process of its own unless the config file says where, and the recording
says what the kernel granted (each run a process of its own here: the priority is the loop's
thread's, never the test's). A stale calibration: which steps to redo."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("pybullet", reason="the mock needs the sim extra")

GRANTED = "the loop runs at real-time priority 10 (SCHED_FIFO)"
REFUSED = "the loop runs at normal priority (real-time priority 10 refused: "


def _fkdrl(*argv: str) -> subprocess.CompletedProcess[str]:
    out = subprocess.run([sys.executable, "-m", "hil", *argv], capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr
    return out


def _said(meta: dict[str, object], stderr: str) -> str:
    said = str(meta["loop_priority"])
    assert said == GRANTED or said.startswith(REFUSED), said
    assert said in stderr
    return said


def test_demo_at_a_loop_priority_records_what_was_granted(tmp_path: Path) -> None:
    out = _fkdrl("demo", "--clock", "sim", "--episodes", "1", "--no-video", "--loop-priority",
                 "10", "--out", str(tmp_path / "demo"))
    meta = json.loads((tmp_path / "demo" / "recording" / "run.json").read_text())
    _said(meta, out.stderr)
    assert meta["runner"]["observe_in"] == "process"
    assert meta["finished"] is True and meta["summary"]["episodes"] == 1


def test_run_at_a_loop_priority_keeps_the_config_files_observe_in(tmp_path: Path) -> None:
    config = tmp_path / "run.yaml"
    config.write_text("runner:\n  observe_in: thread\n", encoding="utf-8")
    out = _fkdrl("run", "--robot", "arm4", "--port", "simservo://arm4?realtime=0&seed=4",
                 "--protocol", "feetech", "--policy", "shipped:arm4", "--camera", "mock",
                 "--calibration", "shipped:arm4", "--episodes", "1", "--no-video",
                 "--config", str(config), "--loop-priority", "10", "--out",
                 str(tmp_path / "run"))
    meta = json.loads((tmp_path / "run" / "run.json").read_text())
    _said(meta, out.stderr)
    assert meta["runner"]["observe_in"] == "thread"  # the file's, not the priority's
    assert meta["finished"] is True and meta["summary"]["episodes"] == 1


def test_a_stale_calibration_is_said_and_recorded_before_the_run(tmp_path: Path) -> None:
    """A calibration whose extrinsics were measured through intrinsics done again since: the
    run says which steps to redo (it goes on with them as they are) and run.json keeps it."""
    from calibration.store import load_calibration, save_calibration
    from policies.assets import resolve_calibration
    from policies.robot import load_robot

    cal = load_calibration(resolve_calibration("shipped:arm4"), load_robot("arm4"))
    stale = save_calibration(tmp_path / "stale.json", cal.with_step("extrinsics", "stale"))
    out = _fkdrl("run", "--robot", "arm4", "--port", "simservo://arm4?realtime=0&seed=4",
                 "--protocol", "feetech", "--policy", "shipped:arm4", "--camera", "mock",
                 "--calibration", str(stale), "--episodes", "1", "--no-video", "--out",
                 str(tmp_path / "run"))
    said = ("calibration: extrinsics stale, measured through a step done again since "
            "(extrinsics through intrinsics); the run uses them as they are; redo them: "
            "fkdrl calibrate wizard --redo extrinsics")
    assert said in out.stderr
    assert json.loads((tmp_path / "run" / "run.json").read_text())["calibration_stale"] == said
