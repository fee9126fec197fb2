"""Every stop is honoured: a stop request (SIGINT, SIGTERM) ends a bus call's retries and back-off
and takes the runner's safe-stop path, however the bus is configured (within its ranges) and
however dead it is; and every verb takes SIGTERM as it takes Ctrl-C.

The unplugged bus is the mock with every reply dropped, under slow configs the ranges admit:
in this process, back-offs of 0.1 s and 1 s (exact, on the lock-step mock's clock); in a
process of its own, calls of 5 s (50 retries 0.1 s apart, the call budget at its top) and 100
bus failures before the runner gives up by itself, some eight minutes of retrying, unless
the stop cuts it short. The tests act on what they observe (a bus fault logged), never on
elapsed time; the one time they check is a generous bound on how long a stop takes.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.bus import BusConfig, open_bus
from hil.bus.core import STOP_POLL_S
from hil.cli import main
from hil.mock import FaultConfig, MockRobot
from hil.runner import PolicyRunner, RunnerConfig, SafeStop
from policies.ik import solve_ik
from policies.onnx_policy import OnnxPolicy
from policies.robot import load_robot
from policies.targets import target_pose_for_block

ARM4 = load_robot("arm4")
GOAL = target_pose_for_block(ARM4, np.array([0.17, 0.05]), 0.0)
Q_STAR = solve_ik(ARM4, GOAL, ARM4.home_q)
TARGET_ARG = ",".join(f"{v:.6f}" for v in GOAL)

SLOW_BUS = BusConfig(retries=50, call_budget_s=5.0, backoff_s=0.1, backoff_factor=10.0)
SLOW_YAML = """\
bus: {retries: 50, call_budget_s: 5, backoff_s: 0.1, backoff_factor: 1}
runner: {max_bus_failures: 100}
"""
STOP_BOUND_S = 10.0
"""How long a stopped process may take to exit after the signal: generous (the stop itself
takes milliseconds; the rest is closing the camera, the mock and the interpreter on a loaded
machine), and far below the two minutes of retries it replaces."""


# -- in this process, on the lock-step mock: exact simulated times -------------------------

@pytest.fixture
def dead() -> Iterator[MockRobot]:
    with MockRobot(ARM4, "feetech", faults=FaultConfig(drop=1.0), realtime=False) as mock:
        yield mock


@pytest.fixture
def policy(constant_policy: Callable[..., Path]) -> OnnxPolicy:
    return OnnxPolicy.load(constant_policy(ARM4, Q_STAR), ARM4)


def _runner(mock: MockRobot, policy: OnnxPolicy) -> PolicyRunner:
    bus = open_bus(mock.url, "feetech", ARM4, config=SLOW_BUS)
    return PolicyRunner(bus, ARM4, policy, config=RunnerConfig(max_bus_failures=100),
                        clock=mock.clock, sleep=mock.sleep)


def test_a_stop_mid_back_off_is_a_safe_stop_within_a_poll(
        dead: MockRobot, policy: OnnxPolicy, monkeypatch: pytest.MonkeyPatch) -> None:
    runner = _runner(dead, policy)
    t0 = dead.clock()
    at = t0 + 0.6  # in the 1 s back-off of the first call
    sleep = dead.sleep

    def sleep_then_signal(seconds: float) -> None:  # a SIGTERM while the bus sleeps
        sleep(seconds)
        if dead.clock() >= at:
            runner.stop.request("SIGTERM received")

    monkeypatch.setattr(dead, "sleep", sleep_then_signal)
    with pytest.raises(SafeStop, match="SIGTERM received") as stop:
        runner.connect()
    assert dead.clock() - at <= STOP_POLL_S + 1e-9
    assert stop.value.action == "none (torque not enabled by the runner)"
    assert runner.stops == [{"cause": "SIGTERM received", "action": stop.value.action,
                             "t": pytest.approx(dead.clock() - runner.t_origin)}]
    assert runner.bus.stats.transactions == 2 and runner.faults == {"MissingServoError": 1}


def test_a_stop_before_the_call_costs_one_attempt(dead: MockRobot, policy: OnnxPolicy) -> None:
    runner = _runner(dead, policy)
    runner.stop.request("SIGINT received")
    t0 = dead.clock()
    with pytest.raises(SafeStop, match="SIGINT received"):
        runner.connect()
    assert runner.bus.stats.transactions == 1 and dead.clock() - t0 < 0.1


def test_without_a_stop_the_dead_bus_is_retried_as_configured(dead: MockRobot,
                                                              policy: OnnxPolicy) -> None:
    bus = open_bus(dead.url, "feetech", ARM4, config=SLOW_BUS)
    runner = PolicyRunner(bus, ARM4, policy, config=RunnerConfig(max_bus_failures=3),
                          clock=dead.clock, sleep=dead.sleep)
    with pytest.raises(SafeStop, match="3 consecutive bus failures"):
        runner.connect()
    assert bus.stats.transactions == 9  # three calls of three attempts each


# -- fkdrl run and fkdrl demo in their own process, signalled ------------------------------

class _Output:
    """What a process writes to stdout and stderr, each read in a thread as it comes."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.proc = proc
        self.out: list[str] = []
        self.err: list[str] = []
        self._threads = [threading.Thread(target=self._read, args=(stream, lines), daemon=True)
                         for stream, lines in ((proc.stdout, self.out), (proc.stderr, self.err))]
        for t in self._threads:
            t.start()

    @staticmethod
    def _read(stream: Any, lines: list[str]) -> None:
        for line in stream:
            lines.append(line)

    def wait_for(self, words: str, timeout: float = 120.0) -> None:
        """Until stderr has a line with ``words``; fails if the process exits first."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if any(words in line for line in self.err):
                return
            if self.proc.poll() is not None:
                raise AssertionError(f"exited ({self.proc.returncode}) before {words!r}:\n"
                                     + self.text()[1])
            time.sleep(0.01)
        raise AssertionError(f"timed out waiting for {words!r}:\n" + "".join(self.err))

    def text(self) -> tuple[str, str]:
        """stdout and stderr, once the process has closed them."""
        for t in self._threads:
            t.join(30)
        return "".join(self.out), "".join(self.err)


def _signal_when_retrying(cmd: list[str], sig: signal.Signals) -> tuple[int, float, str, str]:
    """Run ``cmd``; once it logged its first bus fault (it is in the runner's retries on the
    dead bus, in its second 5 s call), and a little later (in a back-off of that call), send
    ``sig``. Returns the exit status, the seconds from the signal to the exit, stdout and
    stderr."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        output = _Output(proc)
        output.wait_for("bus fault (1 in a row)")
        time.sleep(0.3)
        sent = time.monotonic()
        proc.send_signal(sig)
        try:
            proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise AssertionError(f"{sig.name} did not stop it:\n{output.text()[1]}") from None
        took = time.monotonic() - sent
        return proc.returncode, took, *output.text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _check_safe_stop(run_json: Path, sig: signal.Signals, rc: int, took: float,
                     stderr: str) -> None:
    assert rc == 3, stderr  # a safe stop
    assert took < STOP_BOUND_S, f"{took:.2f} s from {sig.name} to exit"
    assert f"SAFE STOP: {sig.name} received" in stderr
    # The call in progress ended at the signal, not at its budget: the second call failed
    # cut short, and the runner stopped on it.
    assert "bus fault (2 in a row)" in stderr and "bus fault (3 in a row)" not in stderr
    assert "(retries cut short: stop requested)" in stderr.split("bus fault (2 in a row)")[1]
    meta = json.loads(run_json.read_text(encoding="utf-8"))
    assert meta["finished"]
    summary = meta["summary"]
    assert [s["cause"] for s in summary["safe_stops"]] == [f"{sig.name} received"]
    # Three failed calls: the P gain read for run.json before the run (nothing answers, so it
    # is recorded as unknown) and the runner's two.
    assert summary["episodes"] == 0 and summary["bus"]["failures"] == 3
    assert meta["servo_p_gain"] is None
    assert meta["bus"]["retries"] == 50 and meta["runner"]["max_bus_failures"] == 100


@pytest.mark.timeout(300)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=lambda s: s.name)
def test_fkdrl_run_on_an_unplugged_bus_stops_on_a_signal(
        tmp_path: Path, constant_policy: Callable[..., Path], sig: signal.Signals) -> None:
    config = tmp_path / "slow.yaml"
    config.write_text(SLOW_YAML, encoding="utf-8")
    out = tmp_path / "run"
    rc, took, stdout, stderr = _signal_when_retrying(
        [sys.executable, "-m", "hil", "run", "--robot", "arm4", "--port",
         "simservo://arm4?drop=1.0", "--protocol", "feetech", "--policy",
         str(constant_policy(ARM4, Q_STAR)), "--target", TARGET_ARG, "--config", str(config),
         "--out", str(out), "-v"], sig)
    print(f"fkdrl run: {sig.name} to exit {took:.3f} s")
    _check_safe_stop(out / "run.json", sig, rc, took, stderr)
    assert f"SAFE STOP      {sig.name} received" in stdout  # the printed summary


@pytest.mark.timeout(300)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=lambda s: s.name)
def test_fkdrl_demo_on_an_unplugged_bus_stops_on_a_signal(tmp_path: Path,
                                                          sig: signal.Signals) -> None:
    pytest.importorskip("pybullet")
    config = tmp_path / "slow.yaml"
    config.write_text(SLOW_YAML, encoding="utf-8")
    out = tmp_path / "demo"
    rc, took, _, stderr = _signal_when_retrying(
        [sys.executable, "-m", "hil", "demo", "--faults", "drop=1.0", "--config", str(config),
         "--episodes", "1", "--out", str(out), "-v"], sig)
    print(f"fkdrl demo: {sig.name} to exit {took:.3f} s")
    _check_safe_stop(out / "recording" / "run.json", sig, rc, took, stderr)
    demo = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    assert [s["cause"] for s in demo["safe_stops"]] == [f"{sig.name} received"]


# -- SIGTERM as Ctrl-C, in every verb ------------------------------------------------------

def test_sigterm_in_a_verb_is_an_interrupt(monkeypatch: pytest.MonkeyPatch,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    import hil.cli.robots

    seen: list[BaseException] = []

    def verb(args: argparse.Namespace) -> int:
        del args
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(30)  # the signal interrupts this
        except KeyboardInterrupt as err:  # what a verb does on Ctrl-C, it does here
            seen.append(err)
            raise
        return 0

    monkeypatch.setattr(hil.cli.robots, "cmd_list", verb)
    before = signal.getsignal(signal.SIGTERM)
    assert main(["robots", "list"]) == 128 + signal.SIGTERM
    assert capsys.readouterr().err == "fkdrl: interrupted (SIGTERM)\n"
    assert len(seen) == 1
    assert signal.getsignal(signal.SIGTERM) == before  # put back


@pytest.mark.timeout(300)
def test_fkdrl_train_learning_takes_sigterm_as_ctrl_c(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    out = tmp_path / "train"
    results = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        run = out / sig.name
        proc = subprocess.Popen(
            [sys.executable, "-m", "hil", "train", "--robot", "arm4", "--steps", "100000000",
             "--out", str(run), "--no-progress"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            deadline = time.monotonic() + 120
            while not (run / "config.json").exists():  # learning has begun
                assert proc.poll() is None, proc.communicate()
                assert time.monotonic() < deadline, "training did not start"
                time.sleep(0.05)
            time.sleep(1.0)
            proc.send_signal(sig)
            _, err = proc.communicate(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        results[sig.name] = (proc.returncode, err)
    # One line each: the stop, the checkpoint kept, and how to finish the run.
    for name, code in (("SIGINT", 130), ("SIGTERM", 143)):
        got, err = results[name]
        assert got == code, (name, err)
        assert re.fullmatch(rf"fkdrl: interrupted \({name}\): checkpoint saved at \d+ episodes, "
                            r"\d+ steps; the same command with --resume --whole-run finishes "
                            r"the run\n", err), err
