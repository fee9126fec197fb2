"""``fkdrl run`` under a seeded storm of wire faults ends with status 0 or 3, never a traceback,
and always with the run summary in run.json.

Each run is its own process (as a user starts it), against a lock-stepped ``simservo://`` mock
with every wire fault of :class:`hil.mock.FaultConfig` on: 2 % of replies dropped, 5 % with a
byte flipped, 2 % behind random bytes, 1 % late. 20 one-step episodes of the constant-output
TEST FIXTURE policy (``conftest.py``) are some 2 400 transactions. With the runner that
re-raised a ``ValueError`` from a bus call, and a bus that decoded short replies unchecked,
seeds 2 and 6 died with a traceback (an ``EncodeError`` from a reply's missing bytes).
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from hil.cli import EXIT_SAFE_STOP
from policies.ik import solve_ik
from policies.robot import load_robot
from policies.targets import target_pose_for_block

ARM4 = load_robot("arm4")
GOAL = target_pose_for_block(ARM4, np.array([0.17, 0.05]), 0.0)
Q_STAR = solve_ik(ARM4, GOAL, ARM4.home_q)
STORM = "drop=0.02&corrupt=0.05&garbage=0.02&delay=0.01"
EPISODES = 20


@pytest.mark.parametrize("seed", [2, 6])
def test_fault_storm_never_ends_in_a_traceback(seed: int, tmp_path: Path,
                                               constant_policy: Callable[..., Path]) -> None:
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "hil", "run", "--robot", "arm4",
         "--port", f"simservo://arm4?realtime=0&seed={seed}&{STORM}", "--protocol", "feetech",
         "--policy", str(constant_policy(ARM4, Q_STAR)), "--out", str(out),
         "--target", ",".join(f"{v:.6f}" for v in GOAL), "--episodes", str(EPISODES),
         "--json"],
        capture_output=True, text=True, timeout=300)
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert proc.returncode in (0, EXIT_SAFE_STOP), proc.stderr[-3000:]
    meta = json.loads((out / "run.json").read_text())
    assert meta["finished"]
    summary = meta["summary"]
    assert json.loads(proc.stdout)["safe_stops"] == summary["safe_stops"]
    stats = summary["bus"]
    assert stats["timeouts"] > 0 and stats["checksum_errors"] > 0  # the storm did hit
    if proc.returncode == 0:
        assert summary["episodes"] == EPISODES and not summary["safe_stops"]
    else:
        assert summary["safe_stops"]
