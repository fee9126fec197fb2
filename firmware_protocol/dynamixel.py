"""Dynamixel Protocol 2.0 (X series: XL330, XL430, ...).

Frame (ROBOTIS e-Manual, Protocol 2.0, "Instruction Packet" / "Status Packet";
https://emanual.robotis.com/docs/en/dxl/protocol2/)::

    FF FF FD 00  ID  LEN_L LEN_H  INST  PARAM_1 .. PARAM_N  CRC_L CRC_H
    LEN = (stuffed) N + 3        status: INST = 0x55, PARAM_1 = error byte

* CRC-16 with polynomial 0x8005, initial value 0, no reflection, over everything from the
  first header byte to the last parameter (e-Manual "CRC Calculation"; the ROBOTIS
  ``update_crc`` table starts 0x0000, 0x8005, 0x800F, ...).
* Byte stuffing (e-Manual "Packet Process"): when sending, every ``FF FF FD`` in the
  instruction and parameter fields gets an extra ``FD``; LEN and CRC are computed over the
  stuffed bytes. When receiving, the CRC is checked over the stuffed bytes and then the
  extra ``FD`` is removed. Both directions (requests and status replies) are stuffed.
* Status error byte: bit 7 is the Alert flag (see Hardware Error Status, address 70); bits
  0..6 are an error *number*, not flags (:class:`DynamixelErrorNumber`).

Status packets say what they are (INST 0x55), so the parser decodes frames by their
instruction byte whatever its role; the role is accepted for a uniform interface.
"""

from __future__ import annotations

import enum
import struct

from firmware_protocol.errors import (
    ChecksumError,
    EncodeError,
    FrameError,
    LengthError,
    MalformedPacketError,
)
from firmware_protocol.framing import NEED_MORE, NOT_A_FRAME, FrameParser, OnError, Role
from firmware_protocol.interface import RegisterProtocol
from firmware_protocol.packets import (
    BROADCAST_ID,
    BulkRead,
    BulkWrite,
    Clear,
    Echo,
    FactoryReset,
    Reboot,
    Request,
    Status,
)
from firmware_protocol.register_codec import RegisterCodec, check_servo_id
from firmware_protocol.units import Endian

HEADER = b"\xff\xff\xfd\x00"
HEADER_BYTE = 0xFF
STUFF_PATTERN = b"\xff\xff\xfd"
STUFFED_PATTERN = b"\xff\xff\xfd\xfd"
MAX_SERVO_ID = 0xFC
"""Highest unicast id (252); 253 and 255 are never ids, 254 is broadcast."""
MIN_LENGTH = 3
"""LEN of a frame without parameters: instruction and two CRC bytes."""
DEFAULT_MAX_LENGTH = 1024
"""Parser bound on LEN, the ROBOTIS SDK's packet buffer size (``RXPACKET_MAX_LEN``)."""
FRAME_OVERHEAD = 10
"""Bytes of a request without parameters: header (4), id, LEN (2), instruction, CRC (2)."""
STATUS_OVERHEAD = 11
"""Bytes of a status without parameters: a request's overhead plus the error byte."""
CRC_POLYNOMIAL = 0x8005


class DynamixelInstruction(enum.IntEnum):
    """Instruction bytes (e-Manual Protocol 2.0, "Instruction")."""

    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    FACTORY_RESET = 0x06
    REBOOT = 0x08
    CLEAR = 0x10
    STATUS = 0x55
    SYNC_READ = 0x82
    SYNC_WRITE = 0x83
    BULK_READ = 0x92
    BULK_WRITE = 0x93


class DynamixelStatus(enum.IntFlag):
    """Status error byte: ``ALERT`` (bit 7) plus an error number in bits 0..6."""

    ALERT = 0x80


class DynamixelErrorNumber(enum.IntEnum):
    """Bits 0..6 of the status error byte (e-Manual Protocol 2.0, "Error")."""

    NONE = 0x00
    RESULT_FAIL = 0x01
    INSTRUCTION_ERROR = 0x02
    CRC_ERROR = 0x03
    DATA_RANGE_ERROR = 0x04
    DATA_LENGTH_ERROR = 0x05
    DATA_LIMIT_ERROR = 0x06
    ACCESS_ERROR = 0x07


ERROR_NUMBER_MASK = 0x7F
_ERROR_FLAGS = tuple(DynamixelStatus(byte) for byte in range(256))
"""Every error byte's flags, made once: building an ``IntFlag`` costs more than a frame."""


def error_number(error: int) -> DynamixelErrorNumber | int:
    """The error number of a status error byte (an int when it is not a documented one)."""
    number = error & ERROR_NUMBER_MASK
    try:
        return DynamixelErrorNumber(number)
    except ValueError:
        return number


def _crc_table() -> tuple[int, ...]:
    table = []
    for index in range(256):
        crc = index << 8
        for _ in range(8):
            crc = (crc << 1) ^ CRC_POLYNOMIAL if crc & 0x8000 else crc << 1
        table.append(crc & 0xFFFF)
    return tuple(table)


CRC_TABLE = _crc_table()


def _crc_word_table(table: tuple[int, ...]) -> tuple[int, ...]:
    """Two steps of the byte table folded into one: entry ``w`` is the CRC register after
    the 16-bit word ``w`` (already XORed into the register) has been shifted through."""
    words = []
    for word in range(1 << 16):
        high = table[word >> 8]
        words.append(((high << 8) & 0xFFFF) ^ table[(high >> 8) ^ (word & 0xFF)])
    return tuple(words)


CRC_WORD_TABLE = _crc_word_table(CRC_TABLE)


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-16 (poly 0x8005, init 0) of ``data``, continuing from ``crc``.

    The byte loop in Python is what a Dynamixel frame costs to encode and to check, so it
    takes two bytes per step through :data:`CRC_WORD_TABLE` (an odd first byte goes
    through :data:`CRC_TABLE`); the result is the e-Manual's byte-by-byte ``update_crc``.
    """
    size = len(data)
    start = size & 1
    if start:
        # crc stays within 16 bits, so (crc >> 8) ^ byte is already a table index.
        crc = ((crc & 0xFF) << 8) ^ CRC_TABLE[(crc >> 8) ^ data[0]]
    table = CRC_WORD_TABLE
    for word in struct.unpack_from(f">{size >> 1}H", data, start):
        crc = table[crc ^ word]
    return crc


HEADER_CRC = crc16(HEADER)
"""The CRC register after the fixed header, where every frame's CRC goes on from."""
_ID_LEN = struct.Struct("<BH")


def stuff(body: bytes) -> bytes:
    """Add byte stuffing: ``FF FF FD`` becomes ``FF FF FD FD``.

    The pattern cannot overlap itself (it ends in FD and starts with FF), so a plain
    left-to-right replacement is the e-Manual's byte-by-byte rule.
    """
    return body.replace(STUFF_PATTERN, STUFFED_PATTERN)


def unstuff(body: bytes) -> bytes:
    """Remove byte stuffing: ``FF FF FD FD`` becomes ``FF FF FD``."""
    return body.replace(STUFFED_PATTERN, STUFF_PATTERN)


def encode_frame(servo_id: int, instruction: int, params: bytes = b"") -> bytes:
    """One frame, stuffed, with LEN and CRC computed over the stuffed bytes."""
    check_servo_id(servo_id, MAX_SERVO_ID)
    if not 0 <= instruction <= 0xFF:
        raise EncodeError(f"instruction must be 0..255, got {instruction}")
    body = stuff(bytes((instruction,)) + params)
    length = len(body) + 2
    if length > 0xFFFF:
        raise EncodeError(f"{len(params)} parameters do not fit one frame")
    tail = _ID_LEN.pack(servo_id, length) + body
    return b"".join((HEADER, tail, crc16(tail, HEADER_CRC).to_bytes(2, "little")))


def split_frame(frame: bytes) -> tuple[int, int, bytes]:
    """``(servo_id, instruction, unstuffed params)`` of exactly one complete frame."""
    if len(frame) < FRAME_OVERHEAD or frame[:4] != HEADER:
        raise FrameError(
            "not a Dynamixel 2.0 frame (header FF FF FD 00, >= 10 bytes)", bytes(frame)
        )
    length = frame[5] | frame[6] << 8
    if length < MIN_LENGTH or len(frame) != length + 7:
        raise LengthError(f"LEN {length} does not match a {len(frame)}-byte frame", bytes(frame))
    expected = crc16(frame[:-2])
    actual = frame[-2] | frame[-1] << 8
    if expected != actual:
        raise ChecksumError(expected, actual, bytes(frame))
    body = unstuff(bytes(frame[7:-2]))
    return frame[4], body[0], body[1:]


# -- requests ------------------------------------------------------------------------
def _le16(data: bytes, at: int) -> int:
    return data[at] | data[at + 1] << 8


class DynamixelCodec(RegisterCodec):
    """The shared instructions with two-byte address and length fields, plus REBOOT,
    FACTORY_RESET, CLEAR and BULK_READ/BULK_WRITE."""

    def encode_other(self, request: Request) -> bytes:
        inst = DynamixelInstruction
        match request:
            case Reboot(servo_id):
                return encode_frame(servo_id, inst.REBOOT)
            case FactoryReset(servo_id, option):
                if option is None or not 0 <= option <= 0xFF:
                    raise EncodeError(
                        "Dynamixel factory reset needs an option byte (0xFF, 0x01 or 0x02)"
                    )
                return encode_frame(servo_id, inst.FACTORY_RESET, bytes((option,)))
            case Clear(servo_id, option, data):
                if not 0 <= option <= 0xFF:
                    raise EncodeError(f"clear option must be a byte, got {option}")
                return encode_frame(servo_id, inst.CLEAR, bytes((option,)) + data)
            case BulkRead(items):
                if not items:
                    raise EncodeError("bulk read needs at least one servo")
                parts = []
                for servo_id, address, length in items:
                    if length < 1:
                        raise EncodeError("bulk read lengths must be >= 1")
                    parts.append(self._bulk_head(servo_id, address, length))
                return encode_frame(BROADCAST_ID, inst.BULK_READ, b"".join(parts))
            case BulkWrite(items):
                if not items:
                    raise EncodeError("bulk write needs at least one servo")
                parts = []
                for servo_id, address, data in items:
                    if not data:
                        raise EncodeError("bulk write data must not be empty")
                    parts.append(self._bulk_head(servo_id, address, len(data)) + data)
                return encode_frame(BROADCAST_ID, inst.BULK_WRITE, b"".join(parts))
        return super().encode_other(request)

    def _bulk_head(self, servo_id: int, address: int, length: int) -> bytes:
        """``ID ADDR_L ADDR_H LEN_L LEN_H``, the head of a bulk read or write item."""
        head = bytes((self.servo_id(servo_id, broadcast_ok=False),))
        return head + self.field("address", address) + self.field("length", length)

    def decode_other(self, inst: enum.IntEnum, servo_id: int, params: bytes) -> Request:
        n = len(params)
        if inst is DynamixelInstruction.REBOOT:
            if n:
                raise MalformedPacketError(f"REBOOT takes no parameters, got {n}")
            return Reboot(servo_id)
        if inst is DynamixelInstruction.FACTORY_RESET:
            if n != 1:
                raise MalformedPacketError(f"FACTORY_RESET takes one option byte, got {n}")
            return FactoryReset(servo_id, params[0])
        if inst is DynamixelInstruction.CLEAR:
            if n < 1:
                raise MalformedPacketError("CLEAR needs an option byte")
            return Clear(servo_id, params[0], params[1:])
        if inst is DynamixelInstruction.BULK_READ:
            if n == 0 or n % 5:
                raise MalformedPacketError(f"BULK_READ takes 5 bytes per servo, got {n}")
            reads = tuple(
                (params[k], _le16(params, k + 1), _le16(params, k + 3)) for k in range(0, n, 5)
            )
            if any(length == 0 for _, _, length in reads):
                raise MalformedPacketError("BULK_READ lengths must be >= 1")
            return BulkRead(reads)
        if inst is DynamixelInstruction.BULK_WRITE:
            writes = []
            k = 0
            while k < n:
                if n - k < 5:
                    raise MalformedPacketError("BULK_WRITE item shorter than its 5-byte head")
                length = _le16(params, k + 3)
                if length == 0 or k + 5 + length > n:
                    raise MalformedPacketError(
                        f"BULK_WRITE item of length {length} overruns the packet"
                    )
                writes.append((params[k], _le16(params, k + 1), params[k + 5 : k + 5 + length]))
                k += 5 + length
            if not writes:
                raise MalformedPacketError("BULK_WRITE needs at least one servo")
            return BulkWrite(tuple(writes))
        raise MalformedPacketError("a status packet (0x55) is not a request")


CODEC = DynamixelCodec("Dynamixel", DynamixelInstruction, 2, MAX_SERVO_ID, encode_frame)


def encode_request(request: Request) -> bytes:
    """Frame for one request; raises :class:`EncodeError` for out-of-range fields."""
    return CODEC.encode_request(request)


def _request_from_parts(servo_id: int, code: int, params: bytes) -> Request:
    return CODEC.decode_request(servo_id, code, params)


def decode_request(frame: bytes) -> Request:
    """The request carried by one complete frame (mock side)."""
    servo_id, code, params = split_frame(frame)
    return _request_from_parts(servo_id, code, params)


# -- status --------------------------------------------------------------------------
def _status_frame(servo_id: int, error: int, params: bytes) -> bytes:
    if not 0 <= error <= 0xFF:
        raise EncodeError(f"error byte must be 0..255, got {error}")
    return encode_frame(servo_id, DynamixelInstruction.STATUS, bytes((error,)) + params)


def encode_status(status: Status) -> bytes:
    """Status frame: INST 0x55, the error byte, then the returned parameters."""
    return _status_frame(status.servo_id, int(status.error), status.params)


def _status_from_parts(servo_id: int, code: int, params: bytes) -> Status:
    if code != DynamixelInstruction.STATUS:
        raise MalformedPacketError(f"instruction 0x{code:02X} is not a status packet")
    if not params:
        raise MalformedPacketError("status packet without its error byte")
    return Status(servo_id, _ERROR_FLAGS[params[0]], params[1:])


def decode_status(frame: bytes) -> Status:
    """The status carried by one complete frame (host side)."""
    return _status_from_parts(*split_frame(frame))


# -- parser --------------------------------------------------------------------------
class DynamixelParser(FrameParser[Status | Request]):
    """Incremental parser yielding :class:`Status` (INST 0x55), requests, and
    :class:`Echo` for announced echoes (see :mod:`~firmware_protocol.framing`)."""

    header = HEADER
    default_max_length = DEFAULT_MAX_LENGTH
    id_offset = len(HEADER)  # the id follows the four header bytes

    def _frame_end(self, buf: bytearray, start: int) -> int:
        if len(buf) < start + 7:
            return NEED_MORE
        servo_id = buf[start + 4]
        if servo_id > MAX_SERVO_ID and servo_id != BROADCAST_ID:
            return NOT_A_FRAME
        length = buf[start + 5] | buf[start + 6] << 8
        if length < MIN_LENGTH or length > self.max_length:
            raise LengthError(f"impossible LEN {length}", bytes(buf[start : start + 7]))
        end = start + 7 + length
        return end if len(buf) >= end else NEED_MORE

    def _check(self, buf: bytearray, start: int, end: int) -> None:
        # The frame starts with the header (that is how it was found), so the CRC goes on
        # from the header's.
        crc = crc16(buf[start + len(HEADER) : end - 2], HEADER_CRC)
        actual = buf[end - 2] | buf[end - 1] << 8
        if crc != actual:
            raise ChecksumError(crc, actual, bytes(buf[start:end]))

    def _decode(self, frame: bytes) -> Status | Request:
        body = frame[7:-2]
        if STUFFED_PATTERN in body:
            body = unstuff(body)
        if body[0] == DynamixelInstruction.STATUS:
            return _status_from_parts(frame[4], body[0], body[1:])
        return _request_from_parts(frame[4], body[0], body[1:])


class DynamixelProtocol(RegisterProtocol):
    """The uniform interface for Dynamixel 2.0 buses (little-endian register values)."""

    name: str = "dynamixel"
    endian: Endian = "little"
    status_overhead = STATUS_OVERHEAD
    _ping_reply_params = 3  # model number (2) and firmware version (1)
    operations = frozenset(
        {
            "ping",
            "read",
            "write",
            "reg_write",
            "action",
            "factory_reset",
            "reboot",
            "clear",
            "sync_read",
            "sync_write",
            "bulk_read",
            "bulk_write",
        }
    )

    def __repr__(self) -> str:
        return "DynamixelProtocol()"

    codec = CODEC
    decode_request = staticmethod(decode_request)
    encode_status = staticmethod(encode_status)
    decode_status = staticmethod(decode_status)

    _status_frame = staticmethod(_status_frame)

    def error_flags(self, error: int) -> DynamixelStatus:
        if not 0 <= error <= 0xFF:
            raise EncodeError(f"error byte must be 0..255, got {error}")
        return _ERROR_FLAGS[error]

    def parser(self, role: Role = "host", *, on_error: OnError = "raise") -> DynamixelParser:
        return DynamixelParser(role, on_error=on_error)

    def bulk_read(self, items: list[tuple[int, int, int]]) -> bytes:
        """BULK_READ frame: ``items`` are ``(servo_id, address, length)``."""
        return self.encode_request(BulkRead(tuple(items)))

    def reboot(self, servo_id: int) -> bytes:
        """REBOOT frame."""
        return self.encode_request(Reboot(servo_id))


DYNAMIXEL = DynamixelProtocol()

__all__ = [
    "CRC_TABLE",
    "DYNAMIXEL",
    "HEADER",
    "DynamixelErrorNumber",
    "DynamixelInstruction",
    "DynamixelParser",
    "DynamixelProtocol",
    "DynamixelStatus",
    "Echo",
    "crc16",
    "decode_request",
    "decode_status",
    "encode_frame",
    "encode_request",
    "encode_status",
    "error_number",
    "split_frame",
    "stuff",
    "unstuff",
]
