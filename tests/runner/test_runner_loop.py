"""The runner against the in-process mock robot (lock-step, so faster than real time).

Policies here are the constant-output TEST FIXTURE of ``conftest.py``, aimed at a target that
its joint vector reaches; the shipped policies are exercised by the demo test.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from hil.bus import open_bus
from hil.mock import FaultConfig, MockRobot
from hil.recorder import RunRecorder
from hil.runner import (
    PolicyRunner,
    RunnerConfig,
    RunnerError,
    SafeStop,
    TargetRefused,
    run_session,
    summarize,
)
from hil.safety import SafetyError
from policies.episodes import STATUS_COMPLETE, STATUS_STOPPED, load_run
from policies.ik import solve_ik
from policies.onnx_policy import OnnxPolicy, PolicyLoadError
from policies.robot import load_robot
from policies.targets import target_pose_for_block
from policies.task import ReachTask

ARM4 = load_robot("arm4")
TASK = ReachTask(ARM4)
GOAL = target_pose_for_block(ARM4, np.array([0.17, 0.05]), 0.0)
Q_STAR = solve_ik(ARM4, GOAL, ARM4.home_q)


@pytest.fixture
def mock() -> Iterator[MockRobot]:
    robot = MockRobot(ARM4, "feetech", realtime=False)
    yield robot
    robot.close()


@pytest.fixture
def policy(constant_policy: Callable[..., Path]) -> OnnxPolicy:
    return OnnxPolicy.load(constant_policy(ARM4, Q_STAR), ARM4)


def _runner(mock: MockRobot, policy: OnnxPolicy, out: Path | None = None,
            **cfg: object) -> PolicyRunner:
    bus = open_bus(mock.url, "feetech", ARM4)
    rec = RunRecorder(out, ARM4.n_joints, {"test": True}) if out else None
    return PolicyRunner(bus, ARM4, policy, config=RunnerConfig(**cfg),  # type: ignore[arg-type]
                        recorder=rec, clock=mock.clock, sleep=mock.sleep)


def test_episode_reaches_target_and_is_recorded(mock: MockRobot, policy: OnnxPolicy,
                                                tmp_path: Path) -> None:
    runner = _runner(mock, policy, tmp_path / "run")
    runner.connect()
    assert not np.any(np.isnan(runner.q_measured))  # type: ignore[arg-type]
    runner.enable()
    out = run_session(runner, 2, target=GOAL)
    assert out.stop is None
    assert [r.success for r in out.results] == [True, True]
    assert all(r.steps == 1 and r.pos_error < 0.005 for r in out.results)
    # The simulator agrees with forward kinematics of the measured joints.
    runner.move_to(Q_STAR)
    with mock.world_lock:
        true_pose = mock.world.tool_pose()
    pos_true, _ = TASK.errors(true_pose, GOAL)
    assert pos_true < 0.005
    summary = summarize(out.results, runner)
    assert summary["success_rate"] == 1.0 and summary["loop"]["ticks"] > 10
    run = load_run(tmp_path / "run")
    assert [e.status for e in run.episodes] == [STATUS_COMPLETE, STATUS_COMPLETE]
    table = run.episodes[0].table()
    cols = table.to_pydict()
    assert sum(cols["step_end"]) == 1 and cols["success"][-1]
    assert cols["reward"][-1] > 10  # the success bonus eta
    # The ramp: commanded steps never exceed the filter's per-tick limit.
    cmd = np.array(cols["command"])
    assert np.all(np.abs(np.diff(cmd, axis=0)) <= runner.safety.step_limit + 1e-9)
    first_of_step = cols["step"].index(1)
    assert np.isfinite(cols["t_inference"][first_of_step])
    assert np.all(np.array(cols["ticks"]) >= 0)


def test_wire_faults_counted_and_episode_completes(policy: OnnxPolicy, tmp_path: Path) -> None:
    robot = MockRobot(ARM4, "feetech", realtime=False, seed=4,
                      faults=FaultConfig(corrupt=0.05, drop=0.02))
    try:
        runner = _runner(robot, policy, tmp_path / "run")
        runner.connect()
        runner.enable()
        out = run_session(runner, 2, target=GOAL)
        assert out.stop is None and all(r.success for r in out.results)
        stats = runner.bus.stats
        assert stats.retries > 0 and (stats.checksum_errors + stats.timeouts) > 0
        assert summarize(out.results, runner)["bus"]["retries"] == stats.retries
    finally:
        robot.close()


def test_consecutive_bus_failures_safe_stop_torque_off(mock: MockRobot, policy: OnnxPolicy,
                                                       tmp_path: Path) -> None:
    runner = _runner(mock, policy, tmp_path / "run", safe_stop="torque_off", max_bus_failures=3)
    runner.connect()
    runner.enable()

    def silence(i: int) -> None:
        if i == 1:  # the second episode: every reply lost from now on
            mock.faults = FaultConfig(drop=1.0)

    out = run_session(runner, 2, target=GOAL, before_episode=silence)
    assert out.stop is not None and "3 consecutive bus failures" in out.stop.cause
    assert runner.stops and runner.stops[0]["cause"] == out.stop.cause
    run = load_run(tmp_path / "run")
    assert [e.status for e in run.episodes] == [STATUS_COMPLETE, STATUS_STOPPED]
    assert run.episodes[1].partial and "consecutive" in run.episodes[1].meta["cause"]


def test_port_closed_mid_episode_stops_and_keeps_episode(policy: OnnxPolicy,
                                                         tmp_path: Path,
                                                         constant_policy: Callable[..., Path]
                                                         ) -> None:
    robot = MockRobot(ARM4, "feetech", realtime=True)
    try:
        bus = open_bus(robot.url, "feetech", ARM4)
        rec = RunRecorder(tmp_path / "run", ARM4.n_joints, {})
        runner = PolicyRunner(bus, ARM4, policy, recorder=rec, config=RunnerConfig(rate_hz=100))
        runner.connect()
        runner.enable()
        def close_mid_episode() -> None:  # from another thread, as a pulled cable would
            deadline = time.monotonic() + 10
            while runner._tick_in_run < 10 and time.monotonic() < deadline:
                time.sleep(0.002)
            bus.close()

        timer = threading.Thread(target=close_mid_episode)
        timer.start()
        with pytest.raises(SafeStop, match="port closed"):
            runner.run_episode(0, GOAL)
        timer.join()
    finally:
        robot.close()
    run = load_run(tmp_path / "run")
    (ep,) = run.episodes
    assert ep.status == STATUS_STOPPED and ep.partial
    assert ep.rows >= 10 and ep.table().num_rows == ep.rows
    assert "port closed" in ep.meta["cause"]
    assert run.meta["episodes"][0]["status"] == STATUS_STOPPED


def test_stop_request_is_a_safe_stop(mock: MockRobot, policy: OnnxPolicy) -> None:
    runner = _runner(mock, policy)
    runner.connect()
    runner.enable()
    runner.stop.request("SIGTERM received")
    with pytest.raises(SafeStop, match="SIGTERM received"):
        runner.run_episode(0, GOAL)
    assert runner.stops[-1]["action"] == "holding the measured pose"
    assert bool(np.all(mock.torque_enabled()))


def test_over_temperature_is_a_safe_stop(mock: MockRobot, policy: OnnxPolicy) -> None:
    # The mock's servos sit at ambient (30 degC) plus load: a 25 degC limit must trip.
    runner = _runner(mock, policy, max_temperature_c=25.0, health_every=5)
    with pytest.raises(SafeStop, match="degC"):
        runner.connect()


def test_unreachable_and_out_of_workspace_targets_refused(mock: MockRobot,
                                                          policy: OnnxPolicy) -> None:
    runner = _runner(mock, policy)
    runner.connect()
    runner.enable()
    far = target_pose_for_block(ARM4, np.array([0.40, 0.0]), 0.0)
    with pytest.raises(TargetRefused, match="outside the arm4 workspace"):
        runner.run_episode(0, far)
    high = GOAL.copy()
    high[2] = 0.35  # above the table inside the rectangle, but beyond the arm's reach
    with pytest.raises(TargetRefused, match="unreachable"):
        runner.run_episode(0, high)
    with pytest.raises(TargetRefused, match="finite"):
        runner.run_episode(0, np.full(6, np.nan))


def test_pose_outside_limits_refuses_torque(mock: MockRobot, policy: OnnxPolicy) -> None:
    q = ARM4.home_q.copy()
    q[0] = np.radians(165.0)  # base yaw limit is 150 degrees
    mock.reset_joints(q)
    runner = _runner(mock, policy)
    with pytest.raises(SafetyError, match="base_yaw"):
        runner.connect()
    with pytest.raises(RunnerError):
        runner.run_episode(0, GOAL)


def test_mismatching_policy_refused(constant_policy: Callable[..., Path]) -> None:
    arm7 = load_robot("arm7")
    path = constant_policy(arm7, arm7.home_q, name="arm7.onnx")
    with pytest.raises(PolicyLoadError, match="arm7"):
        OnnxPolicy.load(path, ARM4)
    wrong_hash = constant_policy(ARM4, Q_STAR, name="hash.onnx", robot_sha256="0" * 64)
    with pytest.raises(PolicyLoadError, match="different"):
        OnnxPolicy.load(wrong_hash, ARM4)


def test_realtime_loop_timing(policy: OnnxPolicy) -> None:
    robot = MockRobot(ARM4, "feetech", realtime=True)
    try:
        bus = open_bus(robot.url, "feetech", ARM4)
        runner = PolicyRunner(bus, ARM4, policy, config=RunnerConfig(rate_hz=50))
        runner.connect()
        runner.enable()
        t0 = time.monotonic()
        res = runner.run_episode(0, GOAL)
        assert res.success
        stats = runner.loop_stats()
        assert stats["ticks"] >= 5 and stats["requested_hz"] == 50
        assert time.monotonic() - t0 >= (stats["ticks"] - 1) / 50 * 0.9  # paced, not free-running
    finally:
        robot.close()


def test_servo_overheat_flag_is_a_safe_stop(mock: MockRobot, policy: OnnxPolicy,
                                            tmp_path: Path) -> None:
    from firmware_protocol.feetech import FeetechStatus

    runner = _runner(mock, policy, tmp_path / "run", safe_stop="torque_off")
    runner.connect()
    runner.enable()

    def overheat(i: int) -> None:
        if i == 1:
            mock.set_servo_error(3, int(FeetechStatus.OVERHEAT))

    out = run_session(runner, 2, target=GOAL, before_episode=overheat)
    assert out.stop is not None and "servo 3 reports OVERHEAT" in out.stop.cause
    assert out.stop.action == "torque off" and not np.any(mock.torque_enabled())
    run = load_run(tmp_path / "run")
    assert run.episodes[-1].status == STATUS_STOPPED
    assert "OVERHEAT" in run.episodes[-1].meta["cause"]


def test_a_stop_before_enable_leaves_torque_off(mock: MockRobot, policy: OnnxPolicy) -> None:
    """A Ctrl-C between connect and enable is a safe stop with torque never switched on, not
    an arm that powers up and runs its first tick first."""
    runner = _runner(mock, policy)
    runner.bus.set_torque(False)
    runner.connect()
    runner.stop.request("SIGINT received")
    with pytest.raises(SafeStop, match="SIGINT"):
        runner.enable()
    assert not runner.enabled
    assert not mock.torque_enabled().any()


def test_stop_on_signals_sets_the_event_and_restores_handlers() -> None:
    import os
    import signal

    from hil.runner import StopRequest, stop_on_signals

    before = signal.getsignal(signal.SIGTERM)
    stop = StopRequest()
    with stop_on_signals(stop):
        os.kill(os.getpid(), signal.SIGTERM)
        deadline = time.monotonic() + 5
        while not stop.is_set() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert stop.is_set() and stop.reason == "SIGTERM received"
    assert signal.getsignal(signal.SIGTERM) == before


def test_frozen_camera_is_refused(mock: MockRobot, policy: OnnxPolicy) -> None:
    from hil.camera import CallableSource, ThreadedCamera

    calls = {"n": 0}

    def frozen() -> np.ndarray | None:
        calls["n"] += 1
        return np.zeros((4, 4, 3), np.uint8) if calls["n"] == 1 else None

    with ThreadedCamera(CallableSource(frozen), fps=50) as cam:
        runner = _runner(mock, policy)
        runner.camera, runner.locator = cam, lambda image: None
        time.sleep(0.1)
        with pytest.raises(RunnerError, match="no new frame"):
            runner.locate_target(after=time.monotonic(), timeout=0.3)
        assert runner.faults["stale_frame"] == 1


def test_the_closed_loop_correction_reaches_a_target_the_policy_misses(
        mock: MockRobot, constant_policy: Callable[..., Path]) -> None:
    """A policy whose command misses the target (a one-shot map on a worn arm repeats it):
    without a correction every step lands where the first did; with ``correction="dls"``
    the runner moves the command by what the readings show is left, and the episode
    succeeds within a few steps."""
    off = np.clip(Q_STAR + np.array([0.06, -0.06, 0.05, 0.04]), ARM4.lower, ARM4.upper)
    assert TASK.distance(TASK.tool_pose(off), GOAL) > 1.5 * TASK.config.eps
    missing = OnnxPolicy.load(constant_policy(ARM4, off, name="off.onnx"), ARM4)
    results = {}
    for correction in ("none", "dls"):
        runner = _runner(mock, missing, max_steps=5, correction=correction)
        runner.connect()
        runner.enable()
        results[correction] = run_session(runner, 1, target=GOAL).results[0]
        runner.go_home()
    assert not results["none"].success and results["none"].steps == 5
    assert "corrected_steps" not in results["none"].extra
    won = results["dls"]
    assert won.success and won.steps <= 3 and won.pos_error < 0.004
    assert won.extra["corrected_steps"] == {"camera": 0, "carried": 0, "fk": won.steps - 1}
