"""The SO-101 on the mock: six STS3215 servos on the line, the gripper's held at its opening
(its goal in every family's ticks)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.bus import BusConfig, open_bus
from hil.bus.profiles import held_goal_ticks, profile_for
from hil.mock import MockRobot
from policies.robot import load_robot

SO101 = load_robot("so101")
STS3215_MODEL_NUMBER = 777


def test_six_servos_answer_and_the_gripper_holds_its_opening() -> None:
    with MockRobot(SO101, realtime=False) as mock, \
            open_bus(mock.url, "feetech", SO101, config=BusConfig()) as bus:
        assert mock.ids == (1, 2, 3, 4, 5, 6)
        hits = bus.scan(range(0, 10))
        assert [(h.servo_id, h.model_number) for h in hits] == [
            (i, STS3215_MODEL_NUMBER) for i in range(1, 7)]
        (grip,) = SO101.held
        p = bus.profile
        ticks = bus.read_register(6, p.present_position)
        assert ticks == round(2048 + grip.angle * 4096 / (2 * math.pi))
        assert bus.read_register(6, p.torque_enable) == 1
        # the reach's joints move; the gripper stays where it is held
        q0 = bus.read_joint_positions()
        bus.write_joint_positions(q0 + 0.1)
        bus.transport.sleep(1.0)
        assert np.allclose(bus.read_joint_positions(), q0 + 0.1, atol=0.02)
        assert bus.read_register(6, p.present_position) == ticks
        # a goal written to the gripper is where it then stands, within its limits
        bus.write_register(6, p.goal_position, 2048 + 500)
        assert mock.held_angles()[0] == (500 * 2 * math.pi / 4096)
        bus.write_register(6, p.goal_position, 100)  # far below its lower limit
        assert mock.held_angles()[0] == round(grip.lower * 4096 / (2 * math.pi)) * 2 * math.pi / 4096
        bus.write_register(6, p.torque_enable, 0)
        assert not mock.held_torque()[0]


def test_held_goals_in_another_family_take_its_resolution_and_centre() -> None:
    assert held_goal_ticks(SO101, profile_for("feetech")) == {
        6: round(2048 + 0.17 * 4096 / (2 * math.pi))}
    lx = profile_for("lx")
    assert held_goal_ticks(SO101, lx) == {
        6: round(lx.zero_ticks + 0.17 * lx.ticks_per_rev / (2 * math.pi))}
    assert held_goal_ticks(load_robot("arm4"), lx) == {}


def test_lx_holds_a_held_servo_read_loaded_then_moved_at_the_hold_speed(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # The LX mock serves the joints' servos only: servo 6's side of the line is played here.
    from firmware_protocol.lx import LxCommand
    from hil.bus.core import HOLD_SPEED_RAD_S
    from hil.bus.lx import LxServoBus

    with MockRobot(SO101, "lx", realtime=False) as mock, \
            open_bus(mock.url, "lx", SO101, config=BusConfig()) as bus:
        assert isinstance(bus, LxServoBus)
        sent: list[tuple[int, LxCommand, tuple[int, ...]]] = []
        real = bus._command

        def command(servo_id: int, cmd: LxCommand, *values: int) -> tuple[int, ...]:
            if servo_id != 6:
                return real(servo_id, cmd, *values)
            sent.append((servo_id, cmd, values))
            return (800,) if cmd is LxCommand.POS_READ else ()

        monkeypatch.setattr(bus, "_command", command)
        bus.hold()
        lx = bus.profile
        goal = held_goal_ticks(SO101, lx)[6]
        ms = round(abs(goal - 800) * 2 * math.pi / lx.ticks_per_rev / HOLD_SPEED_RAD_S * 1000)
        assert sent == [(6, LxCommand.POS_READ, ()), (6, LxCommand.MOVE_TIME_WRITE, (800, 0)),
                        (6, LxCommand.LOAD_OR_UNLOAD_WRITE, (1,)),
                        (6, LxCommand.MOVE_TIME_WRITE, (goal, ms))]
        sent.clear()
        bus.set_torque(False)  # unloads the joints' servos and the held one
        assert sent == [(6, LxCommand.LOAD_OR_UNLOAD_WRITE, (0,))]
