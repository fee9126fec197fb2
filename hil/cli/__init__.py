"""The ``fkdrl`` command line: one entry point, one module per group of verbs.

Each module in :data:`COMMAND_MODULES` exposes ``register(subparsers)``, adding its verbs with
``set_defaults(func=...)``. The modules keep heavy imports (torch, pybullet, cv2) inside their
handlers so that ``fkdrl --help`` stays fast and the on-robot verbs never load a trainer.

This module also holds what the verbs share: :class:`CliError`, the exit statuses, the
argument types (``--robot``, range-checked numbers, finite number lists, id lists, baud
rates, output paths, ``--policy``/``--calibration`` files or shipped names), the bus options,
the help formatter that shows every default (:class:`DefaultsHelpFormatter`), the progress
bar of long steps (:class:`ProgressBar`), the optional extras and the message naming a missing
one (:data:`EXTRAS`, :func:`needs_extra`), and the one top-level error handler of :func:`main`.

Exit statuses and what reaches stderr
-------------------------------------
* ``0`` done; ``1`` a verb's own "no" (``bus scan`` found nothing, ``calibrate check`` says
  the camera moved), or a bug (below);
* ``2`` a refusal: a bad flag (refused while parsing, before anything runs, with the accepted
  range: ``fkdrl: error: --rate: expected a number in [1, 1000] Hz, got inf``), a bad or
  damaged file, a servo bus that does not answer, a path that cannot be written, an optional
  extra that is not installed (``pip install 'fkdrl-hil[sim]'``). One line
  ``fkdrl: error: ...``;
* ``3`` a safe stop of the runner (``fkdrl run`` and ``fkdrl demo`` return it themselves);
* ``130`` Ctrl-C (SIGINT), ``143`` SIGTERM: ``fkdrl: interrupted`` (``(SIGTERM)``). Every verb
  takes SIGTERM (a service manager's or ``kill``'s stop) as it takes Ctrl-C
  (:func:`sigterm_as_interrupt`); a verb that turns signals into a safe stop (the runner's
  :func:`hil.runner.stop_on_signals`) does so for both;
* any other exception is a bug: one line saying so and where its traceback was written
  (:func:`crash_log_dir`), exit status 1. No traceback is ever printed on stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import importlib
import math
import os
import platform
import signal
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, NoReturn

# Explicit list, in the order shown by ``fkdrl --help``: no registration by import side effect.
COMMAND_MODULES: tuple[str, ...] = (
    "hil.cli.robots",
    "hil.cli.train",
    "hil.cli.study",
    "hil.cli.bus",
    "hil.cli.run",
    "hil.cli.demo",
    "hil.cli.episodes",
    "hil.cli.plot",
    "hil.cli.policies",
    "hil.cli.calibrate",
    "hil.cli.finetune",
    "hil.cli.improve",
    "hil.cli.ui",
)

EXIT_BUG = 1
"""An unexpected exception: a bug, its traceback written to a log file."""
EXIT_USAGE = 2
"""A refused command: bad flag, bad file, nothing done (or nothing moved)."""
EXIT_SAFE_STOP = 3
"""The runner stopped safely before its work was done (bus failure, fault, signal)."""


class CliError(Exception):
    """A user-facing error: printed as ``fkdrl: error: ...`` with exit status 2."""


# The library's typed errors: each says what is wrong with an input (a file, a device, a
# setting) in its message, so the handler prints it as a refusal, not as a bug. By module
# and name, so that checking an error imports nothing (torch stays out of `fkdrl bus`): an
# error of a module that was never imported cannot have been raised.
EXPECTED_ERRORS: tuple[tuple[str, str], ...] = (
    ("policies.robot", "RobotModelError"),
    ("policies.task", "TaskConfigError"),
    ("policies.realism", "RealismError"),
    ("policies.onnx_policy", "PolicyLoadError"),
    ("policies.evaluate", "EvalError"),
    ("policies.export", "ExportError"),
    ("policies.algos.config", "ConfigError"),
    ("policies.algos.run_dir", "RunDirError"),
    ("policies.algos.trainer", "TrainError"),
    ("calibration.store", "CalibrationFileError"),
    ("calibration.servos", "ServoCalibrationError"),
    ("calibration.intrinsics", "CalibrationFailed"),
    ("calibration.extrinsics", "ExtrinsicsError"),
    ("calibration.handeye", "HandEyeInputError"),
    ("calibration.wizard", "WizardError"),
    ("calibration.kinematics_id", "IdentificationError"),
    ("calibration.recorded_poses", "RecordedPosesError"),
    ("policies.finetune", "FinetuneError"),
    ("policies.arrival", "ArrivalError"),
    ("policies.episodes", "RecordingError"),
    ("hil.errors", "ServoBusError"),
    ("hil.camera", "CameraError"),
    ("hil.fields", "ConfigFieldError"),
    ("hil.run_config", "RunConfigError"),
    ("hil.safety", "SafetyError"),
    ("hil.runner", "RunnerError"),
)
SAFE_STOP_ERRORS: tuple[tuple[str, str], ...] = (("hil.runner", "SafeStop"),)
"""Errors that mean the runner stopped the arm safely: exit status 3, not 2."""


def _loaded(names: tuple[tuple[str, str], ...]) -> tuple[type[BaseException], ...]:
    out = []
    for module, name in names:
        mod = sys.modules.get(module)
        cls = getattr(mod, name, None) if mod is not None else None
        if isinstance(cls, type) and issubclass(cls, BaseException):
            out.append(cls)
    return tuple(out)


MAX_MESSAGE = 1200
"""Longest message :func:`one_line` passes on whole; a longer one keeps its head and its tail
(where a refusal says what to do)."""


def one_line(text: object) -> str:
    """``text`` on one line (a YAML or ONNX runtime message may span several), at most about
    :data:`MAX_MESSAGE` characters: a message that quotes a foreign value whole (a 5,000-digit
    number, a megabyte name) is cut in the middle, saying how much was left out."""
    line = " ".join(part.strip() for part in str(text).splitlines() if part.strip())
    if len(line) > MAX_MESSAGE:
        head, tail = line[:MAX_MESSAGE * 2 // 3], line[-MAX_MESSAGE // 4:]
        line = f"{head} [... {len(line) - len(head) - len(tail)} characters left out ...] {tail}"
    return line


# -- the parser -----------------------------------------------------------------------------


def shows_default(action: argparse.Action) -> bool:
    """Whether ``--help`` shows ``action``'s default: an option that takes a value and has
    one (not ``None``, not an empty list); flags (``store_true``, ``--help``) have none."""
    if action.nargs == 0 or action.default in (None, argparse.SUPPRESS, "") or \
            action.default == []:
        return False
    return not isinstance(action, argparse._SubParsersAction)


def _int_ranges(values: Sequence[int]) -> str:
    """``[0, 1, 2, 3, 7]`` -> ``"0-3,7"`` (the id-list syntax of :func:`parse_ids`)."""
    parts: list[str] = []
    start = prev = values[0]
    for v in [*values[1:], None]:
        if v is not None and v == prev + 1:
            prev = v
            continue
        parts.append(str(start) if start == prev else f"{start}-{prev}")
        if v is not None:
            start = prev = v
    return ",".join(parts)


def default_text(action: argparse.Action) -> str:
    """What ``--help`` prints as ``action``'s default (``(default: TEXT)``); a list of
    consecutive integers (servo ids) as ranges, ``0-253``."""
    value = action.default
    if isinstance(value, list | tuple):
        if value and all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            return _int_ranges(list(value))
        return ",".join(str(v) for v in value)
    return str(value)


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Every option's help ends with ``(default: VALUE)``, taken from the parser itself, so
    a default is written once, in ``add_argument`` (or ``set_defaults``), never in a help
    text. Options without a help text get one saying their default."""

    def _format_action(self, action: argparse.Action) -> str:
        if not action.help and shows_default(action):
            action = copy.copy(action)
            action.help = "default: %(default)s"
        return super()._format_action(action)

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "%(default)" in text or not shows_default(action):
            return text
        return f"{text} (default: %(default)s)"

    def _expand_help(self, action: argparse.Action) -> str:
        if shows_default(action):
            action = copy.copy(action)
            action.default = default_text(action)
        return super()._expand_help(action)


class CliParser(argparse.ArgumentParser):
    """argparse, with a parse error as one line ``fkdrl: error: --flag: ...`` (status 2)
    instead of the usage block: the message names the flag and what it accepts, and
    ``--help`` has the usage. Every parser and subparser formats its help with
    :class:`DefaultsHelpFormatter` (combined with a verb's own formatter, if it names one)."""

    def __init__(self, **kwargs: Any) -> None:
        formatter: type[argparse.HelpFormatter] = kwargs.pop("formatter_class",
                                                             DefaultsHelpFormatter)
        if not issubclass(formatter, DefaultsHelpFormatter):
            formatter = type(f"Defaults{formatter.__name__}", (DefaultsHelpFormatter, formatter),
                             {})
        super().__init__(formatter_class=formatter, **kwargs)

    def error(self, message: str) -> NoReturn:
        if message.startswith("argument "):
            message = message[len("argument "):]
        self.exit(EXIT_USAGE, f"fkdrl: error: {one_line(message)} (see {self.prog} --help)\n")


GOT_CHARS = 40
"""Most characters of a refused command-line value a message shows."""


def _got(text: str) -> str:
    if len(text) > GOT_CHARS:  # a 5,000-digit number is refused in a line one can read
        return f"{text[:GOT_CHARS - 10]!r}... ({len(text)} characters)"
    return text if text.strip() else repr(text)


def number(lo: float, hi: float, unit: str = "", *, lo_open: bool = False
           ) -> Callable[[str], float]:
    """argparse type: a finite number in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``), in
    ``unit``; refused with the range: ``expected a number in [1, 1000] Hz, got inf``."""
    span = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]{' ' + unit if unit else ''}"

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            v = math.nan
        if not math.isfinite(v) or v > hi or v < lo or (lo_open and v == lo):
            raise argparse.ArgumentTypeError(f"expected a number in {span}, got {_got(text)}")
        return v

    parse.__name__ = "number"
    return parse


def integer(lo: int, hi: int, unit: str = "") -> Callable[[str], int]:
    """argparse type: an integer in ``[lo, hi]`` (``unit`` in the message)."""
    span = f"[{lo}, {hi}]{' ' + unit if unit else ''}"

    def parse(text: str) -> int:
        try:
            v = int(text.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected an integer in {span}, got {_got(text)}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(
                f"expected an integer in {span}, got {_got(text.strip() or text)}")
        return v

    parse.__name__ = "integer"
    return parse


SEED = integer(0, 2**32 - 1)
"""argparse type of every ``--seed``: what numpy's and torch's generators take from a user."""
PROBABILITY = number(0.0, 1.0)


def robot_arg(value: str) -> Any:
    """argparse type for ``--robot``: a built-in name or a robot YAML path."""
    from policies.robot import RobotModelError, load_robot

    try:
        return load_robot(value)
    except RobotModelError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


def policy_file(text: str) -> Path:
    """argparse type for ``--policy``: an ONNX file, or a shipped policy by name
    (``shipped:arm4``, or plain ``arm4`` where no such file exists; :mod:`policies.assets`)."""
    from policies.assets import AssetError, resolve_policy

    try:
        return resolve_policy(text)
    except AssetError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


def calibration_file(text: str) -> Path:
    """argparse type for ``--calibration``: a calibration file, or a shipped one by name or
    robot (``shipped:arm4`` is ``arm4-mock.json``; :mod:`policies.assets`)."""
    from policies.assets import AssetError, resolve_calibration

    try:
        return resolve_calibration(text)
    except AssetError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


def float_list(value: str) -> list[float]:
    """argparse type for comma-separated finite numbers: ``0.1,0.2,-0.3``."""
    out: list[float] = []
    for i, part in enumerate(p for p in value.split(",") if p.strip()):
        try:
            v = float(part)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected comma-separated numbers, got {value!r} (entry {i + 1} is "
                f"{part.strip()!r})") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(
                f"expected finite numbers, got {value!r} (entry {i + 1} is {part.strip()})")
        out.append(v)
    if not out:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {value!r}")
    return out


def floats(n: int) -> Callable[[str], list[float]]:
    """argparse type for exactly ``n`` comma-separated finite numbers."""
    def parse(value: str) -> list[float]:
        out = float_list(value)
        if len(out) != n:
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got "
                                             f"{len(out)} in {value!r}")
        return out
    parse.__name__ = "floats"
    return parse


def int_list(text: str) -> list[int]:
    """argparse type for comma-separated integers: ``12,-8,0,5``."""
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got "
                                         f"{text!r}") from err


MAX_ID = 253
"""Highest servo id of any family (Feetech and LX: 0..253; Dynamixel 2.0: 0..252)."""


def parse_ids(text: str) -> list[int]:
    """``"1-4,7"`` -> ``[1, 2, 3, 4, 7]``: ids 0..253, ranges low to high."""
    out: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if not part:
                continue
            if "-" in part:
                lo, hi = (int(v) for v in part.split("-", 1))
                if lo > hi:
                    raise argparse.ArgumentTypeError(
                        f"id range {part!r} runs backwards (write {hi}-{lo})")
                out.extend(range(lo, hi + 1))
            else:
                out.append(int(part))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"bad id list {text!r} (expected e.g. 1-4,7)") from err
    if not out:
        raise argparse.ArgumentTypeError(f"no ids in {text!r} (expected e.g. 1-4,7)")
    bad = [i for i in out if not 0 <= i <= MAX_ID]
    if bad:
        raise argparse.ArgumentTypeError(f"ids must be 0..{MAX_ID}, got {bad[0]} in {text!r}")
    return out


def _family_bauds() -> dict[str, tuple[int, ...]]:
    from hil.bus.profiles import PROTOCOLS, profile_for

    return {p: tuple(b for b, _ in profile_for(p).baud_codes) for p in PROTOCOLS}


def baud_arg(text: str) -> int:
    """argparse type for ``--baud``: a rate some servo family talks at (the family's own
    set is checked once the protocol is known, :func:`check_bus_args`)."""
    known = sorted({b for bauds in _family_bauds().values() for b in bauds})
    try:
        v = int(text.strip())
    except ValueError:
        v = -1
    if v not in known:
        raise argparse.ArgumentTypeError(f"expected a servo baud rate ({', '.join(map(str, known))}), "
                                         f"got {_got(text)}")
    return v


def baud_list(text: str) -> list[int]:
    """argparse type for ``--bauds``: comma-separated servo baud rates."""
    out = [baud_arg(part) for part in text.split(",") if part.strip()]
    if not out:
        raise argparse.ArgumentTypeError(f"expected comma-separated baud rates, got {text!r}")
    return out


def check_bus_args(args: argparse.Namespace) -> None:
    """After parsing: ``--baud``/``--bauds`` among the rates ``--protocol``'s servos support
    (a servo answers at no other, and a rate of 12 baud makes every timeout a minute)."""
    protocol = getattr(args, "protocol", None)
    if protocol is None:
        return
    bauds = _family_bauds().get(protocol)
    if bauds is None:
        return
    for flag in ("baud", "bauds"):
        value = getattr(args, flag, None)
        for b in value if isinstance(value, list) else [value]:
            if b is not None and b not in bauds:
                raise CliError(f"--{flag}: {protocol} servos talk at "
                               f"{', '.join(map(str, bauds))} baud, got {b}")


def _unwritable(path: Path, *, directory: bool) -> str | None:
    """Why ``path`` (a folder to create or fill, or a file to write) cannot be written, or
    ``None``. Nothing is created here: a refused command leaves no folder behind."""
    try:
        if path.exists():
            if directory and not path.is_dir():
                return f"{path} exists and is not a folder"
            if not directory and path.is_dir():
                return f"{path} is a folder"
            target = path if directory else path.parent
            return None if os.access(target, os.W_OK | os.X_OK) else f"{target} is not writable"
        parent = path.absolute().parent
        while not parent.exists() and parent != parent.parent:
            parent = parent.parent
    except OSError as err:
        return f"{path}: {err.strerror or err}"
    if not parent.is_dir():
        return f"cannot create {path}: {parent} is a file, not a folder"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"cannot create {path}: {parent} is not writable"
    return None


def out_dir(text: str) -> Path:
    """argparse type for an output folder (``--out`` of train, run, demo): one that exists or
    can be created."""
    path = Path(text)
    why = _unwritable(path, directory=True)
    if why:
        raise argparse.ArgumentTypeError(why)
    return path


def out_file(text: str) -> Path:
    """argparse type for an output file (``--out`` of export, calibrate): writable where it
    is, or in a folder that can be created."""
    path = Path(text)
    if not path.name:
        raise argparse.ArgumentTypeError(f"{text!r} names no file")
    why = _unwritable(path, directory=False)
    if why:
        raise argparse.ArgumentTypeError(why)
    return path


def add_realism_options(p: argparse.ArgumentParser) -> None:
    """``--realism PROFILE`` and ``--realism-seed S``: how far the simulated arm departs from
    its robot file (:mod:`policies.realism`); ``ideal`` is the robot file itself."""
    from policies.realism import PROFILES

    p.add_argument("--realism", choices=sorted(PROFILES), default="ideal",
                   help="simulated arm: ideal (the robot file exactly), worn (zero offsets, "
                        "link errors, sag, backlash, friction, encoder noise of a hobby arm; "
                        "docs/reality-gap.md) or worn-x2 (every worn magnitude doubled)")
    p.add_argument("--realism-seed", type=SEED, default=0,
                   help="which worn arm: the seed its departures are drawn from")


def add_bus_options(p: argparse.ArgumentParser, *, robot: bool = True,
                    baud_default: int | None = None, protocol_from_robot: bool = False) -> None:
    """``--port``, ``--protocol``, ``--baud`` (and ``--robot`` unless the verb has its own).

    ``protocol_from_robot``: ``--protocol`` may be left out, for the family of the robot's
    servos (a verb that has a robot model; :func:`check_robot_bus_args` fills it in)."""
    from hil.bus.profiles import PROTOCOLS

    p.add_argument("--port", required=True,
                   help="serial port or pyserial URL (/dev/ttyUSB0, the pty of fkdrl mock "
                        "serve, simservo://...)")
    if protocol_from_robot:
        p.add_argument("--protocol", default=None, choices=PROTOCOLS,
                       help="servo protocol (default: the robot's servo family)")
    else:
        p.add_argument("--protocol", required=True, choices=PROTOCOLS)
    if robot:
        p.add_argument("--robot", default=None,
                       help="robot model name or file (default: arm4, arm7 for dynamixel)")
    p.add_argument("--baud", type=baud_arg, default=baud_default,
                   help="baud rate, one the servos support (default 1000000; 115200 for lx)")
    p.set_defaults(check_args=check_robot_bus_args if protocol_from_robot else check_bus_args)


def check_robot_bus_args(args: argparse.Namespace) -> None:
    """:func:`check_bus_args`, after a ``--protocol`` left out became the family of
    ``--robot``'s servos (as ``calibrate wizard`` and ``improve`` take it)."""
    if getattr(args, "protocol", None) is None and getattr(args, "robot", None) is not None:
        args.protocol = args.robot.servos[0].family
    check_bus_args(args)


def fkdrl_version() -> str:
    """The installed fkdrl-hil version (``unknown`` when run from a source tree that was
    never installed)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("fkdrl-hil")
    except PackageNotFoundError:
        return "unknown"


def build_parser() -> argparse.ArgumentParser:
    parser = CliParser(
        prog="fkdrl",
        description="fkdrl-hil: train FK-DRL reach policies, calibrate, and run them on "
                    "UART serial-bus servo arms (or on the PyBullet mock robot).",
    )
    parser.add_argument("--version", action="version", version=f"fkdrl {fkdrl_version()}")
    sub = parser.add_subparsers(title="commands", metavar="COMMAND", dest="command")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


# -- progress -------------------------------------------------------------------------------


def progress_wanted(args: argparse.Namespace | None = None) -> bool:
    """Whether to draw progress bars: only for a person at a terminal (stdout and stderr are
    terminals), never with ``--json`` or ``--no-progress``."""
    if args is not None and (getattr(args, "json", False) or getattr(args, "no_progress", False)):
        return False
    try:
        return sys.stdout.isatty() and sys.stderr.isatty()
    except (AttributeError, ValueError):  # a closed or replaced stream
        return False


class ProgressBar:
    """A progress bar with elapsed time and time left, on stderr, gone when done (rich);
    every long step of the CLI draws through this one class. Disabled (``enabled=False``,
    see :func:`progress_wanted`) or without rich installed, it draws nothing::

        with ProgressBar("scanning ids", total=253, enabled=progress_wanted(args)) as bar:
            for ...:
                bar.advance(1, "3 found")
    """

    def __init__(self, description: str, total: float, *, enabled: bool = True) -> None:
        self.description, self.total, self.enabled = description, float(total), enabled
        self._progress: Any = None
        self._task: Any = None

    def __enter__(self) -> ProgressBar:
        if not self.enabled:
            return self
        try:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                Progress,
                TaskProgressColumn,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )
        except ImportError:  # pragma: no cover - rich is a runtime dependency
            return self
        self._progress = Progress(
            TextColumn("{task.description}"), BarColumn(bar_width=24), TaskProgressColumn(),
            TimeElapsedColumn(), TextColumn("elapsed,"), TimeRemainingColumn(),
            TextColumn("left  {task.fields[info]}"),
            console=Console(stderr=True), transient=True)
        self._progress.start()
        self._task = self._progress.add_task(self.description, total=self.total, info="")
        return self

    def advance(self, amount: float = 1.0, info: str | None = None) -> None:
        """``amount`` more done (and the text after the bar, if given)."""
        if self._progress is not None:
            extra = {} if info is None else {"info": info}
            self._progress.update(self._task, advance=amount, **extra)

    def update(self, completed: float, info: str | None = None) -> None:
        """``completed`` of ``total`` done."""
        if self._progress is not None:
            extra = {} if info is None else {"info": info}
            self._progress.update(self._task, completed=completed, **extra)

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.stop()
            self._progress = None


# -- optional extras ------------------------------------------------------------------------

EXTRAS: dict[str, tuple[str, ...]] = {
    "sim": ("pybullet", "gymnasium"),
    "train": ("torch", "onnx", "gymnasium"),
    "plot": ("matplotlib",),
    "ui": ("fastapi", "uvicorn"),
}
"""The top-level modules each extra of pyproject.toml brings (``pip install
'fkdrl-hil[sim]'``). The runtime alone (numpy, pyserial, OpenCV, onnxruntime) runs the robot;
a verb that needs more names the extra to install (:func:`missing_extra`)."""


def missing_extra(err: ModuleNotFoundError, verb: str = "this command",
                  extra: str | None = None) -> str | None:
    """The one-line message for a module of an extra that is not installed, or ``None`` when
    ``err`` is about another module (a bug, not a missing extra). ``extra`` (the verb's own)
    is named first when it brings the module (gymnasium comes with ``sim`` and ``train``)."""
    top = (err.name or "").split(".")[0]
    owners = [name for name, modules in EXTRAS.items() if top in modules]
    if not owners:
        return None
    name = extra if extra in owners else owners[0]
    return (f"{verb} needs {top}, which is not installed; install the {name} extra: "
            f"pip install 'fkdrl-hil[{name}]'")


@contextlib.contextmanager
def needs_extra(extra: str | None, verb: str = "this command") -> Iterator[None]:
    """``with needs_extra("sim", "fkdrl demo"): import pybullet``: a missing module of an
    extra becomes a :class:`CliError` naming the extra to install (exit status 2, one line;
    ``extra``, the verb's own, is named first).

    :func:`main` wraps every verb's handler in it, so any lazy import of a missing extra's
    module is refused this way; a verb may also use it to refuse before it starts work."""
    if extra is not None and extra not in EXTRAS:
        raise ValueError(f"unknown extra {extra!r}; known: {sorted(EXTRAS)}")
    try:
        yield
    except ModuleNotFoundError as err:
        message = missing_extra(err, verb, extra)
        if message is None:
            raise
        raise CliError(message) from None


def verb_name(args: argparse.Namespace) -> str:
    """``fkdrl bus scan``: the command and its sub-verb, from the parsed arguments."""
    words = [getattr(args, "command", None)]
    words += [v for k, v in sorted(vars(args).items())
              if k.endswith("_command") and isinstance(v, str)]
    return " ".join(["fkdrl", *(w for w in words if w)])


# -- the top-level handler ------------------------------------------------------------------


def crash_log_dir() -> Path:
    """Where bug reports go: ``$FKDRL_LOG_DIR``, else ``$XDG_STATE_HOME/fkdrl``, else
    ``~/.local/state/fkdrl``."""
    if os.environ.get("FKDRL_LOG_DIR"):
        return Path(os.environ["FKDRL_LOG_DIR"])
    state = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(state) / "fkdrl"


def write_crash_log(argv: Sequence[str], report: str) -> Path | None:
    """Write ``report`` (a traceback) with the command line and versions to a new file in
    :func:`crash_log_dir` (or, when that cannot be written, the temporary folder); returns
    its path, or ``None`` when nothing could be written."""
    text = (f"fkdrl {fkdrl_version()}, Python {platform.python_version()} on {platform.platform()}\n"
            f"time: {time.strftime('%Y-%m-%dT%H:%M:%S%z')}\n"
            f"command: fkdrl {' '.join(argv)}\n\n{report}")
    prefix = f"crash-{time.strftime('%Y%m%d-%H%M%S')}-"
    for folder in (crash_log_dir(), Path(tempfile.gettempdir())):
        try:
            folder.mkdir(parents=True, exist_ok=True)
            fd, name = tempfile.mkstemp(prefix=prefix, suffix=".log", dir=folder)
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(text)
            return Path(name)
        except OSError:
            continue
    return None


def _os_error_text(err: OSError) -> str:
    what = err.strerror or str(err)
    if err.filename is None:
        return what
    text = f"{what}: {err.filename}"
    return text if err.filename2 is None else f"{text} -> {err.filename2}"


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread as Ctrl-C raises :class:`KeyboardInterrupt`, so that
    whatever a verb does on Ctrl-C (clean up, keep what it finished) it does on SIGTERM too."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_terminated(signum: int, frame: object) -> None:
    del frame
    raise Terminated(signum)


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """While the block runs (main thread only), SIGTERM raises :class:`Terminated`, a
    :class:`KeyboardInterrupt`: without it, SIGTERM ends the process at once, with no
    clean-up and no message, where Ctrl-C says ``interrupted``. A verb may still install its
    own handler inside the block (the runner's safe stop); the one before is put back."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def main(argv: Sequence[str] | None = None) -> int:
    """Run one ``fkdrl`` command and return its exit status (also for ``--help`` and parse
    errors, which argparse ends with ``SystemExit``)."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    try:
        with sigterm_as_interrupt():
            return _main(args_list)
    except KeyboardInterrupt as err:  # one that came after _main's handler
        return _interrupted(err)


def _interrupted(err: KeyboardInterrupt) -> int:
    if isinstance(err, Terminated):
        print(f"fkdrl: interrupted ({err})", file=sys.stderr)
        return 128 + err.signum
    print("fkdrl: interrupted", file=sys.stderr)
    return 130


def _main(args_list: list[str]) -> int:
    try:
        parser = build_parser()
        try:
            args = parser.parse_args(args_list)
        except SystemExit as done:  # --help (0), or a parse error already printed (2)
            return done.code if isinstance(done.code, int) else EXIT_USAGE
        func = getattr(args, "func", None)
        if func is None:
            parser.print_help()
            return 0 if args.command is None else EXIT_USAGE
        check = getattr(args, "check_args", None)
        if check is not None:
            check(args)
        # A verb names the extra it needs with set_defaults(extra=...); any module of an extra
        # that is missing is named with the extra that brings it.
        with needs_extra(getattr(args, "extra", None), verb_name(args)):
            return int(func(args) or 0)
    except CliError as err:
        print(f"fkdrl: error: {one_line(err)}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt as err:
        return _interrupted(err)
    except BrokenPipeError:
        # Output piped into `head` and the reader went away: stop quietly, as Unix tools do.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141
    except Exception as err:
        if isinstance(err, _loaded(SAFE_STOP_ERRORS)):
            print(f"fkdrl: safe stop: {one_line(err)}", file=sys.stderr)
            return EXIT_SAFE_STOP
        if isinstance(err, _loaded(EXPECTED_ERRORS)):
            print(f"fkdrl: error: {one_line(err)}", file=sys.stderr)
            return EXIT_USAGE
        if isinstance(err, OSError):
            # A path the user gave (or the folder a verb writes into) cannot be used.
            print(f"fkdrl: error: {one_line(_os_error_text(err))}", file=sys.stderr)
            return EXIT_USAGE
        log = write_crash_log(args_list, traceback.format_exc())
        where = f"the traceback is in {log}" if log is not None else \
            "and no log file could be written"
        print(f"fkdrl: internal error (a bug in fkdrl, please report it with its log): "
              f"{type(err).__name__}: {one_line(err)[:300]}; {where}", file=sys.stderr)
        return EXIT_BUG


if __name__ == "__main__":
    sys.exit(main())
