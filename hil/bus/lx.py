"""The servo bus for Hiwonder/LewanSoul LX servos (LX-16A, LX-224): commands, not registers.

LX servos have no sync read or sync write and answer only read commands, so:

* positions are read with one ``POS_READ`` per servo (n transactions);
* goals go out as one ``MOVE_TIME_WAIT_WRITE`` per servo and a broadcast ``MOVE_START``,
  so every servo starts its move at the same moment (Hiwonder protocol, commands 7 and 11);
* the "registers" are the entries of :class:`firmware_protocol.lx_tables.Lx16a`, each read
  and written through its command; speed and load cannot be read back (``NaN``).

Positions are 0..1000 ticks over 240 degrees (1500 ticks per turn), with no wrap.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from firmware_protocol.errors import ProtocolError
from firmware_protocol.lx import COMMANDS, LxCommand, LxFault, LxReply
from firmware_protocol.packets import BROADCAST_ID
from hil.bus.core import HOLD_SPEED_RAD_S, ServoBus, ServoHealth
from hil.bus.profiles import held_goal_ticks
from hil.errors import MalformedReplyError, UnsupportedOperationError
from hil.joint_map import IntArray

MAX_MOVE_TIME_MS = 30_000


class LxServoBus(ServoBus):
    """:class:`ServoBus` for the LX command set (see the module docstring)."""

    def _command(self, servo_id: int, cmd: LxCommand, *values: int) -> tuple[int, ...]:
        """Send one command; for a read command, the values of the reply."""
        proto = self.protocol
        if COMMANDS[cmd].reply is None:
            self._transact(lambda _r: proto.command(servo_id, cmd, *values), [servo_id],
                           cmd.name, expect_reply=False)
            return ()
        res = self._transact(lambda _r: proto.command(servo_id, cmd, *values), [servo_id],
                             cmd.name)
        reply = res[servo_id]
        assert isinstance(reply, LxReply)  # the LX parser yields nothing else
        try:
            return reply.values()
        except ProtocolError as err:  # the reply was checked for command and size
            raise MalformedReplyError(f"{cmd.name}: reply from servo {servo_id} cannot be "
                                      f"decoded: {err}", (servo_id,)) from err

    # -- the command map as registers ---------------------------------------------------
    def read_register(self, servo_id: int, reg: Any) -> int:
        """The value of ``reg`` (an :class:`~firmware_protocol.lx_tables.Lx16a` member)."""
        entry = reg.value
        if entry.read is None:
            raise UnsupportedOperationError(f"LX servos cannot read {reg.name}: {entry.note}")
        values = self._command(servo_id, entry.read)
        return int(values[COMMANDS[entry.read].fields.index(entry.field)])

    def write_register(self, servo_id: int, reg: Any, value: int) -> None:
        """Write ``reg``; the other values its command carries are read first and kept."""
        entry = reg.value
        if entry.write is None:
            raise UnsupportedOperationError(f"LX servos cannot write {reg.name}: {entry.note}")
        fields = COMMANDS[entry.write].fields
        if not fields:
            raise UnsupportedOperationError(f"{reg.name} carries no value")
        values = [0] * len(fields)
        if len(fields) > 1:
            if entry.read is None or COMMANDS[entry.read].fields != fields:
                raise UnsupportedOperationError(f"cannot write {reg.name} alone")
            values = list(self._command(servo_id, entry.read))
        values[fields.index(entry.field)] = int(value)
        self._command(servo_id, entry.write, *values)

    def sync_read_register(self, reg: Any, ids: Sequence[int] | None = None) -> dict[int, int]:
        return {i: self.read_register(i, reg) for i in (self.ids if ids is None else ids)}

    def sync_write_register(self, reg: Any, values: Mapping[int, int]) -> None:
        for i, v in values.items():
            self.write_register(i, reg, v)

    def _model_number(self, servo_id: int) -> int | None:
        return None  # LX servos do not report a model number

    # -- robot level ----------------------------------------------------------------------
    def read_ticks(self) -> IntArray:
        """Present positions ``(n,)`` ticks: one ``POS_READ`` per servo."""
        ticks = np.array([self._command(i, LxCommand.POS_READ)[0] for i in self.ids],
                         dtype=np.int64)
        self._last_ticks = ticks
        return ticks

    def write_ticks(self, ticks: npt.ArrayLike, speeds: npt.ArrayLike | None = None,
                    time_ms: npt.ArrayLike | None = None) -> None:
        """Goals ``(n,)`` ticks reached in ``time_ms`` ``(n,)`` (0: at once), started
        together. ``speeds`` do not exist on LX servos and must be ``None``."""
        if speeds is not None:
            raise UnsupportedOperationError("LX servos take a move time, not a speed")
        t = np.asarray(ticks, dtype=np.int64)
        ms = (np.zeros(len(self.ids), dtype=np.int64) if time_ms is None
              else np.asarray(time_ms, dtype=np.int64))
        lo, hi = self.profile.position_range
        for k, sid in enumerate(self.ids):
            self._command(sid, LxCommand.MOVE_TIME_WAIT_WRITE, int(np.clip(t[k], lo, hi)),
                          int(np.clip(ms[k], 0, MAX_MOVE_TIME_MS)))
        self._command(BROADCAST_ID, LxCommand.MOVE_START)

    def write_joint_positions(self, q_rad: npt.ArrayLike, move_time: float | None = None) -> None:
        """Command joint angles ``q_rad`` ``(n,)`` rad (clipped to the joint limits) reached
        in ``move_time`` seconds (``None``: as fast as the servos go)."""
        q = np.asarray(q_rad, dtype=np.float64)
        if q.shape != (len(self.ids),):
            raise ValueError(f"expected {len(self.ids)} joint angles, got shape {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError(f"joint angles must be finite, got {q}")
        if move_time is not None and (not math.isfinite(move_time) or move_time <= 0):
            raise ValueError(f"move_time must be > 0 s, got {move_time!r}")
        q = np.clip(q, self.model.lower, self.model.upper)
        ms = None if move_time is None else np.full(len(self.ids), round(move_time * 1000))
        self.write_ticks(self.joint_map.ticks_from_radians(q), time_ms=ms)

    def set_torque(self, enabled: bool) -> None:
        """Load the joints' servos, or unload every servo, the held ones included."""
        for sid in (self.ids if enabled else self.ids + self.held_ids):
            self._command(sid, LxCommand.LOAD_OR_UNLOAD_WRITE, int(bool(enabled)))

    def hold(self) -> None:
        """The held servos (``model.held``) to their set angles, loaded: each is read, held
        where it stands, then moved to its set angle at :data:`HOLD_SPEED_RAD_S`."""
        lo, hi = self.profile.position_range
        rad_per_tick = 2.0 * math.pi / self.profile.ticks_per_rev
        for sid, goal in held_goal_ticks(self.model, self.profile).items():
            present = self._command(sid, LxCommand.POS_READ)[0]
            held = int(np.clip(present, lo, hi))
            self._command(sid, LxCommand.MOVE_TIME_WRITE, held, 0)
            self._command(sid, LxCommand.LOAD_OR_UNLOAD_WRITE, 1)
            ms = round(abs(goal - held) * rad_per_tick / HOLD_SPEED_RAD_S * 1000)
            self._command(sid, LxCommand.MOVE_TIME_WRITE, goal, min(ms, MAX_MOVE_TIME_MS))

    def read_health(self, ids: Sequence[int] | None = None) -> dict[int, ServoHealth]:
        """Voltage, temperature and position per servo (three reads each); LX servos report
        neither load nor speed (``NaN``) nor a status error (``error`` is 0)."""
        out: dict[int, ServoHealth] = {}
        for sid in (self.ids if ids is None else ids):
            mv = self._command(sid, LxCommand.VIN_READ)[0]
            temp = self._command(sid, LxCommand.TEMP_READ)[0]
            pos = self._command(sid, LxCommand.POS_READ)[0]
            out[sid] = ServoHealth(sid, mv * self.profile.voltage_unit_v, float(temp), math.nan,
                                   int(pos), math.nan, LxFault(0))
        return out
