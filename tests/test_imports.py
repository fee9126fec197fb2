"""The on-robot path imports neither torch nor pybullet."""

from __future__ import annotations

import subprocess
import sys

import pytest

# Modules a robot computer runs: protocol, bus, calibration, kinematics, ONNX runner.
ON_ROBOT_MODULES = [
    "firmware_protocol",
    "policies.robot",
    "policies.kinematics",
    "policies.targets",
    "policies.ik",
    "policies.task",
    "policies.onnx_policy",
    "hil.cli",
    "hil.errors",
    "hil.transport",
    "hil.bus",
    "hil.joint_map",
    "hil.safety",
    "hil.timing",
    "hil.camera",
    "hil.recorder",
    "hil.runner",
    "hil.cli.run",
    "hil.cli.episodes",
    "hil.cli.bus",
    "calibration.camera",
    "calibration.boards",
    "calibration.servos",
    "calibration.store",
    "calibration.localize",
    "calibration.intrinsics",
    "calibration.extrinsics",
]


@pytest.mark.parametrize("module", ON_ROBOT_MODULES)
def test_on_robot_module_imports_no_torch_or_pybullet(module: str) -> None:
    code = (
        "import sys, importlib\n"
        f"importlib.import_module({module!r})\n"
        "bad = sorted(m for m in ('torch', 'pybullet') if m in sys.modules)\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         check=True)
    assert out.stdout.strip() == "", f"{module} pulls in {out.stdout.strip()}"
