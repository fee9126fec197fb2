"""The mock robot: servo faults, timing model, clocks, thread safety of its world."""

from __future__ import annotations

import contextlib
import threading
from collections import Counter

import numpy as np
import pytest

from firmware_protocol.feetech import FEETECH_STS
from firmware_protocol.packets import SyncRead
from hil.bus import BusConfig, open_bus
from hil.errors import ServoBusError
from hil.mock import FaultConfig, MockRobot
from policies.robot import load_robot

ARM4 = load_robot("arm4")
TICK = 2 * np.pi / 4096


def _bus(mock: MockRobot, **cfg: object):  # type: ignore[no-untyped-def]
    return open_bus(mock.url, mock.protocol_name, mock.model, config=BusConfig(**cfg))  # type: ignore[arg-type]


def test_zero_offset_error_shows_in_the_readings() -> None:
    offsets = (40, -25, 0, 12)
    with MockRobot(ARM4, faults=FaultConfig(zero_offset=offsets), realtime=False) as mock, \
            _bus(mock) as bus:
        q = bus.read_joint_positions()
        expected = mock.joint_positions() + np.array(offsets) * TICK
        np.testing.assert_allclose(q, expected, atol=1.5 * TICK)


def test_random_zero_offsets_are_seeded() -> None:
    with MockRobot(ARM4, faults=FaultConfig(zero_offset_max=30), seed=11, realtime=False) as a, \
            MockRobot(ARM4, faults=FaultConfig(zero_offset_max=30), seed=11, realtime=False) as b:
        assert a.zero_offset_ticks == b.zero_offset_ticks
        assert any(a.zero_offset_ticks)
        assert all(abs(v) <= 30 for v in a.zero_offset_ticks)


def test_encoder_noise_has_the_configured_spread() -> None:
    with MockRobot(ARM4, faults=FaultConfig(encoder_noise=3.0), seed=1, realtime=False) as mock, \
            _bus(mock) as bus:
        ticks = np.array([bus.read_ticks() for _ in range(300)])
        spread = ticks.std(axis=0)
        assert np.all(spread > 2.0) and np.all(spread < 4.0)


def test_stalled_servo_does_not_follow_its_goal() -> None:
    with MockRobot(ARM4, faults=FaultConfig(stall=(2,)), realtime=False) as mock, \
            _bus(mock) as bus:
        q0 = bus.read_joint_positions()
        goal = q0 + 0.2
        bus.write_joint_positions(goal)
        bus.transport.sleep(1.0)
        q = bus.read_joint_positions()
        assert abs(q[1] - q0[1]) < 0.02
        np.testing.assert_allclose(q[[0, 2, 3]], goal[[0, 2, 3]], atol=0.02)


def test_deadband_ignores_small_goal_changes() -> None:
    with MockRobot(ARM4, faults=FaultConfig(deadband=20), realtime=False) as mock, \
            _bus(mock) as bus:
        t0 = bus.read_ticks()
        bus.write_ticks(t0 + np.array([10, 0, 0, 0]))
        bus.transport.sleep(0.5)
        assert abs(int(bus.read_ticks()[0]) - int(t0[0])) <= 2
        bus.write_ticks(t0 + np.array([60, 0, 0, 0]))
        bus.transport.sleep(0.5)
        assert abs(int(bus.read_ticks()[0]) - int(t0[0] + 60)) <= 3


def test_gravity_sag_adds_tracking_error_under_load() -> None:
    def shoulder_error(sag: float) -> float:
        with MockRobot(ARM4, faults=FaultConfig(sag=sag), realtime=False) as mock, \
                _bus(mock) as bus:
            goal = np.array([0.0, 0.6, -0.3, 0.0])  # arm stretched out: load on the shoulder
            bus.write_joint_positions(goal)
            bus.transport.sleep(2.0)
            return float(abs(bus.read_joint_positions()[1] - goal[1]))

    assert shoulder_error(0.0) < 0.01
    assert shoulder_error(0.1) > 0.015


def test_torque_off_lets_the_arm_fall() -> None:
    with MockRobot(ARM4, realtime=False) as mock, _bus(mock) as bus:
        q0 = bus.read_joint_positions()
        bus.set_torque(False)
        bus.transport.sleep(1.0)
        assert np.abs(bus.read_joint_positions() - q0).max() > 0.05


def test_modelled_timing_of_a_sync_read_at_1_mbaud() -> None:
    with MockRobot(ARM4, realtime=False, baud=1_000_000) as mock, _bus(mock) as bus:
        t0 = mock.clock()
        bus.read_ticks()
        elapsed = mock.clock() - t0
        request = len(FEETECH_STS.sync_read(56, 2, [1, 2, 3, 4]))
        replies = 4 * (6 + 2)
        assert elapsed == pytest.approx((request + replies) * 10 / 1e6, rel=1e-6)


def test_realtime_read_returns_every_reply_once_the_last_is_due() -> None:
    with MockRobot(ARM4, realtime=True, baud=1_000_000) as mock:
        request = FEETECH_STS.sync_read(56, 2, [1, 2, 3, 4])
        replies = 4 * (6 + 2)
        t0 = mock.clock()
        mock.host_write(request)
        data = mock.host_read(replies, 0.05)  # one call for all four replies
        elapsed = mock.clock() - t0
        assert len(data) == replies
        assert elapsed >= (len(request) + replies) * 10 / 1e6  # never before they are due
        assert elapsed < 0.05


def test_timing_off_answers_at_once() -> None:
    with MockRobot(ARM4, realtime=False, timing=False) as mock, _bus(mock) as bus:
        t0 = mock.clock()
        bus.read_ticks()
        assert mock.clock() == t0


def test_lock_step_timeouts_cost_simulated_time_only() -> None:
    with MockRobot(ARM4, faults=FaultConfig(missing=(4,)), realtime=False) as mock, \
            _bus(mock, retries=3) as bus:
        t0 = mock.clock()
        assert not bus.ping(4)
        assert mock.clock() - t0 == pytest.approx(BusConfig().scan_timeout_s, rel=0.01)
        assert mock.world.sim_time == pytest.approx(mock.clock(), abs=mock.world.config.time_step)


def test_status_return_level_zero_silences_write_replies() -> None:
    with MockRobot(ARM4, realtime=False) as mock, _bus(mock) as bus:
        p = bus.profile
        bus.write_register(1, p.status_return_level, 0)
        quiet = BusConfig(replies_to_writes=False)
        with open_bus(mock.url, "feetech", ARM4, config=quiet) as bus2:
            bus2.write_register(1, p.goal_speed, 100)
            assert bus2.read_register(1, p.goal_speed) == 100
            assert bus2.stats.errors == 0


def test_changing_an_id_moves_the_servo() -> None:
    with MockRobot(ARM4, realtime=False) as mock, _bus(mock) as bus:
        bus.write_register(4, bus.profile.id, 9)
        assert not bus.ping(4) and bus.ping(9)
        assert mock.ids == (1, 2, 3, 9)


def test_world_can_be_read_from_another_thread_while_the_bus_runs() -> None:
    with MockRobot(ARM4, realtime=True) as mock, _bus(mock) as bus:
        errors: list[BaseException] = []
        stop = threading.Event()

        def reader() -> None:
            try:
                while not stop.is_set():
                    with mock.world_lock:
                        T = mock.world.tool_transform()
                    assert T.shape == (4, 4)
            except BaseException as err:  # pragma: no cover - reported below
                errors.append(err)

        t = threading.Thread(target=reader)
        t.start()
        for k in range(100):
            bus.write_joint_positions(ARM4.home_q + 0.1 * np.sin(k / 10))
            bus.read_joint_positions()
        stop.set()
        t.join()
        assert not errors
        assert mock.world.sim_time > 0


def test_realtime_clock_advances_the_physics() -> None:
    with MockRobot(ARM4, realtime=True) as mock, _bus(mock) as bus:
        goal = ARM4.home_q + np.array([0.3, 0.0, 0.0, 0.0])
        bus.write_joint_positions(goal)
        deadline = mock.clock() + 5.0
        while mock.clock() < deadline:
            if abs(bus.read_joint_positions()[0] - goal[0]) < 0.01:
                break
            bus.transport.sleep(0.02)
        assert abs(bus.read_joint_positions()[0] - goal[0]) < 0.01


def test_url_handler_options() -> None:
    url = "simservo://arm4?protocol=dynamixel&realtime=0&seed=3&drop=0.01&encoder_noise=1"
    with open_bus(url, "dynamixel", ARM4) as bus:
        robot = bus.transport.port.robot  # type: ignore[attr-defined]
        assert robot.protocol_name == "dynamixel" and not robot.realtime
        assert robot.faults.drop == 0.01 and robot.seed == 3
        assert bus.read_joint_positions().shape == (4,)


def test_fault_config_validates_and_parses() -> None:
    with pytest.raises(ValueError, match="drop"):
        FaultConfig(drop=1.5)
    f = FaultConfig.from_options({"missing": "2,3", "zero-offset": "1,2,3,4", "echo": "1"})
    assert f.missing == (2, 3) and f.zero_offset == (1, 2, 3, 4) and f.echo
    with pytest.raises(ValueError, match="zero_offset needs one value per joint"):
        MockRobot(ARM4, faults=FaultConfig(zero_offset=(1, 2)), realtime=False)


def test_recorded_answers_name_their_request_and_faults() -> None:
    faults = FaultConfig(drop=0.3, corrupt=0.3)
    with MockRobot(ARM4, "feetech", faults=faults, seed=2, realtime=False,
                   record_answers=True) as mock, \
            open_bus(mock.url, "feetech", ARM4, config=BusConfig(retries=0)) as bus:
        with contextlib.suppress(ServoBusError):
            bus.read_ticks()
        first = list(mock.answers)
        assert [a.servo_id for a in first] == list(mock.ids)
        assert all(a.request_no == 1 and isinstance(a.request, SyncRead) for a in first)
        # The frames are the servos' own, before the wire faults hit them.
        assert all(FEETECH_STS.decode_status(a.frame).servo_id == a.servo_id for a in first)
        mock.answers.clear()
        before = Counter(mock.injected)
        for _ in range(20):
            with contextlib.suppress(ServoBusError):
                bus.read_ticks()
        hit = Counter(name for a in mock.answers for name in a.faults)
        assert hit == Counter(mock.injected) - before
        assert hit["dropped"] > 0 and hit["corrupted"] > 0
        assert len(mock.answers) == 4 * (mock.requests - 1)
    with MockRobot(ARM4, "feetech", realtime=False) as mock, \
            open_bus(mock.url, "feetech", ARM4) as bus:
        bus.read_ticks()
        assert mock.answers == []  # recording is off by default
