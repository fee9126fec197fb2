"""The incremental frame parser shared by every family.

A parser owns a byte buffer. :meth:`FrameParser.feed` appends a chunk, cuts out every
complete frame and returns the decoded packets; a partial frame stays buffered for the next
chunk, so any split of the byte stream yields the same packets.

Resynchronization: the parser searches for the family's header. When a candidate frame is
broken (impossible length, bad checksum) it drops only the first header byte and searches
again from the next byte, so a real frame that starts inside the broken one is still found.
Bytes that cannot start a frame are counted in ``stats.garbage_bytes`` and dropped.

Errors, as the caller chooses with ``on_error``:

* ``"raise"``: the first broken frame of a ``feed`` raises its typed error
  (:class:`~firmware_protocol.errors.ChecksumError`,
  :class:`~firmware_protocol.errors.LengthError` or
  :class:`~firmware_protocol.errors.MalformedPacketError`). Nothing is lost: packets decoded
  before the error and the bytes after it stay in the parser, and the next ``feed`` call
  (``feed(b"")`` will do) returns those packets first and carries on.
* ``"count"``: broken frames are only counted in :attr:`FrameParser.stats`.

Echo: on a single-wire half-duplex adapter the host hears its own request. Announce each
frame you transmit with :meth:`FrameParser.expect_echo`; a received frame equal to the
oldest announced one comes back as :class:`~firmware_protocol.packets.Echo`.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import ClassVar, Generic, Literal, TypeVar

from firmware_protocol.errors import (
    ChecksumError,
    FrameError,
    MalformedPacketError,
    ProtocolError,
)
from firmware_protocol.packets import Echo

OnError = Literal["raise", "count"]
"""What a parser does with a broken frame: raise its typed error, or count it."""

Role = Literal["host", "servo"]
"""Which side of the wire the parser listens for: ``"host"`` decodes status replies (the
bus), ``"servo"`` decodes requests (the mock servo)."""

P = TypeVar("P")

NEED_MORE = -1
"""``_frame_end`` result: the frame is not complete yet."""
NOT_A_FRAME = -2
"""``_frame_end`` result: the header bytes at this position cannot start a frame."""
BROKEN_KEPT = 64
"""How many of the latest broken frames a parser remembers (:attr:`FrameParser.broken`)."""


@dataclass(slots=True)
class ParserStats:
    """Running counts of what a parser has seen since it was made or :meth:`reset`."""

    frames: int = 0
    echoes: int = 0
    garbage_bytes: int = 0
    checksum_errors: int = 0
    length_errors: int = 0
    malformed: int = 0

    @property
    def errors(self) -> int:
        """All broken frames: bad checksum, impossible length or malformed payload."""
        return self.checksum_errors + self.length_errors + self.malformed


class FrameParser(Generic[P]):
    """Base of the per-family parsers; subclasses set ``header``, ``id_offset`` and
    ``default_max_length`` (the bound on the length field unless ``max_length`` is given)
    and supply the three hooks below."""

    header: bytes = b""
    default_max_length: ClassVar[int]
    id_offset: ClassVar[int] = -1
    """Where the servo id sits, counted from a frame's first header byte (-1: nowhere)."""

    def __init__(
        self, role: Role = "host", *, on_error: OnError = "raise", max_length: int | None = None
    ) -> None:
        if role not in ("host", "servo"):
            raise ValueError(f"role must be 'host' or 'servo', got {role!r}")
        if on_error not in ("raise", "count"):
            raise ValueError(f"on_error must be 'raise' or 'count', got {on_error!r}")
        self.role: Role = role
        self.on_error: OnError = on_error
        self.max_length = self.default_max_length if max_length is None else max_length
        self.stats = ParserStats()
        self._buf = bytearray()
        self._pending: list[P | Echo] = []
        self._echoes: deque[bytes] = deque()
        self.broken: deque[tuple[int, int]] = deque(maxlen=BROKEN_KEPT)
        """``(servo id, frame bytes)`` of the latest frames that failed their checksum, with
        the id as the frame says it: a host that asked that servo for a frame of that size
        learns its reply came, broken, rather than not at all (the id byte may itself be
        the broken one, so this is evidence, not proof)."""

    # -- hooks -----------------------------------------------------------------------
    def _frame_end(self, buf: bytearray, start: int) -> int:
        """End index of the frame whose header is at ``start``, or :data:`NEED_MORE`
        or :data:`NOT_A_FRAME`; raises :class:`LengthError` for an impossible length."""
        raise NotImplementedError

    def _check(self, buf: bytearray, start: int, end: int) -> None:
        """Raise :class:`ChecksumError` unless ``buf[start:end]`` carries a good checksum."""
        raise NotImplementedError

    def _decode(self, frame: bytes) -> P:
        """Decode a frame that passed :meth:`_check`; raises :class:`MalformedPacketError`."""
        raise NotImplementedError

    # -- public ----------------------------------------------------------------------
    def expect_echo(self, frame: bytes) -> None:
        """Announce one frame we transmit, so that hearing it back yields an :class:`Echo`.

        Announced frames are matched in order, by their exact bytes.
        """
        self._echoes.append(bytes(frame))

    def forget_echoes(self) -> None:
        """Drop announced echoes that never came back (call when a transaction ends)."""
        self._echoes.clear()

    def reset(self) -> None:
        """Forget buffered bytes, pending packets, announced echoes, broken frames and the
        statistics."""
        self._buf.clear()
        self._pending.clear()
        self._echoes.clear()
        self.broken.clear()
        self.stats = ParserStats()

    @property
    def buffered(self) -> int:
        """Bytes held back waiting for the rest of a frame."""
        return len(self._buf)

    def feed(self, chunk: bytes) -> list[P | Echo]:
        """Append ``chunk`` and return the packets completed by it, in wire order."""
        out = self._pending
        self._pending = []
        buf = self._buf
        buf += chunk
        header = self.header
        stats = self.stats
        # Bound once: this loop runs for every frame on the bus.
        frame_end, check, decode = self._frame_end, self._check, self._decode
        echoes = self._echoes
        append = out.append
        pos = 0
        try:
            while True:
                start = buf.find(header, pos)
                if start < 0:
                    keep = self._partial_header(buf, pos)
                    stats.garbage_bytes += len(buf) - pos - keep
                    pos = len(buf) - keep
                    break
                if start != pos:
                    stats.garbage_bytes += start - pos
                    pos = start
                try:
                    end = frame_end(buf, start)
                    if end == NEED_MORE:
                        break
                    if end == NOT_A_FRAME:
                        stats.garbage_bytes += 1
                        pos = start + 1
                        continue
                    check(buf, start, end)
                except FrameError as err:
                    pos = start + 1
                    if isinstance(err, ChecksumError):
                        stats.checksum_errors += 1
                        if self.id_offset >= 0:
                            self.broken.append((buf[start + self.id_offset], end - start))
                    else:
                        stats.length_errors += 1
                    if self.on_error == "raise":
                        raise
                    continue
                frame = bytes(buf[start:end])
                pos = end
                if echoes and frame == echoes[0]:
                    echoes.popleft()
                    stats.echoes += 1
                    append(Echo(frame))
                    continue
                try:
                    packet = decode(frame)
                except MalformedPacketError:
                    stats.malformed += 1
                    if self.on_error == "raise":
                        raise
                    continue
                stats.frames += 1
                append(packet)
        except ProtocolError:
            self._pending = out
            del buf[:pos]
            raise
        del buf[:pos]
        return out

    def _partial_header(self, buf: bytearray, pos: int) -> int:
        """Length of the longest tail of ``buf[pos:]`` that could begin a header."""
        header = self.header
        for keep in range(min(len(header) - 1, len(buf) - pos), 0, -1):
            if buf.endswith(header[:keep]):
                return keep
        return 0
