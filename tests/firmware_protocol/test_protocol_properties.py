"""Property tests run against every family: round trips, chunking, garbage, random bytes."""

from __future__ import annotations

import contextlib
import itertools
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_protocol import dynamixel, feetech, lx
from firmware_protocol.dynamixel import DYNAMIXEL, DynamixelStatus
from firmware_protocol.errors import ProtocolError
from firmware_protocol.feetech import FEETECH_STS, FeetechStatus
from firmware_protocol.framing import FrameParser
from firmware_protocol.lx import LX, LxCommand, LxReply, LxRequest
from firmware_protocol.packets import (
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
    Reset,
    Status,
    SyncRead,
    SyncWrite,
    Write,
)

FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])

byte = st.integers(0, 0xFF)


@dataclass(frozen=True)
class Family:
    """What the generic properties need to know about one family."""

    name: str
    requests: st.SearchStrategy[Any]
    replies: st.SearchStrategy[Any]
    encode_request: Callable[[Any], bytes]
    decode_request: Callable[[bytes], Any]
    encode_reply: Callable[[Any], bytes]
    decode_reply: Callable[[bytes], Any]
    parser: Callable[..., FrameParser[Any]]
    header_byte: int
    """Garbage without this byte cannot contain or extend a header."""


# -- Feetech -----------------------------------------------------------------------------
fe_id = st.integers(0, feetech.MAX_SERVO_ID)
fe_any_id = st.integers(0, 0xFE)
fe_data = st.binary(min_size=1, max_size=24)


def _fe_sync_write(n: int) -> st.SearchStrategy[SyncWrite]:
    item = st.tuples(fe_id, st.binary(min_size=n, max_size=n))
    return st.builds(SyncWrite, byte, st.just(n), st.lists(item, min_size=1, max_size=8).map(tuple))


FEETECH_REQUESTS = st.one_of(
    st.builds(Ping, fe_any_id),
    st.builds(Read, fe_any_id, byte, st.integers(1, 0xFF)),
    st.builds(Write, fe_any_id, byte, fe_data),
    st.builds(RegWrite, fe_any_id, byte, fe_data),
    st.builds(Action, fe_any_id),
    st.builds(FactoryReset, fe_any_id),
    st.builds(Reset, fe_any_id),
    st.builds(
        SyncRead, byte, st.integers(1, 0xFF), st.lists(fe_id, min_size=1, max_size=16).map(tuple)
    ),
    st.integers(1, 8).flatmap(_fe_sync_write),
)
FEETECH_REPLIES = st.builds(Status, fe_any_id, byte.map(FeetechStatus), st.binary(max_size=32))

# -- Dynamixel ---------------------------------------------------------------------------
dx_id = st.integers(0, dynamixel.MAX_SERVO_ID)
dx_any_id = st.one_of(dx_id, st.just(0xFE))
u16 = st.integers(0, 0xFFFF)
# Bytes rich in FF and FD so that byte stuffing is exercised in every direction.
stuffy_byte = st.one_of(st.sampled_from([0xFF, 0xFD]), byte)


def stuffy(min_size: int = 0, max_size: int = 24) -> st.SearchStrategy[bytes]:
    return st.lists(stuffy_byte, min_size=min_size, max_size=max_size).map(bytes)


def _dx_sync_write(n: int) -> st.SearchStrategy[SyncWrite]:
    item = st.tuples(dx_id, stuffy(n, n))
    return st.builds(SyncWrite, u16, st.just(n), st.lists(item, min_size=1, max_size=6).map(tuple))


DYNAMIXEL_REQUESTS = st.one_of(
    st.builds(Ping, dx_any_id),
    st.builds(Read, dx_any_id, u16, st.integers(1, 0xFFFF)),
    st.builds(Write, dx_any_id, u16, stuffy(1)),
    st.builds(RegWrite, dx_any_id, u16, stuffy(1)),
    st.builds(Action, dx_any_id),
    st.builds(FactoryReset, dx_any_id, byte),
    st.builds(Reboot, dx_any_id),
    st.builds(Clear, dx_any_id, byte, stuffy()),
    st.builds(
        SyncRead, u16, st.integers(1, 0xFFFF), st.lists(dx_id, min_size=1, max_size=12).map(tuple)
    ),
    st.integers(1, 6).flatmap(_dx_sync_write),
    st.builds(
        BulkRead,
        st.lists(st.tuples(dx_id, u16, st.integers(1, 0xFFFF)), min_size=1, max_size=6).map(tuple),
    ),
    st.builds(
        BulkWrite, st.lists(st.tuples(dx_id, u16, stuffy(1, 8)), min_size=1, max_size=6).map(tuple)
    ),
)
DYNAMIXEL_REPLIES = st.builds(Status, dx_any_id, stuffy_byte.map(DynamixelStatus), stuffy())

# -- LX ----------------------------------------------------------------------------------
lx_id = st.integers(0, 0xFE)


def _lx_request(cmd: LxCommand) -> st.SearchStrategy[LxRequest]:
    n = struct.calcsize(lx.COMMANDS[cmd].request)
    return st.builds(LxRequest, lx_id, st.just(cmd), st.binary(min_size=n, max_size=n))


def _lx_reply(cmd: LxCommand) -> st.SearchStrategy[LxReply]:
    fmt = lx.COMMANDS[cmd].reply
    assert fmt is not None
    n = struct.calcsize(fmt)
    return st.builds(LxReply, lx_id, st.just(cmd), st.binary(min_size=n, max_size=n))


LX_REQUESTS = st.sampled_from(list(LxCommand)).flatmap(_lx_request)
LX_REPLIES = st.sampled_from(sorted(lx.READ_COMMANDS)).flatmap(_lx_reply)

FAMILIES = [
    Family(
        "feetech",
        FEETECH_REQUESTS,
        FEETECH_REPLIES,
        FEETECH_STS.encode_request,
        FEETECH_STS.decode_request,
        feetech.encode_status,
        feetech.decode_status,
        FEETECH_STS.parser,
        feetech.HEADER_BYTE,
    ),
    Family(
        "dynamixel",
        DYNAMIXEL_REQUESTS,
        DYNAMIXEL_REPLIES,
        DYNAMIXEL.encode_request,
        DYNAMIXEL.decode_request,
        dynamixel.encode_status,
        dynamixel.decode_status,
        DYNAMIXEL.parser,
        dynamixel.HEADER_BYTE,
    ),
    Family(
        "lx",
        LX_REQUESTS,
        LX_REPLIES,
        lx.encode_request,
        lx.decode_request,
        lx.encode_reply,
        lx.decode_reply,
        LX.parser,
        lx.HEADER_BYTE,
    ),
]

family_params = pytest.mark.parametrize("family", [pytest.param(f, id=f.name) for f in FAMILIES])


def _chunks(wire: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({min(c, len(wire)) for c in cuts})
    edges = [0, *points, len(wire)]
    return [wire[a:b] for a, b in itertools.pairwise(edges)]


def _feed_all(parser: FrameParser[Any], chunks: list[bytes]) -> list[Any]:
    out: list[Any] = []
    for chunk in chunks:
        out += parser.feed(chunk)
    return out


@family_params
@FAST
@given(data=st.data())
def test_request_round_trip(family: Family, data: st.DataObject) -> None:
    request = data.draw(family.requests)
    frame = family.encode_request(request)
    assert family.decode_request(frame) == request
    assert family.parser("servo").feed(frame) == [request]


@family_params
@FAST
@given(data=st.data())
def test_reply_round_trip(family: Family, data: st.DataObject) -> None:
    reply = data.draw(family.replies)
    frame = family.encode_reply(reply)
    assert family.decode_reply(frame) == reply
    assert family.parser("host").feed(frame) == [reply]


@family_params
@FAST
@given(data=st.data())
def test_any_chunking_with_garbage_between(family: Family, data: st.DataObject) -> None:
    role = data.draw(st.sampled_from(["host", "servo"]))
    packets = data.draw(st.lists(family.replies if role == "host" else family.requests, max_size=6))
    encode = family.encode_reply if role == "host" else family.encode_request
    no_header = st.binary(max_size=12).map(lambda b: bytes(x for x in b if x != family.header_byte))
    wire = b""
    for packet in packets:
        wire += data.draw(no_header) + encode(packet)
    wire += data.draw(no_header)
    cuts = data.draw(st.lists(st.integers(0, len(wire)), max_size=12))
    parser = family.parser(role, on_error="count")
    assert _feed_all(parser, _chunks(wire, cuts)) == packets
    assert parser.stats.errors == 0
    assert parser.buffered <= 3  # at most the start of a header stays behind


@family_params
@FAST
@given(data=st.data())
def test_echo_is_recognised_in_any_chunking(family: Family, data: st.DataObject) -> None:
    request = data.draw(family.requests)
    reply = data.draw(family.replies)
    echo = family.encode_request(request)
    wire = echo + family.encode_reply(reply)
    parser = family.parser("host", on_error="count")
    parser.expect_echo(echo)
    cuts = data.draw(st.lists(st.integers(0, len(wire)), max_size=6))
    assert _feed_all(parser, _chunks(wire, cuts)) == [Echo(echo), reply]


@family_params
@FAST
@given(data=st.data())
def test_random_bytes_chunking_invariant_and_typed_errors(
    family: Family, data: st.DataObject
) -> None:
    # Arbitrary bytes, with valid frames sprinkled in so headers and lengths get exercised.
    parts = data.draw(
        st.lists(
            st.one_of(st.binary(max_size=24), family.replies.map(family.encode_reply)),
            max_size=6,
        )
    )
    wire = b"".join(parts)
    role = data.draw(st.sampled_from(["host", "servo"]))
    whole = family.parser(role, on_error="count").feed(wire)
    cuts = data.draw(st.lists(st.integers(0, len(wire)), max_size=10))
    assert _feed_all(family.parser(role, on_error="count"), _chunks(wire, cuts)) == whole

    # In raise mode only protocol errors come out, and draining them yields the same packets.
    parser = family.parser(role, on_error="raise")
    out: list[Any] = []
    for chunk in [*_chunks(wire, cuts), b""]:
        while True:
            try:
                out += parser.feed(chunk)
                break
            except ProtocolError:
                chunk = b""
    assert out == whole


@family_params
@FAST
@given(blob=st.binary(max_size=64))
def test_decoders_raise_only_protocol_errors(family: Family, blob: bytes) -> None:
    for decode in (family.decode_request, family.decode_reply):
        with contextlib.suppress(ProtocolError):
            decode(blob)
