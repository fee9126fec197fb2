"""Hiwonder / LewanSoul LX bus servos (LX-16A, LX-224): a command set, not a register map.

Frame (Hiwonder "Bus Servo Communication Protocol")::

    55 55  ID  LEN  CMD  PARAM_1 .. PARAM_N  CHK
    LEN = N + 3 (LEN, CMD and CHK)   frame = LEN + 3 bytes
    CHK = ~(ID + LEN + CMD + PARAM_1 + .. + PARAM_N) & 0xFF

Commands are numbered; write commands draw no reply, a read command (3-byte request
without parameters) is answered with a frame of the same command number carrying the
value. A frame therefore says what it is: a read command with parameters is a reply,
anything else a request, whatever the parser's role. Values are little-endian; positions
are 0..1000 over 0..240 degrees; the position read back is signed (it can leave 0..1000).

What the uniform interface offers here: ``ping`` is an ID_READ (the servo answers with its
id; broadcast id 254 finds the one servo on a bus). There are **no register reads or
writes and no sync or bulk operations**: ``read``, ``write``, ``sync_read`` and
``sync_write`` raise :class:`~firmware_protocol.errors.UnsupportedOperationError`; use
:meth:`LxProtocol.command` with an :class:`LxCommand` and its values instead.
"""

from __future__ import annotations

import enum
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from firmware_protocol.errors import (
    EncodeError,
    MalformedPacketError,
    UnknownInstructionError,
    UnsupportedOperationError,
)
from firmware_protocol.framing import OnError, Role
from firmware_protocol.interface import NO_REPLY, ExpectedFrame, ReplySpec
from firmware_protocol.packets import BROADCAST_ID, Echo
from firmware_protocol.sum_frame import SumFrame, SumFrameParser, checksum
from firmware_protocol.units import Endian, pack_uint, unpack_uint

HEADER = b"\x55\x55"
HEADER_BYTE = 0x55
MAX_SERVO_ID = 0xFD
MIN_LENGTH = 3
MAX_LENGTH = 7
"""The longest LX frame has 4 parameters (LEN 7); anything longer is impossible."""
FRAME_OVERHEAD = 6
FRAME = SumFrame("LX", HEADER, MIN_LENGTH, 3, "command")
"""The LX framing: LEN counts itself, the command, the parameters and CHK."""
BAUD_RATE = 115_200
"""LX servos talk at a fixed 115200 baud; there is no baud-rate setting."""
POSITION_MAX = 1000
POSITION_SPAN_DEG = 240.0
TICKS_PER_TURN = POSITION_MAX * 360.0 / POSITION_SPAN_DEG
"""1500: for :func:`firmware_protocol.units.radians_from_ticks`; zero at 500 is centre."""


class LxCommand(enum.IntEnum):
    """Command numbers of the Hiwonder bus servo protocol."""

    MOVE_TIME_WRITE = 1
    MOVE_TIME_READ = 2
    MOVE_TIME_WAIT_WRITE = 7
    MOVE_TIME_WAIT_READ = 8
    MOVE_START = 11
    MOVE_STOP = 12
    ID_WRITE = 13
    ID_READ = 14
    ANGLE_OFFSET_ADJUST = 17
    ANGLE_OFFSET_WRITE = 18
    ANGLE_OFFSET_READ = 19
    ANGLE_LIMIT_WRITE = 20
    ANGLE_LIMIT_READ = 21
    VIN_LIMIT_WRITE = 22
    VIN_LIMIT_READ = 23
    TEMP_MAX_LIMIT_WRITE = 24
    TEMP_MAX_LIMIT_READ = 25
    TEMP_READ = 26
    VIN_READ = 27
    POS_READ = 28
    OR_MOTOR_MODE_WRITE = 29
    OR_MOTOR_MODE_READ = 30
    LOAD_OR_UNLOAD_WRITE = 31
    LOAD_OR_UNLOAD_READ = 32
    LED_CTRL_WRITE = 33
    LED_CTRL_READ = 34
    LED_ERROR_WRITE = 35
    LED_ERROR_READ = 36


class LxFault(enum.IntFlag):
    """Alarm bits of LED_ERROR_WRITE/READ (the LX servos have no status error byte)."""

    OVER_TEMPERATURE = 0x01
    OVER_VOLTAGE = 0x02
    LOCKED_ROTOR = 0x04


@dataclass(frozen=True, slots=True)
class CommandSpec:
    """``request``: struct format of a request's parameters; ``reply``: of the reply's,
    or ``None`` for a write command (no reply)."""

    request: str
    reply: str | None
    fields: tuple[str, ...]
    """Names of the values, in order (of the request for writes, of the reply for reads)."""


_C = LxCommand
COMMANDS: Mapping[LxCommand, CommandSpec] = {
    _C.MOVE_TIME_WRITE: CommandSpec("<HH", None, ("position", "time_ms")),
    _C.MOVE_TIME_READ: CommandSpec("", "<HH", ("position", "time_ms")),
    _C.MOVE_TIME_WAIT_WRITE: CommandSpec("<HH", None, ("position", "time_ms")),
    _C.MOVE_TIME_WAIT_READ: CommandSpec("", "<HH", ("position", "time_ms")),
    _C.MOVE_START: CommandSpec("", None, ()),
    _C.MOVE_STOP: CommandSpec("", None, ()),
    _C.ID_WRITE: CommandSpec("<B", None, ("id",)),
    _C.ID_READ: CommandSpec("", "<B", ("id",)),
    _C.ANGLE_OFFSET_ADJUST: CommandSpec("<b", None, ("offset",)),
    _C.ANGLE_OFFSET_WRITE: CommandSpec("", None, ()),
    _C.ANGLE_OFFSET_READ: CommandSpec("", "<b", ("offset",)),
    _C.ANGLE_LIMIT_WRITE: CommandSpec("<HH", None, ("min_position", "max_position")),
    _C.ANGLE_LIMIT_READ: CommandSpec("", "<HH", ("min_position", "max_position")),
    _C.VIN_LIMIT_WRITE: CommandSpec("<HH", None, ("min_mv", "max_mv")),
    _C.VIN_LIMIT_READ: CommandSpec("", "<HH", ("min_mv", "max_mv")),
    _C.TEMP_MAX_LIMIT_WRITE: CommandSpec("<B", None, ("max_temp_c",)),
    _C.TEMP_MAX_LIMIT_READ: CommandSpec("", "<B", ("max_temp_c",)),
    _C.TEMP_READ: CommandSpec("", "<B", ("temp_c",)),
    _C.VIN_READ: CommandSpec("", "<H", ("vin_mv",)),
    _C.POS_READ: CommandSpec("", "<h", ("position",)),
    _C.OR_MOTOR_MODE_WRITE: CommandSpec("<BBh", None, ("mode", "reserved", "speed")),
    _C.OR_MOTOR_MODE_READ: CommandSpec("", "<BBh", ("mode", "reserved", "speed")),
    _C.LOAD_OR_UNLOAD_WRITE: CommandSpec("<B", None, ("loaded",)),
    _C.LOAD_OR_UNLOAD_READ: CommandSpec("", "<B", ("loaded",)),
    _C.LED_CTRL_WRITE: CommandSpec("<B", None, ("led_off",)),
    _C.LED_CTRL_READ: CommandSpec("", "<B", ("led_off",)),
    _C.LED_ERROR_WRITE: CommandSpec("<B", None, ("faults",)),
    _C.LED_ERROR_READ: CommandSpec("", "<B", ("faults",)),
}
"""Parameter layout of every command (Hiwonder protocol, command table)."""

READ_COMMANDS = frozenset(c for c, spec in COMMANDS.items() if spec.reply is not None)
_REQUEST_SIZE = {c: struct.calcsize(spec.request) for c, spec in COMMANDS.items()}
_REPLY_SIZE = {
    c: struct.calcsize(spec.reply) for c, spec in COMMANDS.items() if spec.reply is not None
}
_SIZES_BY_CODE = {int(c): (c, _REPLY_SIZE.get(c), _REQUEST_SIZE[c]) for c in LxCommand}
"""Command, reply and request parameter bytes by command number, for the parser (an int
key hashes in C; an enum member's hash is a Python call)."""


@dataclass(frozen=True, slots=True)
class LxRequest:
    """A command to ``servo_id`` with its raw parameters (see :func:`command`)."""

    servo_id: int
    command: LxCommand
    params: bytes = b""

    def values(self) -> tuple[int, ...]:
        """The request's values, named by ``COMMANDS[command].fields``; raises
        :class:`MalformedPacketError` when ``params`` is not the command's size."""
        return _unpack(COMMANDS[self.command].request, self.params, self.command, "request")


@dataclass(frozen=True, slots=True)
class LxReply:
    """A servo's answer to a read command, with its raw parameters (see :func:`reply`)."""

    servo_id: int
    command: LxCommand
    params: bytes

    def values(self) -> tuple[int, ...]:
        """The reply's values, named by ``COMMANDS[command].fields``; raises
        :class:`MalformedPacketError` when ``params`` is not the reply's size (or the command
        draws no reply)."""
        fmt = COMMANDS[self.command].reply
        if fmt is None:
            raise MalformedPacketError(f"{self.command.name} is a write command and has no reply")
        return _unpack(fmt, self.params, self.command, "reply")


def _unpack(fmt: str, params: bytes, cmd: LxCommand, what: str) -> tuple[int, ...]:
    # Parsed packets always fit (the parser checks the size by command); a packet built by
    # hand, or a reply taken for another command's, may not.
    if len(params) != struct.calcsize(fmt):
        raise MalformedPacketError(
            f"{cmd.name} {what} has {len(params)} parameter bytes, expected {struct.calcsize(fmt)}"
        )
    values: tuple[int, ...] = struct.unpack(fmt, params)
    return values


def _pack(fmt: str, values: Sequence[int], cmd: LxCommand) -> bytes:
    try:
        return struct.pack(fmt, *values)
    except struct.error as err:
        raise EncodeError(f"{cmd.name}: values {tuple(values)} do not fit {fmt!r}: {err}") from err


def command(servo_id: int, cmd: LxCommand, *values: int) -> LxRequest:
    """A request with ``values`` packed as the command's parameters.

    ``command(1, LxCommand.MOVE_TIME_WRITE, 500, 1000)`` moves servo 1 to position 500
    (120 degrees) in 1000 ms; read commands take no values.
    """
    return LxRequest(servo_id, cmd, _pack(COMMANDS[cmd].request, values, cmd))


def reply(servo_id: int, cmd: LxCommand, *values: int) -> LxReply:
    """A reply to read command ``cmd`` with ``values`` packed (mock side)."""
    fmt = COMMANDS[cmd].reply
    if fmt is None:
        raise EncodeError(f"{cmd.name} is a write command and draws no reply")
    return LxReply(servo_id, cmd, _pack(fmt, values, cmd))


def encode_frame(servo_id: int, code: int, params: bytes = b"") -> bytes:
    """One frame with its LEN and checksum."""
    return FRAME.encode(servo_id, code, params)


def _check_params(packet: LxRequest | LxReply) -> None:
    if isinstance(packet, LxRequest):
        size: int | None = _REQUEST_SIZE[packet.command]
    else:
        size = _REPLY_SIZE.get(packet.command)
        if size is None:
            raise EncodeError(f"{packet.command.name} is a write command and draws no reply")
    if len(packet.params) != size:
        raise EncodeError(
            f"{packet.command.name} takes {size} parameter bytes, got {len(packet.params)}"
        )


def encode_request(request: LxRequest) -> bytes:
    """Frame of one request."""
    _check_params(request)
    return encode_frame(request.servo_id, request.command, request.params)


def encode_reply(reply_: LxReply) -> bytes:
    """Frame of one reply (mock side)."""
    _check_params(reply_)
    return encode_frame(reply_.servo_id, reply_.command, reply_.params)


def _packet_from_parts(servo_id: int, code: int, params: bytes) -> LxRequest | LxReply:
    sizes = _SIZES_BY_CODE.get(code)
    if sizes is None:
        raise UnknownInstructionError(f"unknown LX command {code}")
    cmd, reply_size, request_size = sizes
    if reply_size is not None and params:
        if len(params) != reply_size:
            raise MalformedPacketError(
                f"{cmd.name} reply has {len(params)} parameter bytes, expected {reply_size}"
            )
        return LxReply(servo_id, cmd, params)
    if len(params) != request_size:
        raise MalformedPacketError(
            f"{cmd.name} request has {len(params)} parameter bytes, expected {request_size}"
        )
    return LxRequest(servo_id, cmd, params)


def split_frame(frame: bytes) -> tuple[int, int, bytes]:
    """``(servo_id, command, params)`` of exactly one complete frame."""
    return FRAME.split(frame)


def decode_frame(frame: bytes) -> LxRequest | LxReply:
    """The request or reply carried by one complete frame."""
    return _packet_from_parts(*split_frame(frame))


def decode_request(frame: bytes) -> LxRequest:
    """The request carried by one complete frame (mock side)."""
    packet = decode_frame(frame)
    if not isinstance(packet, LxRequest):
        raise MalformedPacketError(
            f"{packet.command.name} frame with a value is a reply, not a request"
        )
    return packet


def decode_reply(frame: bytes) -> LxReply:
    """The reply carried by one complete frame (host side)."""
    packet = decode_frame(frame)
    if not isinstance(packet, LxReply):
        raise MalformedPacketError(f"{packet.command.name} frame is a request, not a reply")
    return packet


class LxParser(SumFrameParser[LxRequest | LxReply]):
    """Incremental parser yielding :class:`LxReply`, :class:`LxRequest` and :class:`Echo`."""

    layout = FRAME
    default_max_length = MAX_LENGTH

    def _decode(self, frame: bytes) -> LxRequest | LxReply:
        return _packet_from_parts(frame[2], frame[4], frame[5:-1])


_NO_REGISTERS = (
    "LX bus servos have no register map and no sync/bulk operations; "
    "use LxProtocol.command() with an LxCommand"
)


class LxProtocol:
    """The uniform interface for LX buses (see the module docstring for what is missing)."""

    name: str = "lx"
    endian: Endian = "little"
    broadcast_id: int = BROADCAST_ID
    operations: frozenset[str] = frozenset({"ping", "command"})

    def __repr__(self) -> str:
        return "LxProtocol()"

    def command(self, servo_id: int, cmd: LxCommand, *values: int) -> bytes:
        """Frame of command ``cmd`` with its values (see :func:`command`)."""
        # Same bytes as encode_request(command(...)), without the intermediate dataclass.
        return FRAME.encode(servo_id, cmd, _pack(COMMANDS[cmd].request, values, cmd))

    def ping(self, servo_id: int) -> bytes:
        """An ID_READ: the servo answers with its id (broadcast finds a lone servo)."""
        return self.command(servo_id, LxCommand.ID_READ)

    def read(self, servo_id: int, address: int, length: int) -> bytes:
        raise UnsupportedOperationError(_NO_REGISTERS)

    def write(self, servo_id: int, address: int, data: bytes) -> bytes:
        raise UnsupportedOperationError(_NO_REGISTERS)

    def sync_read(self, address: int, length: int, servo_ids: Sequence[int]) -> bytes:
        raise UnsupportedOperationError(_NO_REGISTERS)

    def sync_write(self, address: int, items: Mapping[int, bytes]) -> bytes:
        raise UnsupportedOperationError(_NO_REGISTERS)

    encode_request = staticmethod(encode_request)
    decode_request = staticmethod(decode_request)
    decode_reply = staticmethod(decode_reply)

    def _as_request(self, request: LxRequest | bytes) -> LxRequest:
        if isinstance(request, bytes | bytearray | memoryview):
            return decode_request(bytes(request))
        return request

    def expected_replies(self, request: LxRequest | bytes) -> ReplySpec:
        """One reply for a read command, none for a write; a broadcast read is open-ended
        (the one servo on the bus answers with its own id)."""
        req = self._as_request(request)
        fmt = COMMANDS[req.command].reply
        if fmt is None:
            return NO_REPLY
        size = struct.calcsize(fmt)
        length = FRAME_OVERHEAD + size
        if req.servo_id == BROADCAST_ID:
            return ReplySpec(open_ended=True, open_length=length, open_params=size,
                             open_code=req.command)
        return ReplySpec((ExpectedFrame(req.servo_id, length, size, req.command),))

    def encode_reply(
        self, request: LxRequest | bytes, servo_id: int, params: bytes = b"", error: int = 0
    ) -> bytes:
        """Reply frame from ``servo_id`` to read ``request`` with raw ``params`` (mock side).

        LX replies carry no error byte, so ``error`` must be 0.
        """
        if error:
            raise EncodeError("LX replies have no error byte; report faults via LED_ERROR_READ")
        req = self._as_request(request)
        size = _REPLY_SIZE.get(req.command)
        if size is None:
            raise EncodeError(f"{req.command.name} is a write command and draws no reply")
        if len(params) != size:
            raise EncodeError(f"{req.command.name} takes {size} parameter bytes, got {len(params)}")
        return FRAME.encode(servo_id, req.command, bytes(params))

    def parser(self, role: Role = "host", *, on_error: OnError = "raise") -> LxParser:
        return LxParser(role, on_error=on_error)

    def encode_value(self, value: int, size: int) -> bytes:
        return pack_uint(value, size, "little")

    def decode_value(self, data: bytes) -> int:
        return unpack_uint(data, "little")


LX = LxProtocol()

__all__ = [
    "COMMANDS",
    "HEADER",
    "LX",
    "READ_COMMANDS",
    "CommandSpec",
    "Echo",
    "LxCommand",
    "LxFault",
    "LxParser",
    "LxProtocol",
    "LxReply",
    "LxRequest",
    "checksum",
    "command",
    "decode_frame",
    "decode_reply",
    "decode_request",
    "encode_frame",
    "encode_reply",
    "encode_request",
    "reply",
    "split_frame",
]
