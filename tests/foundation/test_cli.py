"""The ``fkdrl`` entry point and the foundation verbs."""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import pytest

from hil.cli import COMMAND_MODULES, build_parser, main


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True, text=True,
                          timeout=120, check=False)


def test_help_lists_every_command() -> None:
    out = run("--help")
    assert out.returncode == 0
    parser = build_parser()
    names = [a for a in parser._subparsers._group_actions[0].choices]  # type: ignore[union-attr]
    assert {"robots", "fk"} <= set(names)
    for name in names:
        assert name in out.stdout
    assert len(COMMAND_MODULES) == len(set(COMMAND_MODULES))


@pytest.mark.parametrize("verb", [["robots", "list"], ["robots", "check"], ["fk"]])
def test_each_verb_has_help(verb: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert main([*verb, "--help"]) == 0
    assert "usage: fkdrl" in capsys.readouterr().out


def test_fk_json_home_arm7() -> None:
    out = run("fk", "--robot", "arm7", "--q", "0,0,0,0,0,0,0", "--json")
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert data["pose"]["z"] == pytest.approx(0.9799)
    assert data["pose"]["x"] == pytest.approx(0.0, abs=1e-12)


def test_fk_wrong_count_names_the_joints(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["fk", "--robot", "arm4", "--q", "0,0"]) == 2
    err = capsys.readouterr().err
    assert "has 4 joints" in err and "base_yaw" in err


def test_robots_list_and_check(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["robots", "list", "--json"]) == 0
    names = [r["name"] for r in json.loads(capsys.readouterr().out)]
    assert names == ["arm4", "arm7", "so101"]
    assert main(["robots", "check", "arm4", "--grid", "4"]) == 0
    assert "reachable: 100.0%" in capsys.readouterr().out
    assert main(["robots", "check", "arm4", "--grid", "5", "--workspace", "0.2,-0.15,0.5,0.15"]) == 0
    out = capsys.readouterr().out
    assert "reachable: 100.0%" not in out and "miss by up to" in out


def test_robots_check_says_what_the_filter_and_task_use(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["robots", "check", "so101", "--grid", "2"]) == 0
    out = capsys.readouterr().out
    assert "table plane: z = 30.1 mm in the base frame (the lowest point of the base link's" in out
    assert "tool point: fixed jaw's end (offset [0.0, -2.2, 6.3] mm" in out
    assert "elbow_flex       [  -96.8,   +96.8] deg" in out
    assert "'wrist camera'" in out and "on wrist_roll" in out
    assert "source of chain: TheRobotStudio/SO-ARM100" in out
    assert main(["robots", "check", "arm4", "--grid", "2", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["table_height_m"] == 0.0
    names = [c["name"] for c in data["collision"]["capsules"]]
    assert names[0] == "base column" and names[-1] == "finger"
    assert data["collision"]["source"].startswith("derived from geometry")


def test_unknown_robot_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["fk", "--robot", "arm5", "--q", "0"]) == 2
    assert "unknown robot 'arm5'" in capsys.readouterr().err


def test_output_into_a_closed_pipe_stops_quietly(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    # `fkdrl robots list | head -1`: the reader went away; no traceback, exit status 141
    sink = open(tmp_path / "sink", "w")  # noqa: SIM115 - stands in for the pipe's file descriptor

    class ClosedPipe(io.StringIO):
        def write(self, text: str) -> int:
            raise BrokenPipeError(32, "Broken pipe")

        def fileno(self) -> int:
            return sink.fileno()

    with capsys.disabled():
        monkeypatch.setattr(sys, "stdout", ClosedPipe())
        assert main(["robots", "list"]) == 141
    sink.close()
