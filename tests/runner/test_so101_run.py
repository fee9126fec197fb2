"""The SO-101 through the whole on-robot path: ``fkdrl bus scan`` finds its six STS3215
servos on ``fkdrl mock serve``, ``fkdrl run`` with the shipped so101 policy reaches a block
over the pseudo-terminal without importing torch or pybullet, and the recording exports as a
LeRobotDataset v3.0."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from lerobot_v3 import check_v3_layout
from mock_serve import CLI_REPORTING_IMPORTS, MockServer

from hil.cli import main
from policies.episodes import STATUS_COMPLETE, frame_grid, load_run
from policies.onnx_policy import shipped_policy_path
from policies.robot import load_robot
from policies.targets import target_pose_for_block

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="pseudo-terminals of fkdrl mock serve")

SO101 = load_robot("so101")


@pytest.fixture
def server() -> Iterator[MockServer]:
    srv = MockServer("so101", "feetech")
    yield srv
    srv.stop()


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", CLI_REPORTING_IMPORTS, *args], capture_output=True, text=True,
                          timeout=180)


def test_scan_then_run_the_shipped_policy(server: MockServer, tmp_path: Path) -> None:
    scan = _cli("bus", "scan", "--port", server.path, "--protocol", "feetech", "--robot",
                "so101", "--ids", "0-8", "--json")
    assert scan.returncode == 0, scan.stderr
    rows = json.loads(scan.stdout)["servos"]
    assert [(h["id"], h["model_number"]) for h in rows] == [(i, 777) for i in range(1, 7)]

    policy = shipped_policy_path("so101")
    assert policy.is_file()
    out = tmp_path / "run"
    ws = SO101.workspace
    goal = target_pose_for_block(SO101, np.array([ws.x[0] + 0.03, ws.y[0] + 0.02]), 0.3)
    run = _cli("run", "--robot", "so101", "--port", server.path, "--protocol", "feetech",
               "--policy", str(policy), "--out", str(out),
               "--target=" + ",".join(f"{v:.6f}" for v in goal), "--episodes", "1", "--json")
    assert run.returncode == 0, run.stderr
    assert "FORBIDDEN_MODULES=\n" in run.stderr + "\n"
    summary = json.loads(run.stdout)
    assert summary["successes"] == 1, summary
    rec = load_run(out)
    assert [e.status for e in rec.episodes] == [STATUS_COMPLETE]
    assert rec.meta["robot"]["sha256"] == SO101.sha256
    # the recording as a LeRobotDataset v3.0 at 100 fps: the frame grid over the episode's
    # measured duration (one frame per tick where the loop kept its rate; a loaded machine's
    # slower loop spans more frames than it ran ticks)
    ds = tmp_path / "dataset"
    assert main(["episodes", "export-lerobot", str(out), "--out", str(ds)]) == 0
    frames = len(frame_grid(rec.episodes[0].table().column("t").to_numpy(), 100).tick)
    info = check_v3_layout(ds, [frames], list(SO101.joint_names), 100)
    assert info["robot_type"] == "so101"
