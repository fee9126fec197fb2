"""The small uniform interface every family offers to generic code (the bus, the mock servo).

See the package docstring of :mod:`firmware_protocol` for the contract in prose.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

from firmware_protocol.errors import EncodeError
from firmware_protocol.framing import FrameParser, OnError, Role
from firmware_protocol.packets import (
    BROADCAST_ID,
    BulkRead,
    Ping,
    Read,
    Request,
    Status,
    SyncRead,
    SyncWrite,
)
from firmware_protocol.register_codec import RegisterCodec
from firmware_protocol.units import Endian, pack_uint, unpack_uint

ReqT = TypeVar("ReqT")


class ReplyPacket(Protocol):
    """What every family's decoded reply has (:class:`~firmware_protocol.packets.Status`,
    :class:`~firmware_protocol.lx.LxReply`)."""

    @property
    def servo_id(self) -> int: ...

    @property
    def params(self) -> bytes: ...


@dataclass(frozen=True, slots=True)
class ExpectedFrame:
    """One reply frame a request should draw: from ``servo_id`` (any servo where that is the
    broadcast id: an open-ended request), ``length`` bytes long (before Dynamixel byte
    stuffing, which can only make it longer), carrying ``params`` parameter bytes (the read
    data, or a Dynamixel ping's model and firmware; the status error byte is not counted)
    and, where a family's replies name the command they answer (LX), the command ``code``.
    """

    servo_id: int
    length: int
    params: int = 0
    code: int | None = None

    def accepts(self, reply: ReplyPacket) -> bool:
        """Whether ``reply`` (decoded) is this frame: from this servo, with as many parameter
        bytes and, where replies name one, the same command. One that is not answers some
        other request (a late reply to an earlier one, or traffic of another host), and its
        bytes must not be decoded as this request's data."""
        if self.servo_id != BROADCAST_ID and reply.servo_id != self.servo_id:
            return False
        if len(reply.params) != self.params:
            return False
        return self.code is None or getattr(reply, "command", None) == self.code


@dataclass(frozen=True, slots=True)
class ReplySpec:
    """The replies a request should draw, in the order the servos send them.

    Assumes the servos answer every instruction (Feetech status return level 1, Dynamixel
    level 2, the factory defaults). ``open_ended`` is set for a broadcast ping: any number
    of ``open_length``-byte replies (``open_params`` parameter bytes, command ``open_code``
    where replies name one) from servos whose ids are not known in advance, so the bus
    collects until its timeout. The echo of a half-duplex adapter is not included.
    """

    frames: tuple[ExpectedFrame, ...] = ()
    open_ended: bool = False
    open_length: int = 0
    open_params: int = 0
    open_code: int | None = None

    @property
    def total_length(self) -> int:
        """Bytes of the known frames together (0 when no reply is expected)."""
        return sum(frame.length for frame in self.frames)

    @property
    def expects_reply(self) -> bool:
        return bool(self.frames) or self.open_ended

    @property
    def open_frame(self) -> ExpectedFrame:
        """Each reply of an open-ended request, from any servo."""
        return ExpectedFrame(BROADCAST_ID, self.open_length, self.open_params, self.open_code)


NO_REPLY = ReplySpec()


class ServoProtocol(Protocol[ReqT]):
    """What generic code may call on every family (see the package docstring)."""

    name: str
    endian: Endian
    broadcast_id: int
    operations: frozenset[str]

    def ping(self, servo_id: int) -> bytes: ...

    def read(self, servo_id: int, address: int, length: int) -> bytes: ...

    def write(self, servo_id: int, address: int, data: bytes) -> bytes: ...

    def sync_read(self, address: int, length: int, servo_ids: Sequence[int]) -> bytes: ...

    def sync_write(self, address: int, items: Mapping[int, bytes]) -> bytes: ...

    def encode_request(self, request: ReqT) -> bytes: ...

    def decode_request(self, frame: bytes) -> ReqT: ...

    def expected_replies(self, request: ReqT | bytes) -> ReplySpec: ...

    def encode_reply(
        self, request: ReqT | bytes, servo_id: int, params: bytes = b"", error: int = 0
    ) -> bytes: ...

    def parser(self, role: Role = "host", *, on_error: OnError = "raise") -> FrameParser[Any]: ...

    def encode_value(self, value: int, size: int) -> bytes: ...

    def decode_value(self, data: bytes) -> int: ...


class RegisterProtocol:
    """Shared behaviour of the register-based families (Feetech, Dynamixel).

    Subclasses define ``codec`` (the family's :class:`RegisterCodec`, which builds the
    request frames) and the framing: ``decode_request``,
    ``encode_status``, ``decode_status``, ``_status_frame``, ``error_flags``, ``parser``
    and ``status_overhead`` (bytes of a status frame without parameters).
    """

    name: str
    endian: Endian
    broadcast_id: int = BROADCAST_ID
    operations: frozenset[str]
    status_overhead: int
    codec: RegisterCodec

    def encode_request(self, request: Request) -> bytes:
        """Frame for one request (see :meth:`RegisterCodec.encode_request`)."""
        return self.codec.encode_request(request)

    def decode_request(self, frame: bytes) -> Request:
        raise NotImplementedError

    def encode_status(self, status: Status) -> bytes:
        raise NotImplementedError

    def decode_status(self, frame: bytes) -> Status:
        raise NotImplementedError

    def _status_frame(self, servo_id: int, error: int, params: bytes, /) -> bytes:
        """The status frame of ``servo_id`` with error byte ``error``: what
        ``encode_status`` makes of a :class:`Status`, from its fields."""
        raise NotImplementedError

    def error_flags(self, error: int) -> enum.IntFlag:
        """The status error byte ``error`` as this family's ``IntFlag``."""
        raise NotImplementedError

    def parser(self, role: Role = "host", *, on_error: OnError = "raise") -> FrameParser[Any]:
        raise NotImplementedError

    # -- request builders --------------------------------------------------------------
    def ping(self, servo_id: int) -> bytes:
        """PING frame for ``servo_id`` (or :data:`BROADCAST_ID`)."""
        return self.codec.ping(servo_id)

    def read(self, servo_id: int, address: int, length: int) -> bytes:
        """READ frame: ``length`` bytes from register ``address``."""
        return self.codec.read(servo_id, address, length)

    def write(self, servo_id: int, address: int, data: bytes) -> bytes:
        """WRITE frame: raw register ``data`` from ``address`` on."""
        return self.codec.write(servo_id, address, bytes(data))

    def action(self, servo_id: int = BROADCAST_ID) -> bytes:
        """ACTION frame (runs registered writes)."""
        return self.codec.action(servo_id)

    def sync_read(self, address: int, length: int, servo_ids: Sequence[int]) -> bytes:
        """SYNC_READ frame: ``length`` bytes at ``address`` from each id, replies in order."""
        return self.codec.sync_read(address, length, tuple(servo_ids))

    def sync_write(self, address: int, items: Mapping[int, bytes]) -> bytes:
        """SYNC_WRITE frame: ``items`` maps servo id to its raw data, all the same length."""
        if not items:
            raise EncodeError("sync_write needs at least one servo")
        lengths = {len(data) for data in items.values()}
        if len(lengths) != 1:
            raise EncodeError(f"sync_write data must all have one length, got {sorted(lengths)}")
        return self.codec.sync_write(address, lengths.pop(), items.items())

    # -- values ------------------------------------------------------------------------
    def encode_value(self, value: int, size: int) -> bytes:
        """Unsigned register value as ``size`` bytes in this family's byte order."""
        return pack_uint(value, size, self.endian)

    def decode_value(self, data: bytes) -> int:
        """Unsigned register value of raw bytes in this family's byte order."""
        return unpack_uint(data, self.endian)

    # -- replies -----------------------------------------------------------------------
    def _as_request(self, request: Request | bytes) -> Request:
        if isinstance(request, bytes | bytearray | memoryview):
            return self.decode_request(bytes(request))
        return request

    def expected_replies(self, request: Request | bytes) -> ReplySpec:
        """The status frames ``request`` (a request or its encoded frame) should draw."""
        req = self._as_request(request)
        one = self.status_overhead
        if isinstance(req, SyncRead):
            n = req.length
            return ReplySpec(tuple(ExpectedFrame(i, one + n, n) for i in req.servo_ids))
        if isinstance(req, BulkRead):
            return ReplySpec(tuple(ExpectedFrame(i, one + n, n) for i, _, n in req.items))
        ping = self._ping_reply_params
        if isinstance(req, SyncWrite) or req.servo_id == BROADCAST_ID:
            if isinstance(req, Ping):
                return ReplySpec(open_ended=True, open_length=one + ping, open_params=ping)
            return ReplySpec()
        if isinstance(req, Ping):
            return ReplySpec((ExpectedFrame(req.servo_id, one + ping, ping),))
        if isinstance(req, Read):
            return ReplySpec((ExpectedFrame(req.servo_id, one + req.length, req.length),))
        return ReplySpec((ExpectedFrame(req.servo_id, one),))

    _ping_reply_params: int = 0

    def encode_reply(
        self, request: Request | bytes, servo_id: int, params: bytes = b"", error: int = 0
    ) -> bytes:
        """Status frame from ``servo_id`` answering ``request`` (mock side).

        ``params``: the returned bytes (the read data; for a Dynamixel ping the model
        number and firmware version). ``error``: the status error byte, for example a
        ``FeetechStatus`` or ``DynamixelStatus`` value.
        """
        del request  # the register families' replies do not depend on the request
        return self._status_frame(servo_id, error, bytes(params))
