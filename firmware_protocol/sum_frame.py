"""Frames closed by an inverted 8-bit sum: the framing Feetech SCS/STS and Hiwonder LX share.

Both families put a two-byte header, the id, a length byte and an instruction (or error,
or command) byte in front of the parameters, and close the frame with
``~(ID + LEN + CODE + PARAM_1 + .. + PARAM_N) & 0xFF``::

    Feetech:  FF FF  ID  LEN  INST|ERROR  PARAMS  CHK     LEN = N + 2, frame = LEN + 4 bytes
    LX:       55 55  ID  LEN  CMD         PARAMS  CHK     LEN = N + 3, frame = LEN + 3 bytes

They differ only in the header and in what LEN counts, so one :class:`SumFrame` describes
each, and :class:`SumFrameParser` finds, measures and checks frames for both; what the
bytes inside mean stays in :mod:`~firmware_protocol.feetech` and :mod:`~firmware_protocol.lx`.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import ClassVar, TypeVar

from firmware_protocol.errors import ChecksumError, EncodeError, FrameError, LengthError
from firmware_protocol.framing import NEED_MORE, NOT_A_FRAME, FrameParser
from firmware_protocol.packets import BROADCAST_ID

P = TypeVar("P")

NOT_AN_ID = 0xFF
"""An id byte of 0xFF cannot start a frame on either bus: after the header it means a
longer preamble (Feetech SDKs send ``FF FF FF``), so the parser slides on by one byte."""
MAX_LEN_FIELD = 0xFF
"""LEN is one byte."""
_ID_AT = 2
_LEN_AT = 3
_CODE_AT = 4
_PARAMS_AT = 5
_HEAD = struct.Struct("<2sBBB")
"""Header, id, LEN and code, packed in one call (this is the encoders' hot path)."""
_BYTE = tuple(bytes((value,)) for value in range(256))


def checksum(body: bytes | bytearray | memoryview) -> int:
    """``~(sum of body) & 0xFF``; ``body`` is ID, LEN, INST/ERROR/CMD and the parameters."""
    return ~sum(body) & 0xFF


@dataclass(frozen=True, slots=True)
class SumFrame:
    """The layout of one family's frames.

    ``min_length``: LEN of a frame without parameters; ``uncounted``: bytes of a frame
    that LEN does not count (frame size = LEN + ``uncounted``); ``code_name`` names the
    byte after LEN in error messages.
    """

    family: str
    header: bytes
    min_length: int
    uncounted: int
    code_name: str

    @property
    def overhead(self) -> int:
        """Bytes of a frame without parameters."""
        return self.min_length + self.uncounted

    def encode(self, servo_id: int, code: int, params: bytes = b"") -> bytes:
        """One frame with its LEN and checksum; :class:`EncodeError` for a field out of range."""
        if not 0 <= servo_id <= BROADCAST_ID:
            raise EncodeError(f"servo id must be 0..{BROADCAST_ID}, got {servo_id}")
        if not 0 <= code <= 0xFF:
            raise EncodeError(f"{self.code_name} must be 0..255, got {code}")
        length = len(params) + self.min_length
        if length > MAX_LEN_FIELD:
            raise EncodeError(
                f"{len(params)} parameters do not fit one frame "
                f"(max {MAX_LEN_FIELD - self.min_length})"
            )
        chk = ~(servo_id + length + code + sum(params)) & 0xFF
        return b"".join((_HEAD.pack(self.header, servo_id, length, code), params, _BYTE[chk]))

    def split(self, frame: bytes) -> tuple[int, int, bytes]:
        """``(servo_id, code, params)`` of exactly one complete frame.

        Raises :class:`FrameError` (bad header or too short), :class:`LengthError` or
        :class:`ChecksumError`.
        """
        if len(frame) < self.overhead or frame[:2] != self.header:
            raise FrameError(
                f"not a frame of the {self.family} protocol "
                f"(header {self.header.hex(' ').upper()}, at least {self.overhead} bytes)",
                bytes(frame),
            )
        length = frame[_LEN_AT]
        if length < self.min_length or len(frame) != length + self.uncounted:
            raise LengthError(
                f"LEN {length} does not match a {len(frame)}-byte frame", bytes(frame)
            )
        expected = checksum(frame[_ID_AT:-1])
        if expected != frame[-1]:
            raise ChecksumError(expected, frame[-1], bytes(frame))
        return frame[_ID_AT], frame[_CODE_AT], bytes(frame[_PARAMS_AT:-1])


class SumFrameParser(FrameParser[P]):
    """Finds, measures and checks :class:`SumFrame` frames; subclasses set ``layout`` and
    decode the frames in ``_decode``."""

    layout: ClassVar[SumFrame]
    id_offset: ClassVar[int] = _ID_AT
    _min_length: ClassVar[int]
    _uncounted: ClassVar[int]

    def __init_subclass__(cls) -> None:
        super().__init_subclass__()
        # Copied out of the layout once: the hooks below run for every frame.
        cls.header = cls.layout.header
        cls._min_length = cls.layout.min_length
        cls._uncounted = cls.layout.uncounted

    def _frame_end(self, buf: bytearray, start: int) -> int:
        if len(buf) < start + _CODE_AT:
            return NEED_MORE
        if buf[start + _ID_AT] == NOT_AN_ID:
            return NOT_A_FRAME
        length = buf[start + _LEN_AT]
        if length < self._min_length or length > self.max_length:
            raise LengthError(f"impossible LEN {length}", bytes(buf[start : start + _CODE_AT]))
        end = start + self._uncounted + length
        return end if len(buf) >= end else NEED_MORE

    def _check(self, buf: bytearray, start: int, end: int) -> None:
        # A slice copy of a frame this short costs less than a memoryview of it.
        expected = ~sum(buf[start + _ID_AT : end - 1]) & 0xFF
        if expected != buf[end - 1]:
            raise ChecksumError(expected, buf[end - 1], bytes(buf[start:end]))
