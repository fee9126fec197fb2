"""Import hygiene: the packages keep their order, and the on-robot path imports neither torch
nor pybullet (``firmware_protocol``'s purity has its own test beside it)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# Modules a robot computer runs: protocol, bus, calibration, kinematics, ONNX runner.
ON_ROBOT_MODULES = [
    "firmware_protocol",
    "policies.robot",
    "policies.kinematics",
    "policies.targets",
    "policies.ik",
    "policies.task",
    "policies.onnx_policy",
    "policies.episodes",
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
    "calibration.handeye",
    "calibration.kinematics_id",
    "calibration.wizard",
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


def test_packages_import_only_downward() -> None:
    """``firmware_protocol`` < ``policies`` < ``calibration`` < ``hil``: the import-linter
    layers contract in pyproject.toml, the same check ``make lint`` runs."""
    pytest.importorskip("importlinter")
    out = subprocess.run([sys.executable, "-c",
                          "import sys; from importlinter.cli import lint_imports; "
                          "sys.exit(lint_imports(no_cache=True))"],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
    assert "1 kept, 0 broken" in out.stdout
