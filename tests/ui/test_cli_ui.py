"""``fkdrl ui`` on the command line: the extra it needs named in one line, its refusals."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest

from hil.cli import main
from hil.cli.ui import _loopback

BLOCKED = ("import sys\nfor m in ('fastapi', 'uvicorn'): sys.modules[m] = None\n"
           "from hil.cli import main\nsys.exit(main(sys.argv[1:]))\n")


def test_without_the_ui_extra_one_line_names_it() -> None:
    out = subprocess.run([sys.executable, "-c", BLOCKED, "ui", "--mock", "--robot", "arm4"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stderr
    (line,) = out.stderr.splitlines()
    assert re.fullmatch(r"fkdrl: error: fkdrl ui needs (fastapi|uvicorn), which is not "
                        r"installed; install the ui extra: pip install 'fkdrl-hil\[ui\]'", line)


def test_it_needs_the_mock_or_a_servo_port(capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("fastapi", reason="the ui extra is not installed")
    assert main(["ui", "--robot", "arm4"]) == 2
    assert "give --mock, or --port-device PORT" in capsys.readouterr().err
    assert main(["ui", "--port-device", "/dev/null", "--robot", "arm4"]) == 2
    assert "give --target, --block, or --camera" in capsys.readouterr().err


@pytest.mark.parametrize(("host", "loopback"), [
    ("127.0.0.1", True), ("localhost", True), ("::1", True), ("127.0.0.2", True),
    ("0.0.0.0", False), ("192.168.1.5", False), ("robot.local", False)])
def test_only_the_loopback_goes_without_a_token(host: str, loopback: bool) -> None:
    assert _loopback(host) is loopback


def test_a_bad_file_is_refused_before_it_serves(tmp_path: object,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("fastapi", reason="the ui extra is not installed")
    pytest.importorskip("pybullet", reason="the mock needs the sim extra")
    from pathlib import Path

    bad = Path(str(tmp_path)) / "bad.yaml"
    bad.write_text("runner: [\n")
    assert main(["ui", "--mock", "--config", str(bad), "--port", "1"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("fkdrl: error: config: ") and "not valid YAML" in line


def test_a_loop_priority_needs_the_loop_in_its_own_process(
        capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("fastapi", reason="the ui extra is not installed")
    assert main(["ui", "--mock", "--run-in", "thread", "--loop-priority", "50"]) == 2
    assert ("--loop-priority is for --run-in process (a thread of the server shares its "
            "interpreter") in capsys.readouterr().err
    assert main(["ui", "--mock", "--loop-priority", "100"]) == 2
    assert "--loop-priority: expected an integer in [1, 99], got 100" in \
        capsys.readouterr().err
