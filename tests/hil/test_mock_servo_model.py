"""The mock's servos under ``worn``: the identified STS3215 model (policies.servo_model) runs
the position loops, its P register is the one the bus writes, and ``fkdrl bus setup`` and the
run metadata see that register. Lock-step, so the figures are the simulator's, not the clock's."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from hil.app.session import servo_gains
from hil.bus import BusConfig, ServoBus, open_bus
from hil.cli.bus_setup import setup_one
from hil.mock import FaultConfig, MockRobot
from policies.realism import Realism
from policies.robot import load_robot
from policies.servo_model import load_servo_params

ARM4 = load_robot("arm4")
SO101 = load_robot("so101")
STS = load_servo_params("sts3215")
STRETCHED = np.array([0.0, 0.05, 0.0, 0.0])
"""The shoulder carries the stretched arm: about 0.45 N m on it."""


@pytest.fixture
def make() -> Iterator[Any]:
    opened: list[tuple[MockRobot, ServoBus]] = []

    def _make(realism: Realism | str | None = "worn", **kw: Any) -> tuple[MockRobot, ServoBus]:
        mock = MockRobot(ARM4, "feetech", realtime=False, realism=realism, **kw)
        bus = open_bus(mock.url, "feetech", ARM4)
        opened.append((mock, bus))
        return mock, bus

    yield _make
    for mock, bus in opened:
        bus.close()
        mock.close()


def _sag_after_a_lift(bus: ServoBus, goal: np.ndarray) -> np.ndarray:
    """Goal minus reading (rad) after a slow lift into ``goal`` (against gravity)."""
    start = goal - np.array([0.0, 0.3, 0.0, 0.0])
    bus.write_joint_positions(start)
    bus.transport.sleep(1.0)
    for s in np.linspace(0.0, 1.0, 40):
        bus.write_joint_positions(start + (goal - start) * s)
        bus.transport.sleep(0.025)
    bus.transport.sleep(1.0)
    return goal - bus.read_joint_positions()


def test_worn_runs_the_servo_model_and_ideal_does_not(make: Any) -> None:
    worn, _ = make("worn")
    ideal, _ = make("ideal")
    assert worn.world.servo is not None and worn.world.servo.params == STS
    assert ideal.world.servo is None
    assert Realism.draw(ARM4, "worn-x2", 0).servo_model is None  # the hand loop, doubled


def test_the_factory_p_register_is_32_and_p_16_doubles_the_sag(make: Any) -> None:
    _, bus = make(Realism.draw(ARM4, "worn", 1).only("loop"))
    reg = bus.profile.table.P_COEFFICIENT
    assert bus.sync_read_register(reg) == {s.id: 32 for s in ARM4.servos}
    at_32 = _sag_after_a_lift(bus, STRETCHED)[1]
    bus.sync_write_register(reg, {s.id: 16 for s in ARM4.servos})
    at_16 = _sag_after_a_lift(bus, STRETCHED)[1]
    # About a degree per N m at P 32 (the bench: 2.4 deg per N m against gravity).
    assert math.radians(0.3) < at_32 < math.radians(2.5)
    assert at_16 == pytest.approx(2.0 * at_32, rel=0.3)


def test_p_changes_nothing_on_the_ideal_arm(make: Any) -> None:
    _, bus = make("ideal")
    reg = bus.profile.table.P_COEFFICIENT
    before = _sag_after_a_lift(bus, STRETCHED)
    bus.sync_write_register(reg, {s.id: 4 for s in ARM4.servos})
    np.testing.assert_allclose(_sag_after_a_lift(bus, STRETCHED), before, atol=2e-3)


def test_a_goal_moves_the_joint_only_after_the_servo_delay(make: Any) -> None:
    mock, bus = make(Realism.draw(ARM4, "worn", 1).only("loop"))
    bus.transport.sleep(0.5)
    q0 = mock.joint_positions()
    bus.write_joint_positions(ARM4.home_q + np.array([0.5, 0.0, 0.0, 0.0]))
    t0 = mock.clock()
    moved_at = None
    while mock.clock() - t0 < 0.3:
        bus.transport.sleep(0.005)
        if abs(mock.joint_positions()[0] - q0[0]) > math.radians(0.5):
            moved_at = mock.clock() - t0
            break
    assert moved_at is not None
    # The bench's 50-80 ms from goal write to 0.5 deg of motion.
    assert STS.delay_s < moved_at < 0.1


def test_the_load_register_reads_the_motor_torque(make: Any) -> None:
    mock, bus = make(Realism.draw(ARM4, "worn", 1).only("loop"))
    bus.write_joint_positions(STRETCHED)
    bus.transport.sleep(1.5)
    _, _, tau = mock.present()
    with mock.world_lock:
        load = mock.world.gravity_load()
    # At rest the motor holds the gravity load, to within its friction (which grows with the
    # torque the gears carry).
    assert tau[1] > 0.1
    assert abs(tau[1] - load[1]) <= STS.friction_on + STS.friction_load * abs(tau[1]) + 0.02


def test_bus_setup_writes_the_p_gain_and_the_run_metadata_reads_it() -> None:
    others = (2, 3, 4, 5, 6)
    with MockRobot(SO101, faults=FaultConfig(missing=others), realtime=False) as mock, \
            open_bus(mock.url, "feetech", SO101, config=BusConfig()) as bus:
        res = setup_one(bus, "gripper", 6, 1_000_000, list(range(9)), [1_000_000], p_gain=16)
        assert res.p_gain == 16
        assert bus.read_register(6, bus.profile.table.P_COEFFICIENT) == 16
    with MockRobot(SO101, realtime=False) as mock, \
            open_bus(mock.url, "feetech", SO101, config=BusConfig()) as bus:
        assert servo_gains(bus, SO101) == {s.joint: 32 for s in SO101.servos}
    with MockRobot(ARM4, "dynamixel", realtime=False) as mock, \
            open_bus(mock.url, "dynamixel", ARM4) as bus:
        assert servo_gains(bus, ARM4) is None


def test_bus_setup_cli_takes_a_p_gain(capsys: pytest.CaptureFixture[str]) -> None:
    from hil.cli import main

    with MockRobot(SO101, faults=FaultConfig(missing=(2, 3, 4, 5, 6)), realtime=False) as mock:
        assert main(["bus", "setup", "--robot", "so101", "--port", mock.url, "--protocol",
                     "feetech", "--joint", "wrist_roll", "--ids", "0-8", "--from-bauds",
                     "1000000", "--p-gain", "16"]) == 0
    assert "-> id 5 at 1000000 baud, P 16, EEPROM locked" in capsys.readouterr().out
    assert main(["bus", "setup", "--robot", "so101", "--port", "simservo://so101",
                 "--protocol", "feetech", "--joint", "wrist_roll", "--p-gain", "300"]) == 2
    assert "--p-gain takes 0-254" in capsys.readouterr().err


def test_loop_faults_run_worn_on_the_hand_loop_their_truth_says(make: Any) -> None:
    mock, _ = make("worn", faults=FaultConfig(backlash=12))
    assert mock.world.servo is None  # the servo model has no play to add to
    assert mock.truth.servos.backlash == pytest.approx((12 * 2 * math.pi / 4096,) * 4)
    limited, _ = make("worn", faults=FaultConfig(torque_limit=0.5))
    assert limited.world.servo is not None
    np.testing.assert_allclose(limited.world.servo.torque_limit, 0.5)
