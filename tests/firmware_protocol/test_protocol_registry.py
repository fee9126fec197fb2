"""The registry and the uniform interface, exercised the way the bus and the mock use them."""

from __future__ import annotations

from typing import Any

import pytest

import firmware_protocol
from firmware_protocol import PROTOCOLS, get_protocol
from firmware_protocol.errors import UnsupportedOperationError
from firmware_protocol.interface import ServoProtocol
from firmware_protocol.lx import LxCommand, LxReply
from firmware_protocol.packets import Echo


def test_registry_names() -> None:
    assert set(PROTOCOLS) == {"feetech", "scs", "lx", "dynamixel"}
    assert get_protocol("feetech").endian == "little"
    assert get_protocol("scs").endian == "big"
    for name, protocol in PROTOCOLS.items():
        assert protocol.name == name
        assert protocol.broadcast_id == 0xFE
    with pytest.raises(KeyError, match="known: dynamixel, feetech, lx, scs"):
        get_protocol("herkulex")
    with pytest.raises(TypeError):
        PROTOCOLS["x"] = PROTOCOLS["lx"]  # type: ignore[index]


@pytest.mark.parametrize("name", sorted(PROTOCOLS))
def test_ping_through_a_mock_and_back(name: str) -> None:
    """Host builds a ping, the mock side decodes it and answers, the host parses the
    echo and the reply; the reply length matches the expectation."""
    p: ServoProtocol[Any] = get_protocol(name)
    request = p.ping(3)
    servo_side = p.parser("servo")
    (decoded,) = servo_side.feed(request)
    assert p.decode_request(request) == decoded
    params = b"\x03" if name == "lx" else (b"\x06\x04\x26" if name == "dynamixel" else b"")
    answer = p.encode_reply(decoded, 3, params)
    spec = p.expected_replies(request)
    assert [f.servo_id for f in spec.frames] == [3]
    assert spec.total_length == len(answer)

    host = p.parser("host")
    host.expect_echo(request)
    packets = host.feed(request + answer)
    assert packets[0] == Echo(request)
    assert len(packets) == 2 and packets[1].servo_id == 3


@pytest.mark.parametrize("name", ["feetech", "scs", "dynamixel"])
def test_read_and_sync_read_through_a_mock(name: str) -> None:
    p: ServoProtocol[Any] = get_protocol(name)
    value = p.encode_value(2048, 2)
    request = p.read(1, 56, 2)
    answer = p.encode_reply(request, 1, value)
    assert p.expected_replies(request).total_length == len(answer)
    (status,) = p.parser("host").feed(answer)
    assert p.decode_value(status.params) == 2048

    sync = p.sync_read(56, 2, [1, 2])
    replies = b"".join(p.encode_reply(sync, i, p.encode_value(i, 2)) for i in (1, 2))
    assert p.expected_replies(sync).total_length == len(replies)
    got = p.parser("host").feed(replies)
    assert [(s.servo_id, p.decode_value(s.params)) for s in got] == [(1, 1), (2, 2)]
    assert "sync_read" in p.operations


def test_lx_says_what_it_lacks() -> None:
    assert "read" not in firmware_protocol.LX.operations
    with pytest.raises(UnsupportedOperationError, match="no register map"):
        firmware_protocol.LX.read(1, 56, 2)


def test_register_families_number_the_shared_instructions_alike() -> None:
    """One codec encodes the shared instructions of Feetech and Dynamixel 2.0, so both
    families' instruction enums must agree with it."""
    from firmware_protocol.dynamixel import DynamixelInstruction
    from firmware_protocol.feetech import FeetechInstruction
    from firmware_protocol.register_codec import SharedInstruction

    for inst in SharedInstruction:
        assert FeetechInstruction[inst.name] == inst
        assert DynamixelInstruction[inst.name] == inst


@pytest.mark.parametrize("name", ["feetech", "scs", "dynamixel"])
def test_an_expected_frame_accepts_only_the_reply_it_asked_for(name: str) -> None:
    p: ServoProtocol[Any] = get_protocol(name)
    sync = p.sync_read(56, 2, [1, 2])
    first, second = p.expected_replies(sync).frames
    assert (first.servo_id, first.params, second.servo_id) == (1, 2, 2)

    def reply(servo_id: int, params: bytes) -> Any:
        (status,) = p.parser("host").feed(p.encode_reply(sync, servo_id, params))
        return status

    assert first.accepts(reply(1, b"\x00\x08"))
    assert not first.accepts(reply(2, b"\x00\x08"))  # another servo's
    assert not first.accepts(reply(1, bytes(8)))  # the reply to a longer read
    assert not first.accepts(reply(1, b""))  # a write's acknowledgement
    (ack,) = p.expected_replies(p.write(1, 40, b"\x01")).frames
    assert ack.params == 0 and ack.accepts(reply(1, b"")) and not ack.accepts(reply(1, b"\x01"))
    spec = p.expected_replies(p.ping(0xFE))
    assert spec.open_ended and spec.open_frame.length == spec.open_length
    ping_params = b"\x06\x04\x26" if name == "dynamixel" else b""
    assert spec.open_frame.accepts(reply(7, ping_params))
    assert not spec.open_frame.accepts(reply(7, ping_params + b"\x00"))


def test_an_lx_expected_frame_checks_the_command() -> None:
    p = firmware_protocol.LX
    (pos,) = p.expected_replies(p.command(1, LxCommand.POS_READ)).frames
    assert (pos.servo_id, pos.params, pos.code) == (1, 2, LxCommand.POS_READ)
    assert pos.accepts(LxReply(1, LxCommand.POS_READ, b"\xec\x01"))
    # VIN_READ replies have the same size: only the command tells them apart.
    assert not pos.accepts(LxReply(1, LxCommand.VIN_READ, b"\xe8\x1c"))
    assert not pos.accepts(LxReply(1, LxCommand.TEMP_READ, b"\x1e"))
    spec = p.expected_replies(p.ping(0xFE))
    assert spec.open_frame.accepts(LxReply(5, LxCommand.ID_READ, b"\x05"))
    assert not spec.open_frame.accepts(LxReply(5, LxCommand.TEMP_READ, b"\x05"))


@pytest.mark.parametrize("name", sorted(PROTOCOLS))
def test_parser_remembers_whose_frame_failed_its_checksum(name: str) -> None:
    p: ServoProtocol[Any] = get_protocol(name)
    request = p.ping(3)
    params = b"\x03" if name == "lx" else (b"\x06\x04\x26" if name == "dynamixel" else b"")
    good = p.encode_reply(request, 3, params)
    bad = bytearray(good)
    bad[-1] ^= 0x40  # the checksum / CRC
    parser = p.parser("host", on_error="count")
    assert [pk.servo_id for pk in parser.feed(bytes(bad) + good)] == [3]
    assert list(parser.broken) == [(3, len(good))]
    parser.reset()
    assert not parser.broken
