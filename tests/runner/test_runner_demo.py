"""``fkdrl demo`` end to end with the shipped policy, in its own process (it hosts the mock
and may import pybullet, but never torch).

To stay within the test budget the demo is given a calibration holding the mock camera's true
parameters (a TEST FIXTURE written here) instead of running the wizard; ``make demo`` runs the
wizard. The policy is the shipped one, so these tests skip when it is missing.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import pytest

from policies.episodes import STATUS_COMPLETE, load_run
from policies.onnx_policy import shipped_policy_path
from policies.robot import load_robot

ARM4 = load_robot("arm4")
SHIPPED = shipped_policy_path("arm4")
pytestmark = pytest.mark.skipif(not SHIPPED.is_file(), reason="no shipped arm4 policy")

DEMO = (
    "import sys\n"
    "from hil.cli import main\n"
    "rc = main(['demo', *sys.argv[1:]])\n"
    "print('TORCH_LOADED=' + str('torch' in sys.modules), file=sys.stderr)\n"
    "sys.exit(rc)\n"
)


@pytest.fixture(scope="module")
def true_calibration(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """TEST FIXTURE: the mock world's camera as a calibration file, from the simulator's truth."""
    from calibration.store import Calibration, save_calibration
    from hil.sim.camera import MOCK_DISTORTION, default_camera_pose, default_intrinsics

    cam = replace(default_intrinsics(), dist=tuple(MOCK_DISTORTION))
    cal = Calibration.empty(ARM4)
    cal = cal.with_step("intrinsics", "done", camera=cam)
    cal = cal.with_step("extrinsics", "done", T_base_cam=default_camera_pose(ARM4))
    return save_calibration(tmp_path_factory.mktemp("cal") / "truth.json", cal)


def _demo(out: Path, calibration: Path, *extra: str) -> tuple[dict, str]:
    proc = subprocess.run([sys.executable, "-c", DEMO, "--out", str(out), "--calibration",
                           str(calibration), "--json", *extra],
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "TORCH_LOADED=False" in proc.stderr
    return json.loads(proc.stdout), proc.stderr


def test_demo_with_shipped_policy(tmp_path: Path, true_calibration: Path) -> None:
    summary, stderr = _demo(tmp_path / "demo", true_calibration, "--episodes", "4", "--seed", "3")
    assert summary["episodes"] == 4
    assert summary["success_rate"] >= 0.75, stderr[-2000:]
    for key in ("mean_steps", "final_pos_error_fk_m", "final_pos_error_true_m", "loop", "faults"):
        assert key in summary
    assert summary["final_pos_error_true_m"]["median"] < 0.01
    # The error to the true block's target: the located target's error and the
    # localization's together (the target sits above the block's xy), never more.
    for e in summary["per_episode"]:
        to_block, loc = e["pos_error_to_block_m"], e["localization_error_m"]
        assert abs(to_block - e["pos_error_true_m"]) <= loc + 1e-6, e
    assert summary["final_pos_error_to_block_m"]["median"] < 0.01
    assert summary["loop"]["achieved_hz"] > 50
    sheet = cv2.imread(summary["picture"])
    assert sheet is not None and sheet.shape[0] > 100
    run = load_run(summary["recording"])
    assert [e.status for e in run.episodes] == [STATUS_COMPLETE] * 4
    assert run.episodes[0].meta["detection"]["found"]
    assert run.meta["finished"] and run.meta["calibration"]["sha256"]


def test_demo_with_bus_faults_counts_them(tmp_path: Path, true_calibration: Path) -> None:
    summary, _ = _demo(tmp_path / "demo", true_calibration, "--episodes", "2",
                       "--faults", "drop=0.02,corrupt=0.05")
    assert summary["episodes"] == 2 and summary["successes"] >= 1
    assert summary["bus"]["retries"] > 0


@pytest.mark.parametrize("robot", ["arm4", "arm7", "so101"])
def test_the_demos_observation_pose_is_one_the_filter_lets_the_arm_reach(robot: str) -> None:
    """Where the demo moves the arm before the camera looks for the block: a pose the safety
    filter accepts (the SO-101's earlier fold put the wrist camera into the upper arm, and
    every episode was refused)."""
    import numpy as np

    from hil.app.session import MOCK_OBSERVE_POSES
    from hil.safety import SafetyFilter

    model = load_robot(robot)
    safety = SafetyFilter(model, None, 0.01)
    q = np.clip(np.array(MOCK_OBSERVE_POSES[robot]), safety.lower, safety.upper)
    assert safety.is_safe(q)
