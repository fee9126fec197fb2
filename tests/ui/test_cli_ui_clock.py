"""``fkdrl ui --clock``: the mock's lock-step clock is the mock's alone."""

from __future__ import annotations

import pytest

from hil.cli import main


def test_a_sim_clock_on_a_port_is_refused_by_name(capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("uvicorn", reason="the ui extra is not installed")
    assert main(["ui", "--clock", "sim", "--port-device", "loop://", "--target",
                 "0.15,0,0.05,0,0,0"]) == 2
    assert "--clock sim is the mock's: an arm on a port runs in wall time" in \
        capsys.readouterr().err
