"""``fkdrl improve`` under SIGTERM, in a process of its own (``python -m hil improve --mock``
with tiny budgets): a SIGTERM while a session records and one while a round learns each end
the improve as SIGTERM ends every verb (exit 143, ``fkdrl: interrupted (SIGTERM)``, no
traceback), keep what was recorded (the session's run.json finished and summarised, its
stopped episode on disk), and the same command resumes: the cut-off session is kept aside
and recorded again, the cut-off learning is redone without recording round 0 again.

The test acts on what it observes (an episode file on disk, the learning's line on stderr),
never on elapsed time alone. It runs three improves of two sessions' worth at most, about 40 s
of CPU and a minute or more of wall time on a loaded two-core machine, so it is marked slow
(``--run-slow``); the in-process test below it checks the same ending of a signalled session
in a second, in every run of the suite.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from policies.episodes import load_run

pytest.importorskip("pybullet")
pytest.importorskip("torch")

STOP_BOUND_S = 30.0
"""How long a signalled improve may take to exit: generous (the stop itself is a tick of the
runner or a Python bytecode of the trainer; the rest is closing the mock and the interpreter
on a loaded machine)."""


@pytest.fixture(scope="module")
def start(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A run of 64 training steps and its export: improve starts from them without a warm-up
    of its own (what the policy does on the arm does not matter here)."""
    from hil.cli import main

    d = tmp_path_factory.mktemp("improve-sigterm")
    assert main(["train", "--robot", "arm4", "--steps", "64", "--out", str(d / "start"),
                 "--no-progress", "--set", "eval_episodes=2"]) == 0
    assert main(["export", "--run", str(d / "start"), "--out", str(d / "start.onnx"),
                 "--parity-samples", "100"]) == 0
    return {"dir": d, "run": d / "start", "policy": d / "start.onnx"}


class _Process:
    """``python -m hil improve ...`` with its stderr read line by line as it comes."""

    def __init__(self, argv: list[str]) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "hil", *argv],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                     text=True)
        self.err: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.err.append(line)

    def wait_until(self, what: str, done: callable, timeout: float = 240.0) -> None:  # type: ignore[valid-type]
        deadline = time.monotonic() + timeout
        while not done():
            if self.proc.poll() is not None:
                self._reader.join(10)
                raise AssertionError(f"exited ({self.proc.returncode}) before {what}:\n"
                                     + "".join(self.err))
            if time.monotonic() > deadline:
                raise AssertionError(f"no {what} within {timeout:g} s:\n" + "".join(self.err))
            time.sleep(0.02)

    def terminate_and_wait(self) -> tuple[int, float, list[str]]:
        sent = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise AssertionError("SIGTERM did not end it:\n" + "".join(self.err)) from None
        took = time.monotonic() - sent
        self._reader.join(10)
        return self.proc.returncode, took, self.err

    def wait(self) -> tuple[int, list[str]]:
        self.proc.wait(timeout=300)
        self._reader.join(10)
        return self.proc.returncode, self.err

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture
def processes() -> Iterator[list[_Process]]:
    started: list[_Process] = []
    yield started
    for p in started:
        p.kill()


def _check_terminated(rc: int, took: float, err: list[str]) -> None:
    text = "".join(err)
    assert rc == 128 + signal.SIGTERM, text
    assert took < STOP_BOUND_S, f"{took:.1f} s from SIGTERM to exit"
    assert "Traceback" not in text and "internal error" not in text, text
    assert err[-1] == "fkdrl: interrupted (SIGTERM)\n", text


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_improve_ends_on_sigterm_while_recording_and_while_learning_and_resumes(
        start: dict[str, Path], tmp_path: Path, processes: list[_Process]) -> None:
    out = tmp_path / "imp"
    argv = ["improve", "--robot", "arm4", "--policy", str(start["policy"]), "--run",
            str(start["run"]), "--mock", "--rounds", "1", "--episodes-per-round", "2",
            "--max-steps", "2", "--updates", "10", "--strategy", "finetune", "--out", str(out)]
    session = out / "round-0" / "session"
    state_file = out / "improve.json"

    # 1. SIGTERM while round 0's session records its first episode.
    first = _Process(argv)
    processes.append(first)
    first.wait_until("an episode being recorded", lambda: any(
        (session / "recording").glob("episode_0000.*")))
    rc, took, err = first.terminate_and_wait()
    _check_terminated(rc, took, err)
    state = json.loads(state_file.read_text())
    assert state["rounds"][0]["session"] is None  # not noted: it is recorded again
    cut = load_run(session / "recording")
    assert not cut.damage and cut.meta["finished"]
    assert [s["cause"] for s in cut.meta["summary"]["safe_stops"]] == ["SIGTERM received"]
    assert cut.episodes and cut.episodes[0].status == "stopped"
    assert not any(e.damage for e in cut.episodes)

    # 2. The same command: the cut-off session kept aside, recorded again; SIGTERM once the
    # round learns.
    second = _Process(argv)
    processes.append(second)
    second.wait_until("the learning", lambda: any("round 0: learning" in ln
                                                  for ln in second.err))
    time.sleep(0.3)
    rc, took, err = second.terminate_and_wait()
    _check_terminated(rc, took, err)
    assert any("round 0: 2 episodes with" in ln for ln in err)
    aside = sorted((out / "round-0").glob("session.incomplete-*"))
    assert len(aside) == 1 and load_run(aside[0] / "recording").meta["finished"]
    state = json.loads(state_file.read_text())
    assert state["rounds"][0]["session"]["episodes"] == 2
    assert state["rounds"][0]["learned"] is None
    assert not (out / "round-0" / "run").exists()  # a half fine-tune is never the run

    # 3. The same command: the learning redone, round 0 not recorded again, and on to the end.
    third = _Process(argv)
    processes.append(third)
    rc, err = third.wait()
    text = "".join(err)
    assert rc == 0, text
    assert not any("round 0: 2 episodes with" in ln for ln in err), text
    assert any("round 0: learning" in ln for ln in err) and "Traceback" not in text
    state = json.loads(state_file.read_text())
    assert state["rounds"][0]["learned"] is not None and state["rounds"][1]["session"]
    assert (out / "round-0" / "run" / "config.json").is_file()


@pytest.mark.parametrize(("cause", "status", "line"), [
    ("SIGTERM received", 143, "fkdrl: interrupted (SIGTERM)"),
    ("SIGINT received", 130, "fkdrl: interrupted"),
])
def test_a_session_stopped_by_a_signal_ends_the_improve_as_the_signal_does(
        start: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str], cause: str, status: int, line: str) -> None:
    """The runner takes SIGTERM and Ctrl-C as a stop request (a safe stop, exit 3 of the
    session); improve then ends as the signal ends any verb, even with --go-on-after-stop,
    and learns nothing from the cut-off session."""
    import hil.cli.improve as improve
    from hil.cli import main

    def stopped_session(*args: object, **kwargs: object) -> tuple[dict[str, object], int]:
        return {"episodes": 1, "safe_stops": [{"cause": cause, "action": "hold"}]}, 3

    monkeypatch.setattr(improve, "_session", stopped_session)
    out = tmp_path / "imp"
    rc = main(["improve", "--robot", "arm4", "--policy", str(start["policy"]), "--run",
               str(start["run"]), "--mock", "--rounds", "1", "--episodes-per-round", "1",
               "--updates", "10", "--strategy", "finetune", "--go-on-after-stop", "--out",
               str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == status and err[-1] == line, err
    state = json.loads((out / "improve.json").read_text())
    assert state["rounds"][0]["session"] is None and state["rounds"][0]["learned"] is None
