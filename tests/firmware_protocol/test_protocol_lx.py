"""Hiwonder/LewanSoul LX bus servos: frames, commands, replies, unsupported operations."""

from __future__ import annotations

import math

import pytest

from firmware_protocol import lx
from firmware_protocol.errors import (
    ChecksumError,
    EncodeError,
    LengthError,
    MalformedPacketError,
    UnknownInstructionError,
    UnsupportedOperationError,
)
from firmware_protocol.lx import LX, LxCommand, LxFault, LxReply, LxRequest
from firmware_protocol.lx_tables import Lx16a
from firmware_protocol.packets import Echo
from firmware_protocol.units import radians_from_ticks, ticks_from_radians

C = LxCommand

# Frame layout and checksum: Hiwonder "Bus Servo Communication Protocol" (LX-16A), section
# "Command packet format" and its command table (command numbers and lengths).
# The move example "55 55 01 07 01 F4 01 E8 03 16" (servo 1 to 500 in 1000 ms) is the
# protocol document's example as quoted by public LX-16A drivers; the position read and its
# reply "55 55 01 05 1C EC 01 F0" (position 492) are frames captured from a servo and
# published in LX-16A driver notes. The remaining vectors are hand-checked against the
# checksum definition (sum written out in each id).
REQUEST_VECTORS = [
    pytest.param(
        lx.command(1, C.MOVE_TIME_WRITE, 500, 1000),
        "55 55 01 07 01 F4 01 E8 03 16",
        id="move-500-in-1000ms",
    ),
    pytest.param(lx.command(1, C.POS_READ), "55 55 01 03 1C DF", id="pos-read"),
    pytest.param(lx.command(1, C.MOVE_STOP), "55 55 01 03 0C EF", id="move-stop-sum-0x10"),
    pytest.param(
        lx.command(0xFE, C.ID_WRITE, 2), "55 55 FE 04 0D 02 EE", id="id-write-broadcast-sum-0x111"
    ),
    pytest.param(
        lx.command(1, C.LOAD_OR_UNLOAD_WRITE, 0), "55 55 01 04 1F 00 DB", id="unload-sum-0x24"
    ),
    pytest.param(
        lx.command(1, C.ANGLE_OFFSET_ADJUST, -10),
        "55 55 01 04 11 F6 F3",
        id="offset-adjust-minus10-sum-0x10C",
    ),
    pytest.param(
        lx.command(1, C.ANGLE_LIMIT_WRITE, 0, 1000),
        "55 55 01 07 14 00 00 E8 03 F8",
        id="angle-limit-sum-0x107",
    ),
    pytest.param(lx.command(1, C.VIN_READ), "55 55 01 03 1B E0", id="vin-read-sum-0x1F"),
    pytest.param(lx.command(1, C.TEMP_READ), "55 55 01 03 1A E1", id="temp-read-sum-0x1E"),
]

REPLY_VECTORS = [
    pytest.param(lx.reply(1, C.POS_READ, 492), "55 55 01 05 1C EC 01 F0", (492,), id="pos-492"),
    pytest.param(
        lx.reply(1, C.POS_READ, -10), "55 55 01 05 1C F6 FF E8", (-10,), id="pos-minus10-sum-0x217"
    ),
    pytest.param(
        lx.reply(1, C.VIN_READ, 7400), "55 55 01 05 1B E8 1C DA", (7400,), id="vin-7400mV-sum-0x125"
    ),
    pytest.param(
        lx.reply(1, C.TEMP_READ, 35), "55 55 01 04 1A 23 BD", (35,), id="temp-35C-sum-0x42"
    ),
]


@pytest.mark.parametrize(("request_", "wire"), REQUEST_VECTORS)
def test_request_golden(request_: LxRequest, wire: str) -> None:
    frame = bytes.fromhex(wire)
    assert lx.encode_request(request_) == frame
    assert lx.decode_request(frame) == request_
    assert LX.parser("servo").feed(frame) == [request_]


@pytest.mark.parametrize(("reply", "wire", "values"), REPLY_VECTORS)
def test_reply_golden(reply: LxReply, wire: str, values: tuple[int, ...]) -> None:
    frame = bytes.fromhex(wire)
    assert lx.encode_reply(reply) == frame
    assert lx.decode_reply(frame) == reply
    assert lx.decode_reply(frame).values() == values
    assert LX.parser("host").feed(frame) == [reply]


def test_move_values_and_units() -> None:
    request = lx.decode_request(bytes.fromhex("55 55 01 07 01 F4 01 E8 03 16"))
    assert request.values() == (500, 1000)
    # 0..1000 spans 0..240 degrees: 500 ticks from the 500 centre is 120 degrees.
    assert math.isclose(radians_from_ticks(1000, lx.TICKS_PER_TURN, 500), math.radians(120))
    assert ticks_from_radians(math.radians(-120), lx.TICKS_PER_TURN, 500) == 0


def test_uniform_interface() -> None:
    assert LX.ping(1) == bytes.fromhex("55 55 01 03 0E ED")  # ID_READ, sum 0x12
    assert LX.expected_replies(LX.ping(1)).total_length == 7
    assert LX.expected_replies(LX.ping(0xFE)).open_ended
    assert not LX.expected_replies(lx.command(1, C.MOVE_TIME_WRITE, 0, 0)).expects_reply
    assert LX.encode_reply(LX.command(1, C.POS_READ), 1, b"\xec\x01") == bytes.fromhex(
        "55 55 01 05 1C EC 01 F0"
    )
    assert LX.operations == {"ping", "command"}
    for call in (
        lambda: LX.read(1, 0, 2),
        lambda: LX.write(1, 0, b"\x00"),
        lambda: LX.sync_read(0, 2, [1]),
        lambda: LX.sync_write(0, {1: b"\x00"}),
    ):
        with pytest.raises(UnsupportedOperationError):
            call()
    with pytest.raises(EncodeError):
        LX.encode_reply(LX.ping(1), 1, b"\x01", error=1)


def test_echo_of_read_request() -> None:
    request = LX.command(1, C.POS_READ)
    wire = request + bytes.fromhex("55 55 01 05 1C EC 01 F0")
    parser = LX.parser("host")
    parser.expect_echo(request)
    assert parser.feed(wire) == [Echo(request), lx.reply(1, C.POS_READ, 492)]
    # Unannounced, the echo still decodes as what it is: a request.
    assert LX.parser("host").feed(wire)[0] == lx.command(1, C.POS_READ)


def test_id_0x55_after_header() -> None:
    # 0x55 is both the header byte and a valid id: in "55 55 55 55 03 ..." the first
    # candidate (id 0x55, LEN 0x55) is impossible, the parser counts it and resyncs.
    frame = lx.encode_request(lx.command(0x55, C.POS_READ))
    parser = LX.parser("servo", on_error="count")
    assert parser.feed(b"\x55" + frame) == [lx.command(0x55, C.POS_READ)]
    assert parser.stats.length_errors == 1


@pytest.mark.parametrize(
    ("wire", "error"),
    [
        pytest.param("55 55 01 03 1C DE", ChecksumError, id="bad-checksum"),
        pytest.param("55 55 01 08 01 F4 01 E8 03 00 00 00", LengthError, id="len-above-7"),
        pytest.param("55 55 01 02 1C E0", LengthError, id="len-below-3"),
        pytest.param(lx.encode_frame(1, 99).hex(), UnknownInstructionError, id="unknown-command"),
        pytest.param(
            lx.encode_frame(1, C.MOVE_TIME_WRITE, b"\x01").hex(),
            MalformedPacketError,
            id="move-short",
        ),
        pytest.param(
            lx.encode_frame(1, C.POS_READ, b"\x01").hex(),
            MalformedPacketError,
            id="pos-reply-short",
        ),
    ],
)
def test_parser_rejects(wire: str, error: type[Exception]) -> None:
    with pytest.raises(error):
        LX.parser().feed(bytes.fromhex(wire))


def test_encode_rejects() -> None:
    with pytest.raises(EncodeError):
        lx.command(1, C.MOVE_TIME_WRITE, 70000, 0)
    with pytest.raises(EncodeError):
        lx.reply(1, C.MOVE_TIME_WRITE, 1, 2)
    with pytest.raises(EncodeError):
        lx.encode_request(LxRequest(1, C.POS_READ, b"\x00"))
    with pytest.raises(EncodeError):
        LX.command(0xFF, C.POS_READ)


def test_faults_and_table() -> None:
    faults = LxFault(lx.reply(1, C.LED_ERROR_READ, 5).values()[0])
    assert faults == LxFault.OVER_TEMPERATURE | LxFault.LOCKED_ROTOR
    assert len({entry.name for entry in Lx16a}) == len(Lx16a.__members__)
    for entry in Lx16a:
        for cmd in (entry.entry.read, entry.entry.write):
            if cmd is not None:
                assert entry.entry.field in lx.COMMANDS[cmd].fields, entry
    assert Lx16a.PRESENT_POSITION.entry.read is C.POS_READ
    assert Lx16a.BAUD_RATE.entry.read is None and lx.BAUD_RATE == 115_200


def test_values_of_the_wrong_size_are_a_malformed_packet() -> None:
    with pytest.raises(MalformedPacketError, match="POS_READ reply has 1 parameter bytes, expected 2"):
        LxReply(1, C.POS_READ, b"\x01").values()
    with pytest.raises(MalformedPacketError, match="no reply"):
        LxReply(1, C.MOVE_START, b"").values()
    with pytest.raises(MalformedPacketError, match="MOVE_TIME_WRITE request has 1"):
        LxRequest(1, C.MOVE_TIME_WRITE, b"\x00").values()
