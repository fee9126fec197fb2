"""``fkdrl run`` in its own process against ``fkdrl mock serve`` in another, over a
pseudo-terminal, as a robot computer would talk to a USB adapter.

The runner process must import neither torch nor pybullet. Policies are the constant-output
TEST FIXTURE of ``conftest.py``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest
from mock_serve import CLI_REPORTING_IMPORTS, MockServer

from hil.cli import main
from policies.episodes import (
    PARTIAL_SUFFIX,
    STATUS_COMPLETE,
    STATUS_INTERRUPTED,
    STATUS_STOPPED,
    RecordingError,
    load_run,
    read_episode,
)
from policies.ik import solve_ik
from policies.robot import load_robot
from policies.targets import target_pose_for_block

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="pseudo-terminals of fkdrl mock serve")

ARM4 = load_robot("arm4")
GOAL = target_pose_for_block(ARM4, np.array([0.17, 0.05]), 0.0)
Q_STAR = solve_ik(ARM4, GOAL, ARM4.home_q)
TARGET_ARG = ",".join(f"{v:.6f}" for v in GOAL)
# Joints a constant policy can command that never reach GOAL: every episode runs 16 steps.
Q_OTHER = solve_ik(ARM4, target_pose_for_block(ARM4, np.array([0.14, -0.08]), 0.0), ARM4.home_q)



SERVE_ARGS: dict[str, tuple[str, ...]] = {
    "test_faulty_replies_counted_episode_completes": ("--corrupt", "0.05", "--drop", "0.02",
                                                      "--seed", "7"),
}


@pytest.fixture
def server(request: pytest.FixtureRequest) -> Iterator[MockServer]:
    srv = MockServer("arm4", "feetech", *SERVE_ARGS.get(request.node.originalname, ()))
    yield srv
    srv.stop()


def _run_args(port: str, policy: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-c", CLI_REPORTING_IMPORTS, "run", "--robot", "arm4", "--port", port,
            "--protocol", "feetech", "--policy", str(policy), "--out", str(out), *extra]


def _forbidden(stderr: str) -> str:
    for line in stderr.splitlines():
        if line.startswith("FORBIDDEN_MODULES="):
            return line.split("=", 1)[1]
    raise AssertionError(f"runner did not report its modules; stderr:\n{stderr}")


def test_run_over_pty_without_torch_or_pybullet(server: MockServer, tmp_path: Path,
                                                constant_policy: Callable[..., Path]) -> None:
    policy = constant_policy(ARM4, Q_STAR)
    out = tmp_path / "run"
    proc = subprocess.run(_run_args(server.path, policy, out, "--target", TARGET_ARG,
                                    "--episodes", "2", "--json"),
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert _forbidden(proc.stderr) == ""
    summary = json.loads(proc.stdout)
    assert summary["successes"] == 2 and summary["loop"]["ticks"] > 10
    assert summary["loop"]["requested_hz"] == 100
    run = load_run(out)
    assert [e.status for e in run.episodes] == [STATUS_COMPLETE] * 2
    assert run.meta["finished"] and run.meta["robot"]["sha256"] == ARM4.sha256
    assert run.meta["policy"]["sha256"] and "onnxruntime" in run.meta["versions"]


def test_faulty_replies_counted_episode_completes(server: MockServer, tmp_path: Path,
                                                  constant_policy: Callable[..., Path]) -> None:
    policy = constant_policy(ARM4, Q_STAR)
    proc = subprocess.run(_run_args(server.path, policy, tmp_path / "run", "--target",
                                    TARGET_ARG, "--episodes", "2", "--json"),
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["successes"] == 2
    bus = summary["bus"]
    assert bus["retries"] > 0
    assert bus["checksum_errors"] + bus["timeouts"] > 0


def _wait_for(proc: subprocess.Popen[str], what: str, check: Callable[[], Any],
              timeout: float = 60.0) -> Any:
    """Poll ``check()`` until it returns something; fails if the runner exits first. The
    test acts on what it observed on disk, never on elapsed time."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = check()
        if found is not None:
            return found
        if proc.poll() is not None:
            _, err = proc.communicate()
            raise AssertionError(f"the runner exited ({proc.returncode}) before {what}: {err}")
        time.sleep(0.002)
    raise AssertionError(f"timed out waiting for {what}")


def _open_episode(out: Path, min_index: int = 0, min_rows: int = 0,
                  min_step_ends: int = 0) -> tuple[int, pa.Table] | None:
    """An episode being written (index >= ``min_index``) whose stream on disk already holds
    ``min_rows`` rows and ``min_step_ends`` step ends: ``(index, table read)``, else None."""
    for p in sorted(out.glob(f"episode_*{PARTIAL_SUFFIX}")):
        index = int(p.name.split("_")[1].split(".")[0])
        if index < min_index:
            continue
        try:
            table, _ = read_episode(p)
        except RecordingError:  # closed (renamed away) while we looked
            continue
        if table.num_rows >= min_rows and \
                sum(table.column("step_end").to_pylist()) >= min_step_ends:
            return index, table
    return None


def test_sigint_is_a_safe_stop_with_data_intact(server: MockServer, tmp_path: Path,
                                                constant_policy: Callable[..., Path],
                                                capsys: pytest.CaptureFixture[str]) -> None:
    policy = constant_policy(ARM4, Q_STAR)
    out = tmp_path / "run"
    proc = subprocess.Popen(_run_args(server.path, policy, out, "--target", TARGET_ARG,
                                      "--episodes", "200", "-v"),
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    # Once episode 1 is open, episode 0 is complete; the signal then lands anywhere: in an
    # episode (before its first tick or after), or between episodes, on the way home.
    _wait_for(proc, "episode 1 opened", lambda: _open_episode(out, min_index=1))
    proc.send_signal(signal.SIGINT)
    stdout, _ = proc.communicate(timeout=60)
    assert proc.returncode == 3, stdout
    assert "SAFE STOP" in stdout and "SIGINT received" in stdout
    run = load_run(out)
    assert run.meta["finished"] and run.all_damage() == []
    assert run.meta["summary"]["safe_stops"][0]["cause"] == "SIGINT received"
    assert not list(out.glob(f"*{PARTIAL_SUFFIX}"))  # a stopped episode is closed too
    *done, last = run.episodes
    assert len(done) >= 1 and all(e.status == STATUS_COMPLETE for e in done)
    for e in done:
        assert e.table().num_rows == e.rows > 0
    assert last.status in (STATUS_COMPLETE, STATUS_STOPPED)
    assert last.table().num_rows == last.rows
    if last.status == STATUS_COMPLETE:  # stopped on the way home: no episode cut short
        assert last.rows > 0
        return
    # A stop before the episode's first tick leaves it with 0 rows, but with its header.
    assert last.meta["cause"] == "SIGINT received" and last.rows >= 0
    np.testing.assert_allclose(last.meta["target"], GOAL, atol=1e-6)
    assert main(["episodes", "show", str(out), str(last.index)]) == 0
    shown = capsys.readouterr().out
    assert "stopped (partial)" in shown
    assert (last.rows == 0) == ("stopped before its first tick" in shown)


def test_server_gone_mid_episode_stops_and_keeps_partial_episode(
        server: MockServer, tmp_path: Path, constant_policy: Callable[..., Path]) -> None:
    # A policy that never reaches the target keeps the episode running for its 16 steps.
    policy = constant_policy(ARM4, Q_OTHER)
    out = tmp_path / "run"
    proc = subprocess.Popen(_run_args(server.path, policy, out, "--target", TARGET_ARG,
                                      "--episodes", "1", "-v", "--max-bus-failures", "3"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # Unplug once the episode has rows on disk.
    _, seen = _wait_for(proc, "rows on disk", lambda: _open_episode(out, min_rows=1))
    server.proc.kill()  # the adapter is unplugged: the pseudo-terminal goes away
    server.proc.wait()
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 3, stdout + stderr
    run = load_run(out)
    (ep,) = run.episodes
    assert ep.status == STATUS_STOPPED and ep.partial
    assert ep.table().num_rows == ep.rows >= seen.num_rows
    assert ep.meta["cause"]


# -- SIGKILL: what a kill leaves ------------------------------------------------------------

# Where the runner is killed: (policy joints, how many episodes must be done, rows and step
# ends that must be on disk in the episode being written). Q_STAR reaches the target in one
# step (a normal 22-27-tick episode); Q_OTHER never does (16 steps, rows flushed per step).
KILL_POINTS = {
    "header-only": ("star", 0, 0, 0),
    "first-rows": ("other", 0, 1, 0),
    "third-step": ("other", 0, 1, 3),
    "second-episode": ("other", 1, 1, 1),
}


@pytest.mark.parametrize("point", list(KILL_POINTS))
def test_sigkill_keeps_header_and_every_flushed_row(server: MockServer, tmp_path: Path,
                                                    constant_policy: Callable[..., Path],
                                                    capsys: pytest.CaptureFixture[str],
                                                    point: str) -> None:
    which, min_index, min_rows, min_steps = KILL_POINTS[point]
    policy = constant_policy(ARM4, Q_STAR if which == "star" else Q_OTHER)
    out = tmp_path / "run"
    proc = subprocess.Popen(_run_args(server.path, policy, out, "--target", TARGET_ARG,
                                      "--episodes", "50"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    index, seen = _wait_for(proc, f"the kill point {point}",
                            lambda: _open_episode(out, min_index, min_rows, min_steps))
    proc.kill()
    proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGKILL

    run = load_run(out)
    assert not run.meta["finished"] and run.damage == []
    assert [e.index for e in run.episodes][-1] == index
    for e in run.episodes[:-1]:
        assert e.status == STATUS_COMPLETE and e.rows > 0 and not e.damage
    killed = run.episodes[-1]
    assert killed.status == STATUS_INTERRUPTED and killed.partial
    # The header: written when the episode opened.
    np.testing.assert_allclose(killed.meta["target"], GOAL, atol=1e-6)
    assert killed.meta["rate_hz"] == 100 and killed.meta["index"] == index
    # Every row seen on disk before the kill is still there, unchanged (the runner may have
    # flushed more before it died).
    table = killed.table()
    assert table.num_rows == killed.rows >= seen.num_rows >= min_rows
    np.testing.assert_equal(table.slice(0, seen.num_rows).to_pylist(), seen.to_pylist())
    # A kill between two writes leaves whole batches; one inside a write, a torn batch that
    # the reader skips and names.
    for d in killed.damage:
        assert d.path == killed.path and "cut off mid-write" in str(d)
    assert main(["episodes", "ls", str(out)]) == 0
    listed = capsys.readouterr()
    assert "interrupted *" in listed.out and "Traceback" not in listed.err
    assert main(["episodes", "show", str(out), str(index)]) == 0
    shown = capsys.readouterr()
    assert f"episode {index} of {out}: interrupted (partial), {killed.rows} ticks" in shown.out
    print(f"kill at {point}: episode {index}, {seen.num_rows} rows seen on disk, "
          f"{killed.rows} kept, {sum(table.column('step_end').to_pylist())} step ends, "
          f"{len(killed.damage)} torn batches")


def test_mismatching_policy_refused_by_cli(server: MockServer, tmp_path: Path,
                                           constant_policy: Callable[..., Path]) -> None:
    arm7 = load_robot("arm7")
    policy = constant_policy(arm7, arm7.home_q, name="arm7.onnx")
    proc = subprocess.run(_run_args(server.path, policy, tmp_path / "run", "--target",
                                    TARGET_ARG),
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "policy refused" in proc.stderr and "arm7" in proc.stderr


def test_out_of_workspace_target_refused_by_cli(server: MockServer, tmp_path: Path,
                                                constant_policy: Callable[..., Path]) -> None:
    policy = constant_policy(ARM4, Q_STAR)
    proc = subprocess.run(_run_args(server.path, policy, tmp_path / "run", "--block",
                                    "0.45,0.0,0.0"),
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "target refused" in proc.stderr and "outside the arm4 workspace" in proc.stderr
    assert os.path.isdir(tmp_path / "run")  # the refusal is on record; nothing moved
