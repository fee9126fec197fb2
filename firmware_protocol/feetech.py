"""Feetech SCS/STS serial-bus servo protocol (STS3215 of the SO-100/SO-101 arms, SCS series).

Frame (Feetech "Communication Protocol User Manual", sections 1.1 and 1.2)::

    FF FF  ID  LEN  INST|ERROR  PARAM_1 .. PARAM_N  CHK
    LEN = N + 2                  CHK = ~(ID + LEN + INST + PARAM_1 + .. + PARAM_N) & 0xFF

Requests carry an instruction byte, status replies an error byte in the same place, so a
frame alone does not say which it is: the parser is told its role (``"host"`` decodes
replies, ``"servo"`` decodes requests), and a half-duplex echo is recognised by the bytes
announced with ``expect_echo``.

Byte order of multi-byte *register values* (not of the framing, which has none): the
magnetic-encoder STS/SMS series is little-endian, the potentiometer SCS series big-endian
(manual section 1.0; Feetech's SDK ``scs_makeword`` with ``protocol_end`` 0 for STS/SMS and
1 for SCS). :data:`FEETECH_STS` and :data:`FEETECH_SCS` differ only in that.
"""

from __future__ import annotations

import enum

from firmware_protocol.errors import EncodeError, MalformedPacketError
from firmware_protocol.framing import OnError, Role
from firmware_protocol.interface import RegisterProtocol
from firmware_protocol.packets import (
    Echo,
    FactoryReset,
    Request,
    Reset,
    Status,
)
from firmware_protocol.register_codec import RegisterCodec
from firmware_protocol.sum_frame import SumFrame, SumFrameParser, checksum
from firmware_protocol.units import Endian

HEADER = b"\xff\xff"
HEADER_BYTE = 0xFF
MAX_SERVO_ID = 0xFD
"""Highest unicast id (253); 0xFE is broadcast."""
MIN_LENGTH = 2
"""LEN of a frame without parameters: instruction/error byte and checksum."""
MAX_LENGTH = 0xFF
FRAME_OVERHEAD = 6
"""Bytes of a frame with no parameters: header (2), id, LEN, instruction/error, checksum."""


class FeetechInstruction(enum.IntEnum):
    """Instruction bytes (manual section 1.3; RESET 0x0A from the FTServo SDK ``INST.h``)."""

    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    RECOVERY = 0x06
    """Restore the factory control table (the manual's "RESET 0x06")."""
    RESET = 0x0A
    SYNC_READ = 0x82
    SYNC_WRITE = 0x83


class FeetechStatus(enum.IntFlag):
    """Status error byte, bit by bit (Feetech SDK ``ERRBIT_*``; 0 means no error).

    Bits the SDK does not name (4, 6, 7) are kept as raw bits of the value.
    """

    VOLTAGE = 0x01
    ANGLE = 0x02
    OVERHEAT = 0x04
    OVERCURRENT = 0x08
    OVERLOAD = 0x20


NO_ERROR = FeetechStatus(0)
_ERROR_FLAGS = tuple(FeetechStatus(byte) for byte in range(256))
"""Every error byte's flags, made once: building an ``IntFlag`` costs more than a frame."""

FRAME = SumFrame("Feetech", HEADER, MIN_LENGTH, 4, "instruction/error")
"""The Feetech framing: LEN counts the parameters, the instruction/error byte and CHK."""


def _byte(name: str, value: int) -> int:
    if not 0 <= value <= 0xFF:
        raise EncodeError(f"{name} must be 0..255, got {value}")
    return value


def encode_frame(servo_id: int, code: int, params: bytes = b"") -> bytes:
    """One frame: ``code`` is the instruction (request) or error byte (status)."""
    return FRAME.encode(servo_id, code, params)


def split_frame(frame: bytes) -> tuple[int, int, bytes]:
    """``(servo_id, instruction_or_error, params)`` of exactly one complete frame.

    Raises :class:`FrameError` (bad header), :class:`LengthError` or :class:`ChecksumError`.
    """
    return FRAME.split(frame)


# -- requests ------------------------------------------------------------------------
class FeetechCodec(RegisterCodec):
    """The shared instructions with one-byte address and length fields, plus RECOVERY and
    RESET (no parameters)."""

    def encode_other(self, request: Request) -> bytes:
        match request:
            case FactoryReset(servo_id, None):
                return encode_frame(servo_id, FeetechInstruction.RECOVERY)
            case Reset(servo_id):
                return encode_frame(servo_id, FeetechInstruction.RESET)
        return super().encode_other(request)

    def decode_other(self, inst: enum.IntEnum, servo_id: int, params: bytes) -> Request:
        if params:
            raise MalformedPacketError(f"{inst.name} takes no parameters, got {len(params)}")
        if inst is FeetechInstruction.RECOVERY:
            return FactoryReset(servo_id)
        return Reset(servo_id)


CODEC = FeetechCodec("Feetech", FeetechInstruction, 1, MAX_SERVO_ID, FRAME.encode)


def encode_request(request: Request) -> bytes:
    """Frame for one request; raises :class:`EncodeError` for out-of-range fields or a
    request Feetech does not have (reboot, clear, bulk read/write)."""
    return CODEC.encode_request(request)


def _request_from_parts(servo_id: int, code: int, params: bytes) -> Request:
    return CODEC.decode_request(servo_id, code, params)


def decode_request(frame: bytes) -> Request:
    """The request carried by one complete frame (mock side)."""
    servo_id, code, params = split_frame(frame)
    return _request_from_parts(servo_id, code, params)


# -- status --------------------------------------------------------------------------
def encode_status(status: Status) -> bytes:
    """Status (reply) frame: id, error byte, returned parameters."""
    return encode_frame(status.servo_id, int(status.error), status.params)


def decode_status(frame: bytes) -> Status:
    """The status carried by one complete frame (host side)."""
    servo_id, error, params = split_frame(frame)
    return Status(servo_id, _ERROR_FLAGS[error], params)


# -- parser --------------------------------------------------------------------------
class FeetechParser(SumFrameParser[Status | Request]):
    """Incremental parser: ``role="host"`` yields :class:`Status`, ``role="servo"`` yields
    requests; both yield :class:`Echo` for announced echoes (see :mod:`~firmware_protocol.framing`)."""

    layout = FRAME
    default_max_length = MAX_LENGTH

    def _decode(self, frame: bytes) -> Status | Request:
        if self.role == "host":
            return Status(frame[2], _ERROR_FLAGS[frame[4]], frame[5:-1])
        return _request_from_parts(frame[2], frame[4], frame[5:-1])


class FeetechProtocol(RegisterProtocol):
    """The uniform interface for Feetech buses; ``endian`` picks STS (little) or SCS (big)."""

    status_overhead = FRAME_OVERHEAD
    operations = frozenset(
        {
            "ping",
            "read",
            "write",
            "reg_write",
            "action",
            "sync_read",
            "sync_write",
            "factory_reset",
            "reset",
        }
    )

    def __init__(self, name: str, endian: Endian) -> None:
        self.name = name
        self.endian = endian

    def __repr__(self) -> str:
        return f"FeetechProtocol(name={self.name!r}, endian={self.endian!r})"

    codec = CODEC
    decode_request = staticmethod(decode_request)
    encode_status = staticmethod(encode_status)
    decode_status = staticmethod(decode_status)
    _status_frame = staticmethod(FRAME.encode)  # the error byte stands where requests carry INST

    def error_flags(self, error: int) -> FeetechStatus:
        return _ERROR_FLAGS[_byte("error", error)]

    def parser(self, role: Role = "host", *, on_error: OnError = "raise") -> FeetechParser:
        return FeetechParser(role, on_error=on_error)


FEETECH_STS = FeetechProtocol("feetech", "little")
"""STS/SMS series (STS3215): little-endian register words."""
FEETECH_SCS = FeetechProtocol("scs", "big")
"""SCS series: big-endian register words."""

__all__ = [
    "FEETECH_SCS",
    "FEETECH_STS",
    "HEADER",
    "Echo",
    "FeetechInstruction",
    "FeetechParser",
    "FeetechProtocol",
    "FeetechStatus",
    "checksum",
    "decode_request",
    "decode_status",
    "encode_frame",
    "encode_request",
    "encode_status",
    "split_frame",
]
