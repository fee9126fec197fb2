"""What a SIGKILL of ``fkdrl run`` loses, exactly: the runner runs on the lock-step mock
(``simservo://...?realtime=0``, simulated time, so every run ticks the same) and kills itself
with SIGKILL just before it records its N-th row, after printing how many rows it had recorded,
how many of them were still in memory and how many its writer thread had yet to put on disk.
What is on disk afterwards must be every row but those, and those in memory must be fewer
than 0.25 s of the runner's clock and all of the step in progress.

(The kills from outside, at points observed on disk, against ``fkdrl mock serve`` are in
``test_runner_process.py``.)
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from hil.cli import main
from hil.recorder import FLUSH_INTERVAL_S
from policies.episodes import STATUS_COMPLETE, STATUS_INTERRUPTED, load_run
from policies.ik import solve_ik
from policies.robot import load_robot
from policies.targets import target_pose_for_block

ARM4 = load_robot("arm4")
GOAL = target_pose_for_block(ARM4, np.array([0.17, 0.05]), 0.0)
# Never reaches GOAL: every episode runs its 16 steps.
Q_OTHER = solve_ik(ARM4, target_pose_for_block(ARM4, np.array([0.14, -0.08]), 0.0), ARM4.home_q)
RATE_HZ = 100

KILLER = """
import json, os, signal, sys
from hil import recorder
N = int(sys.argv[1])
count = 0
append = recorder.EpisodeWriter.append
def append_or_die(self, row, frame=None):
    global count
    count += 1
    if count == N:
        print(json.dumps({"episode": self.index, "rows": self.rows, "pending": self.pending,
                          "in_flight": self.in_flight, "step": row["step"]}), flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
    append(self, row, frame)
recorder.EpisodeWriter.append = append_or_die
from hil.cli import main
sys.exit(main(sys.argv[2:]))
"""


# The N-th row: the first of the run (only the header is on disk), two in the first step
# (longer than 0.25 s: the arm moves from home),
# one deep into the first episode, one in the second episode.
@pytest.mark.parametrize("nth", [1, 12, 30, 150, 400])
def test_sigkill_loses_only_the_rows_in_memory(tmp_path: Path, nth: int,
                                               constant_policy: Callable[..., Path],
                                               capsys: pytest.CaptureFixture[str]) -> None:
    policy = constant_policy(ARM4, Q_OTHER)
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-c", KILLER, str(nth), "run", "--robot", "arm4", "--port",
         "simservo://arm4?realtime=0", "--protocol", "feetech", "--policy", str(policy),
         "--target", ",".join(f"{v:.6f}" for v in GOAL), "--episodes", "3",
         "--rate", str(RATE_HZ), "--out", str(out)],
        capture_output=True, text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    at_kill = json.loads(proc.stdout.splitlines()[-1])

    run = load_run(out)
    # A kill can cut the batch the writer thread was writing: the reader skips it and says
    # so; nothing else may be damaged, and with nothing in flight nothing at all.
    damage = run.all_damage()
    if at_kill["in_flight"] == 0:
        assert damage == []
    else:
        assert all(d.path.name.endswith(".arrows.partial") and all(
            "cut off mid-write" in problem for problem in d.problems) for d in damage), damage
    *done, killed = run.episodes
    assert killed.index == at_kill["episode"] and killed.status == STATUS_INTERRUPTED
    assert all(e.status == STATUS_COMPLETE for e in done)
    np.testing.assert_allclose(killed.meta["target"], GOAL, atol=1e-6)
    # Every row is on disk but those still in memory and those the background writer had
    # not yet pushed to disk (it may have finished some between the print and the kill) ...
    flushed = at_kill["rows"] - at_kill["pending"]
    assert flushed - at_kill["in_flight"] <= killed.rows <= flushed
    # ... those in memory were under 0.25 s of the runner's clock, all of the step in
    # progress; the steps on disk are whole and in order, every one that ended before the
    # rows in flight.
    assert at_kill["pending"] <= round(FLUSH_INTERVAL_S * RATE_HZ) + 1
    cols = killed.table().to_pydict()
    step = at_kill["step"]
    ended = [s for s, end in zip(cols["step"], cols["step_end"], strict=True) if end]
    assert ended == list(range(1, len(ended) + 1)) and len(ended) <= max(step - 1, 0)
    if at_kill["in_flight"] == 0:
        assert killed.rows == flushed and ended == list(range(1, step))
    assert main(["episodes", "show", str(out), str(killed.index)]) == 0
    assert f"interrupted (partial), {killed.rows} ticks" in capsys.readouterr().out
    print(f"killed before row {nth}: episode {killed.index} step {step}, "
          f"{at_kill['rows']} rows recorded, {killed.rows} on disk, "
          f"{at_kill['pending']} lost")
