"""The typed errors of the servo bus.

Every failure of a port or of a transaction on the bus is a :class:`ServoBusError`. Errors of
the byte protocol (:mod:`firmware_protocol.errors`) and of pyserial are wrapped with
``raise ... from err`` so the cause stays attached.

::

    ServoBusError
    ├── BusTimeoutError            a reply did not arrive (in full) before its deadline
    │   └── MissingServoError      one servo never answers, even after the retries
    ├── ChecksumError              replies kept failing their checksum / CRC
    ├── MalformedReplyError        replies were intact but did not fit the request
    ├── ServoStatusError           a servo answered with error flags set
    ├── PortClosedError            the port is closed (or was closed under a running loop)
    ├── PortOpenError              the port could not be opened
    │   └── PortBusyError          another process (or bus) holds the port
    └── UnsupportedOperationError  the protocol family has no such operation
"""

from __future__ import annotations

import enum


class ServoBusError(Exception):
    """Base of every error of the transport and the servo bus."""


class BusTimeoutError(ServoBusError):
    """No (complete) reply before the deadline; ``servo_ids`` are the servos still missing."""

    def __init__(self, message: str, servo_ids: tuple[int, ...] = ()) -> None:
        super().__init__(message)
        self.servo_ids = servo_ids


class MissingServoError(BusTimeoutError):
    """Servo ``servo_id`` does not answer: absent, powered off, on another baud rate or id."""

    def __init__(self, servo_id: int, message: str | None = None) -> None:
        super().__init__(message or f"servo id {servo_id} does not answer", (servo_id,))
        self.servo_id = servo_id


class ChecksumError(ServoBusError):
    """Replies kept failing their checksum (Feetech, LX) or CRC (Dynamixel) after the retries."""


class MalformedReplyError(ServoBusError):
    """Replies from ``servo_ids`` came intact (checksum good) but did not fit the request:
    the wrong number of data bytes, or (LX) an answer to another command, after the
    retries; or reply bytes that could not be decoded as the value asked for."""

    def __init__(self, message: str, servo_ids: tuple[int, ...] = ()) -> None:
        super().__init__(message)
        self.servo_ids = servo_ids


class ServoStatusError(ServoBusError):
    """Servo ``servo_id`` answered with error flags set; ``flags`` is the family's ``IntFlag``
    (:class:`firmware_protocol.feetech.FeetechStatus`, ...), decoded into names in the message."""

    def __init__(self, servo_id: int, flags: enum.IntFlag | int) -> None:
        names = _flag_names(flags)
        super().__init__(f"servo {servo_id} reports error 0x{int(flags):02X} ({names})")
        self.servo_id = servo_id
        self.flags = flags


class PortClosedError(ServoBusError):
    """The port is closed, or was closed while a transaction was in flight."""


class PortOpenError(ServoBusError):
    """The port could not be opened (no such device, busy, permission, bad URL)."""


class PortBusyError(PortOpenError):
    """Someone else has ``port`` open: another process, or another bus in this one (the bus
    opens its ports exclusively, see :func:`hil.transport.open_transport`)."""

    def __init__(self, port: str) -> None:
        super().__init__(f"port {port} is busy: another program (or another bus in this one) "
                         "has it open")
        self.port = port


class UnsupportedOperationError(ServoBusError):
    """The protocol family has no such operation (for example a sync read on LX servos)."""


def _flag_names(flags: enum.IntFlag | int) -> str:
    if isinstance(flags, enum.IntFlag):
        known = [m.name for m in type(flags) if m.value and m in flags and m.name]
        rest = int(flags) & ~sum(m.value for m in type(flags) if m in flags)
        if rest:
            known.append(f"bits 0x{rest:02X}")
        return ", ".join(known) or "none"
    return f"bits 0x{int(flags):02X}"
