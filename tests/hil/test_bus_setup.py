"""``fkdrl bus setup`` (ids and baud rate, one servo at a time, EEPROM lock) against the mock,
and ``fkdrl bus ports`` on a stubbed port list."""

from __future__ import annotations

import io
import json
from types import SimpleNamespace

import pytest

from hil.bus import BusConfig, open_bus
from hil.cli import main
from hil.cli.bus_setup import SetupError, port_rows, setup_one
from hil.mock import FaultConfig, MockRobot
from policies.robot import load_robot

SO101 = load_robot("so101")
IDS = list(range(0, 9))


def _alone(servo_id: int = 1) -> MockRobot:
    """The mock with one servo on the line (a new servo: factory id 1)."""
    others = tuple(i for i in range(1, 7) if i != servo_id)
    return MockRobot(SO101, faults=FaultConfig(missing=others), realtime=False)


def test_a_lone_servo_gets_its_id_with_the_eeprom_locked() -> None:
    with _alone(1) as mock, open_bus(mock.url, "feetech", SO101, config=BusConfig()) as bus:
        bus.write_register(1, bus.profile.return_delay, 250)  # the factory's 500 us
        res = setup_one(bus, "gripper", 6, 1_000_000, IDS, [1_000_000])
        assert (res.found_id, res.new_id, res.locked) == (1, 6, True)
        assert mock.ids == (6,)
        lock = bus.profile.table.LOCK
        assert bus.read_register(6, lock) == 1
        assert bus.read_register(6, bus.profile.baud_rate) == 0  # code 0: 1 Mbaud
        assert bus.read_register(6, bus.profile.return_delay) == 0
        # the same servo again (already id 6): found there, left as it is, verified
        again = setup_one(bus, "gripper", 6, 1_000_000, IDS, [1_000_000])
        assert (again.found_id, again.new_id) == (6, 6)


def test_two_servos_or_none_are_refused() -> None:
    with MockRobot(SO101, faults=FaultConfig(missing=(3, 4, 5, 6)), realtime=False) as mock, \
            open_bus(mock.url, "feetech", SO101, config=BusConfig()) as bus:
        with pytest.raises(SetupError, match=r"2 servos answered \(id 1 at 1000000, id 2 at "
                                             r"1000000\): connect only the gripper servo"):
            setup_one(bus, "gripper", 6, 1_000_000, IDS, [1_000_000])
        with pytest.raises(SetupError, match="no servo answered"):
            setup_one(bus, "gripper", 6, 1_000_000, [20, 21], [1_000_000])


def test_cli_setup_one_joint(capsys: pytest.CaptureFixture[str],
                             monkeypatch: pytest.MonkeyPatch) -> None:
    with _alone(1) as mock:
        rc = main(["bus", "setup", "--robot", "so101", "--port", mock.url, "--protocol",
                   "feetech", "--joint", "wrist_roll", "--ids", "0-8", "--from-bauds", "1000000"])
        assert rc == 0
        assert mock.ids == (5,)
    out = capsys.readouterr().out
    assert "wrist_roll: id 1 at 1000000 baud -> id 5 at 1000000 baud, EEPROM locked" in out
    monkeypatch.setattr("sys.stdin", io.StringIO(""))
    with _alone(1) as mock:  # the walk through every servo asks first; no stdin: refused
        assert main(["bus", "setup", "--robot", "so101", "--port", mock.url, "--protocol",
                     "feetech", "--ids", "0-8", "--from-bauds", "1000000"]) == 2
        assert mock.ids == (1,)
    assert "set up one servo at a time with --joint" in capsys.readouterr().err
    assert main(["bus", "setup", "--robot", "so101", "--port", "simservo://so101",
                 "--protocol", "feetech", "--joint", "elbow"]) == 2
    assert "--joint 'elbow': robot so101 has servos" in capsys.readouterr().err


def test_ports_list_usb_ids_and_a_udev_rule(capsys: pytest.CaptureFixture[str],
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    ports = [SimpleNamespace(device="/dev/ttyACM0", description="USB Single Serial",
                             vid=0x1A86, pid=0x55D3, serial_number="5A46083062",
                             manufacturer="wch.cn"),
             SimpleNamespace(device="/dev/ttyS0", description="n/a", vid=None, pid=None,
                             serial_number=None, manufacturer=None)]
    rows = port_rows(lambda: ports)
    assert rows[0]["vid_pid"] == "1a86:55d3" and "CH343" in rows[0]["adapter"]
    assert rows[0]["udev_rule"] == (
        'SUBSYSTEM=="tty", ATTRS{idVendor}=="1a86", ATTRS{idProduct}=="55d3", '
        'ATTRS{serial}=="5A46083062", SYMLINK+="fkdrl-bus", MODE="0660", GROUP="dialout"')
    assert rows[1]["vid_pid"] is None and rows[1]["udev_rule"] is None
    from serial.tools import list_ports

    monkeypatch.setattr(list_ports, "comports", lambda: ports)
    assert main(["bus", "ports", "--json"]) == 0
    assert [r["device"] for r in json.loads(capsys.readouterr().out)] == ["/dev/ttyACM0",
                                                                          "/dev/ttyS0"]
    assert main(["bus", "ports"]) == 0
    text = capsys.readouterr().out
    assert "/dev/ttyACM0  USB 1a86:55d3" in text and "99-fkdrl.rules" in text
