"""The runner and the servos the reach does not move: on enable the SO-101's gripper goes to
its set opening, gently, with torque on; a torque-off stop leaves it limp with the joints.
Policies are the constant-output TEST FIXTURE of ``conftest.py``."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from hil.bus import BusConfig, open_bus
from hil.bus.core import HOLD_SPEED_RAD_S
from hil.mock import MockRobot
from hil.runner import PolicyRunner
from policies.onnx_policy import OnnxPolicy
from policies.robot import load_robot

SO101 = load_robot("so101")



def test_the_runner_holds_the_gripper_and_a_torque_off_releases_it(
        constant_policy: Callable[..., Path]) -> None:
    (grip,) = SO101.held
    set_ticks = round(2048 + grip.angle * 4096 / (2 * math.pi))
    with MockRobot(SO101, realtime=False) as mock, \
            open_bus(mock.url, "feetech", SO101, config=BusConfig()) as bus:
        p = bus.profile
        # Left wide open and limp, as after a hand-guided session.
        bus.write_register(6, p.goal_position, 2048 + 1000)
        bus.set_torque(False)
        assert not mock.held_torque()[0] and not np.any(mock.torque_enabled())
        assert mock.held_angles()[0] == pytest.approx(1000 * 2 * math.pi / 4096)

        policy = OnnxPolicy.load(constant_policy(SO101, SO101.home_q), SO101)
        runner = PolicyRunner(bus, SO101, policy, clock=mock.clock, sleep=mock.sleep)
        runner.connect()
        assert not mock.held_torque()[0]  # connect touches no torque
        runner.enable()
        assert mock.held_torque()[0] and bool(np.all(mock.torque_enabled()))
        assert bus.read_register(6, p.present_position) == set_ticks
        assert bus.read_register(6, p.goal_speed) == round(HOLD_SPEED_RAD_S / p.speed_unit_rad_s)

        runner.close(torque_off=True)
        assert not mock.held_torque()[0] and not np.any(mock.torque_enabled())
