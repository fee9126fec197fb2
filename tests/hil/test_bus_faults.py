"""The bus under the mock's injected wire faults: errors are counted and retried, failures
are typed and name the servo, late replies are never taken for new ones, and nothing else
escapes."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from firmware_protocol.feetech import FEETECH_STS, FeetechStatus
from firmware_protocol.feetech_tables import Sts3215
from firmware_protocol.lx_tables import Lx16a
from hil.bus import BusConfig, open_bus
from hil.errors import (
    MalformedReplyError,
    MissingServoError,
    PortClosedError,
    PortOpenError,
    ServoBusError,
    ServoStatusError,
)
from hil.mock import FaultConfig, MockRobot
from policies.robot import load_robot

ARM4 = load_robot("arm4")
TICK = 2 * np.pi / 4096


def _loop(faults: FaultConfig, seed: int, n: int = 1000, protocol: str = "feetech"
          ) -> tuple[dict[str, int], dict[str, int], float]:
    with MockRobot(ARM4, protocol, faults=faults, seed=seed, realtime=False) as mock, \
            open_bus(mock.url, protocol, ARM4) as bus:
        worst = 0.0
        for _ in range(n):
            q = bus.read_joint_positions()
            worst = max(worst, float(np.abs(q - mock.joint_positions()).max()))
        return bus.stats.as_dict(), dict(mock.injected), worst


@pytest.mark.parametrize("protocol", ["feetech", "dynamixel"])
def test_corrupt_and_dropped_replies_are_counted_and_retried(protocol: str) -> None:
    stats, injected, worst = _loop(FaultConfig(corrupt=0.05, drop=0.02), seed=7,
                                   protocol=protocol)
    assert injected["corrupted"] > 100 and injected["dropped"] > 40  # 4 replies per read
    assert stats["failures"] == 0
    # Every attempt that lost a reply was counted as a timeout and retried once.
    assert stats["timeouts"] > 0
    assert stats["retries"] == stats["timeouts"]
    assert stats["transactions"] == 1000 + stats["retries"]
    broken = stats["checksum_errors"] + stats["length_errors"] + stats["malformed"]
    assert broken > 0
    # Every lost or broken reply cost its servo a retry, so no read went unverified.
    assert stats["timeouts"] >= (injected["dropped"] + broken) / 4
    # No broken frame was ever taken for data.
    assert worst < 2 * TICK


def test_fault_runs_are_deterministic_with_a_seed() -> None:
    faults = FaultConfig(corrupt=0.05, drop=0.02, garbage=0.03, encoder_noise=1.5)
    assert _loop(faults, seed=3, n=200) == _loop(faults, seed=3, n=200)
    assert _loop(faults, seed=3, n=200)[1] != _loop(faults, seed=4, n=200)[1]


def test_garbage_before_replies_is_skipped() -> None:
    stats, injected, worst = _loop(FaultConfig(garbage=0.2), seed=1, n=200)
    assert injected["garbage"] > 0
    assert stats["garbage_bytes"] > 0
    assert stats["failures"] == 0
    assert worst < 2 * TICK


def test_late_replies_are_survived() -> None:
    stats, injected, _ = _loop(FaultConfig(delay=0.05, delay_s=0.03), seed=2, n=300)
    assert injected["delayed"] > 0
    assert stats["failures"] == 0
    assert stats["timeouts"] > 0


def test_missing_servo_error_names_its_id() -> None:
    with MockRobot(ARM4, "feetech", faults=FaultConfig(missing=(3,)), realtime=False) as mock, \
            open_bus(mock.url, "feetech", ARM4) as bus:
        assert bus.ping(2) and not bus.ping(3)
        with pytest.raises(MissingServoError, match=r"servo id.* 3 ") as info:
            bus.read_joint_positions()
        assert info.value.servo_id == 3
        assert info.value.servo_ids == (3,)
        assert bus.stats.failures == 1
        assert bus.stats.retries == BusConfig().retries
        with pytest.raises(MissingServoError) as info2:
            bus.read_register(3, bus.profile.present_position)
        assert info2.value.servo_id == 3


def test_port_closed_mid_loop_raises_a_clean_typed_error() -> None:
    with MockRobot(ARM4, "feetech", realtime=True) as mock:
        bus = open_bus(mock.url, "feetech", ARM4)
        reads = 0
        started = threading.Event()

        def close_soon() -> None:
            started.wait(5)
            bus.close()

        closer = threading.Thread(target=close_soon)
        closer.start()
        with pytest.raises(PortClosedError):
            for _ in range(100_000):
                bus.read_joint_positions()
                reads += 1
                if reads == 20:
                    started.set()
        closer.join()
        assert reads >= 20
        with pytest.raises(PortClosedError):
            bus.write_joint_positions(ARM4.home_q)


def test_owned_mock_closes_with_its_port() -> None:
    bus = open_bus("simservo://arm4?protocol=feetech&realtime=0", "feetech", ARM4)
    robot = bus.transport.port.robot  # type: ignore[attr-defined]
    assert bus.read_joint_positions().shape == (4,)
    bus.close()
    assert robot.closed
    with pytest.raises(PortClosedError):
        bus.read_ticks()


def test_status_error_flags_raise_or_count() -> None:
    with MockRobot(ARM4, "feetech", realtime=False) as mock:
        mock.set_servo_error(2, FeetechStatus.OVERLOAD | FeetechStatus.OVERHEAT)
        with open_bus(mock.url, "feetech", ARM4) as bus:
            with pytest.raises(ServoStatusError, match=r"servo 2 .*OVERHEAT.*OVERLOAD") as info:
                bus.read_joint_positions()
            assert info.value.servo_id == 2
            assert FeetechStatus.OVERLOAD in info.value.flags
            health = bus.read_health()  # reports, never raises
            assert FeetechStatus.OVERLOAD in health[2].error
            assert int(health[1].error) == 0
        with open_bus(mock.url, "feetech", ARM4, config=BusConfig(status_errors="count")) as bus:
            assert bus.read_joint_positions().shape == (4,)
            assert bus.stats.status_errors == 1


def test_half_duplex_echo_is_recognised() -> None:
    with MockRobot(ARM4, "feetech", faults=FaultConfig(echo=True), realtime=False) as mock:
        with open_bus(mock.url, "feetech", ARM4, config=BusConfig(echo=True)) as bus:
            for _ in range(10):
                bus.read_joint_positions()
            bus.write_joint_positions(ARM4.home_q)
            assert bus.read_joint_positions().shape == (4,)
            assert bus.stats.echoes == 12
            assert bus.stats.errors == 0
        # Not told about the echo: the bus counts the foreign frame and carries on.
        with open_bus(mock.url, "feetech", ARM4) as bus:
            bus.read_joint_positions()
            assert bus.stats.wrong_ids == 1 and bus.stats.failures == 0


def test_bad_mock_url_option_is_a_port_open_error() -> None:
    with pytest.raises(PortOpenError, match="wobble"):
        open_bus("simservo://arm4?protocol=feetech&wobble=1", "feetech", ARM4)
    with pytest.raises(PortOpenError, match="no mock robot"):
        open_bus("simservo://@nosuchmock", "feetech", ARM4)


def test_every_failure_is_a_servo_bus_error() -> None:
    faults = FaultConfig(drop=0.6)
    with MockRobot(ARM4, "feetech", faults=faults, seed=5, realtime=False) as mock, \
            open_bus(mock.url, "feetech", ARM4, config=BusConfig(retries=1)) as bus:
        outcomes = {"ok": 0, "error": 0}
        for _ in range(100):
            try:
                bus.read_joint_positions()
                outcomes["ok"] += 1
            except ServoBusError:
                outcomes["error"] += 1
        assert outcomes["error"] > 0 and outcomes["ok"] > 0
        assert bus.stats.failures == outcomes["error"]


def test_robot_closed_under_an_attached_port_is_port_closed() -> None:
    mock = MockRobot(ARM4, "feetech", realtime=False)
    bus = open_bus(mock.url, "feetech", ARM4)
    assert bus.read_joint_positions().shape == (4,)
    mock.close()
    with pytest.raises(PortClosedError):
        bus.read_joint_positions()
    bus.close()


def _late_by(mock: MockRobot, seconds: float) -> None:
    """Let time pass until ``seconds`` before the next byte queued for the host is due."""
    due = mock.next_arrival()
    assert due is not None, "nothing is on its way"
    mock.sleep(due - mock.clock() - seconds)


def test_a_reply_given_up_on_is_waited_out_not_taken_for_the_next() -> None:
    with MockRobot(ARM4, "feetech", realtime=False) as mock, \
            open_bus(mock.url, "feetech", ARM4, config=BusConfig(retries=0)) as bus:
        mock.faults = FaultConfig(delay=1.0, delay_s=0.03)  # every reply long after its deadline
        with pytest.raises(MissingServoError):
            bus.read_ticks()
        # From now on the servos' answers are lost: all the next read could hear are the
        # four late replies to the first, due 2 ms after it starts.
        mock.faults = FaultConfig(drop=1.0)
        _late_by(mock, 0.002)
        with pytest.raises(MissingServoError):
            bus.read_ticks()
        assert bus.stats.drains == 1 and bus.stats.late_frames == 4
        assert bus.stats.failures == 2


def test_a_late_reply_of_another_size_is_dropped_not_decoded() -> None:
    with MockRobot(ARM4, "feetech", realtime=False, record_answers=True) as mock, \
            open_bus(mock.url, "feetech", ARM4, config=BusConfig(retries=0)) as bus:
        mock.faults = FaultConfig(delay=1.0, delay_s=0.03)
        with pytest.raises(MissingServoError):
            bus.read_health()
        # The position read's own replies come 5 ms late (in time), the health replies of
        # 8 data bytes 2 ms after it started: in the middle of it.
        mock.faults = FaultConfig(delay=1.0, delay_s=0.005)
        _late_by(mock, 0.002)
        mock.answers.clear()
        ticks = bus.read_ticks()
        answered = [FEETECH_STS.decode_status(a.frame).params for a in mock.answers]
        assert ticks.tolist() == [int.from_bytes(p, "little") for p in answered]
        assert bus.stats.late_frames == 4 and bus.stats.drains == 0  # no shape to confuse
        assert bus.stats.timeouts == 1  # the health read only


def test_lx_tells_late_replies_apart_by_their_command() -> None:
    with MockRobot(ARM4, "lx", realtime=False, record_answers=True) as mock, \
            open_bus(mock.url, "lx", ARM4, config=BusConfig(baudrate=115_200, retries=0)) as bus:
        mock.faults = FaultConfig(delay=1.0, delay_s=0.03)
        with pytest.raises(MissingServoError):
            bus.read_register(1, Lx16a.VOLTAGE)
        # A VIN_READ reply (7400 mV) is two bytes, like a position: only its command differs.
        mock.faults = FaultConfig(delay=1.0, delay_s=0.005)
        _late_by(mock, 0.002)
        mock.answers.clear()
        position = bus.read_register(1, Lx16a.PRESENT_POSITION)
        (answer,) = mock.answers
        assert position == int.from_bytes(answer.frame[5:7], "little", signed=True) != 7400
        assert bus.stats.late_frames == 1


def test_an_intact_reply_of_the_wrong_size_is_a_malformed_reply_error() -> None:
    # loop:// hands every request back. A Feetech host reads the frame of READ(servo 1,
    # address, 1 byte) as a status from servo 1 carrying two bytes (address and length):
    # intact, from the servo asked, and not the size asked for. It is never decoded.
    with open_bus("loop://", "feetech", ARM4, config=BusConfig(retries=2)) as bus:
        with pytest.raises(MalformedReplyError, match=r"servo\(s\) 1 did not fit") as info:
            bus.read_register(1, Sts3215.PRESENT_TEMPERATURE)
        assert info.value.servo_ids == (1,)
        assert bus.stats.mismatched == 3 and bus.stats.retries == 2 and bus.stats.failures == 1


def test_late_reply_time_must_fit_the_call_budget() -> None:
    with pytest.raises(ValueError, match=r"late_reply_s: expected a time shorter than call_budget_s \(0.25\)"):
        BusConfig(late_reply_s=0.3, call_budget_s=0.25)
