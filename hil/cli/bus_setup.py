"""``fkdrl bus ports`` (which serial adapters are plugged in) and ``fkdrl bus setup`` (give a
new arm's servos their ids and baud rate, one servo at a time).

::

    fkdrl bus ports [--json]
    fkdrl bus setup --robot so101 --port /dev/ttyACM0 [--protocol feetech] [--joint gripper]
                    [--p-gain 16]

Servos leave the factory with the same id (Feetech STS3215: id 1 at 1 Mbaud), so on a chain
they cannot be told apart: each is set up alone on the line, in turn. ``bus setup`` finds the
one servo that answers (any id, any of the family's baud rates), checks its model against the
robot file, and writes its id and baud rate from the robot's servo map, with the EEPROM lock
handled as the Feetech STS memory table says (address 55, ``Lock``: 0 makes the EEPROM
writable, 1 protects it; values written while it is 1 are lost at power-off): torque off,
unlock, return delay 0 (the factory's 500 us slows every reply), id, baud rate, lock at the new
id. It then scans again and checks that exactly the new
id answers at the new baud rate, and reads the id, baud-rate and lock registers back.
``--p-gain`` also writes the position loop's P register (Feetech ``P_Coefficient``, address
21, EEPROM; the STS3215 leaves the factory at 32, LeRobot's SO-101 setup writes 16, which
doubles the sag under a load) while the EEPROM is open, and reads it back.
Dynamixel has no lock register: the EEPROM is writable while torque is off. The LX family
(command bus) is not supported here.
"""

from __future__ import annotations

import argparse
import contextlib
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from hil.cli import CliError, add_bus_options, baud_list, parse_ids, robot_arg

KNOWN_ADAPTERS: dict[tuple[int, int], str] = {
    (0x1A86, 0x55D3): "WCH CH343 (Waveshare bus servo adapter, the SO-101 kit's board)",
    (0x1A86, 0x7523): "WCH CH340",
    (0x1A86, 0x55D4): "WCH CH9102",
    (0x0403, 0x6001): "FTDI FT232R (U2D2-style adapters)",
    (0x0403, 0x6014): "FTDI FT232H (Dynamixel U2D2)",
    (0x0403, 0x6015): "FTDI FT231X",
    (0x10C4, 0xEA60): "Silicon Labs CP210x",
}
"""USB ids of the serial adapters seen on these arms (``lsusb`` shows the same pairs)."""


def register_bus_verbs(verbs: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    """Add ``ports`` and ``setup`` to the ``bus`` verbs."""
    ports = verbs.add_parser(
        "ports", help="list serial adapters (device, USB vendor:product, a udev rule)",
        description="List the serial ports pyserial finds, with the USB vendor and product ids, "
                    "serial number and a udev rule that gives the adapter a fixed name "
                    "(/dev/fkdrl-bus) whichever order it is plugged in.")
    ports.add_argument("--json", action="store_true", help="print JSON")
    ports.set_defaults(func=cmd_ports)

    setup = verbs.add_parser(
        "setup", help="give each servo its id and baud rate, one servo at a time",
        description="For each servo of the robot (last joint first, as LeRobot's setup does): "
                    "connect that servo alone, press Enter, and it is found at any id and baud "
                    "rate, checked against the robot's servo model, and given its id, the bus "
                    "baud rate and no return delay (EEPROM unlocked, written, locked), then "
                    "verified by a re-scan. With --joint, only the named servo(s), without "
                    "prompts.")
    add_bus_options(setup, robot=False, baud_default=None)
    setup.add_argument("--robot", type=robot_arg, required=True,
                       help="robot whose servo map gives the ids (e.g. so101)")
    setup.add_argument("--joint", action="append", default=None, metavar="NAME",
                       help="set up only this servo (a joint or held servo name; repeatable); "
                            "no prompt: it must be alone on the line")
    setup.add_argument("--from-bauds", type=baud_list, default=None, metavar="BAUDS",
                       help="baud rates to look for the servo at (default: every rate of "
                            "the family, the bus rate first)")
    setup.add_argument("--ids", type=parse_ids, default=list(range(0, 254)),
                       help="ids to look for the servo at")
    setup.add_argument("--p-gain", type=int, default=None, metavar="P",
                       help="also write the position loop's P register (Feetech P_Coefficient, "
                            "0-254; STS3215 factory 32, LeRobot's SO-101 setting 16)")
    setup.set_defaults(func=cmd_setup)


# -- ports ------------------------------------------------------------------------------------


def _udev_rule(vid: int, pid: int, serial: str | None) -> str:
    serial_part = f', ATTRS{{serial}}=="{serial}"' if serial else ""
    return (f'SUBSYSTEM=="tty", ATTRS{{idVendor}}=="{vid:04x}", ATTRS{{idProduct}}=="{pid:04x}"'
            f'{serial_part}, SYMLINK+="fkdrl-bus", MODE="0660", GROUP="dialout"')


def port_rows(comports: Callable[[], Sequence[Any]] | None = None) -> list[dict[str, Any]]:
    """One row per serial port: device, description, USB ids, adapter kind, udev rule."""
    if comports is None:
        from serial.tools import list_ports

        comports = list_ports.comports
    rows = []
    for p in sorted(comports(), key=lambda p: str(p.device)):
        vid, pid = getattr(p, "vid", None), getattr(p, "pid", None)
        serial = getattr(p, "serial_number", None)
        usb = (vid, pid) if isinstance(vid, int) and isinstance(pid, int) else None
        rows.append({
            "device": str(p.device), "description": getattr(p, "description", "") or "",
            "vid_pid": f"{usb[0]:04x}:{usb[1]:04x}" if usb else None,
            "serial_number": serial,
            "manufacturer": getattr(p, "manufacturer", None),
            "adapter": KNOWN_ADAPTERS.get(usb) if usb else None,
            "udev_rule": _udev_rule(usb[0], usb[1], serial) if usb else None,
        })
    return rows


def cmd_ports(args: argparse.Namespace) -> int:
    rows = port_rows()
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    if not rows:
        print("no serial ports found (is the adapter plugged in? on Linux: dmesg | tail)")
        return 0
    for r in rows:
        usb = f"  USB {r['vid_pid']}" if r["vid_pid"] else ""
        kind = f"  ({r['adapter']})" if r["adapter"] else ""
        print(f"{r['device']}{usb}{kind}  {r['description']}")
        if r["serial_number"]:
            print(f"    serial number {r['serial_number']}")
    usb_rows = [r for r in rows if r["udev_rule"]]
    if usb_rows:
        print("\nA fixed name for an adapter (Linux): put its line into "
              "/etc/udev/rules.d/99-fkdrl.rules,\nthen `sudo udevadm control --reload && sudo "
              "udevadm trigger`, and use --port /dev/fkdrl-bus:")
        for r in usb_rows:
            print(f"  {r['udev_rule']}")
        print("Without root: add yourself to the dialout group (sudo usermod -aG dialout $USER, "
              "then log in again).")
    return 0


# -- setup ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SetupResult:
    """One servo set up: where it was found and what it is now."""

    name: str
    found_id: int
    found_baud: int
    model_number: int | None
    new_id: int
    new_baud: int
    locked: bool | None
    """The lock register read back (``None``: the family has none)."""
    p_gain: int | None = None
    """The P register read back, when the setup wrote it."""


class SetupError(Exception):
    """A servo could not be set up; the message says what to do."""


def _targets(model: Any) -> list[tuple[str, int]]:
    """``(name, id)`` of every servo of the robot, last first (the gripper before the base)."""
    servos = [(s.joint, s.id) for s in model.servos] + [(h.name, h.id) for h in model.held]
    return list(reversed(servos))


def p_gain_register(profile: Any) -> Any:
    """The family's P-gain register (``P_COEFFICIENT``), or ``None`` if it has none here."""
    return getattr(profile.table, "P_COEFFICIENT", None)


def setup_one(bus: Any, name: str, new_id: int, new_baud: int, ids: Sequence[int],
              bauds: Sequence[int], p_gain: int | None = None) -> SetupResult:
    """Find the lone servo on ``bus`` (among ``ids`` at ``bauds``), give it ``new_id`` and
    ``new_baud`` (and the P register ``p_gain``), lock its EEPROM and verify (module
    docstring). Raises :class:`SetupError`."""
    from hil.errors import ServoBusError

    profile = bus.profile
    hits = bus.scan(ids, bauds)
    if not hits:
        raise SetupError(f"{name}: no servo answered (ids {ids[0]}-{ids[-1]} at "
                         f"{', '.join(map(str, bauds))} baud): is it connected and powered?")
    if len(hits) > 1:
        found = ", ".join(f"id {h.servo_id} at {h.baudrate}" for h in hits)
        raise SetupError(f"{name}: {len(hits)} servos answered ({found}): connect only the "
                         f"{name} servo and try again")
    hit = hits[0]
    if hit.model_number is not None and hit.model_number != profile.model_number:
        raise SetupError(f"{name}: the servo at id {hit.servo_id} is model number "
                         f"{hit.model_number}, the robot's are {profile.model} "
                         f"({profile.model_number})")
    lock = getattr(profile.table, "LOCK", None)
    sid = hit.servo_id
    try:
        # EEPROM writes need torque off; on Feetech STS also the lock open (Lock = 0).
        bus.write_register(sid, profile.torque_enable, 0)
        if lock is not None:
            bus.write_register(sid, lock, 0)
        # The factory return delay (STS3215: 250, i.e. 500 us) slows every reply; LeRobot's
        # configure_motors sets it to 0 too.
        bus.write_register(sid, profile.return_delay, 0)
        if p_gain is not None:
            bus.write_register(sid, p_gain_register(profile), p_gain)
        if new_id != sid:
            bus.write_register(sid, profile.id, new_id)  # acknowledged from the old id
        code = profile.baud_code(new_baud)
        if new_baud == hit.baudrate:
            bus.write_register(new_id, profile.baud_rate, code)
        else:
            # The servo may switch rate before its status reply is out: the reply is lost
            # or garbled at the old rate. The re-scan below is the check.
            with contextlib.suppress(ServoBusError):
                bus.write_register(new_id, profile.baud_rate, code)
            bus.scan([new_id], [new_baud])  # the port follows to the new rate
        if lock is not None:
            bus.write_register(new_id, lock, 1)
    except ServoBusError as err:
        raise SetupError(f"{name}: writing id {new_id} / baud {new_baud} failed: {err}; the "
                         "servo may be half set up: run the setup again") from err
    # Verify: exactly the new id answers at the new rate, and its registers say so.
    again = bus.scan(ids, [new_baud])
    if [h.servo_id for h in again] != [new_id]:
        raise SetupError(f"{name}: after the setup the line answers at "
                         f"{[h.servo_id for h in again]} ({new_baud} baud), not [{new_id}]")
    try:
        got_id = bus.read_register(new_id, profile.id)
        got_baud = bus.read_register(new_id, profile.baud_rate)
        locked = bool(bus.read_register(new_id, lock)) if lock is not None else None
        got_p = (bus.read_register(new_id, p_gain_register(profile))
                 if p_gain is not None else None)
    except ServoBusError as err:
        raise SetupError(f"{name}: reading the registers back failed: {err}") from err
    if got_id != new_id or got_baud != code or locked is False or got_p != p_gain:
        raise SetupError(f"{name}: read back id {got_id}, baud code {got_baud}, lock {locked}, "
                         f"P {got_p}; expected {new_id}, {code}, locked, P {p_gain}")
    return SetupResult(name, sid, hit.baudrate, hit.model_number, new_id, new_baud, locked,
                       got_p)


def cmd_setup(args: argparse.Namespace) -> int:
    from hil.bus import BusConfig, default_baud, open_bus
    from hil.bus.profiles import profile_for
    from hil.errors import ServoBusError

    model = args.robot
    profile = profile_for(args.protocol)
    if profile.bus_kind != "register":
        raise CliError(f"bus setup: the {args.protocol} family is not supported (register "
                       "families only: feetech, scs, dynamixel)")
    family = {s.family for s in model.servos}
    if family != {profile.family}:
        raise CliError(f"--protocol {args.protocol} speaks to {profile.family} servos; robot "
                       f"{model.name} has {sorted(family)}")
    new_baud = args.baud or default_baud(args.protocol)
    p_gain = getattr(args, "p_gain", None)
    if p_gain is not None:
        if p_gain_register(profile) is None:
            raise CliError(f"--p-gain: the {args.protocol} family has no P register here "
                           "(Feetech only)")
        if not 0 <= p_gain <= 254:
            raise CliError(f"--p-gain takes 0-254, got {p_gain}")
    targets = _targets(model)
    if args.joint:
        names = [t[0] for t in targets]
        unknown = [j for j in args.joint if j not in names]
        if unknown:
            raise CliError(f"--joint {unknown[0]!r}: robot {model.name} has servos {names}")
        targets = [t for t in targets if t[0] in args.joint]
    all_bauds = [b for b, _ in profile.baud_codes]
    for b in args.from_bauds or []:
        if b not in all_bauds:
            raise CliError(f"--from-bauds: {args.protocol} servos talk at "
                           f"{', '.join(map(str, all_bauds))} baud, got {b}")
    bauds = args.from_bauds or [new_baud] + [b for b in all_bauds if b != new_baud]
    try:
        bus = open_bus(args.port, args.protocol, model, config=BusConfig(baudrate=bauds[0]))
    except (ServoBusError, ValueError) as err:
        raise CliError(str(err)) from err
    results = []
    with bus:
        for name, new_id in targets:
            if not args.joint:
                try:
                    input(f"Connect the controller board to the '{name}' servo only (it becomes "
                          f"id {new_id}) and press Enter ...")
                except EOFError as err:
                    raise CliError("no answer on stdin: set up one servo at a time with "
                                   "--joint NAME instead") from err
            try:
                res = setup_one(bus, name, new_id, new_baud, args.ids, bauds, p_gain)
            except SetupError as err:
                raise CliError(str(err)) from err
            results.append(res)
            lock = "" if res.locked is None else ", EEPROM locked"
            gain = "" if res.p_gain is None else f", P {res.p_gain}"
            print(f"{name}: id {res.found_id} at {res.found_baud} baud -> id {res.new_id} at "
                  f"{res.new_baud} baud{gain}{lock}; verified by a re-scan")
    if not args.joint:
        print(f"all {len(results)} servos set up; connect them in a chain and run "
              f"`fkdrl bus scan --port {args.port} --protocol {args.protocol} --robot "
              f"{model.name}`")
    return 0
