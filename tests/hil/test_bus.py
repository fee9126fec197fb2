"""One bus test class, run against the mock robot for every protocol variant (lock-stepped,
so simulated seconds cost no wall time) and against real servos with ``--hil-port``.

Hardware, through the package's pytest plugin (:mod:`hil.pytest_plugin`)::

    pytest tests/hil/test_bus.py -m hardware --hil-port /dev/ttyUSB0 --hil-protocol feetech

(``HIL_PORT``, ``HIL_PROTOCOL`` and ``HIL_BAUD`` work as the options' defaults; ``HIL_ROBOT``
names the arm, default arm4, arm7 for dynamixel). The pty of ``fkdrl mock serve`` stands in for
the arm: ``--hil-port /dev/pts/N``. The hardware run moves the arm by small steps around where
it stands.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest

from hil.bus import PROTOCOLS, BusConfig, ServoBus, open_bus
from hil.errors import PortClosedError, ServoBusError
from hil.mock import MockRobot
from hil.pytest_plugin import RobotSpec
from policies.robot import RobotModel, load_robot

ROBOT_FOR = {"feetech": "arm4", "scs": "arm4", "dynamixel": "arm7", "lx": "arm4"}


@dataclass
class Rig:
    bus: ServoBus
    model: RobotModel
    mock: MockRobot | None

    def wait(self, seconds: float) -> None:
        """Let time pass on the bus's clock (simulated for the lock-stepped mock)."""
        self.bus.transport.sleep(seconds)


BACKENDS = [pytest.param(p, id=f"mock-{p}") for p in PROTOCOLS] + [
    pytest.param("hardware", id="hardware", marks=pytest.mark.hardware)
]


@pytest.fixture
def fkdrl_robot_spec(request: pytest.FixtureRequest) -> RobotSpec:
    """The arm on the real bus (the plugin's ``fkdrl_bus`` opens it): ``HIL_ROBOT``, else the
    usual robot of ``--hil-protocol``'s family."""
    protocol = request.config.getoption("--hil-protocol") or "feetech"
    return RobotSpec(os.environ.get("HIL_ROBOT") or ROBOT_FOR.get(protocol, "arm4"))


@pytest.fixture(params=BACKENDS)
def rig(request: pytest.FixtureRequest) -> Iterator[Rig]:
    if request.param == "hardware":
        yield Rig(request.getfixturevalue("fkdrl_bus"), request.getfixturevalue("fkdrl_model"),
                  None)
        return
    protocol = request.param
    model = load_robot(ROBOT_FOR[protocol])
    baud = 115_200 if protocol == "lx" else 1_000_000
    with MockRobot(model, protocol, realtime=False, baud=baud) as mock, \
            open_bus(mock.url, protocol, model, config=BusConfig(baudrate=baud)) as bus:
        yield Rig(bus, model, mock)


class TestServoBus:
    def test_ping_every_servo(self, rig: Rig) -> None:
        for sid in rig.bus.ids:
            assert rig.bus.ping(sid), f"servo {sid} did not answer"

    def test_ping_absent_id_is_false(self, rig: Rig) -> None:
        assert not rig.bus.ping(200)

    def test_scan_finds_every_servo(self, rig: Rig) -> None:
        hits = rig.bus.scan(range(0, max(rig.bus.ids) + 3))
        assert [h.servo_id for h in hits] == sorted(rig.bus.ids)
        assert {h.baudrate for h in hits} == {rig.bus.transport.baudrate}

    def test_read_joint_positions(self, rig: Rig) -> None:
        q = rig.bus.read_joint_positions()
        assert q.shape == (rig.model.n_joints,)
        assert q.dtype == np.float64
        assert np.all(q >= rig.model.lower - 0.05) and np.all(q <= rig.model.upper + 0.05)
        if rig.mock is not None:
            tick = 2 * np.pi / np.array([s.ticks_per_rev for s in rig.bus.servo_map])
            np.testing.assert_allclose(q, rig.mock.joint_positions(), atol=float(tick.max()) * 1.5)

    def test_read_ticks_match_register_reads(self, rig: Rig) -> None:
        ticks = rig.bus.read_ticks()
        assert ticks.dtype == np.int64
        first = rig.bus.ids[0]
        single = rig.bus.read_register(first, rig.bus.profile.present_position)
        assert abs(int(single) - int(ticks[0])) <= 3

    def test_write_goal_and_arrive(self, rig: Rig) -> None:
        q0 = rig.bus.read_joint_positions()
        goal = np.clip(q0 + 0.15, rig.model.lower, rig.model.upper)
        rig.bus.set_torque(True)
        rig.bus.write_joint_positions(goal, move_time=0.5)
        rig.wait(1.5)
        q = rig.bus.read_joint_positions()
        np.testing.assert_allclose(q, goal, atol=0.03)
        if rig.mock is not None:
            np.testing.assert_allclose(rig.mock.joint_positions(), goal, atol=0.03)

    def test_move_time_sets_pace(self, rig: Rig) -> None:
        q0 = rig.bus.read_joint_positions()
        goal = np.clip(q0 + 0.3, rig.model.lower, rig.model.upper)
        rig.bus.write_joint_positions(goal, move_time=1.0)
        rig.wait(0.4)
        mid = rig.bus.read_joint_positions()
        # Still on the way (not at the maximum speed), and moving toward the goal.
        moved = np.abs(mid - q0)
        total = np.abs(goal - q0)
        big = total > 0.1
        assert np.all(moved[big] < 0.85 * total[big])
        assert np.all(np.abs(goal - mid)[big] < total[big])
        rig.wait(1.5)
        np.testing.assert_allclose(rig.bus.read_joint_positions(), goal, atol=0.03)

    def test_torque_off_and_on(self, rig: Rig) -> None:
        if rig.mock is None and not os.environ.get("HIL_ALLOW_LIMP"):
            pytest.skip("a real arm falls with torque off: set HIL_ALLOW_LIMP=1 to run")
        rig.bus.set_torque(False)
        if rig.mock is not None:
            assert not rig.mock.torque_enabled().any()
        rig.bus.set_torque(True)
        if rig.mock is not None:
            assert rig.mock.torque_enabled().all()

    def test_read_health(self, rig: Rig) -> None:
        health = rig.bus.read_health()
        assert sorted(health) == sorted(rig.bus.ids)
        for h in health.values():
            assert 4.0 < h.voltage_v < 15.0
            assert 0.0 < h.temperature_c < 80.0
            assert np.isnan(h.load) or -1.0 <= h.load <= 1.0  # LX servos sense no load
            assert int(h.error) == 0

    def test_clean_line_counts_no_errors(self, rig: Rig) -> None:
        for _ in range(20):
            rig.bus.read_joint_positions()
        s = rig.bus.stats
        assert s.errors == 0 and s.retries == 0 and s.failures == 0
        assert s.transactions >= 20

    def test_closed_bus_raises_typed_error(self, rig: Rig) -> None:
        rig.bus.close()
        with pytest.raises(PortClosedError):
            rig.bus.read_joint_positions()
        with pytest.raises(ServoBusError):
            rig.bus.write_joint_positions(rig.model.home_q)


@pytest.mark.parametrize("protocol", ["feetech", "dynamixel"])
def test_sync_read_is_one_transaction(protocol: str) -> None:
    model = load_robot("arm4")
    with MockRobot(model, protocol, realtime=False) as mock, \
            open_bus(mock.url, protocol, model) as bus:
        bus.read_joint_positions()
        bus.write_joint_positions(model.home_q)
        assert bus.stats.transactions == 2
        assert mock.requests == 2


def test_scs_speaks_the_scs_table() -> None:
    """SCS0009 servos: the Scs control table, big-endian words, 1024 steps over 300 degrees
    that do not wrap, and a robot file's STS servo map adapted to them."""
    from firmware_protocol.feetech_tables import Scs

    model = load_robot("arm4")
    with MockRobot(model, "scs", realtime=False) as mock, \
            open_bus(mock.url, "scs", model) as bus:
        assert bus.profile.table is Scs
        assert [(s.family, s.model, s.zero_ticks) for s in bus.servo_map] == [("scs", "scs0009", 512)] * 4
        assert bus.read_register(1, Scs.MODEL_NUMBER) == 1284
        ticks = bus.read_ticks()
        assert np.all((ticks >= 0) & (ticks <= 1023))
        raw = mock.chain.by_id(1).regs.read(Scs.PRESENT_POSITION.address, 2)  # type: ignore[union-attr]
        assert raw == int(ticks[0]).to_bytes(2, "big")
        # 300 degrees over 1024 steps: a quarter turn is 307 steps from the zero.
        q = bus.read_joint_positions()
        assert q[1] == pytest.approx(np.pi / 2, abs=300 / 1024 * np.pi / 180)
        assert int(ticks[1]) - 512 == pytest.approx(1024 * 90 / 300, abs=1)
        # Goals past the 300 degree range are clipped, not wrapped.
        goal = bus.joint_map.ticks_from_radians([np.pi, 0.0, 0.0, -np.pi])
        assert (int(goal[0]), int(goal[3])) == (1023, 0)


def test_unknown_protocol_is_refused_before_opening() -> None:
    with pytest.raises(ValueError, match="unknown protocol"):
        open_bus("simservo://arm4", "herkulex", load_robot("arm4"))


def test_servo_map_override_moves_the_zero() -> None:
    model = load_robot("arm4")
    spec = model.servos[0]
    shifted = type(spec)(spec.joint, spec.id, spec.family, spec.model, spec.ticks_per_rev,
                         spec.direction, spec.zero_ticks + 512)
    with MockRobot(model, "feetech", realtime=False) as mock, \
            open_bus(mock.url, "feetech", model, servo_map=[shifted]) as bus:
        q = bus.read_joint_positions()
        truth = mock.joint_positions()
        assert q[0] == pytest.approx(truth[0] - 512 * 2 * np.pi / 4096, abs=2e-3)
        np.testing.assert_allclose(q[1:], truth[1:], atol=2e-3)


def test_wrong_baud_rate_finds_nothing_then_scan_finds_the_right_one() -> None:
    model = load_robot("arm4")
    with MockRobot(model, "feetech", realtime=False, baud=500_000) as mock, \
            open_bus(mock.url, "feetech", model) as bus:
        assert not bus.ping(1)
        hits = bus.scan(range(1, 6), bauds=[1_000_000, 500_000])
        assert [(h.servo_id, h.baudrate) for h in hits] == [(i, 500_000) for i in (1, 2, 3, 4)]
        assert bus.transport.baudrate == 500_000
        assert bus.read_joint_positions().shape == (4,)
