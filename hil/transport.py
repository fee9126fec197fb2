"""Byte transports: the tiny interface the servo bus talks through, and how ports are opened.

Every port, real or not, is opened with :func:`serial.serial_for_url`, so ``/dev/ttyUSB0``,
``COM3``, ``socket://host:port``, ``loop://`` and the mock robot's ``simservo://`` scheme all
take the same code path (:func:`open_transport`). The bus sees only :class:`Transport`:
``write``, ``read`` with a timeout, ``reset_input_buffer`` and ``close``.

Time: a transport carries the clock its timeouts run on (``clock``, ``sleep``). For a real
port that is :func:`time.monotonic`; the lock-stepped mock robot supplies its simulated clock,
so retries and backoff in tests cost no wall time and are deterministic.
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import serial

from hil.errors import PortBusyError, PortClosedError, PortOpenError, ServoBusError

MOCK_HANDLER_PACKAGE = "hil.mock"
"""Package holding ``protocol_simservo``: pyserial's URL handler for ``simservo://``."""

DEFAULT_BAUDRATE = 1_000_000

TIMEOUT_STEP_S = 0.001
"""Read timeouts of a second or less are set on the port rounded down to this step (see
:class:`SerialTransport`)."""

try:  # POSIX: pyserial's tcflush/tcsetattr raise termios.error, which is no OSError
    from termios import error as _TermiosError
except ImportError:  # Windows
    class _TermiosError(Exception):  # type: ignore[no-redef]
        """Stand-in where there is no termios."""

_PORT_ERRORS = (serial.SerialException, OSError, ValueError, TypeError, AttributeError,
                _TermiosError)
"""What pyserial raises when a port fails or a device is unplugged mid-call."""

_GONE_ERRNOS = {errno.EIO, errno.ENXIO, errno.ENODEV, errno.EBADF}
"""errno values meaning the device went away (USB adapter unplugged, pty server ended)."""

_BUSY_ERRNOS = {errno.EBUSY, errno.EWOULDBLOCK, errno.EAGAIN}
"""errno values of an open that fails because someone else has the port: ``EBUSY`` from
the kernel (a tty in exclusive mode, TIOCEXCL), ``EWOULDBLOCK`` from pyserial's ``flock``."""


@runtime_checkable
class Transport(Protocol):
    """What the bus needs of a byte stream."""

    @property
    def is_open(self) -> bool: ...

    @property
    def baudrate(self) -> int: ...

    def write(self, data: bytes) -> None:
        """Send ``data`` (returns once it is handed to the driver)."""
        ...

    def read(self, size: int, timeout_s: float) -> bytes:
        """Up to ``size`` bytes: returns as soon as ``size`` bytes arrived, or what arrived
        within ``timeout_s`` seconds (possibly nothing)."""
        ...

    def reset_input_buffer(self) -> None:
        """Drop bytes received and not yet read (stale replies from an earlier request)."""
        ...

    def close(self) -> None: ...

    def clock(self) -> float:
        """Monotonic seconds on the clock this transport's timeouts run on."""
        ...

    def sleep(self, seconds: float) -> None:
        """Wait ``seconds`` on that clock."""
        ...


def register_url_handlers() -> None:
    """Make ``simservo://`` known to :func:`serial.serial_for_url` (idempotent).

    Explicit rather than an import side effect: :func:`open_transport` calls it.
    """
    if MOCK_HANDLER_PACKAGE not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append(MOCK_HANDLER_PACKAGE)


class SerialTransport:
    """A :class:`Transport` over a pyserial port object (``serial.Serial`` or a URL handler).

    pyserial's ``timeout`` setter reconfigures a real port (``tcgetattr`` and, when the
    settings differ, ``tcsetattr``), so the timeout is only set when it changes. A control
    loop asks for nearly the same timeout every time (the time left to a deadline, a few
    microseconds apart), so the port keeps a timeout rounded down to
    :data:`TIMEOUT_STEP_S`; a read that comes back short before the caller's timeout is
    over reads on for the rest of it, so the caller still waits exactly ``timeout_s``.
    """

    def __init__(self, port: serial.SerialBase) -> None:
        self.port = port
        self._timeout: float | None = port.timeout
        # The lock-stepped mock brings its own simulated clock; real ports use wall time.
        self._clock: Callable[[], float] = getattr(port, "clock", time.monotonic)
        self._sleep: Callable[[float], None] = getattr(port, "sleep", time.sleep)

    def __repr__(self) -> str:
        return f"SerialTransport({self.port.portstr or self.port.port!r})"

    @property
    def is_open(self) -> bool:
        return bool(self.port.is_open)

    @property
    def baudrate(self) -> int:
        return int(self.port.baudrate)

    @property
    def name(self) -> str:
        return str(self.port.portstr or self.port.port)

    def set_baudrate(self, baudrate: int) -> None:
        """Change the line rate (a scan over baud rates)."""
        try:
            self.port.baudrate = int(baudrate)
        except (serial.SerialException, OSError, ValueError) as err:
            raise self._io_error(err) from err

    def clock(self) -> float:
        return self._clock()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            self._sleep(seconds)

    def _io_error(self, err: BaseException) -> ServoBusError:
        if not self.port.is_open:
            return PortClosedError(f"port {self.name} is closed")
        code = getattr(err, "errno", None)
        if code is None and isinstance(err, _TermiosError) and err.args:
            code = err.args[0]
        if code in _GONE_ERRNOS:
            return PortClosedError(f"port {self.name} went away: {err}")
        return ServoBusError(f"port {self.name}: {err}")

    def write(self, data: bytes) -> None:
        if not self.port.is_open:
            raise PortClosedError(f"port {self.name} is closed")
        try:
            self.port.write(data)
        except _PORT_ERRORS as err:
            raise self._io_error(err) from err

    def read(self, size: int, timeout_s: float) -> bytes:
        if not self.port.is_open:
            raise PortClosedError(f"port {self.name} is closed")
        if size <= 0:
            return b""
        timeout = max(0.0, timeout_s)
        try:
            if timeout > 1.0 or timeout < TIMEOUT_STEP_S:
                return self._read_for(size, timeout)
            end = self._clock() + timeout
            data = self._read_for(size, math.floor(timeout / TIMEOUT_STEP_S) * TIMEOUT_STEP_S)
            if len(data) < size and (left := end - self._clock()) > 0:
                data += self._read_for(size - len(data), left)
            return data
        except _PORT_ERRORS as err:
            raise self._io_error(err) from err

    def _read_for(self, size: int, timeout: float) -> bytes:
        if self._timeout is None or abs(self._timeout - timeout) > 1e-9:
            self.port.timeout = timeout
            self._timeout = timeout
        return bytes(self.port.read(size))

    def reset_input_buffer(self) -> None:
        if not self.port.is_open:
            raise PortClosedError(f"port {self.name} is closed")
        try:
            self.port.reset_input_buffer()
        except _PORT_ERRORS as err:
            raise self._io_error(err) from err

    def close(self) -> None:
        with contextlib.suppress(serial.SerialException, OSError):
            self.port.close()

    def __enter__(self) -> SerialTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_transport(url: str, baudrate: int = DEFAULT_BAUDRATE, **kwargs: Any) -> SerialTransport:
    """Open ``url`` (a device path or any pyserial URL, ``simservo://`` included) as 8N1 at
    ``baudrate``, exclusively; extra keyword arguments go to :func:`serial.serial_for_url`.

    Exclusive: two processes writing requests to one bus would each read the other's
    replies, so a device is locked while open (pyserial's ``exclusive=True``: an advisory
    ``flock`` on POSIX, held until the port is closed; Windows opens COM ports exclusively
    anyway). A second open of a locked port, from this process or another, fails at once.
    The lock binds programs that ask for it (this one, pyserial with ``exclusive=True``);
    the vendors' SDKs do not. URL handlers (``loop://``, ``socket://``, ``simservo://``)
    take the option and ignore it: an in-process mock is not shared with other processes.

    Raises :class:`PortBusyError` naming the port when another holder has it,
    :class:`PortOpenError` naming the port when it cannot be opened for another reason.
    """
    register_url_handlers()
    kwargs.setdefault("exclusive", True)
    try:
        port = serial.serial_for_url(url, baudrate=baudrate, timeout=0.0, write_timeout=1.0,
                                     **kwargs)
    except (serial.SerialException, OSError, ValueError) as err:
        if getattr(err, "errno", None) in _BUSY_ERRNOS:
            raise PortBusyError(url) from err
        raise PortOpenError(_open_error_text(url, err)) from err
    return SerialTransport(port)


def _open_error_text(url: str, err: BaseException) -> str:
    """Why ``url`` did not open, in one clause: pyserial's own message repeats the port
    twice (``could not open port X: [Errno 2] No such file or directory: 'X'``)."""
    code = getattr(err, "errno", None)
    if code == errno.ENOENT:
        why = "no such device"
    elif code in (errno.EACCES, errno.EPERM):
        why = "permission denied (the udev rule in the README gives your user the adapter)"
    else:
        why = str(err)
    # A device path, not a URL (simservo://, socket://): the adapter may be on another one.
    hint = "" if "://" in url else "; `fkdrl bus ports` lists the serial adapters"
    return f"cannot open {url!r}: {why}{hint}"


# -- FTDI latency timer (Linux) -----------------------------------------------------------
# FTDI USB adapters buffer received bytes for up to the latency timer (16 ms by default)
# before handing them to the host, which caps a request/reply bus at ~30 transactions/s.
# The kernel exposes the timer in sysfs: /sys/bus/usb-serial/devices/ttyUSB0/latency_timer
# (https://www.kernel.org/doc/html/latest/usb/usb-serial.html, ftdi_sio driver).

def latency_timer_path(device: str) -> Path | None:
    """The sysfs latency-timer file of an FTDI device such as ``/dev/ttyUSB0``, if any."""
    if "://" in device:
        return None
    name = os.path.basename(os.path.realpath(device))
    path = Path("/sys/bus/usb-serial/devices") / name / "latency_timer"
    return path if path.exists() else None


def read_latency_timer(device: str) -> int | None:
    """The adapter's latency timer in ms, or ``None`` when the device has none."""
    path = latency_timer_path(device)
    if path is None:
        return None
    try:
        return int(path.read_text().strip())
    except (OSError, ValueError):
        return None


def set_latency_timer(device: str, ms: int = 1) -> None:
    """Set the FTDI latency timer (needs write access to sysfs, e.g. a udev rule)."""
    path = latency_timer_path(device)
    if path is None:
        raise ServoBusError(f"{device} has no FTDI latency timer")
    try:
        path.write_text(f"{int(ms)}\n")
    except OSError as err:
        raise ServoBusError(f"cannot set the latency timer of {device}: {err}") from err
