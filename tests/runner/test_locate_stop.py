"""A stop request honoured while the runner waits for a camera frame to locate the block
(:meth:`hil.runner.PolicyRunner.locate_target`, up to 10 s): the wait ends within a control
period and takes the safe-stop path, as a stop mid bus call does."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from hil.bus import open_bus
from hil.camera import CallableSource, ThreadedCamera
from hil.mock import MockRobot
from hil.runner import PolicyRunner, RunnerConfig, SafeStop, run_session
from policies.ik import solve_ik
from policies.onnx_policy import OnnxPolicy
from policies.robot import load_robot
from policies.targets import target_pose_for_block

ARM4 = load_robot("arm4")
GOAL = target_pose_for_block(ARM4, np.array([0.17, 0.05]), 0.0)
Q_STAR = solve_ik(ARM4, GOAL, ARM4.home_q)
PROMPT_S = 1.0
"""How soon a stop must end the wait: generous for a loaded machine; the wait itself polls
every control period (10 ms at 100 Hz)."""


@pytest.fixture
def mock() -> Iterator[MockRobot]:
    with MockRobot(ARM4, "feetech", realtime=False) as robot:
        yield robot


@pytest.fixture
def policy(constant_policy: Callable[..., Path]) -> OnnxPolicy:
    return OnnxPolicy.load(constant_policy(ARM4, Q_STAR), ARM4)


@pytest.fixture
def blind() -> Iterator[ThreadedCamera]:
    """A camera that delivers nothing (every capture dropped), as one unplugged mid-run."""
    def nothing() -> None:
        time.sleep(0.01)
        return None

    with ThreadedCamera(CallableSource(nothing), fps=50) as cam:  # type: ignore[arg-type]
        yield cam


def _runner(mock: MockRobot, policy: OnnxPolicy, cam: ThreadedCamera) -> PolicyRunner:
    bus = open_bus(mock.url, "feetech", ARM4)
    runner = PolicyRunner(bus, ARM4, policy, config=RunnerConfig(), clock=mock.clock,
                          sleep=mock.sleep)
    runner.camera, runner.locator = cam, lambda image: None  # type: ignore[assignment]
    return runner


def _stop_later(runner: PolicyRunner, delay: float) -> list[float]:
    at: list[float] = []

    def later() -> None:
        time.sleep(delay)
        at.append(time.monotonic())
        runner.stop.request("SIGTERM received")

    threading.Thread(target=later, daemon=True).start()
    return at


def test_a_stop_during_the_frame_wait_is_a_safe_stop_at_once(
        mock: MockRobot, policy: OnnxPolicy, blind: ThreadedCamera) -> None:
    runner = _runner(mock, policy, blind)
    runner.connect()
    runner.enable()
    at = _stop_later(runner, 0.2)
    with pytest.raises(SafeStop, match="SIGTERM received") as stop:
        runner.locate_target(timeout=10.0)
    ended = time.monotonic()
    assert at and ended - at[0] < PROMPT_S
    assert stop.value.action == "holding the measured pose"
    assert [s["cause"] for s in runner.stops] == ["SIGTERM received"]


def test_a_stop_already_requested_never_waits(mock: MockRobot, policy: OnnxPolicy,
                                             blind: ThreadedCamera) -> None:
    runner = _runner(mock, policy, blind)
    runner.stop.request("SIGINT received")
    t0 = time.monotonic()
    with pytest.raises(SafeStop, match="SIGINT received"):
        runner.locate_target(timeout=10.0)
    assert time.monotonic() - t0 < PROMPT_S


def test_the_session_ends_on_the_stop_with_one_safe_stop(
        mock: MockRobot, policy: OnnxPolicy, blind: ThreadedCamera) -> None:
    """run_session's camera path passes the runner's SafeStop on as the session's stop (one
    safe stop, its cause the request's), not as a camera failure stopped a second time."""
    runner = _runner(mock, policy, blind)
    runner.connect()
    runner.enable()
    at = _stop_later(runner, 0.2)
    out = run_session(runner, 3)
    assert at and time.monotonic() - at[0] < PROMPT_S
    assert out.stop is not None and out.stop.cause == "SIGTERM received"
    assert out.results == [] and [s["cause"] for s in runner.stops] == ["SIGTERM received"]


def test_without_a_stop_the_wait_still_times_out(mock: MockRobot, policy: OnnxPolicy,
                                                 blind: ThreadedCamera) -> None:
    from hil.runner import RunnerError

    runner = _runner(mock, policy, blind)
    t0 = time.monotonic()
    with pytest.raises(RunnerError, match=r"no new frame within 0\.3 s"):
        runner.locate_target(timeout=0.3)
    assert 0.3 <= time.monotonic() - t0 < 0.3 + PROMPT_S
    assert runner.faults["stale_frame"] == 1


def test_a_stopped_camera_is_a_camera_failure_not_a_spin(mock: MockRobot,
                                                         policy: OnnxPolicy) -> None:
    from hil.runner import RunnerError

    cam = ThreadedCamera(CallableSource(lambda: None), fps=50).start()  # type: ignore[arg-type]
    cam.stop()
    runner = _runner(mock, policy, cam)
    t0 = time.monotonic()
    with pytest.raises(RunnerError, match=r"camera failed: .*stopped"):
        runner.locate_target(timeout=5.0)
    assert time.monotonic() - t0 < PROMPT_S
