"""The servo-family registry: every family's entry is complete, and the bus, the mock and the
runner take their family facts from it."""

from __future__ import annotations

import pytest

from firmware_protocol.dynamixel import DynamixelStatus
from firmware_protocol.feetech import FeetechStatus
from firmware_protocol.lx import LxFault
from hil.bus import PROTOCOLS, default_baud, open_bus, profile_for
from hil.bus.lx import LxServoBus
from hil.bus.profiles import hazard_names
from hil.mock import MockRobot
from policies.robot import load_robot


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_every_family_entry_is_complete(protocol: str) -> None:
    p = profile_for(protocol)
    assert p.bus_kind in ("register", "command")
    assert p.default_baud in [b for b, _ in p.baud_codes]
    assert 4.0 < p.supply_v < 15.0
    assert p.hazard, f"{protocol}: no hazard bits"
    assert default_baud(protocol) == p.default_baud


@pytest.mark.parametrize(("flags", "want"), [
    (FeetechStatus.OVERHEAT | FeetechStatus.ANGLE, "OVERHEAT"),
    (FeetechStatus.ANGLE, None),  # a refused goal is not a hazard
    (FeetechStatus.VOLTAGE | FeetechStatus.OVERLOAD, "VOLTAGE, OVERLOAD"),
    (DynamixelStatus.ALERT, "ALERT"),
    (LxFault.LOCKED_ROTOR, "LOCKED_ROTOR"),
    (LxFault.OVER_TEMPERATURE | LxFault.OVER_VOLTAGE, "OVER_TEMPERATURE, OVER_VOLTAGE"),
    (FeetechStatus(0), None),
    (0, None),
])
def test_hazard_bits_are_the_familys_own(flags: object, want: str | None) -> None:
    assert hazard_names(flags) == want


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_bus_and_mock_follow_the_registry(protocol: str) -> None:
    model = load_robot("arm7" if protocol == "dynamixel" else "arm4")
    with MockRobot(model, protocol, realtime=False) as mock, \
            open_bus(mock.url, protocol, model) as bus:
        assert isinstance(bus, LxServoBus) == (profile_for(protocol).bus_kind == "command")
        volts = {round(h.voltage_v, 1) for h in bus.read_health().values()}
        assert volts == {profile_for(protocol).supply_v}
