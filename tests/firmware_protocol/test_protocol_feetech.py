"""Feetech SCS/STS: golden frames from the vendor manual, values, control table."""

from __future__ import annotations

import pytest

from firmware_protocol import feetech
from firmware_protocol.errors import (
    ChecksumError,
    DecodeError,
    EncodeError,
    LengthError,
    MalformedPacketError,
    UnknownInstructionError,
)
from firmware_protocol.feetech import (
    FEETECH_SCS,
    FEETECH_STS,
    FeetechParser,
    FeetechStatus,
)
from firmware_protocol.feetech_tables import Scs, Sts3215
from firmware_protocol.packets import (
    Action,
    Echo,
    FactoryReset,
    Ping,
    Read,
    RegWrite,
    Reset,
    Status,
    SyncRead,
    SyncWrite,
    Write,
)
from firmware_protocol.tables import check_table

# Source of every vector below: Feetech "Communication Protocol User Manual" (FT-SCS
# protocol), section 1.3 "Instruction Types", the worked example of each instruction
# (http://doc.feetech.cn/#/prodinfodownload?srcType=FT-SCS-Protocol-41ad23fe8a244712ba160b93).
# Its examples use an STS (magnetic encoder, little-endian) servo: 2048 is "00 08".
GOAL_2048_SPEED_1000 = bytes.fromhex("00 08 00 00 E8 03")  # position 2048, time 0, speed 1000

REQUEST_VECTORS = [
    pytest.param(Ping(1), "FF FF 01 02 01 FB", id="1.3.1-ping-id1"),
    pytest.param(Read(1, 0x38, 2), "FF FF 01 04 02 38 02 BE", id="1.3.2-read-position-id1"),
    pytest.param(
        Write(0xFE, 0x05, b"\x01"), "FF FF FE 04 03 05 01 F4", id="1.3.3-write-id-broadcast"
    ),
    pytest.param(
        Write(1, 0x2A, GOAL_2048_SPEED_1000),
        "FF FF 01 09 03 2A 00 08 00 00 E8 03 D5",
        id="1.3.3-write-goal-id1",
    ),
    pytest.param(
        RegWrite(1, 0x2A, GOAL_2048_SPEED_1000),
        "FF FF 01 09 04 2A 00 08 00 00 E8 03 D4",
        id="1.3.4-reg-write-goal-id1",
    ),
    pytest.param(Action(0xFE), "FF FF FE 02 05 FA", id="1.3.5-action-broadcast"),
    pytest.param(
        SyncWrite(0x2A, 6, tuple((i, GOAL_2048_SPEED_1000) for i in (1, 2, 3, 4))),
        "FF FF FE 20 83 2A 06 01 00 08 00 00 E8 03 02 00 08 00 00 E8 03"
        " 03 00 08 00 00 E8 03 04 00 08 00 00 E8 03 58",
        id="1.3.6-sync-write-ids1-4",
    ),
    pytest.param(
        SyncRead(0x38, 8, (1, 2)), "FF FF FE 06 82 38 08 01 02 36", id="1.3.7-sync-read-ids1-2"
    ),
    pytest.param(FactoryReset(1), "FF FF 01 02 06 F6", id="1.3.8-reset-0x06-id1"),
]

STATUS_VECTORS = [
    pytest.param(Status(1, FeetechStatus(0)), "FF FF 01 02 00 FC", id="1.3.1-ping-reply"),
    pytest.param(
        Status(1, FeetechStatus(0), b"\x18\x05"), "FF FF 01 04 00 18 05 DD", id="1.3.2-read-reply"
    ),
    pytest.param(
        Status(1, FeetechStatus(0), bytes.fromhex("00 08 00 00 00 00 79 1E")),
        "FF FF 01 0A 00 00 08 00 00 00 00 79 1E 55",
        id="1.3.7-sync-read-reply-id1",
    ),
    pytest.param(
        Status(2, FeetechStatus(0), bytes.fromhex("FF 07 00 00 00 00 77 23")),
        "FF FF 02 0A 00 FF 07 00 00 00 00 77 23 53",
        id="1.3.7-sync-read-reply-id2",
    ),
]


@pytest.mark.parametrize(("request_", "wire"), REQUEST_VECTORS)
def test_request_golden(request_: object, wire: str) -> None:
    frame = bytes.fromhex(wire)
    assert FEETECH_STS.encode_request(request_) == frame  # type: ignore[arg-type]
    assert FEETECH_STS.decode_request(frame) == request_
    assert FeetechParser("servo").feed(frame) == [request_]


@pytest.mark.parametrize(("status", "wire"), STATUS_VECTORS)
def test_status_golden(status: Status, wire: str) -> None:
    frame = bytes.fromhex(wire)
    assert feetech.encode_status(status) == frame
    assert feetech.decode_status(frame) == status
    assert FeetechParser("host").feed(frame) == [status]


def test_builders_match_manual() -> None:
    # Manual 1.3.2 and 1.3.6, built through the uniform interface.
    assert FEETECH_STS.read(1, Sts3215.PRESENT_POSITION.address, 2) == bytes.fromhex(
        "FF FF 01 04 02 38 02 BE"
    )
    items = {i: GOAL_2048_SPEED_1000 for i in (1, 2, 3, 4)}
    assert FEETECH_STS.sync_write(0x2A, items).hex().endswith("58")
    assert FEETECH_STS.sync_read(0x38, 8, [1, 2]) == bytes.fromhex("FF FF FE 06 82 38 08 01 02 36")
    assert FEETECH_STS.ping(1) == bytes.fromhex("FF FF 01 02 01 FB")


def test_read_reply_value_endianness() -> None:
    # Manual 1.3.2: the reply "18 05" is position 0x0518 = 1304 on the little-endian STS.
    # The same bytes on a big-endian SCS servo would be 0x1805 (manual 1.0 "Byte Order").
    assert FEETECH_STS.decode_value(b"\x18\x05") == 1304
    assert FEETECH_SCS.decode_value(b"\x18\x05") == 0x1805
    assert FEETECH_STS.encode_value(2048, 2) == b"\x00\x08"
    assert FEETECH_SCS.encode_value(2048, 2) == b"\x08\x00"


def test_reset_0x0a_and_unknown_instruction() -> None:
    frame = FEETECH_STS.encode_request(Reset(3))
    assert frame[4] == feetech.FeetechInstruction.RESET
    assert FEETECH_STS.decode_request(frame) == Reset(3)
    with pytest.raises(UnknownInstructionError):
        FEETECH_STS.decode_request(feetech.encode_frame(1, 0x42))


def test_error_flags_decode() -> None:
    status = feetech.decode_status(feetech.encode_frame(1, 0x25))
    assert status.error == FeetechStatus.VOLTAGE | FeetechStatus.OVERHEAT | FeetechStatus.OVERLOAD
    assert FeetechStatus.OVERCURRENT not in status.error
    # An unnamed bit survives decoding as a raw bit.
    assert int(feetech.decode_status(feetech.encode_frame(1, 0x10)).error) == 0x10


@pytest.mark.parametrize(
    ("frame", "error"),
    [
        pytest.param("FF FF 01 02 01 FA", ChecksumError, id="bad-checksum"),
        pytest.param("FF FF 01 01 01 FC", LengthError, id="len-below-2"),
        pytest.param("FF FF 01 05 02 38 02 BE", LengthError, id="len-mismatch"),
        pytest.param("FF FF 01 03 02 38 C1", MalformedPacketError, id="read-missing-length"),
        pytest.param(
            feetech.encode_frame(0xFE, 0x83, bytes.fromhex("2A 02 01 00 08 01")).hex(" "),
            MalformedPacketError,
            id="sync-write-ragged",
        ),
    ],
)
def test_decode_rejects(frame: str, error: type[Exception]) -> None:
    with pytest.raises(error):
        FEETECH_STS.decode_request(bytes.fromhex(frame))


@pytest.mark.parametrize(
    "request_",
    [
        pytest.param(Ping(0xFF), id="id-255"),
        pytest.param(Read(1, 256, 2), id="address-256"),
        pytest.param(Read(1, 0, 0), id="length-0"),
        pytest.param(Write(1, 0, b""), id="write-no-data"),
        pytest.param(SyncWrite(0x2A, 2, ((1, b"\x00"),)), id="sync-write-short-data"),
        pytest.param(SyncRead(0x38, 2, (0xFE,)), id="sync-read-broadcast-id"),
        pytest.param(FactoryReset(1, option=1), id="factory-reset-option"),
    ],
)
def test_encode_rejects(request_: object) -> None:
    with pytest.raises(EncodeError):
        FEETECH_STS.encode_request(request_)  # type: ignore[arg-type]


def test_parser_echo_then_reply_on_half_duplex() -> None:
    # A single-wire adapter hears "FF FF 01 02 01 FB" (our ping) before the reply; as a
    # status it would read as "error = VOLTAGE", which is why echoes are announced.
    request = FEETECH_STS.ping(1)
    parser = FEETECH_STS.parser("host")
    parser.expect_echo(request)
    wire = request + bytes.fromhex("FF FF 01 02 00 FC")
    assert parser.feed(wire[:3]) == []
    assert parser.feed(wire[3:]) == [Echo(request), Status(1, FeetechStatus(0))]
    assert parser.stats.echoes == 1
    assert parser.stats.frames == 1


def test_parser_resyncs_inside_corrupt_frame() -> None:
    good = bytes.fromhex("FF FF 01 04 00 18 05 DD")
    # A header whose LEN claims 4 bytes swallows the start of a good frame; its checksum
    # fails and the parser finds the good frame that began inside it.
    wire = b"\x13\x37" + bytes.fromhex("FF FF 05 04") + good
    parser = FEETECH_STS.parser("host", on_error="count")
    assert parser.feed(wire) == [feetech.decode_status(good)]
    assert parser.stats.checksum_errors == 1
    assert parser.stats.garbage_bytes >= 2


def test_parser_raise_mode_loses_nothing() -> None:
    good = bytes.fromhex("FF FF 01 02 00 FC")
    bad = bytes.fromhex("FF FF 01 02 00 FD")
    parser = FEETECH_STS.parser("host")
    with pytest.raises(ChecksumError):
        parser.feed(good + bad + good)
    assert parser.feed(b"") == [feetech.decode_status(good)] * 2


def test_parser_longer_preamble() -> None:
    # FF FF FF 01 ...: 0xFF is not an id, the first FF is preamble.
    assert FeetechParser("host").feed(bytes.fromhex("FF FF FF 01 02 00 FC")) == [
        Status(1, FeetechStatus(0))
    ]


def test_expected_replies() -> None:
    assert FEETECH_STS.expected_replies(Read(1, 56, 2)).total_length == 8
    assert FEETECH_STS.expected_replies(FEETECH_STS.sync_read(56, 4, [1, 2, 3])).total_length == 30
    assert not FEETECH_STS.expected_replies(
        FEETECH_STS.sync_write(42, {1: b"\x00\x08"})
    ).expects_reply
    assert not FEETECH_STS.expected_replies(Write(0xFE, 40, b"\x01")).expects_reply
    spec = FEETECH_STS.expected_replies(Ping(0xFE))
    assert spec.open_ended and spec.open_length == 6
    assert FEETECH_STS.encode_reply(Read(1, 56, 2), 1, b"\x18\x05") == bytes.fromhex(
        "FF FF 01 04 00 18 05 DD"
    )


def test_sts3215_table() -> None:
    check_table(Sts3215)
    assert (
        Sts3215.ID.address,
        Sts3215.GOAL_POSITION.address,
        Sts3215.PRESENT_POSITION.address,
    ) == (5, 42, 56)
    assert Sts3215.PRESENT_POSITION.size == 2 and not Sts3215.PRESENT_POSITION.writable
    # Sign-magnitude: homing offset bit 11, speed bit 15, load bit 10.
    assert Sts3215.HOMING_OFFSET.register.encode(-5, "little") == b"\x05\x08"
    assert Sts3215.GOAL_SPEED.register.encode(-1000, "little") == b"\xe8\x83"
    assert Sts3215.PRESENT_LOAD.register.decode(b"\x64\x04", "little") == -100
    assert Sts3215.PRESENT_SPEED.register.decode(b"\xe8\x03", "little") == 1000
    with pytest.raises(EncodeError):
        Sts3215.HOMING_OFFSET.register.encode(2048, "little")


def test_scs_table_is_big_endian() -> None:
    check_table(Scs)
    assert Scs.PRESENT_POSITION.address == 56 and Scs.LOCK.address == 48
    # Manual 1.0: potentiometer (SCS) servos send the high byte first.
    assert Scs.GOAL_POSITION.register.encode(512, "big") == b"\x02\x00"
    assert Scs.PRESENT_LOAD.register.decode(b"\x04\x64", "big") == -100


def test_register_bytes_of_the_wrong_size_are_a_decode_error() -> None:
    position = Sts3215.PRESENT_POSITION.register
    assert position.decode(b"\x00\x08", "little") == 2048
    # A health read's 8 bytes are no position: typed, never a bare ValueError of the encoder.
    with pytest.raises(DecodeError, match="register at 56 has 2 bytes, got 8") as info:
        position.decode(bytes(8), "little")
    assert isinstance(info.value, MalformedPacketError)
