"""A stop check (:meth:`hil.bus.ServoBus.stop_when`) ends a call's retries and back-off: on a
dead bus whose config allows long back-offs, the call ends within ``STOP_POLL_S`` of the
check turning true, not at the end of its budget; the first attempt of a call, the safe
stop's writes, always goes out.

Lock-step mock (simulated time): the clock readings below are the bus's own, exact."""

from __future__ import annotations

import pytest

from hil.bus import BusConfig, open_bus
from hil.bus.core import STOP_POLL_S
from hil.errors import MissingServoError
from hil.mock import FaultConfig, MockRobot
from policies.robot import load_robot

ARM4 = load_robot("arm4")
# The top of every range a bus config may state: a call may last 5 s, its back-offs
# 0.1 s, 1 s, 10 s (over the budget: the call fails before that one).
SLOW = BusConfig(retries=50, call_budget_s=5.0, backoff_s=0.1, backoff_factor=10.0)


@pytest.fixture
def dead() -> MockRobot:
    """A lock-stepped arm whose every reply is lost (an unplugged bus)."""
    with MockRobot(ARM4, "feetech", faults=FaultConfig(drop=1.0), realtime=False) as mock:
        yield mock


def test_without_a_check_the_call_runs_its_retries(dead: MockRobot) -> None:
    with open_bus(dead.url, "feetech", ARM4, config=SLOW) as bus:
        t0 = dead.clock()
        with pytest.raises(MissingServoError, match=r"after 3 attempt\(s\) \(feetech"):
            bus.read_ticks()
        assert bus.stats.transactions == 3 and bus.stats.retries == 2
        assert dead.clock() - t0 > 1.1  # both back-offs were slept


@pytest.mark.parametrize("at_s", [0.05, 0.5, 1.0])
def test_a_stop_ends_the_back_off_within_a_poll(dead: MockRobot, at_s: float) -> None:
    with open_bus(dead.url, "feetech", ARM4, config=SLOW) as bus:
        t0 = dead.clock()
        bus.stop_when(lambda: dead.clock() - t0 >= at_s)
        with pytest.raises(MissingServoError, match=r"retries cut short: stop requested"):
            bus.read_ticks()
        waited = dead.clock() - t0
        assert at_s <= waited <= at_s + STOP_POLL_S + 1e-9
        assert bus.stats.failures == 1
        # No attempt after the stop: the ones sent were sent before it.
        sent_before = 1 if at_s < 0.1 else 2
        assert bus.stats.transactions == sent_before
        assert bus.stats.retries == sent_before - 1  # the retry cut short was never made


def test_after_a_stop_a_call_makes_its_first_attempt_only(dead: MockRobot) -> None:
    with open_bus(dead.url, "feetech", ARM4, config=SLOW) as bus:
        bus.stop_when(lambda: True)
        t0 = dead.clock()
        with pytest.raises(MissingServoError, match=r"after 1 attempt\(s\) \(retries cut short"):
            bus.read_ticks()
        assert bus.stats.transactions == 1 and bus.stats.retries == 0
        assert dead.clock() - t0 < 0.1  # one reply timeout, no back-off
        # The safe stop's writes (sync writes, answered by nobody) still go out.
        bus.write_ticks([2048, 3072, 1024, 1820])
        bus.set_torque(False)
        assert bus.stats.transactions == 3
        assert not bus.ping(1, retries=True)
        assert bus.stats.transactions == 4  # one ping, not 1 + 50
        bus.stop_when(None)  # and without the check, retries as configured
        assert not bus.ping(1, retries=True)
        assert bus.stats.transactions == 4 + 51


def test_a_stop_changes_nothing_on_a_healthy_bus() -> None:
    with MockRobot(ARM4, "feetech", realtime=False) as mock, \
            open_bus(mock.url, "feetech", ARM4, config=SLOW) as bus:
        bus.stop_when(lambda: True)
        assert bus.read_ticks().shape == (4,)
        assert bus.stats.transactions == 1 and bus.stats.failures == 0
