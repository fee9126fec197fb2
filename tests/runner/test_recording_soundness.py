"""A recording the runner writes through a storm of wire faults (failed reads among them) is
sound: the reader's damage checks (non-finite readings, rows against run.json) find nothing
in it, so fine-tuning and export-lerobot accept what the runner records."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from hil.cli import EXIT_SAFE_STOP
from policies.episodes import check_sound, episode_tables, load_run
from policies.ik import solve_ik
from policies.robot import load_robot
from policies.targets import target_pose_for_block

ARM4 = load_robot("arm4")
GOAL = target_pose_for_block(ARM4, np.array([0.17, 0.05]), 0.0)


def test_a_runner_recording_with_failed_reads_is_sound(
        tmp_path: Path, constant_policy: Callable[..., Path]) -> None:
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "hil", "run", "--robot", "arm4",
         "--port", "simservo://arm4?realtime=0&seed=2&drop=0.35&corrupt=0.05",
         "--protocol", "feetech", "--out", str(out),
         "--policy", str(constant_policy(ARM4, solve_ik(ARM4, GOAL, ARM4.home_q))),
         "--target", ",".join(f"{v:.6f}" for v in GOAL), "--episodes", "4"],
        capture_output=True, text=True, timeout=300)
    assert proc.returncode in (0, EXIT_SAFE_STOP), proc.stderr[-3000:]
    rec = load_run(out)
    assert rec.unsound() == [] and rec.all_damage() == []
    check_sound(rec)
    tables = [t for _, t in episode_tables(out, robot="arm4", strict=True)]
    assert tables
    # the storm did fail reads: rows with q null (and p_e NaN) are in it, and are no damage
    assert sum(t.column("q").null_count for t in tables) > 0
