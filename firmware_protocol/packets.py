"""Decoded packets shared by the register-based families (Feetech SCS/STS, Dynamixel 2.0).

Requests are what the host sends, :class:`Status` is what a servo answers. Both families
speak the same instruction set (ping, read, write, reg-write, action, sync read/write);
which instructions exist where is stated in each family module. The LX family has a
command set instead of registers and defines its own packets in :mod:`firmware_protocol.lx`.

Addresses and lengths are register addresses and byte counts; data is raw register bytes in
the family's byte order (see :mod:`firmware_protocol.units` to give them meaning).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

BROADCAST_ID = 0xFE
"""Broadcast id, the same on Feetech, Dynamixel 2.0 and LX buses."""


@dataclass(frozen=True, slots=True)
class Ping:
    """Ask ``servo_id`` for a status (Dynamixel: model number and firmware)."""

    servo_id: int


@dataclass(frozen=True, slots=True)
class Read:
    """Read ``length`` bytes from register ``address``."""

    servo_id: int
    address: int
    length: int


@dataclass(frozen=True, slots=True)
class Write:
    """Write ``data`` to consecutive registers starting at ``address``."""

    servo_id: int
    address: int
    data: bytes


@dataclass(frozen=True, slots=True)
class RegWrite:
    """Like :class:`Write`, but held until an :class:`Action`."""

    servo_id: int
    address: int
    data: bytes


@dataclass(frozen=True, slots=True)
class Action:
    """Execute the registered :class:`RegWrite` (usually broadcast)."""

    servo_id: int


@dataclass(frozen=True, slots=True)
class FactoryReset:
    """Restore the factory control table.

    Feetech calls this RECOVERY (0x06) and takes no option (``option`` is ``None``);
    Dynamixel takes an option byte (0xFF all, 0x01 all but id, 0x02 all but id and baud).
    """

    servo_id: int
    option: int | None = None


@dataclass(frozen=True, slots=True)
class Reset:
    """Feetech RESET (0x0A) as listed in Feetech's FTServo SDK ``INST.h``; no parameters."""

    servo_id: int


@dataclass(frozen=True, slots=True)
class Reboot:
    """Dynamixel REBOOT (0x08)."""

    servo_id: int


@dataclass(frozen=True, slots=True)
class Clear:
    """Dynamixel CLEAR (0x10): ``option`` then option-specific ``data``
    (option 0x01 with ``b"DXL\\x22"`` resets the multi-turn count)."""

    servo_id: int
    option: int
    data: bytes = b""


@dataclass(frozen=True, slots=True)
class SyncRead:
    """Read the same ``length`` bytes at ``address`` from each of ``servo_ids``, in order."""

    address: int
    length: int
    servo_ids: tuple[int, ...]

    @property
    def servo_id(self) -> int:
        return BROADCAST_ID


@dataclass(frozen=True, slots=True)
class SyncWrite:
    """Write ``length`` bytes at ``address`` on several servos: ``items`` is
    ``((servo_id, data), ...)`` with ``len(data) == length`` for every item."""

    address: int
    length: int
    items: tuple[tuple[int, bytes], ...]

    @property
    def servo_id(self) -> int:
        return BROADCAST_ID


@dataclass(frozen=True, slots=True)
class BulkRead:
    """Dynamixel BULK_READ: ``items`` is ``((servo_id, address, length), ...)``."""

    items: tuple[tuple[int, int, int], ...]

    @property
    def servo_id(self) -> int:
        return BROADCAST_ID


@dataclass(frozen=True, slots=True)
class BulkWrite:
    """Dynamixel BULK_WRITE: ``items`` is ``((servo_id, address, data), ...)``."""

    items: tuple[tuple[int, int, bytes], ...]

    @property
    def servo_id(self) -> int:
        return BROADCAST_ID


Request = (
    Ping
    | Read
    | Write
    | RegWrite
    | Action
    | FactoryReset
    | Reset
    | Reboot
    | Clear
    | SyncRead
    | SyncWrite
    | BulkRead
    | BulkWrite
)
"""Any decoded request of the register-based families."""


@dataclass(frozen=True, slots=True)
class Status:
    """A status (reply) packet: ``error`` decoded into the family's ``IntFlag``
    (:class:`~firmware_protocol.feetech.FeetechStatus` or
    :class:`~firmware_protocol.dynamixel.DynamixelStatus`), ``params`` the returned bytes."""

    servo_id: int
    error: enum.IntFlag
    params: bytes = b""


@dataclass(frozen=True, slots=True)
class Echo:
    """A frame identical to one the caller announced with ``Parser.expect_echo``.

    Single-wire half-duplex adapters hear their own transmission; the parser hands that
    back as an ``Echo`` instead of mistaking it for a reply.
    """

    raw: bytes
