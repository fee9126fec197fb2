"""The typed errors of the byte protocols.

Everything in ``firmware_protocol`` that rejects bytes or arguments raises a subclass of
:class:`ProtocolError`; a parser fed arbitrary bytes raises nothing else. The bus layer
(``hil``) wraps these into its own ``ServoBusError`` hierarchy with ``raise ... from err``.

::

    ProtocolError
    ├── FrameError                 a frame on the wire is broken
    │   ├── ChecksumError          checksum / CRC does not match
    │   └── LengthError            length field is impossible
    ├── MalformedPacketError       frame is intact but its payload does not fit its instruction
    │   ├── UnknownInstructionError
    │   └── DecodeError            bytes are not the size of the value asked for
    ├── EncodeError                arguments cannot be encoded (id, address or value out of range)
    └── UnsupportedOperationError  the family has no such operation (LX has no register reads)
"""

from __future__ import annotations


class ProtocolError(Exception):
    """Base of every error raised by ``firmware_protocol``."""


class FrameError(ProtocolError):
    """A frame on the wire is broken; ``raw`` holds the bytes that were rejected."""

    def __init__(self, message: str, raw: bytes = b"") -> None:
        super().__init__(message)
        self.raw = raw


class ChecksumError(FrameError):
    """The checksum (Feetech, LX) or CRC-16 (Dynamixel) of a frame does not match."""

    def __init__(self, expected: int, actual: int, raw: bytes = b"") -> None:
        super().__init__(
            f"checksum mismatch: computed 0x{expected:02X}, frame has 0x{actual:02X}", raw
        )
        self.expected = expected
        self.actual = actual


class LengthError(FrameError):
    """The length field of a frame is below the minimum or above the configured maximum."""


class MalformedPacketError(ProtocolError):
    """The frame passed its checksum but its parameters do not fit its instruction."""


class UnknownInstructionError(MalformedPacketError):
    """The instruction (or LX command) byte is not one this family defines."""


class DecodeError(MalformedPacketError, ValueError):
    """Bytes do not have the size of the value asked for (a register read back with the
    wrong number of bytes: a reply to some other read)."""


class EncodeError(ProtocolError, ValueError):
    """An id, address, length or value is out of the range the protocol can carry."""


class UnsupportedOperationError(ProtocolError):
    """The servo family has no such operation (for example register reads on LX servos)."""
