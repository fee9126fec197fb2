"""The servo bus over UART: open a port, talk to a chain of servos in joint radians.

::

    from hil.bus import open_bus
    with open_bus("/dev/ttyUSB0", "feetech", load_robot("arm4")) as bus:
        q = bus.read_joint_positions()          # (n,) rad, robot joint order
        bus.write_joint_positions(q, move_time=0.5)

``url`` is anything :func:`serial.serial_for_url` opens, the mock's ``simservo://`` included.
Retry, timeout and backoff policy is a :class:`BusConfig`; errors are
:class:`hil.errors.ServoBusError` subclasses.

Lifecycle (ros2_control style): read first (``read_joint_positions``), then
``set_torque(True)`` and write; ``set_torque(False)`` and ``close()`` at the end.

Time: ``bus.transport.clock()`` / ``bus.transport.sleep(s)`` are the clock the bus's
timeouts run on: wall time for a real port, the simulated clock for a lock-stepped mock
(``simservo://arm4?realtime=0`` or ``MockRobot(..., realtime=False)``), so a control loop
that sleeps through them runs faster than real time and deterministically.

One bus per port at a time; a bus may be closed from another thread, which makes a call
in flight raise :class:`hil.errors.PortClosedError`.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

from hil.bus.config import BusConfig, BusStats
from hil.bus.core import ScanHit, ServoBus, ServoHealth
from hil.bus.profiles import PROTOCOLS, FamilyProfile, default_baud, profile_for
from hil.transport import Transport, open_transport, read_latency_timer
from policies.robot import RobotModel, ServoSpec

__all__ = [
    "PROTOCOLS",
    "BusConfig",
    "BusStats",
    "FamilyProfile",
    "ScanHit",
    "ServoBus",
    "ServoHealth",
    "bus_for_transport",
    "default_baud",
    "open_bus",
    "profile_for",
]


def bus_for_transport(transport: Transport, protocol: str, model: RobotModel,
                      servo_map: Sequence[ServoSpec] | None = None,
                      config: BusConfig | None = None) -> ServoBus:
    """A :class:`ServoBus` of family ``protocol`` over an already open ``transport``."""
    from hil.bus.lx import LxServoBus

    profile = profile_for(protocol)
    cls = {"register": ServoBus, "command": LxServoBus}[profile.bus_kind]
    return cls(transport, profile, model, servo_map, config)


def open_bus(url: str, protocol: str, model: RobotModel,
             servo_map: Sequence[ServoSpec] | None = None,
             config: BusConfig | None = None) -> ServoBus:
    """Open ``url`` and return the bus of ``model``'s servos speaking ``protocol``
    (``"feetech"``, ``"scs"``, ``"lx"`` or ``"dynamixel"``).

    ``servo_map`` overrides the robot's default servo map by joint name (the servo
    calibration's output). ``config`` defaults to ``BusConfig()`` at the family's usual
    baud rate (``FamilyProfile.default_baud``: 1 Mbaud; LX 115200).
    Raises ``ValueError`` for an unknown protocol, :class:`hil.errors.PortOpenError`
    when the port cannot be opened.
    """
    profile_for(protocol)  # unknown protocol: fail before opening anything
    cfg = config or BusConfig(baudrate=default_baud(protocol))
    latency_ms = read_latency_timer(url)
    if latency_ms is not None and latency_ms / 1000.0 >= cfg.margin_s:
        warnings.warn(
            f"{url}: the USB adapter's latency timer is {latency_ms} ms, longer than the bus "
            f"timeout margin ({cfg.margin_s * 1000:.0f} ms): replies will time out. Set it to 1 ms "
            "(fkdrl bus scan --set-latency) or raise BusConfig.margin_s.", stacklevel=2)
    transport = open_transport(url, cfg.baudrate)
    try:
        return bus_for_transport(transport, protocol, model, servo_map, cfg)
    except BaseException:
        transport.close()
        raise
