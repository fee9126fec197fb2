"""Pure byte protocols of UART serial-bus servos: frames in, frames out, no I/O.

This package imports no I/O module (no ``serial``, ``time``, ``threading``, ``socket``,
``logging``) and nothing else from this repository. The servo bus (``hil``) and the mock
servo chain are built on the interface described here; both sides of the wire come from
the same encoders and parsers.

Families and modules
--------------------
======================  ==================================  ======================================
registry name           protocol object (module)             control tables
======================  ==================================  ======================================
``"feetech"``           ``FEETECH_STS`` (:mod:`.feetech`)    :class:`.feetech_tables.Sts3215`
``"scs"``               ``FEETECH_SCS`` (:mod:`.feetech`)    :class:`.feetech_tables.Scs` (big-endian)
``"dynamixel"``         ``DYNAMIXEL`` (:mod:`.dynamixel`)    :class:`.dynamixel_tables.Xl330`, ``Xl430``
``"lx"``                ``LX`` (:mod:`.lx`)                  :class:`.lx_tables.Lx16a` (command map)
======================  ==================================  ======================================

:data:`PROTOCOLS` is the explicit registry ``name -> protocol object``; :func:`get_protocol`
looks a name up and names the known ones when it is wrong. Nothing registers itself on
import.

The uniform interface (:class:`~.interface.ServoProtocol`)
----------------------------------------------------------
Every protocol object ``p`` offers, for generic code:

``p.name``, ``p.endian`` (``"little"``/``"big"``: byte order of register values),
``p.broadcast_id`` (254 everywhere), ``p.operations`` (a ``frozenset`` of what the family
supports: ``"ping"``, ``"read"``, ``"write"``, ``"sync_read"``, ``"sync_write"``, ...).

Host side (the bus)
    ``p.ping(servo_id) -> bytes``, ``p.read(servo_id, address, length) -> bytes``,
    ``p.write(servo_id, address, data) -> bytes``,
    ``p.sync_read(address, length, servo_ids) -> bytes``,
    ``p.sync_write(address, {servo_id: data}) -> bytes`` build request frames;
    ``p.encode_request(request) -> bytes`` encodes any decoded request object.
    ``p.expected_replies(request_or_frame) -> ReplySpec``: the reply frames to wait for,
    in order, with their lengths in bytes (``total_length``), or ``open_ended`` for a
    broadcast ping; the half-duplex echo is not included (add ``len(request)``).
    Each :class:`~.interface.ExpectedFrame` also says how many parameter bytes (and, on
    LX, which command) its reply carries: ``frame.accepts(reply)`` tells the reply to this
    request from a late reply to another one before its bytes are decoded.
    ``p.parser("host", on_error="raise"|"count")`` makes an incremental parser whose
    ``feed(chunk) -> list[packet]`` yields :class:`~.packets.Status` replies (LX:
    :class:`~.lx.LxReply`) and :class:`~.packets.Echo` for frames announced with
    ``parser.expect_echo(frame)`` (single-wire adapters hear their own request).
    ``p.encode_value(value, size)`` / ``p.decode_value(data)``: unsigned register values
    in the family's byte order (signed encodings: ``Register.encode`` / ``decode``).

Servo side (the mock)
    ``p.parser("servo")`` yields decoded requests; ``p.decode_request(frame)`` decodes one
    frame; ``p.encode_reply(request, servo_id, params=b"", error=0) -> bytes`` builds the
    status reply of ``servo_id`` (``error``: the family's status flags, ``params``: read
    data, or model number and firmware for a Dynamixel ping).

What the families lack
    LX servos (LX-16A, LX-224) have **no register map and no sync/bulk operations**:
    ``LX.read``, ``LX.write``, ``LX.sync_read``, ``LX.sync_write`` raise
    :class:`~.errors.UnsupportedOperationError`. ``LX.ping`` is an ID_READ; everything else
    goes through ``LX.command(servo_id, LxCommand.X, *values)``, and ``LxReply.values()``
    decodes the answer. Feetech has no reboot, clear or bulk instructions; Dynamixel has
    all of them (``DYNAMIXEL.bulk_read``, ``DYNAMIXEL.reboot``).

Packets
    Requests of the register families are frozen dataclasses in :mod:`.packets`
    (``Ping``, ``Read``, ``Write``, ``RegWrite``, ``Action``, ``FactoryReset``, ``Reset``,
    ``Reboot``, ``Clear``, ``SyncRead``, ``SyncWrite``, ``BulkRead``, ``BulkWrite``) and the
    reply is ``Status(servo_id, error, params)`` with ``error`` an ``IntFlag``
    (:class:`~.feetech.FeetechStatus`; :class:`~.dynamixel.DynamixelStatus` with its
    :func:`~.dynamixel.error_number`). LX uses :class:`~.lx.LxRequest` / :class:`~.lx.LxReply`.

Parsers (:mod:`.framing`)
    Any chunk split yields the same packets; leading garbage is skipped; after a broken
    frame the parser resynchronizes on the next header. ``on_error="raise"`` raises the
    typed error of the first broken frame and keeps everything else for the next
    ``feed`` (``feed(b"")`` continues); ``on_error="count"`` only counts, in
    ``parser.stats`` (:class:`~.framing.ParserStats`), and ``parser.broken`` keeps the
    ``(servo id, size)`` of the latest frames that failed their checksum. Random bytes
    raise nothing but :class:`~.errors.ProtocolError` subclasses.

Shared pieces
    Feetech and LX frames differ only in their header and in what LEN counts:
    :mod:`.sum_frame` frames, splits and parses both. Feetech and Dynamixel 2.0 share
    seven instructions with one parameter layout (one- vs two-byte address and length
    fields): :mod:`.register_codec` encodes and decodes them for both.

Units (:mod:`.units`)
    Ticks <-> radians, sign-magnitude and two's complement fields, word packing, apart
    from the framing. Control tables (:mod:`.tables`) are ``Enum``s whose values are
    :class:`~.tables.Register` entries (address, size, access, EEPROM/RAM, unit, signed
    encoding, datasheet link).
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

from firmware_protocol.dynamixel import DYNAMIXEL, DynamixelProtocol, DynamixelStatus
from firmware_protocol.errors import (
    ChecksumError,
    DecodeError,
    EncodeError,
    FrameError,
    LengthError,
    MalformedPacketError,
    ProtocolError,
    UnknownInstructionError,
    UnsupportedOperationError,
)
from firmware_protocol.feetech import FEETECH_SCS, FEETECH_STS, FeetechProtocol, FeetechStatus
from firmware_protocol.framing import FrameParser, OnError, ParserStats, Role
from firmware_protocol.interface import ExpectedFrame, ReplySpec, ServoProtocol
from firmware_protocol.lx import LX, LxCommand, LxProtocol, LxReply, LxRequest
from firmware_protocol.packets import (
    BROADCAST_ID,
    Action,
    BulkRead,
    BulkWrite,
    Clear,
    Echo,
    FactoryReset,
    Ping,
    Read,
    Reboot,
    RegWrite,
    Request,
    Reset,
    Status,
    SyncRead,
    SyncWrite,
    Write,
)

PROTOCOLS: Mapping[str, ServoProtocol[Any]] = MappingProxyType(
    {
        "feetech": FEETECH_STS,
        "scs": FEETECH_SCS,
        "lx": LX,
        "dynamixel": DYNAMIXEL,
    }
)
"""The supported protocol variants by name (read-only)."""


def get_protocol(name: str) -> ServoProtocol[Any]:
    """The protocol object registered as ``name``; ``KeyError`` naming the known ones."""
    try:
        return PROTOCOLS[name]
    except KeyError:
        known = ", ".join(sorted(PROTOCOLS))
        raise KeyError(f"unknown servo protocol {name!r}; known: {known}") from None


__all__ = [
    "BROADCAST_ID",
    "DYNAMIXEL",
    "FEETECH_SCS",
    "FEETECH_STS",
    "LX",
    "PROTOCOLS",
    "Action",
    "BulkRead",
    "BulkWrite",
    "ChecksumError",
    "Clear",
    "DecodeError",
    "DynamixelProtocol",
    "DynamixelStatus",
    "Echo",
    "EncodeError",
    "ExpectedFrame",
    "FactoryReset",
    "FeetechProtocol",
    "FeetechStatus",
    "FrameError",
    "FrameParser",
    "LengthError",
    "LxCommand",
    "LxProtocol",
    "LxReply",
    "LxRequest",
    "MalformedPacketError",
    "OnError",
    "ParserStats",
    "Ping",
    "ProtocolError",
    "Read",
    "Reboot",
    "RegWrite",
    "ReplySpec",
    "Request",
    "Reset",
    "Role",
    "ServoProtocol",
    "Status",
    "SyncRead",
    "SyncWrite",
    "UnknownInstructionError",
    "UnsupportedOperationError",
    "Write",
    "get_protocol",
]
