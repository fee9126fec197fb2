"""The ``fkdrl`` command line: one entry point, one module per group of verbs.

Each module in :data:`COMMAND_MODULES` exposes ``register(subparsers)``, adding its verbs with
``set_defaults(func=...)``. The modules keep heavy imports (torch, pybullet, cv2) inside their
handlers so that ``fkdrl --help`` stays fast and the on-robot verbs never load a trainer.

This module also holds what the verbs share: :class:`CliError`, the exit statuses, the
argument types (``--robot``, number and id lists) and the bus options.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

# Explicit list, in the order shown by ``fkdrl --help``: no registration by import side effect.
COMMAND_MODULES: tuple[str, ...] = (
    "hil.cli.robots",
    "hil.cli.train",
    "hil.cli.bus",
    "hil.cli.run",
    "hil.cli.demo",
    "hil.cli.episodes",
    "hil.cli.calibrate",
)

EXIT_USAGE = 2
"""A refused command: bad flag, bad file, nothing done (or nothing moved)."""
EXIT_SAFE_STOP = 3
"""The runner stopped safely before its work was done (bus failure, fault, signal)."""


class CliError(Exception):
    """A user-facing error: printed as ``fkdrl: error: ...`` with exit status 2."""


# -- argument types shared by the verbs --------------------------------------------------------


def robot_arg(value: str) -> Any:
    """argparse type for ``--robot``: a built-in name or a robot YAML path."""
    from policies.robot import RobotModelError, load_robot

    try:
        return load_robot(value)
    except RobotModelError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


def float_list(value: str) -> list[float]:
    """argparse type for comma-separated numbers: ``0.1,0.2,-0.3``."""
    try:
        return [float(v) for v in value.split(",") if v.strip()]
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {value!r}") from err


def floats(n: int) -> Callable[[str], list[float]]:
    """argparse type for exactly ``n`` comma-separated numbers."""
    def parse(value: str) -> list[float]:
        out = float_list(value)
        if len(out) != n:
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got "
                                             f"{len(out)} in {value!r}")
        return out
    return parse


def int_list(text: str) -> list[int]:
    """argparse type for comma-separated integers: ``1000000,115200``."""
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"bad integer list {text!r}") from err


def parse_ids(text: str) -> list[int]:
    """``"1-4,7"`` -> ``[1, 2, 3, 4, 7]``."""
    out: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if not part:
                continue
            if "-" in part:
                lo, hi = (int(v) for v in part.split("-", 1))
                out.extend(range(lo, hi + 1))
            else:
                out.append(int(part))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"bad id list {text!r} (expected e.g. 1-4,7)") from err
    if any(not 0 <= i <= 253 for i in out):
        raise argparse.ArgumentTypeError(f"ids must be 0..253, got {text!r}")
    return out


def add_bus_options(p: argparse.ArgumentParser, *, robot: bool = True,
                    baud_default: int | None = None) -> None:
    """``--port``, ``--protocol``, ``--baud`` (and ``--robot`` unless the verb has its own)."""
    from hil.bus.profiles import PROTOCOLS

    p.add_argument("--port", required=True,
                   help="serial port or pyserial URL (/dev/ttyUSB0, the pty of fkdrl mock "
                        "serve, simservo://...)")
    p.add_argument("--protocol", required=True, choices=PROTOCOLS)
    if robot:
        p.add_argument("--robot", default=None,
                       help="robot model name or file (default: arm4, arm7 for dynamixel)")
    p.add_argument("--baud", type=int, default=baud_default,
                   help="baud rate (default 1000000; 115200 for lx)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fkdrl",
        description="fkdrl-hil: train FK-DRL reach policies, calibrate, and run them on "
                    "UART serial-bus servo arms (or on the PyBullet mock robot).",
    )
    sub = parser.add_subparsers(title="commands", metavar="COMMAND", dest="command")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 0 if args.command is None else 2
    try:
        return int(func(args) or 0)
    except CliError as err:
        print(f"fkdrl: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fkdrl: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # Output piped into `head` and the reader went away: stop quietly, as Unix tools do.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
