"""docs/testing.md as a new user meets it: its test file, copied to a folder outside the clone,
passes with the installed package against the mock, and again through ``--hil-port`` against
``fkdrl mock serve``; its table of ``simservo://`` options names every option there is.

The test file is read from the page, so the page cannot drift from what passes.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import fields
from pathlib import Path

import pytest
from mock_serve import MockServer

from hil.cli import build_parser
from hil.mock.faults import FaultConfig
from hil.mock.protocol_simservo import _ROBOT_OPTIONS

REPO = Path(__file__).resolve().parents[2]
PAGE = REPO / "docs" / "testing.md"
RUN_TIMEOUT_S = 300  # generous for a loaded machine; each run takes a few seconds


def page_test_file() -> str:
    """The first Python block under the page's "A test file to copy" heading."""
    section = PAGE.read_text(encoding="utf-8").split("## A test file to copy", 1)[1]
    match = re.search(r"```python\n(.*?)```", section, re.S)
    assert match, "docs/testing.md: no python block under 'A test file to copy'"
    return match.group(1)


@pytest.fixture
def user_folder(tmp_path: Path) -> Path:
    """A new folder outside the clone holding the page's test file and an empty pytest.ini
    (so pytest's rootdir is this folder and no conftest or ini of the repository applies)."""
    assert REPO not in tmp_path.parents
    (tmp_path / "test_my_arm.py").write_text(page_test_file(), encoding="utf-8")
    (tmp_path / "pytest.ini").write_text("[pytest]\n", encoding="utf-8")
    return tmp_path


def run_pytest(folder: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("HIL_", "PYTEST_")) and k != "PYTHONPATH"}
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-rs", "--strict-markers", "-p",
         "no:cacheprovider", "--rootdir", str(folder), "test_my_arm.py", *args],
        cwd=folder, env=env, capture_output=True, text=True, timeout=RUN_TIMEOUT_S)


@pytest.fixture
def served() -> Iterator[MockServer]:
    server = MockServer("arm4", "feetech")
    yield server
    server.stop()


def test_page_test_file_passes_against_the_mock(user_folder: Path) -> None:
    out = run_pytest(user_folder)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "2 passed" in out.stdout and "in-process mock robot" in out.stdout
    # The folder's own ini, not the repository's pyproject.toml, configured the run.
    assert f"rootdir: {user_folder}" in out.stdout and "configfile: pytest.ini" in out.stdout


def test_page_test_file_passes_against_fkdrl_mock_serve(user_folder: Path,
                                                        served: MockServer) -> None:
    out = run_pytest(user_folder, "--hil-port", served.path, "--hil-protocol", "feetech")
    assert out.returncode == 0, out.stdout + out.stderr
    assert "2 passed" in out.stdout and f"real bus on {served.path}" in out.stdout


def _table_rows() -> dict[str, list[str]]:
    """The option table of the page: option name -> its cells."""
    section = PAGE.read_text(encoding="utf-8").split("## Every `simservo://` option", 1)[1]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| `") and len(cells) == 5:
            rows[cells[0].strip("`")] = cells
    return rows


def test_option_table_names_every_simservo_option_once() -> None:
    rows = _table_rows()
    options = set(_ROBOT_OPTIONS) | {f.name for f in fields(FaultConfig)}
    assert set(rows) == options


def test_option_table_flags_are_mock_serve_flags(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["mock", "serve", "--help"])
    flags = set(re.findall(r"(--[a-z][a-z-]*)", capsys.readouterr().out))
    for option, cells in _table_rows().items():
        flag = cells[4].strip("`")
        if flag.startswith("--"):
            assert flag in flags, f"{option}: fkdrl mock serve has no {flag}"
        else:
            assert option == "realtime", f"{option}: no fkdrl mock serve flag given"
