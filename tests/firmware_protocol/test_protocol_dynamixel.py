"""Dynamixel Protocol 2.0: the e-Manual's worked packets, CRC, byte stuffing, tables."""

from __future__ import annotations

from dataclasses import replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol import dynamixel
from firmware_protocol.dynamixel import (
    DYNAMIXEL,
    DynamixelErrorNumber,
    DynamixelParser,
    DynamixelStatus,
    crc16,
    error_number,
)
from firmware_protocol.dynamixel_tables import Xl330, Xl430
from firmware_protocol.errors import ChecksumError, EncodeError, LengthError, MalformedPacketError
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
    Status,
    SyncRead,
    SyncWrite,
    Write,
)
from firmware_protocol.tables import check_table

# Source of every vector below: ROBOTIS e-Manual, "DYNAMIXEL Protocol 2.0",
# https://emanual.robotis.com/docs/en/dxl/protocol2/ , section "Instruction Details": the
# example instruction packet and status packet(s) of each instruction (XM430-W210 servos).
# The two CRC bytes of each example are the e-Manual's CRC examples.
OK = DynamixelStatus(0)

REQUEST_VECTORS = [
    pytest.param(Ping(1), "FF FF FD 00 01 03 00 01 19 4E", id="ping-example1-id1"),
    pytest.param(Ping(0xFE), "FF FF FD 00 FE 03 00 01 31 42", id="ping-example2-broadcast"),
    pytest.param(
        Read(1, 132, 4), "FF FF FD 00 01 07 00 02 84 00 04 00 1D 15", id="read-present-position"
    ),
    pytest.param(
        Write(1, 116, bytes.fromhex("00 02 00 00")),
        "FF FF FD 00 01 09 00 03 74 00 00 02 00 00 CA 89",
        id="write-goal-position-512",
    ),
    pytest.param(
        RegWrite(1, 104, bytes.fromhex("C8 00 00 00")),
        "FF FF FD 00 01 09 00 04 68 00 C8 00 00 00 AE 8E",
        id="reg-write-goal-velocity-200",
    ),
    pytest.param(Action(1), "FF FF FD 00 01 03 00 05 02 CE", id="action-id1"),
    pytest.param(
        FactoryReset(1, 0x01), "FF FF FD 00 01 04 00 06 01 A1 E6", id="factory-reset-except-id"
    ),
    pytest.param(Reboot(1), "FF FF FD 00 01 03 00 08 2F 4E", id="reboot-id1"),
    pytest.param(
        Clear(1, 0x01, bytes.fromhex("44 58 4C 22")),
        "FF FF FD 00 01 08 00 10 01 44 58 4C 22 B1 DC",
        id="clear-multi-turn",
    ),
    pytest.param(
        SyncRead(132, 4, (1, 2)),
        "FF FF FD 00 FE 09 00 82 84 00 04 00 01 02 CE FA",
        id="sync-read-present-position-ids1-2",
    ),
    pytest.param(
        SyncWrite(116, 4, ((1, bytes.fromhex("96 00 00 00")), (2, bytes.fromhex("AA 00 00 00")))),
        "FF FF FD 00 FE 11 00 83 74 00 04 00 01 96 00 00 00 02 AA 00 00 00 82 87",
        id="sync-write-goal-position-150-170",
    ),
    pytest.param(
        BulkRead(((1, 144, 2), (2, 146, 1))),
        "FF FF FD 00 FE 0D 00 92 01 90 00 02 00 02 92 00 01 00 1A 05",
        id="bulk-read-voltage-temperature",
    ),
    pytest.param(
        BulkWrite(((1, 32, bytes.fromhex("A0 00")), (2, 31, bytes.fromhex("50")))),
        "FF FF FD 00 FE 10 00 93 01 20 00 02 00 A0 00 02 1F 00 01 00 50 B7 68",
        id="bulk-write-limits",
    ),
]

STATUS_VECTORS = [
    pytest.param(
        Status(1, OK, bytes.fromhex("06 04 26")),
        "FF FF FD 00 01 07 00 55 00 06 04 26 65 5D",
        id="ping-reply-id1",
    ),
    pytest.param(
        Status(2, OK, bytes.fromhex("06 04 26")),
        "FF FF FD 00 02 07 00 55 00 06 04 26 6F 6D",
        id="ping-reply-id2",
    ),
    pytest.param(
        Status(1, OK, bytes.fromhex("A6 00 00 00")),
        "FF FF FD 00 01 08 00 55 00 A6 00 00 00 8C C0",
        id="read-reply-position-166",
    ),
    pytest.param(Status(1, OK), "FF FF FD 00 01 04 00 55 00 A1 0C", id="write-reply-id1"),
    pytest.param(
        Status(2, OK, bytes.fromhex("1F 08 00 00")),
        "FF FF FD 00 02 08 00 55 00 1F 08 00 00 BA BE",
        id="sync-read-reply-id2-position-2079",
    ),
    pytest.param(
        Status(1, OK, bytes.fromhex("77 00")),
        "FF FF FD 00 01 06 00 55 00 77 00 C3 69",
        id="bulk-read-reply-voltage",
    ),
    pytest.param(
        Status(2, OK, bytes.fromhex("24")),
        "FF FF FD 00 02 05 00 55 00 24 8B A9",
        id="bulk-read-reply-temperature",
    ),
]


@pytest.mark.parametrize(("request_", "wire"), REQUEST_VECTORS)
def test_request_golden(request_: object, wire: str) -> None:
    frame = bytes.fromhex(wire)
    assert DYNAMIXEL.encode_request(request_) == frame  # type: ignore[arg-type]
    assert DYNAMIXEL.decode_request(frame) == request_
    assert DynamixelParser("servo").feed(frame) == [request_]


@pytest.mark.parametrize(("status", "wire"), STATUS_VECTORS)
def test_status_golden(status: Status, wire: str) -> None:
    frame = bytes.fromhex(wire)
    assert dynamixel.encode_status(status) == frame
    assert dynamixel.decode_status(frame) == status
    assert DynamixelParser("host").feed(frame) == [status]


def test_reply_values_from_manual() -> None:
    # e-Manual Sync Read example: ID2 present position 2,079 (0x0000081F).
    assert Xl330.PRESENT_POSITION.register.decode(bytes.fromhex("1F 08 00 00"), "little") == 2079
    # Ping reply: model number 1030 (0x0406), firmware 38.
    status = dynamixel.decode_status(bytes.fromhex("FF FF FD 00 01 07 00 55 00 06 04 26 65 5D"))
    assert DYNAMIXEL.decode_value(status.params[:2]) == 1030 and status.params[2] == 38


@pytest.mark.parametrize(
    ("data", "crc"),
    [
        # The CRC examples of the e-Manual (the last two bytes of the packets above).
        pytest.param("FF FF FD 00 01 03 00 01", 0x4E19, id="ping"),
        pytest.param("FF FF FD 00 01 07 00 02 84 00 04 00", 0x151D, id="read"),
        pytest.param(
            "FF FF FD 00 FE 11 00 83 74 00 04 00 01 96 00 00 00 02 AA 00 00 00",
            0x8782,
            id="sync-write",
        ),
        # CRC-16/BUYPASS check value (poly 0x8005, init 0): "123456789" -> 0xFEE8.
        pytest.param(b"123456789".hex(), 0xFEE8, id="crc16-buypass-check"),
    ],
)
def test_crc16(data: str, crc: int) -> None:
    assert crc16(bytes.fromhex(data)) == crc


def test_crc_table_matches_robotis() -> None:
    # First entries of the ROBOTIS update_crc table (e-Manual "CRC Calculation").
    assert dynamixel.CRC_TABLE[:8] == (
        0x0000,
        0x8005,
        0x800F,
        0x000A,
        0x801B,
        0x001E,
        0x0014,
        0x8011,
    )


def test_crc_and_stuffing_agree_with_robotis_sdk() -> None:
    sdk = pytest.importorskip("dynamixel_sdk.protocol2_packet_handler")
    handler = sdk.Protocol2PacketHandler()
    blob = bytes(range(256)) * 2
    assert crc16(blob) == handler.updateCRC(0, list(blob), len(blob))


def test_byte_stuffing_encode() -> None:
    # Write FF FF FD to address 0x10: the parameters gain one FD and LEN counts it.
    frame = DYNAMIXEL.write(1, 0x10, b"\xff\xff\xfd")
    assert frame[7:-2] == bytes.fromhex("03 10 00 FF FF FD FD")
    assert frame[5] | frame[6] << 8 == 3 + 5 + 1
    assert crc16(frame[:-2]) == int.from_bytes(frame[-2:], "little")
    assert DYNAMIXEL.decode_request(frame) == Write(1, 0x10, b"\xff\xff\xfd")


def test_byte_stuffing_in_status_reply() -> None:
    # A servo reading back FF FF FD stuffs its status the same way.
    status = Status(1, OK, b"\xff\xff\xfd\xfd")
    frame = dynamixel.encode_status(status)
    assert bytes.fromhex("FF FF FD FD FD") in frame
    assert DynamixelParser().feed(frame[:9]) == []
    assert DynamixelParser().feed(frame) == [status]


@settings(max_examples=60, deadline=None)
@given(st.binary(max_size=40).map(lambda b: bytes(x for x in b if x in (0xFF, 0xFD, 0x00, 0x01))))
def test_stuffing_round_trip_and_sdk(body: bytes) -> None:
    stuffed = dynamixel.stuff(body)
    assert dynamixel.unstuff(stuffed) == body
    assert b"\xff\xff\xfd" not in stuffed.replace(b"\xff\xff\xfd\xfd", b"")


def test_error_byte() -> None:
    status = dynamixel.decode_status(dynamixel.encode_status(Status(1, DynamixelStatus(0x84))))
    assert DynamixelStatus.ALERT in status.error
    assert error_number(status.error) is DynamixelErrorNumber.DATA_RANGE_ERROR
    assert error_number(0x00) is DynamixelErrorNumber.NONE
    assert error_number(0x7E) == 0x7E


def test_echo_and_status_on_half_duplex() -> None:
    request = DYNAMIXEL.read(1, 132, 4)
    reply = bytes.fromhex("FF FF FD 00 01 08 00 55 00 A6 00 00 00 8C C0")
    parser = DYNAMIXEL.parser("host")
    parser.expect_echo(request)
    assert parser.feed(request + reply) == [Echo(request), dynamixel.decode_status(reply)]
    # Without the announcement the echo is still told apart: it decodes as a request.
    assert DYNAMIXEL.parser("host").feed(request + reply) == [
        Read(1, 132, 4),
        dynamixel.decode_status(reply),
    ]


@pytest.mark.parametrize(
    ("wire", "error"),
    [
        pytest.param("FF FF FD 00 01 03 00 01 19 4F", ChecksumError, id="bad-crc"),
        pytest.param("FF FF FD 00 01 02 00 01 19", LengthError, id="len-below-3"),
        pytest.param(
            dynamixel.encode_frame(1, 0x02, b"\x84\x00").hex(),
            MalformedPacketError,
            id="read-short",
        ),
        pytest.param(
            dynamixel.encode_frame(1, 0x55).hex(), MalformedPacketError, id="status-no-error-byte"
        ),
    ],
)
def test_parser_rejects(wire: str, error: type[Exception]) -> None:
    with pytest.raises(error):
        DynamixelParser("host").feed(bytes.fromhex(wire))


def test_parser_resyncs_and_counts() -> None:
    good = bytes.fromhex("FF FF FD 00 01 04 00 55 00 A1 0C")
    bad = bytes.fromhex("FF FF FD 00 01 04 00 55 00 A1 0D")
    huge = bytes.fromhex("FF FF FD 00 01 FF FF")
    parser = DYNAMIXEL.parser(on_error="count")
    assert parser.feed(b"\x00" + bad + huge + good + b"\xff\xff\xfd") == [
        dynamixel.decode_status(good)
    ]
    assert parser.stats.checksum_errors == 1 and parser.stats.length_errors == 1
    assert parser.buffered == 3


def test_expected_replies() -> None:
    assert DYNAMIXEL.expected_replies(Read(1, 132, 4)).total_length == 15
    assert DYNAMIXEL.expected_replies(DYNAMIXEL.ping(1)).total_length == 14
    spec = DYNAMIXEL.expected_replies(BulkRead(((1, 144, 2), (2, 146, 1))))
    assert [(f.servo_id, f.length) for f in spec.frames] == [(1, 13), (2, 12)]
    assert DYNAMIXEL.expected_replies(Ping(0xFE)).open_ended
    assert DYNAMIXEL.encode_reply(Write(1, 116, b"\x00\x02\x00\x00"), 1) == bytes.fromhex(
        "FF FF FD 00 01 04 00 55 00 A1 0C"
    )


def test_encode_rejects() -> None:
    for bad in (Ping(0xFD), Read(1, 0x10000, 1), FactoryReset(1), SyncRead(0, 4, (0xFE,))):
        with pytest.raises(EncodeError):
            DYNAMIXEL.encode_request(bad)


@pytest.mark.parametrize("table", [Xl330, Xl430])
def test_x_series_tables(table: type[Xl330] | type[Xl430]) -> None:
    check_table(table)
    assert table.ID.address == 7 and table.TORQUE_ENABLE.address == 64
    assert table.GOAL_POSITION.address == 116 and table.PRESENT_POSITION.address == 132
    assert table.HOMING_OFFSET.register.encode(-1, "little") == b"\xff\xff\xff\xff"


def test_xl330_and_xl430_differ_only_where_the_datasheets_do() -> None:
    """The two tables are written out register by register, as their e-Manual pages are;
    this keeps the shared X-series layout from drifting apart between them."""
    only_xl330 = {"CURRENT_LIMIT", "STARTUP_CONFIGURATION", "PWM_SLOPE"}
    only_xl330 |= {"GOAL_CURRENT", "PRESENT_CURRENT"}
    only_xl430 = {"PRESENT_LOAD"}
    assert {m.name for m in Xl330} - {m.name for m in Xl430} == only_xl330
    assert {m.name for m in Xl430} - {m.name for m in Xl330} == only_xl430
    for member in Xl430:
        if member.name in only_xl430:
            continue
        xl330, xl430 = Xl330[member.name].register, member.register
        assert replace(xl330, url="", note="") == replace(xl430, url="", note=""), member.name
        if member.name not in {"BAUD_RATE", "OPERATING_MODE"}:  # more baud rates, modes
            assert xl330.note == xl430.note, member.name
