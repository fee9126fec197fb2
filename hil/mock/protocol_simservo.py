"""pyserial URL handler for ``simservo://``: a port onto a mock robot in this process.

::

    simservo://arm4?protocol=feetech&drop=0.01&seed=3     a new MockRobot, owned by the port
    simservo://@mock1                                      an existing MockRobot (its .url)

Query options of a new robot: ``protocol`` (feetech, scs, dynamixel, lx), ``seed``,
``realtime`` (1: wall clock, the default; 0: lock-step), ``timing`` (1: model byte times),
``baud`` (the servos' baud rate, default 1000000; LX 115200), ``torque`` (1: start holding the home
pose), ``realism`` (a realism profile of the simulated arm: ``ideal``, the default,
``worn`` or ``worn-x2``) and ``realism_seed`` (which arm of that profile), and every
:class:`~hil.mock.faults.FaultConfig` field (``drop``, ``corrupt``, ``missing=3``,
``zero_offset=10,0,-5,0``, ``backlash=12``, ``friction``, ``torque_limit``, ``echo``, ...).
docs/testing.md has the table of every option, its type, default and meaning; the pytest
plugin's ``fkdrl_robot`` marker and ``fkdrl mock serve`` take the same options. The robot may
also be a robot file path: ``simservo:///path/to/robot.yaml?...``::

    simservo://arm4?protocol=feetech&realtime=0&realism=worn&realism_seed=3

pyserial finds this module as ``hil.mock.protocol_simservo`` once
:func:`hil.transport.register_url_handlers` has added ``hil.mock`` to
``serial.protocol_handler_packages``. The port's ``clock``/``sleep`` are the robot's, so a
lock-stepped bus waits on simulated time.
"""

from __future__ import annotations

import urllib.parse
from typing import Any

from serial.serialutil import PortNotOpenError, SerialBase, SerialException

from hil.mock.faults import FaultConfig

_ROBOT_OPTIONS = {"protocol", "seed", "realtime", "timing", "baud", "torque", "realism",
                  "realism_seed"}
_FOREVER = 1e9


def _flag(value: str) -> bool:
    return value.lower() in ("1", "true", "yes", "on")


def robot_from_url(url: str) -> tuple[Any, bool]:
    """The :class:`~hil.mock.MockRobot` a ``simservo://`` URL names, and whether the port
    owns it (created it, so closes it)."""
    from hil.mock.robot import MockRobot, attached

    parts = urllib.parse.urlsplit(url)
    if parts.scheme != "simservo":
        raise SerialException(f"expected a simservo:// URL, got {url!r}")
    if parts.netloc.startswith("@"):
        try:
            return attached(parts.netloc[1:]), False
        except LookupError as err:
            raise SerialException(str(err)) from err
    robot = parts.netloc or parts.path
    if not robot:
        raise SerialException(f"{url!r}: name a robot, e.g. simservo://arm4?protocol=feetech")
    query = {k: v[-1] for k, v in urllib.parse.parse_qs(parts.query, keep_blank_values=True).items()}
    opts = {k: query.pop(k) for k in list(query) if k in _ROBOT_OPTIONS}
    try:
        faults = FaultConfig.from_options(query)
        mock = MockRobot(
            robot, opts.get("protocol", "feetech"), faults=faults,
            seed=int(opts.get("seed", 0)), realtime=_flag(opts.get("realtime", "1")),
            timing=_flag(opts.get("timing", "1")),
            baud=int(opts["baud"]) if "baud" in opts else None,
            torque_on=_flag(opts.get("torque", "1")),
            realism=opts.get("realism"), realism_seed=int(opts.get("realism_seed", 0)))
    except (ValueError, LookupError, NotImplementedError) as err:
        raise SerialException(f"{url!r}: {err}") from err
    return mock, True


class Serial(SerialBase):  # type: ignore[misc,unused-ignore]  # pyserial ships no type hints
    """A pyserial port whose other end is a :class:`~hil.mock.MockRobot`."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.robot: Any = None
        self._owns_robot = False
        self.is_open: bool = False
        super().__init__(*args, **kwargs)

    def open(self) -> None:
        if self.is_open:
            raise SerialException("Port is already open.")
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        self.robot, self._owns_robot = robot_from_url(str(self._port))
        self.is_open = True

    def close(self) -> None:
        if self.is_open:
            self.is_open = False
            if self._owns_robot and self.robot is not None:
                self.robot.close()
        super().close()

    def _reconfigure_port(self) -> None:
        if not isinstance(self._baudrate, int) or not 0 < self._baudrate < 2**32:
            raise ValueError(f"invalid baudrate: {self._baudrate!r}")

    # The robot's clock: a lock-stepped bus waits on simulated time.
    def clock(self) -> float:
        return float(self.robot.clock())

    def sleep(self, seconds: float) -> None:
        self.robot.sleep(seconds)

    @property
    def in_waiting(self) -> int:
        if not self.is_open:
            raise PortNotOpenError()
        return int(self.robot.host_in_waiting())

    def read(self, size: int = 1) -> bytes:
        if not self.is_open:
            raise PortNotOpenError()
        timeout = _FOREVER if self._timeout is None else float(self._timeout)
        try:
            data = self.robot.host_read(size, timeout)
        except OSError as err:
            self._gone()
            raise PortNotOpenError() from err
        if not self.is_open:
            raise PortNotOpenError()
        return bytes(data)

    def _gone(self) -> None:
        """The robot was closed under the port: like an adapter unplugged, the port is gone."""
        self.is_open = False

    def write(self, data: bytes | bytearray | memoryview) -> int:
        if not self.is_open:
            raise PortNotOpenError()
        payload = bytes(data)
        try:
            self.robot.host_write(payload, self._baudrate)
        except OSError as err:
            self._gone()
            raise PortNotOpenError() from err
        return len(payload)

    def reset_input_buffer(self) -> None:
        if not self.is_open:
            raise PortNotOpenError()
        self.robot.host_reset_input()

    def reset_output_buffer(self) -> None:
        if not self.is_open:
            raise PortNotOpenError()

    def flush(self) -> None:
        if not self.is_open:
            raise PortNotOpenError()

    @property
    def out_waiting(self) -> int:
        return 0

    # Modem lines do not exist on the mock line.
    def _update_rts_state(self) -> None:
        pass

    def _update_dtr_state(self) -> None:
        pass

    def _update_break_state(self) -> None:
        pass

    @property
    def cts(self) -> bool:
        return True

    @property
    def dsr(self) -> bool:
        return True

    @property
    def ri(self) -> bool:
        return False

    @property
    def cd(self) -> bool:
        return True
