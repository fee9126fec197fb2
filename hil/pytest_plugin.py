"""pytest plugin: test code for a servo arm against the mock robot, then on the real bus.

Installed with the package (entry point ``pytest11: fkdrl``), so a test file needs no
conftest. docs/testing.md shows a test file and how to run it in CI and on the arm.

Fixtures (each per test; the ones below a fixture build on it):

* ``fkdrl_model``: the :class:`~policies.robot.RobotModel` of the marker's robot.
* ``fkdrl_mock``: an in-process :class:`~hil.mock.MockRobot`, lock-step by default (simulated
  time moves only while the test waits on the bus, so seconds of motion cost no wall time).
* ``fkdrl_port``: the port to open, ``fkdrl_mock.url`` (``simservo://@...``) or ``--hil-port``.
* ``fkdrl_bus``: a :class:`~hil.bus.ServoBus` on ``fkdrl_port``, closed after the test. Let
  time pass with ``fkdrl_bus.transport.sleep(s)``: simulated on the mock, real on hardware.
* ``fkdrl_policy``: the policy shipped for the robot (override the fixture to test yours).
* ``fkdrl_runner``: a :class:`~hil.runner.PolicyRunner` of ``fkdrl_policy`` on ``fkdrl_bus``,
  on the bus's clock.
* ``fkdrl_pty``: the pseudo-terminal path of a ``fkdrl mock serve`` subprocess (real time), for
  code that opens a device path itself.

The robot and the mock are set by a marker on the test, class or module (the closest wins)::

    @pytest.mark.fkdrl_robot("so101", realism="worn", drop=0.01)

Its first argument is a built-in robot name or a robot YAML path (default ``arm4``); its
keywords are the ``simservo://`` URL options (docs/testing.md has the table: ``protocol``,
``realtime``, ``timing``, ``torque``, ``seed``, ``baud``, ``realism``, ``realism_seed`` and
every fault), ``realtime`` defaulting to false here. The marker as data is the
``fkdrl_robot_spec`` fixture (a :class:`RobotSpec`); parametrize it to run a test on several
robots or mocks.

``--hil-port PORT`` (or ``HIL_PORT``) runs the same tests on a real bus: ``fkdrl_port`` is
that port, the bus speaks ``--hil-protocol`` (``HIL_PROTOCOL``; default the marker's protocol,
else the robot's servo family) at ``--hil-baud`` (``HIL_BAUD``; default the family's), the
mock's options are ignored, and tests that use ``fkdrl_mock`` or ``fkdrl_pty`` skip. Tests
marked ``hardware`` run only with ``--hil-port``.

Importing this module loads neither torch nor pybullet: pybullet loads when a test first uses
``fkdrl_mock``, and the on-robot modules when a test uses a fixture.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import subprocess
import sys
import urllib.parse
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

MARKER = "fkdrl_robot"
PROTOCOLS = ("feetech", "scs", "dynamixel", "lx")
"""``hil.bus.PROTOCOLS``, spelled out so that loading the plugin imports no bus code."""
DEFAULT_ROBOT = "arm4"
SERVE_STARTUP_TIMEOUT_S = 60.0
"""Longest wait for ``fkdrl mock serve`` to print its pty (it loads pybullet first)."""

# simservo:// options that ``fkdrl mock serve`` spells differently (the rest: _ to -).
_SERVE_FLAG = {"stall_after_s": "--stall-after"}
_SERVE_SWITCH = {"timing": "--no-timing", "torque": "--torque-off"}  # given when false


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("fkdrl", "fkdrl-hil: the mock robot or a real servo bus")
    group.addoption("--hil-port", default=os.environ.get("HIL_PORT") or None, metavar="PORT",
                    help="run the fkdrl fixtures on this real bus (a device path such as "
                         "/dev/ttyUSB0, the pty of fkdrl mock serve, any pyserial URL) instead "
                         "of the in-process mock; tests that need the mock skip "
                         "(default: $HIL_PORT)")
    group.addoption("--hil-protocol", default=os.environ.get("HIL_PROTOCOL") or None,
                    choices=PROTOCOLS, metavar="PROTOCOL",
                    help="servo protocol on --hil-port: feetech, scs, dynamixel or lx "
                         "(default: $HIL_PROTOCOL, else the marker's, else the robot's family)")
    # argparse converts a string default with the option's type: a bad $HIL_BAUD is a usage
    # error naming --hil-baud, not a crash of every pytest run.
    group.addoption("--hil-baud", type=int, default=os.environ.get("HIL_BAUD") or None,
                    metavar="BAUD",
                    help="baud rate on --hil-port (default: $HIL_BAUD, else the family's: "
                         "1000000, 115200 for lx)")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "hardware: needs a real servo bus; runs only with --hil-port (and "
                   "--hil-protocol)")
    config.addinivalue_line(
        "markers", f"{MARKER}(robot='arm4', **options): the robot of the fkdrl fixtures and "
                   "the options of its mock (simservo:// URL options; docs/testing.md)")


def pytest_report_header(config: pytest.Config) -> str:
    port = config.getoption("--hil-port")
    if port:
        protocol = config.getoption("--hil-protocol") or "the marker's or the robot's family"
        return f"fkdrl: real bus on {port}, protocol {protocol}"
    return "fkdrl: in-process mock robot (lock-step unless a test's marker says realtime)"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--hil-port"):
        return
    skip = pytest.mark.skip(reason="hardware: run with --hil-port PORT (and --hil-protocol)")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)


@dataclass(frozen=True)
class RobotSpec:
    """The robot of the fkdrl fixtures and the options of its mock: ``robot`` (a built-in name
    or a robot YAML path) and ``simservo://`` options as Python values (``missing=(3,)``,
    ``torque=False``), kept as the URL's strings. ``realtime`` defaults to false (lock-step).

    A test's ``fkdrl_robot`` marker makes one; parametrizing the ``fkdrl_robot_spec`` fixture
    with several runs a test on each::

        @pytest.mark.parametrize("fkdrl_robot_spec", [RobotSpec("arm4"), RobotSpec("so101")])
    """

    robot: str = DEFAULT_ROBOT
    options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        robot = str(self.robot)
        if robot.endswith((".yaml", ".yml")):
            robot = str(Path(robot).resolve())
        object.__setattr__(self, "robot", robot)
        object.__setattr__(self, "options",
                           {k: _option_text(v) for k, v in self.options.items()})

    @classmethod
    def from_marker(cls, marker: pytest.Mark | None) -> RobotSpec:
        if marker is None:
            return cls()
        if len(marker.args) > 1:
            raise pytest.UsageError(f"@pytest.mark.{MARKER} takes one robot, got {marker.args}")
        options = dict(marker.kwargs)
        robot = marker.args[0] if marker.args else options.pop("robot", DEFAULT_ROBOT)
        options.pop("robot", None)
        return cls(robot, options)

    @property
    def url(self) -> str:
        """The ``simservo://`` URL of this mock (``simservo:///abs/robot.yaml?...`` for a file)."""
        query = {"realtime": "0", **self.options}
        return f"simservo://{self.robot}?{urllib.parse.urlencode(query)}"

    def serve_args(self) -> list[str]:
        """The same mock as ``fkdrl mock serve`` arguments (which always runs in real time)."""
        args = ["--robot", self.robot]
        for key, value in self.options.items():
            if key == "realtime":
                continue
            if key in _SERVE_SWITCH:
                if value.lower() in ("0", "false", "no", "off"):
                    args.append(_SERVE_SWITCH[key])
                continue
            flag = _SERVE_FLAG.get(key, "--" + key.replace("_", "-"))
            if key == "echo":
                if value.lower() in ("1", "true", "yes", "on"):
                    args.append(flag)
                continue
            args += [flag, value]
        return args


def _option_text(value: Any) -> str:
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, list | tuple):
        return ",".join(str(v) for v in value)
    return str(value)


def _real_port(request: pytest.FixtureRequest) -> str | None:
    port = request.config.getoption("--hil-port")
    return str(port) if port else None


def _skip_on_hardware(request: pytest.FixtureRequest, what: str) -> None:
    port = _real_port(request)
    if port:
        pytest.skip(f"mock only: {what} needs the mock robot, and --hil-port {port} runs the "
                    "fkdrl fixtures on a real bus")


@pytest.fixture
def fkdrl_robot_spec(request: pytest.FixtureRequest) -> RobotSpec:
    """The robot and mock options of this test (its closest ``fkdrl_robot`` marker)."""
    return RobotSpec.from_marker(request.node.get_closest_marker(MARKER))


@pytest.fixture
def fkdrl_model(fkdrl_robot_spec: RobotSpec) -> Any:
    """The :class:`~policies.robot.RobotModel` of the marker's robot."""
    from policies.robot import RobotModelError, load_robot

    try:
        return load_robot(fkdrl_robot_spec.robot)
    except RobotModelError as err:
        pytest.fail(f"@pytest.mark.{MARKER}: {err}", pytrace=False)


def _protocol(request: pytest.FixtureRequest, spec: RobotSpec, model: Any) -> str:
    chosen = request.config.getoption("--hil-protocol") if _real_port(request) else None
    return str(chosen or spec.options.get("protocol") or model.servos[0].family)


@pytest.fixture
def fkdrl_mock(request: pytest.FixtureRequest, fkdrl_robot_spec: RobotSpec,
               fkdrl_model: Any) -> Iterator[Any]:
    """An in-process :class:`~hil.mock.MockRobot` as the marker describes it (lock-step
    unless ``realtime=True``); skips with ``--hil-port``."""
    _skip_on_hardware(request, "fkdrl_mock")
    try:
        import pybullet  # noqa: F401
    except ImportError:
        pytest.fail("the mock robot needs pybullet: pip install 'fkdrl-hil[sim]'", pytrace=False)
    from serial import SerialException

    from hil.mock.protocol_simservo import robot_from_url

    spec = fkdrl_robot_spec
    if "protocol" not in spec.options:
        spec = RobotSpec(spec.robot, {"protocol": fkdrl_model.servos[0].family, **spec.options})
    try:
        mock, _ = robot_from_url(spec.url)
    except SerialException as err:
        pytest.fail(f"@pytest.mark.{MARKER}: {err}", pytrace=False)
    with mock:
        yield mock


@pytest.fixture
def fkdrl_port(request: pytest.FixtureRequest) -> str:
    """The port the bus opens: ``--hil-port`` when given, else the mock's ``simservo://@``
    URL."""
    port = _real_port(request)
    if port:
        return port
    return str(request.getfixturevalue("fkdrl_mock").url)


@pytest.fixture
def fkdrl_bus(request: pytest.FixtureRequest, fkdrl_robot_spec: RobotSpec, fkdrl_model: Any,
              fkdrl_port: str) -> Iterator[Any]:
    """A :class:`~hil.bus.ServoBus` of the robot's servos on ``fkdrl_port``, closed after."""
    from hil.bus import BusConfig, default_baud, open_bus

    protocol = _protocol(request, fkdrl_robot_spec, fkdrl_model)
    if _real_port(request):
        baud = request.config.getoption("--hil-baud") or default_baud(protocol)
    else:
        baud = request.getfixturevalue("fkdrl_mock").baud
    with open_bus(fkdrl_port, protocol, fkdrl_model, config=BusConfig(baudrate=baud)) as bus:
        yield bus


@pytest.fixture
def fkdrl_policy(fkdrl_model: Any) -> Any:
    """The policy shipped for the robot (:func:`policies.onnx_policy.shipped_policy_path`);
    define a fixture of this name in your conftest to run yours."""
    from policies.onnx_policy import OnnxPolicy, shipped_policy_path

    path = shipped_policy_path(fkdrl_model.name)
    if not path.exists():
        pytest.fail(f"no policy is shipped for robot {fkdrl_model.name!r}: override the "
                    "fkdrl_policy fixture with OnnxPolicy.load(your_file, fkdrl_model)",
                    pytrace=False)
    return OnnxPolicy.load(path, fkdrl_model)


@pytest.fixture
def fkdrl_runner(fkdrl_bus: Any, fkdrl_model: Any, fkdrl_policy: Any) -> Iterator[Any]:
    """A :class:`~hil.runner.PolicyRunner` of ``fkdrl_policy`` on ``fkdrl_bus`` (default
    config, on the bus's clock); ``connect()`` and ``enable()`` it, or hand it to
    :func:`~hil.runner.run_lifecycle`. Closed after the test (the arm keeps holding)."""
    from hil.runner import PolicyRunner

    runner = PolicyRunner(fkdrl_bus, fkdrl_model, fkdrl_policy)
    yield runner
    with contextlib.suppress(Exception):  # the bus may be gone: the test said why
        runner.close()


@pytest.fixture
def fkdrl_pty(request: pytest.FixtureRequest, fkdrl_robot_spec: RobotSpec) -> Iterator[str]:
    """The pseudo-terminal of ``fkdrl mock serve`` run with the marker's robot and options (in
    real time, a subprocess), stopped after the test; skips with ``--hil-port``."""
    _skip_on_hardware(request, "fkdrl_pty")
    with MockServe(fkdrl_robot_spec.serve_args()) as path:
        yield path


class MockServe:
    """``python -m hil mock serve ARGS`` in a subprocess; entering it gives the pty path the
    server prints first, leaving it stops the server (SIGTERM, as a service manager would)."""

    def __init__(self, args: list[str]) -> None:
        self.args = args
        self.proc: subprocess.Popen[str] | None = None

    def __enter__(self) -> str:
        self.proc = subprocess.Popen([sys.executable, "-m", "hil", "mock", "serve", *self.args],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], SERVE_STARTUP_TIMEOUT_S)
        line = self.proc.stdout.readline().strip() if ready else ""
        if not line.startswith("/dev/"):
            self.proc.kill()
            _, err = self.proc.communicate()
            pytest.fail(f"fkdrl mock serve {' '.join(self.args)} printed {line!r}: {err}",
                        pytrace=False)
        return line

    def __exit__(self, *exc: object) -> None:
        proc = self.proc
        if proc is None:
            return
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()
