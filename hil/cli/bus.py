"""``fkdrl bus`` (scan, read, write a servo bus) and ``fkdrl mock`` (serve the mock robot).

::

    fkdrl bus scan  --port /dev/ttyUSB0 --protocol feetech [--ids 0-252] [--bauds 1000000,500000]
    fkdrl bus read  --port URL --protocol P [--ids 1-4] [--robot arm4] [--json]
    fkdrl bus write --port URL --protocol P --id 1 --register GOAL_POSITION --value 2048 --yes
    fkdrl bus write --port URL --protocol P --joints 0,1.57,-1.57,-0.35 [--move-time 1] --yes
    fkdrl mock serve --robot arm4 --protocol feetech [--drop 0.01 --seed 3 ...]

``--port`` takes a device path or any pyserial URL (``simservo://arm4?protocol=feetech``).
Writes move hardware: ``bus write`` refuses to run without ``--yes``. Heavy imports (the
mock's pybullet) stay inside the handlers.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
from typing import Any

from hil.bus.profiles import PROTOCOLS, default_baud, model_name
from hil.cli import (
    MAX_ID,
    PROBABILITY,
    SEED,
    CliError,
    ProgressBar,
    add_bus_options,
    add_realism_options,
    baud_arg,
    baud_list,
    check_bus_args,
    float_list,
    int_list,
    integer,
    number,
    one_line,
    parse_ids,
    progress_wanted,
    robot_arg,
)

MOCK_SERVE_DESCRIPTION = """\
Run the PyBullet mock robot, its simulated servos speaking the real protocol, on a
pseudo-terminal: other processes (fkdrl run, fkdrl bus, a vendor SDK, pytest --hil-port)
open its path as they would open a USB adapter. The path is the first line on stdout;
the server runs in real time until Ctrl-C or SIGTERM (exit status 0)."""

MOCK_SERVE_EPILOG = """\
example:
  fkdrl mock serve --robot arm4 --protocol feetech --drop 0.01 --seed 3
  (prints /dev/pts/N)   fkdrl bus read --port /dev/pts/N --protocol feetech
                        pytest --hil-port /dev/pts/N --hil-protocol feetech

Every option here is also a simservo:// URL option, the mock in the caller's own process
(simservo://arm4?protocol=feetech&drop=0.01&realtime=0, lock-step: faster than real time).
docs/testing.md has the table of them all, and the pytest plugin that runs tests against
the mock and, with --hil-port, against this server or the real arm."""

MAX_MOVE_TIME_S = 60.0
"""Longest ``bus write --move-time``: a slower move is a mistake in units (ms for s)."""


def robot_name(text: str) -> str:
    """argparse type for ``mock serve --robot``: a robot that loads (the mock loads it by
    name again)."""
    robot_arg(text)
    return text


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    bus = subparsers.add_parser("bus", help="scan, read and write a UART servo bus")
    verbs = bus.add_subparsers(title="bus commands", metavar="VERB", dest="bus_command")

    scan = verbs.add_parser("scan", help="ping ids (at one or several baud rates)")
    add_bus_options(scan)
    scan.add_argument("--ids", type=parse_ids, default="0-252",
                      help="ids to ping, e.g. 1-20")
    scan.add_argument("--bauds", type=baud_list, default=None,
                      help="comma-separated baud rates to try (default: --baud)")
    scan.add_argument("--set-latency", action="store_true",
                      help="set the FTDI adapter's latency timer to 1 ms (Linux sysfs)")
    scan.add_argument("--json", action="store_true")
    scan.set_defaults(func=cmd_scan)

    read = verbs.add_parser(
        "read", help="positions (ticks, rad), voltage, temperature",
        description="Read each servo's position, voltage, temperature and load. Servos that "
                    "do not answer are named on stderr after the table of those that did "
                    "(exit status 1).")
    add_bus_options(read)
    read.add_argument("--ids", type=parse_ids, default=None,
                      help="servo ids (default: the robot's)")
    read.add_argument("--json", action="store_true")
    read.set_defaults(func=cmd_read)

    write = verbs.add_parser("write", help="write a register or joint goals (needs --yes)")
    add_bus_options(write)
    write.add_argument("--id", type=integer(0, MAX_ID), help="servo id for --register")
    write.add_argument("--register", help="control-table register name, e.g. GOAL_POSITION")
    write.add_argument("--value", type=integer(-(2**31), 2**32 - 1),
                       help="register value (raw units; checked against the register's size)")
    write.add_argument("--joints", type=float_list, help="joint goals in rad, robot joint order")
    write.add_argument("--move-time", type=number(0.0, MAX_MOVE_TIME_S, "s", lo_open=True),
                       default=None, help="seconds for the move")
    write.add_argument("--torque", choices=("on", "off"), help="torque on/off for all servos")
    write.add_argument("--yes", action="store_true", help="confirm: this moves the servos")
    write.set_defaults(func=cmd_write)
    from hil.cli.bus_setup import register_bus_verbs  # bus ports, bus setup
    register_bus_verbs(verbs)

    mock = subparsers.add_parser("mock", help="serve the PyBullet mock robot on a pseudo-terminal")
    mverbs = mock.add_subparsers(title="mock commands", metavar="VERB", dest="mock_command")
    serve = mverbs.add_parser(
        "serve", help="run the mock robot and serve it on a pty (prints the device path)",
        description=MOCK_SERVE_DESCRIPTION,
        epilog=MOCK_SERVE_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    serve.add_argument("--robot", type=robot_name, default="arm4",
                       help="built-in robot (fkdrl robots list) or robot YAML")
    serve.add_argument("--protocol", default="feetech", choices=PROTOCOLS,
                       help="servo protocol the mock speaks")
    serve.add_argument("--baud", type=baud_arg, default=None,
                       help="baud rate the servos listen at (default 1000000; 115200 for lx); "
                            "a client at another rate is not heard")
    serve.add_argument("--seed", type=SEED, default=0, help="seed of the fault generator")
    add_realism_options(serve)
    serve.add_argument("--no-timing", action="store_true",
                       help="answer at once instead of after the reply's byte times")
    serve.add_argument("--torque-off", action="store_true",
                       help="start with torque off (limp) instead of holding the home pose")
    faults = serve.add_argument_group("faults (deterministic with --seed)")
    faults.add_argument("--drop", type=PROBABILITY, default=0.0,
                        help="probability a reply is lost")
    faults.add_argument("--corrupt", type=PROBABILITY, default=0.0,
                        help="probability a reply byte flips")
    faults.add_argument("--garbage", type=PROBABILITY, default=0.0,
                        help="probability of junk bytes before a reply")
    faults.add_argument("--delay", type=PROBABILITY, default=0.0,
                        help="probability a reply is late (arrives after the host gave up)")
    faults.add_argument("--delay-s", type=number(0.0, 10.0, "s"), default=0.05,
                        help="lateness of a late reply (s)")
    faults.add_argument("--missing", type=parse_ids, default=[], help="ids that never answer")
    faults.add_argument("--stall", type=parse_ids, default=[],
                        help="ids that stop following their goal (after --stall-after)")
    faults.add_argument("--stall-after", type=number(0.0, 1e6, "s"), default=0.0,
                        help="seconds after start when --stall servos freeze")
    faults.add_argument("--encoder-noise", type=number(0.0, 1000.0, "ticks"), default=0.0,
                        help="position noise, ticks (standard deviation)")
    faults.add_argument("--zero-offset", type=int_list, default=[],
                        help="per-joint zero error in ticks, e.g. 12,-8,0,5")
    faults.add_argument("--zero-offset-max", type=integer(0, 2048, "ticks"), default=0,
                        help="random per-joint zero error up to this many ticks")
    faults.add_argument("--sag", type=number(0.0, 10.0, "rad/(N m)"), default=0.0,
                        help="tracking error under load, rad per N m")
    faults.add_argument("--deadband", type=integer(0, 4096, "ticks"), default=0,
                        help="goal changes below this many ticks do not move the servo")
    faults.add_argument("--backlash", type=number(0.0, 4096.0, "ticks"), default=0.0,
                        help="free play in the gears, ticks")
    faults.add_argument("--friction", type=number(0.0, 100.0, "N m"), default=0.0,
                        help="Coulomb friction the position loop must overcome, N m")
    faults.add_argument("--torque-limit", type=number(0.0, 1.0, lo_open=True), default=1.0,
                        help="fraction of the robot file's max_effort the loop can give")
    faults.add_argument("--echo", action="store_true",
                        help="echo requests back, like a single-wire half-duplex adapter")
    serve.set_defaults(func=cmd_mock_serve, check_args=check_bus_args)

    bus.set_defaults(func=lambda args: _help(bus))
    mock.set_defaults(func=lambda args: _help(mock))


def _help(parser: argparse.ArgumentParser) -> int:
    parser.print_help()
    return 2


# -- bus verbs ----------------------------------------------------------------------------
def _model(args: argparse.Namespace) -> Any:
    from policies.robot import RobotModelError, load_robot

    robot = args.robot or ("arm7" if args.protocol == "dynamixel" else "arm4")
    try:
        return load_robot(robot)
    except RobotModelError as err:
        raise CliError(f"--robot: {err}") from err


def _open(args: argparse.Namespace, model: Any = None) -> Any:
    from hil.bus import BusConfig, open_bus
    from hil.errors import ServoBusError

    model = model or _model(args)
    baud = args.baud or default_baud(args.protocol)
    try:
        return open_bus(args.port, args.protocol, model, config=BusConfig(baudrate=baud))
    except (ServoBusError, ValueError) as err:
        raise CliError(str(err)) from err


SCAN_CHUNK = 8
"""Ids pinged per step of ``bus scan``'s progress bar."""


def _scan(bus: Any, ids: list[int], bauds: list[int] | None, enabled: bool) -> list[Any]:
    """``bus.scan`` in steps of :data:`SCAN_CHUNK` ids per baud rate, with a progress bar;
    the port is left at the last rate that found a servo (or the first tried), as
    :meth:`hil.bus.core.ServoBus.scan` leaves it."""
    rates = bauds if bauds is not None else [bus.transport.baudrate]
    hits: list[Any] = []
    found_at: int | None = None
    with ProgressBar("scanning", total=len(ids) * len(rates), enabled=enabled) as bar:
        for baud in rates:
            for k in range(0, len(ids), SCAN_CHUNK):
                chunk = ids[k:k + SCAN_CHUNK]
                found = bus.scan(chunk, [baud])
                hits.extend(found)
                found_at = baud if found else found_at
                bar.advance(len(chunk), f"{len(hits)} found, id {chunk[-1]} at {baud} baud")
    final = found_at if found_at is not None else rates[0]
    if final != bus.transport.baudrate:
        bus.scan([], [final])  # sets the rate, pings nothing
    return hits


def _model_text(protocol: str, number: int | None) -> str:
    if number is None:
        return "?"
    name = model_name(protocol, number)
    return f"{name} ({number})" if name else f"unknown model number {number}"


def cmd_scan(args: argparse.Namespace) -> int:
    from hil.errors import ServoBusError
    from hil.transport import latency_timer_path, read_latency_timer, set_latency_timer

    latency = read_latency_timer(args.port)
    if args.set_latency:
        if latency_timer_path(args.port) is None:
            print(f"fkdrl: warning: --set-latency: {args.port} is not an FTDI USB adapter "
                  "with a latency timer (Linux: /sys/bus/usb-serial/devices/TTY/latency_timer)"
                  "; nothing was set", file=sys.stderr)
        else:
            try:
                set_latency_timer(args.port, 1)
            except ServoBusError as err:
                raise CliError(str(err)) from err
            latency = read_latency_timer(args.port)
    with _open(args) as bus:
        try:
            hits = _scan(bus, list(args.ids), args.bauds, progress_wanted(args))
        except ServoBusError as err:
            raise CliError(str(err)) from err
    if args.json:
        print(json.dumps({"port": args.port, "protocol": args.protocol,
                          "latency_timer_ms": latency,
                          "servos": [{"id": h.servo_id, "baud": h.baudrate,
                                      "model_number": h.model_number,
                                      "model": model_name(args.protocol, h.model_number)}
                                     for h in hits]}))
    else:
        for h in hits:
            print(f"id {h.servo_id:3d}  baud {h.baudrate:7d}  "
                  f"model {_model_text(args.protocol, h.model_number)}")
        print(f"{len(hits)} servo(s) found on {args.port} ({args.protocol})")
        if latency is not None and latency > 1:
            print(f"note: the adapter's latency timer is {latency} ms; "
                  "--set-latency sets it to 1 ms", file=sys.stderr)
    return 0 if hits else 1


def _read_each(bus: Any, ids: list[int]) -> tuple[dict[int, Any], dict[int, str]]:
    """Health of ``ids`` in one sync read, or (when a servo does not answer it) servo by
    servo: ``(answered, missing)``, missing ids with the bus's reason."""
    from hil.errors import ServoBusError

    try:
        return bus.read_health(ids), {}
    except ServoBusError:
        pass
    health: dict[int, Any] = {}
    missing: dict[int, str] = {}
    for sid in ids:
        try:
            health.update(bus.read_health([sid]))
        except ServoBusError as err:
            missing[sid] = one_line(err)
    return health, missing


def cmd_read(args: argparse.Namespace) -> int:
    with _open(args) as bus:
        ids = args.ids or list(bus.ids)
        health, missing = _read_each(bus, ids)
        rad = bus.radians_by_id({i: h.position_ticks for i, h in health.items()})
    if not health:
        raise CliError(f"no servo answered on {args.port} ({args.protocol}, ids "
                       f"{', '.join(map(str, ids))}): {next(iter(missing.values()))}")
    rows = []
    for sid in ids:
        if sid not in health:
            continue
        row = health[sid].as_dict()
        row["position_rad"] = rad.get(sid)
        rows.append(row)
    code = 1 if missing else 0
    if args.json:
        # Quantities a family cannot measure are NaN in Python and null in JSON.
        clean = [{k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items()}
                 for r in rows]
        print(json.dumps({"port": args.port, "protocol": args.protocol, "servos": clean,
                          "missing": [{"id": i, "error": e} for i, e in missing.items()]}))
        return code
    print(f"{'id':>3} {'ticks':>6} {'rad':>8} {'volt':>6} {'temp':>5} {'load':>6}  error")
    for r in rows:
        q = "-" if r["position_rad"] is None else f"{r['position_rad']:8.4f}"
        print(f"{r['id']:3d} {r['position_ticks']:6d} {q:>8} {r['voltage_v']:6.2f} "
              f"{r['temperature_c']:5.1f} {r['load']:6.3f}  {r['error_flags']}")
    if missing:
        print(f"missing: id{'s' if len(missing) > 1 else ''} "
              f"{', '.join(map(str, missing))} did not answer "
              f"({len(rows)} of {len(ids)} answered)", file=sys.stderr)
        for sid, why in missing.items():
            print(f"  id {sid}: {why}", file=sys.stderr)
    return code


def cmd_write(args: argparse.Namespace) -> int:
    from hil.errors import ServoBusError

    actions = [a for a in (args.register, args.joints, args.torque) if a is not None]
    if len(actions) != 1:
        raise CliError("give exactly one of --register/--value (with --id), --joints, --torque")
    if args.register is not None and (args.id is None or args.value is None):
        raise CliError("--register needs --id and --value")
    model = _model(args)
    if args.joints is not None:
        _check_joint_goals(args.joints, model)
    if not args.yes:
        raise CliError("this moves the servos; repeat with --yes to confirm")
    with _open(args, model) as bus:
        try:
            if args.torque is not None:
                bus.set_torque(args.torque == "on")
                print(f"torque {args.torque}")
            elif args.joints is not None:
                bus.read_joint_positions()  # read before anything moves
                bus.write_joint_positions(args.joints, move_time=args.move_time)
                print(f"goals written to ids {list(bus.ids)}")
            else:
                try:
                    reg = bus.register_named(args.register)
                except (KeyError, ValueError) as err:
                    raise CliError(f"--register: {one_line(err.args[0] if err.args else err)}"
                                   ) from err
                try:
                    bus.write_register(args.id, reg, args.value)
                except ValueError as err:
                    raise CliError(f"--value {args.value} for {reg.name}: {err}") from err
                print(f"id {args.id}: {reg.name} = {args.value}")
        except (ServoBusError, ValueError, KeyError) as err:
            raise CliError(str(err)) from err
    return 0


def _check_joint_goals(q: list[float], model: Any) -> None:
    """``--joints``: one angle per joint, each within the robot file's limits."""
    import numpy as np

    if len(q) != model.n_joints:
        raise CliError(f"--joints has {len(q)} values; robot {model.name!r} has "
                       f"{model.n_joints} joints ({', '.join(model.joint_names)})")
    for name, v, lo, hi in zip(model.joint_names, q, model.lower, model.upper, strict=True):
        if not lo <= v <= hi:
            raise CliError(f"--joints: {name} = {v:g} rad is outside its limits "
                           f"[{lo:.4f}, {hi:.4f}] rad ({np.degrees(v):.1f} deg, limits "
                           f"[{np.degrees(lo):.1f}, {np.degrees(hi):.1f}] deg)")


# -- mock serve ---------------------------------------------------------------------------
def cmd_mock_serve(args: argparse.Namespace) -> int:
    from hil.mock.faults import FaultConfig
    from hil.mock.pty_server import PtyServer
    from hil.mock.robot import MockRobot
    from policies.robot import RobotModelError

    try:
        faults = FaultConfig(
            drop=args.drop, corrupt=args.corrupt, garbage=args.garbage, delay=args.delay,
            delay_s=args.delay_s, missing=tuple(args.missing), stall=tuple(args.stall),
            stall_after_s=args.stall_after, encoder_noise=args.encoder_noise,
            zero_offset=tuple(args.zero_offset), zero_offset_max=args.zero_offset_max,
            sag=args.sag, deadband=args.deadband, backlash=args.backlash,
            friction=args.friction, torque_limit=args.torque_limit, echo=args.echo)
        mock = MockRobot(args.robot, args.protocol, faults=faults, seed=args.seed,
                         realtime=True, baud=args.baud or default_baud(args.protocol),
                         timing=not args.no_timing, torque_on=not args.torque_off,
                         realism=args.realism, realism_seed=args.realism_seed)
    except (ValueError, RobotModelError, NotImplementedError) as err:
        raise CliError(str(err)) from err
    with mock, PtyServer(mock) as server:
        def stop(signum: int, frame: object) -> None:
            server.stop()

        signal.signal(signal.SIGTERM, stop)
        signal.signal(signal.SIGINT, stop)
        print(server.path, flush=True)
        print(f"serving {mock!r} at {mock.baud} baud on {server.path}; Ctrl-C to stop",
              file=sys.stderr, flush=True)
        server.serve_forever()
    return 0
