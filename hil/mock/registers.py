"""Register files of the simulated servos: one byte array per servo id, laid out by the
family's control table from :mod:`firmware_protocol`, starting from factory values.

Factory values used (datasheets linked from each control table): Feetech STS3215 id 1,
baud 1 Mbaud (code 0), return delay 0, status return level 1 (answer every instruction),
model number 777, P coefficient 32; Feetech SCS0009 the same with model number 1284; Dynamixel X id 1, baud 57600 (code 1), return delay 250 (500 us), status
return level 2. The mock starts every servo at the baud rate it is served at, since the ids
and baud rates of a built arm have been set once already.
"""

from __future__ import annotations

import bisect
import contextlib
from dataclasses import dataclass, field
from typing import Any

from firmware_protocol.packets import Ping, Read, Request, SyncRead
from firmware_protocol.tables import ControlTable, Register
from hil.bus.profiles import FamilyProfile

FACTORY_P_GAIN = 32
"""The STS3215's P register as it leaves the factory (LeRobot's SO-101 setup writes 16)."""

_LAYOUTS: dict[Any, tuple[tuple[ControlTable, int, int, bool], ...]] = {}


def _layout(table: Any) -> tuple[tuple[ControlTable, int, int, bool], ...]:
    """``(member, address, size, writable)`` of every register of ``table``, by address."""
    if table not in _LAYOUTS:
        _LAYOUTS[table] = tuple(sorted(((m, m.address, m.size, m.writable) for m in table),
                                       key=lambda item: item[1]))
    return _LAYOUTS[table]


@dataclass
class RegisterFile:
    """The control-table bytes of one servo, read and written by address."""

    profile: FamilyProfile
    data: bytearray = field(default_factory=bytearray)

    def __post_init__(self) -> None:
        self._layout = _layout(self.profile.table)
        self._ends = [a + n for _, a, n, _ in self._layout]  # ascending: registers do not overlap
        self._endian = self.profile.endian
        if not self.data:
            self.data = bytearray(max(self._ends))

    def get(self, reg: ControlTable) -> int:
        return self.get_register(reg.register)

    def set(self, reg: ControlTable, value: int) -> None:
        self.set_register(reg.register, value)

    def get_register(self, r: Register) -> int:
        """:meth:`get` by the table entry itself (the mock's hot path binds them once)."""
        return r.decode(bytes(self.data[r.address:r.address + r.size]), self._endian)

    def set_register(self, r: Register, value: int) -> None:
        """:meth:`set` by the table entry itself."""
        self.data[r.address:r.address + r.size] = r.encode(int(value), self._endian)

    def read(self, address: int, length: int) -> bytes:
        """Raw bytes; addresses past the table read as zeros (as unused addresses do)."""
        out = bytes(self.data[address:address + length])
        return out + bytes(length - len(out))

    def write(self, address: int, data: bytes) -> list[ControlTable]:
        """Store ``data`` at ``address`` (read-only registers keep their value) and return
        the registers touched, so the servo can react to them."""
        touched: list[ControlTable] = []
        end = address + len(data)
        layout = self._layout
        # The first register ending after ``address``; the ones before it are untouched.
        for k in range(bisect.bisect_right(self._ends, address), len(layout)):
            member, a, n, writable = layout[k]
            if a >= end:
                break
            if writable:
                lo, hi = max(a, address), min(a + n, end)
                self.data[lo:hi] = data[lo - address:hi - address]
            touched.append(member)
        return touched


def factory_registers(profile: FamilyProfile, servo_id: int, baud: int) -> RegisterFile:
    """A register file as a configured servo of ``profile``'s family holds it."""
    regs = RegisterFile(profile)
    regs.set(profile.id, servo_id)
    regs.set(profile.model_number_reg, profile.model_number)
    # A baud rate this family cannot be set to leaves the register at 0.
    with contextlib.suppress(ValueError):
        regs.set(profile.baud_rate, profile.baud_code(baud))
    dynamixel = profile.name == "dynamixel"
    regs.set(profile.return_delay, 250 if dynamixel else 0)
    regs.set(profile.status_return_level, 2 if dynamixel else 1)
    p_gain = getattr(profile.table, "P_COEFFICIENT", None)
    if p_gain is not None and profile.model == "sts3215":
        regs.set(p_gain, FACTORY_P_GAIN)
    return regs


def replies_at_level(profile: FamilyProfile, level: int, request: Request) -> bool:
    """Whether a servo at status return ``level`` answers ``request`` (unicast).

    Feetech: level 0 answers read and ping only, 1 answers everything (STS manual,
    "response status level"). Dynamixel 2.0: 0 ping only, 1 ping and reads, 2 everything
    (e-Manual, "Status Return Level").
    """
    is_read = isinstance(request, Read | SyncRead)
    if isinstance(request, Ping):
        return True
    if profile.name == "dynamixel":
        return level >= 2 or (level == 1 and is_read)
    return level >= 1 or is_read
