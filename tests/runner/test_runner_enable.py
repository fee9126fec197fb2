"""Torque-on: the first goal is where the servos stand, and any move from there keeps the
filter's speed limit, even when the servo map is wrong (lock-step mock, speeds read from the
simulated world). Policies are the constant-output TEST FIXTURE of ``conftest.py``."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from hil.bus import open_bus
from hil.mock import MockRobot
from hil.runner import PolicyRunner, RunnerConfig
from hil.safety import SafetyConfig, SafetyError
from policies.onnx_policy import OnnxPolicy
from policies.robot import load_robot

ARM4 = load_robot("arm4")
WRIST = ARM4.joint_names.index("wrist")
WINDOW_S = 0.05
"""Speeds are displacements over this window: within one servo tick the simulated servo
sprints to its new goal at its own top speed and waits, so instantaneous speeds say nothing
about the commanded rate."""


def _trace_world(mock: MockRobot, monkeypatch: pytest.MonkeyPatch) -> list[tuple[float, np.ndarray]]:
    """Joint angles of the simulated arm after every physics step."""
    samples: list[tuple[float, np.ndarray]] = []
    world = mock.world
    step = world.step

    def traced(n: int = 1) -> None:
        step(n)
        samples.append((world.sim_time, world.joint_state()[0]))

    monkeypatch.setattr(world, "step", traced)
    return samples


def _max_speed(samples: list[tuple[float, np.ndarray]]) -> np.ndarray:
    """Largest displacement over any ``WINDOW_S`` window, per joint, as rad/s."""
    t = np.array([s[0] for s in samples])
    q = np.array([s[1] for s in samples])
    k = round(WINDOW_S / float(np.median(np.diff(t))))
    return np.abs(q[k:] - q[:-k]).max(axis=0) / (t[k] - t[0])  # type: ignore[no-any-return]


@pytest.mark.parametrize("margin", [0.0, 0.6], ids=["no-margin", "margin-0.6"])
def test_torque_on_with_a_flipped_servo_keeps_the_speed_limit(
        margin: float, monkeypatch: pytest.MonkeyPatch,
        constant_policy: Callable[..., Path]) -> None:
    # The wrist servo is mounted the other way round from what the robot file says: the
    # runner measures +1.5 rad where the wrist stands at -1.5 rad.
    true_map = list(ARM4.servos)
    true_map[WRIST] = replace(true_map[WRIST], direction=-true_map[WRIST].direction)
    mock = MockRobot(ARM4, "feetech", realtime=False, servo_map=true_map)
    try:
        q_true = ARM4.home_q.copy()
        q_true[WRIST] = -1.5
        mock.reset_joints(q_true)
        samples = _trace_world(mock, monkeypatch)
        bus = open_bus(mock.url, "feetech", ARM4)
        policy = OnnxPolicy.load(constant_policy(ARM4, ARM4.home_q), ARM4)
        runner = PolicyRunner(bus, ARM4, policy, config=RunnerConfig(rate_hz=100),
                              safety=SafetyConfig(limit_margin=margin),
                              clock=mock.clock, sleep=mock.sleep)
        runner.connect()
        assert runner.q_measured is not None
        assert runner.q_measured[WRIST] == pytest.approx(1.5, abs=0.01)  # wrong, as the map is
        runner.enable()
        assert bool(np.all(mock.torque_enabled()))
        # Hold for half a second: whatever the enable wrote must have played out by then.
        for _ in range(50):
            runner._tick(runner.q_command, np.zeros(6), None, 0, 0, {})  # type: ignore[arg-type]
        limit = runner.safety.step_limit / runner.dt
        speed = _max_speed(samples)
        assert np.all(speed <= limit * 1.05), (speed, limit)
        q_now = mock.joint_positions()
        if margin:
            # Inside the margined limits, reached by a ramp, not a jump.
            assert runner.q_command is not None
            assert runner.q_command[WRIST] == pytest.approx(runner.safety.upper[WRIST])
            assert q_now[WRIST] == pytest.approx(-runner.safety.upper[WRIST], abs=0.01)
            assert speed[WRIST] > 0.5 * limit[WRIST]  # it did move, at about the limit
        else:
            assert q_now[WRIST] == pytest.approx(q_true[WRIST], abs=0.01)  # the wrist stayed
    finally:
        mock.close()


def test_enable_refuses_a_pose_outside_the_limits_before_torque_on(
        constant_policy: Callable[..., Path]) -> None:
    mock = MockRobot(ARM4, "feetech", realtime=False, torque_on=False)
    try:
        bus = open_bus(mock.url, "feetech", ARM4)
        policy = OnnxPolicy.load(constant_policy(ARM4, ARM4.home_q), ARM4)
        runner = PolicyRunner(bus, ARM4, policy, clock=mock.clock, sleep=mock.sleep)
        runner.connect()
        q = ARM4.home_q.copy()
        q[0] = np.radians(165.0)  # moved by hand after connect: enable reads again
        mock.reset_joints(q)
        with pytest.raises(SafetyError, match="base_yaw"):
            runner.enable()
        assert not np.any(mock.torque_enabled())
    finally:
        mock.close()
