"""Control tables as data: one :class:`Register` per entry, keyed by an ``Enum`` per model.

A control table enum's members carry a :class:`Register` as their value, so code names
registers (``Sts3215.PRESENT_POSITION``), never strings, and the table can be listed,
checked and printed. ``Register.encode`` / ``Register.decode`` turn signed values into
register bytes with the register's own signed encoding and size.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Literal

from firmware_protocol.errors import DecodeError, EncodeError
from firmware_protocol.units import (
    Endian,
    decode_sign_magnitude,
    decode_twos_complement,
    encode_sign_magnitude,
    encode_twos_complement,
    pack_uint,
    unpack_uint,
)


class Access(enum.Enum):
    R = "R"
    RW = "RW"


class Memory(enum.Enum):
    """EEPROM entries persist across power cycles (and usually need torque off or an
    unlocked EEPROM to write); RAM entries reset at power-up."""

    EEPROM = "EEPROM"
    RAM = "RAM"


Signedness = Literal["unsigned", "sign_magnitude", "twos_complement"]


@dataclass(frozen=True, slots=True)
class Register:
    """One control-table entry.

    ``address``/``size`` in bytes; ``unit`` in words ("ticks", "0.1 V", ...);
    ``sign_bit`` only for sign-magnitude registers; ``url`` is the datasheet section.
    """

    address: int
    size: int
    access: Access
    memory: Memory
    unit: str
    url: str
    signed: Signedness = "unsigned"
    sign_bit: int | None = None
    note: str = ""

    def encode(self, value: int, endian: Endian) -> bytes:
        """Register bytes for ``value`` in this register's signed encoding."""
        if self.signed == "sign_magnitude":
            assert self.sign_bit is not None
            raw = encode_sign_magnitude(value, self.sign_bit)
        elif self.signed == "twos_complement":
            raw = encode_twos_complement(value, 8 * self.size)
        else:
            raw = value
        try:
            return pack_uint(raw, self.size, endian)
        except EncodeError as err:
            raise EncodeError(
                f"value {value} does not fit register at {self.address}: {err}"
            ) from err

    def decode(self, data: bytes, endian: Endian) -> int:
        """The value held by this register's bytes; :class:`DecodeError` when ``data`` is not
        exactly the register's size (a reply to some other read)."""
        if len(data) != self.size:
            raise DecodeError(f"register at {self.address} has {self.size} bytes, got {len(data)}")
        raw = unpack_uint(data, endian)
        if self.signed == "sign_magnitude":
            assert self.sign_bit is not None
            return decode_sign_magnitude(raw, self.sign_bit)
        if self.signed == "twos_complement":
            return decode_twos_complement(raw, 8 * self.size)
        return raw


class ControlTable(enum.Enum):
    """Base of the per-model control-table enums; members' values are :class:`Register`."""

    @property
    def register(self) -> Register:
        value = self.value
        assert isinstance(value, Register)
        return value

    @property
    def address(self) -> int:
        return self.register.address

    @property
    def size(self) -> int:
        return self.register.size

    @property
    def writable(self) -> bool:
        return self.register.access is Access.RW


def check_table(table: type[ControlTable]) -> None:
    """Raise ``ValueError`` if two registers of ``table`` overlap."""
    taken: dict[int, str] = {}
    for member in table:
        reg = member.register
        for addr in range(reg.address, reg.address + reg.size):
            if addr in taken:
                raise ValueError(f"{table.__name__}.{member.name} overlaps {taken[addr]} at {addr}")
            taken[addr] = member.name
