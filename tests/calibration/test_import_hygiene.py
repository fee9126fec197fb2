"""Calibration modules a robot computer loads import neither pybullet nor torch."""

from __future__ import annotations

import subprocess
import sys

import pytest


@pytest.mark.parametrize("module", [
    "calibration.camera", "calibration.boards", "calibration.servos", "calibration.wizard",
    "calibration.store", "calibration.localize",
])
def test_no_simulator_or_trainer_imports(module: str) -> None:
    code = (f"import sys, importlib; importlib.import_module({module!r}); "
            "print(','.join(m for m in ('torch', 'pybullet') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True)
    assert out.stdout.strip() == ""
