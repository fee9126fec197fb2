"""``fkdrl episodes diagnose``: the report, --json, the figures, and the refusals.

The measures themselves are tested on a synthetic arm in tests/policies/test_diagnose.py;
here a recording whose joints all sag :data:`SAG` and whose camera sees the tool 3 mm off
FK (in the first episode only) goes through the command line."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from hil.cli import main
from hil.recorder import RunRecorder
from policies.episodes import STATUS_COMPLETE, STATUS_STOPPED

SAG = 0.02
TICK = 2 * math.pi / 4096


def _record(d: Path, observed_episodes: int = 1) -> Path:
    rec = RunRecorder(d, 2, {"robot": {"name": "arm2", "sha256": "ab" * 32,
                                       "joints": ["a", "b"]},
                             "runner": {"rate_hz": 50.0}}, clock=lambda: 0.0)
    for e in range(2):
        ep = rec.episode(e, {"target": [0.2, 0.1 * e, 0.03, 0.0, 0.0, 0.0]})
        command = np.zeros(2)
        for k in range(13):
            step = (k + 2) // 3          # tick 0: step 0, then 3 ticks a step
            if k % 3 == 1:
                command = command + (0.03 if step % 2 else -0.02)
            q = np.rint((command - SAG) / TICK) * TICK
            p_e = [0.2 + q[0] * 0.1, q[1] * 0.1, 0.03, 0.0, 0.0, 0.0]
            seen = e < observed_episodes
            ep.append({"step": step, "tick": k, "t": 0.02 * k, "ticks": (np.rint(q / TICK)
                       + 2048).astype(int).tolist(), "q": q.tolist(),
                       "action_raw": command.tolist(), "command": command.tolist(),
                       "filter_flags": 0, "p_e": p_e, "p_g": [0.2, 0.1 * e, 0.03, 0, 0, 0],
                       "d": 0.05, "p_obs": [p_e[0] + 0.003, *p_e[1:]] if seen else None})
            if k % 3 == 0 and k > 0:
                ep.end_step(reward=-1.0, success=False)
        status = STATUS_COMPLETE if e == 0 else STATUS_STOPPED
        ep.close(status, {"success": False, "steps": 4},
                 cause=None if e == 0 else "SIGINT received")
    rec.finish({})
    return d


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    rc = main(["episodes", "diagnose", *argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = _record(tmp_path / "run")
    rc, out, err = _run(capsys, str(run))
    assert (rc, err) == (0, "")
    assert f"diagnosis of {run}" in out
    # Both joints sag 0.02 rad = 1.146 deg = 13 ticks below every command.
    for name in ("a", "b"):
        line = next(ln for ln in out.splitlines() if ln.startswith(f"  {name} "))
        assert line.split()[1] == "8"                       # steps
        assert "-1.14" in line and "(-13.0)" in line        # mean signed e, deg (ticks)
    assert "camera vs FK tool pose at step ends: 4 of 8 steps observed, 4 not" in out
    assert "median 3.0 mm" in out
    assert "requested 50 Hz, achieved 50.0 Hz" in out
    assert "SIGINT received" in out


def test_json_and_figures(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("matplotlib")
    a = _record(tmp_path / "a")
    b = _record(tmp_path / "b", observed_episodes=0)
    rc, out, _ = _run(capsys, str(a), str(b), "--json", "--out", str(tmp_path / "fig"))
    assert rc == 0
    doc = json.loads(out)
    assert doc["sources"] == [str(a), str(b)]
    assert doc["joints"][0]["steady_state_error"]["mean_signed"]["rad"] == \
        pytest.approx(-SAG, abs=TICK)
    assert doc["tool"]["observed_steps"] == 4 and doc["tool"]["unobserved_steps"] == 12
    assert [e["status"] for e in doc["episodes"]] == ["complete", "stopped"] * 2
    assert doc["figures"] == [str(tmp_path / "fig" / n) for n in ("joints.png",
                                                                  "tool_errors.png")]
    for f in doc["figures"]:
        data = Path(f).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_without_camera_pose_says_not_observed(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = _run(capsys, str(_record(tmp_path / "run", observed_episodes=0)))
    assert rc == 0
    assert "camera vs FK tool pose: not observed (no camera pose of the tool at any of 8 " \
           "step ends)" in out
    assert " 0.0 mm" not in out


def test_a_damaged_episode_is_warned_and_the_rest_diagnosed(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = _record(tmp_path / "run")
    bad = run / "episode_0001.parquet"
    bad.write_bytes(b"not parquet")
    rc, out, err = _run(capsys, str(run))
    assert rc == 0
    assert err.startswith("fkdrl: warning: ") and "episode_0001.parquet" in err
    assert "not a readable Parquet file" in err
    line = next(ln for ln in out.splitlines() if ln.startswith("  a "))
    assert line.split()[1] == "4"  # the steps of the readable episode
    assert "damage (diagnosed as far as the files go)" in out


@pytest.mark.parametrize("case", ["missing", "file", "empty", "parent"])
def test_not_a_recording_is_refused_naming_it(tmp_path: Path, case: str,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    target = tmp_path / "x"
    want = {"missing": "does not exist", "file": "is not a directory",
            "empty": "is not a recording: no run.json and no episode files",
            "parent": "it holds recordings: r1, r2: name those"}[case]
    if case == "file":
        target.write_text("hello")
    elif case == "empty":
        target.mkdir()
    elif case == "parent":
        _record(target / "r1")
        _record(target / "r2")
    rc, out, err = _run(capsys, str(target))
    assert (rc, out) == (2, "")
    assert err.startswith(f"fkdrl: error: {str(target)!r}") and want in err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_out_without_matplotlib_is_refused_naming_the_extra(
        tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    run = _record(tmp_path / "run")
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    rc, out, err = _run(capsys, str(run), "--out", str(tmp_path / "fig"))
    assert (rc, out) == (2, "")
    assert "pip install 'fkdrl-hil[plot]'" in err
    assert not (tmp_path / "fig" / "joints.png").exists()


def test_a_directory_named_twice_is_diagnosed_once(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = _record(tmp_path / "run")
    rc, out, err = _run(capsys, str(run), str(tmp_path / "." / "run"), "--json")
    assert rc == 0 and "named twice: diagnosed once" in err
    assert json.loads(out)["sources"] == [str(run)]


def test_bad_flags_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = _record(tmp_path / "run")
    rc, _, err = _run(capsys, str(run), "--motion-floor", "nan")
    assert rc == 2 and "--motion-floor: expected a number in [0, 10] deg" in err
