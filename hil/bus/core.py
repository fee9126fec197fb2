"""The servo bus: transactions with retries over a :class:`~hil.transport.Transport`, and the
robot-level reads and writes (joint radians in, joint radians out) on top of them.

One class serves every register-based family (Feetech STS/SCS, Dynamixel 2.0): the family's
differences are data (:class:`~hil.bus.profiles.FamilyProfile`) and the byte encoding is
:mod:`firmware_protocol`'s. Families without sync read/write override the small hooks
:meth:`ServoBus._read_block` and :meth:`ServoBus._write_block`.

Units: angles rad, in the robot model's joint order; speeds rad/s; voltages V; temperatures
degC; load as a signed fraction of the servo's full torque. Ticks and registers stay here.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from firmware_protocol.errors import ProtocolError
from firmware_protocol.interface import ExpectedFrame, ReplySpec
from firmware_protocol.lx import LxReply
from firmware_protocol.packets import BROADCAST_ID, Echo, Status
from firmware_protocol.tables import ControlTable
from hil.bus.config import BusConfig, BusStats
from hil.bus.profiles import FamilyProfile, held_goal_ticks, joint_map_for
from hil.errors import (
    BusTimeoutError,
    ChecksumError,
    MalformedReplyError,
    MissingServoError,
    PortClosedError,
    ServoStatusError,
)
from hil.joint_map import IntArray
from hil.transport import Transport
from policies.kinematics import FloatArray
from policies.robot import RobotModel, ServoSpec

Reply = Status | LxReply
REPLY_TYPES = (Status, LxReply)
"""What servos send back: a status packet, or an LX read reply (``servo_id`` on both)."""

HOLD_SPEED_RAD_S = 1.0
"""Speed (rad/s) at which :meth:`ServoBus.hold` moves a held servo to its set angle."""

_CACHE_LIMIT = 256
"""Entries kept in a bus's request-frame and reply-spec caches before they start over."""

STOP_POLL_S = 0.005
"""Longest slice (s, on the transport's clock) of a retry's back-off between two looks at the
stop check of :meth:`ServoBus.stop_when`: a stop request ends a back-off within this, well
inside one control period (10 ms at 100 Hz)."""


@dataclass(eq=False)
class _Owed:
    """A reply the bus stopped waiting for in call number ``call``: it may still arrive,
    until ``expires`` (transport clock, s), and must not be taken for a newer one."""

    frame: ExpectedFrame
    expires: float
    call: int


@dataclass
class _Attempt:
    """What one attempt heard: the replies that fit, by id; the broken frames; whether a
    frame was cut off at the deadline; the asked servos whose intact replies did not fit."""

    got: dict[int, Reply]
    broken: int
    incomplete: bool
    mismatched: set[int]


def _could_pass_for(owed: ExpectedFrame, wanted: ExpectedFrame) -> bool:
    """Whether a late ``owed`` reply would be taken for the ``wanted`` one (same shape)."""
    if wanted.servo_id == BROADCAST_ID:  # an open-ended request takes any servo's
        return owed.params == wanted.params and owed.code == wanted.code
    return owed == wanted


def _decoded(what: str, servo_ids: Sequence[int], err: Exception) -> MalformedReplyError:
    ids = ", ".join(str(i) for i in servo_ids)
    return MalformedReplyError(f"{what}: reply from servo(s) {ids} cannot be decoded: {err}",
                               tuple(servo_ids))


@dataclass(frozen=True)
class ServoHealth:
    """One servo's state: ``voltage_v`` (V), ``temperature_c`` (degC), ``load`` (signed
    fraction of full torque, -1..1), ``position_ticks``, ``speed_rad_s`` and ``error``, the
    status error flags of its reply (the family's ``IntFlag``; 0 when healthy)."""

    servo_id: int
    voltage_v: float
    temperature_c: float
    load: float
    position_ticks: int
    speed_rad_s: float
    error: Any

    def as_dict(self) -> dict[str, Any]:
        return {"id": self.servo_id, "voltage_v": self.voltage_v,
                "temperature_c": self.temperature_c, "load": self.load,
                "position_ticks": self.position_ticks, "speed_rad_s": self.speed_rad_s,
                "error": int(self.error), "error_flags": str(self.error)}


@dataclass(frozen=True)
class ScanHit:
    """A servo found by :meth:`ServoBus.scan`: its id, the baud rate it answered at and its
    model number (``None`` where it could not be read)."""

    servo_id: int
    baudrate: int
    model_number: int | None


class ServoBus:
    """A chain of servos on one port, speaking one protocol family.

    Thread safety: one transaction at a time (an internal lock); :meth:`close` may be
    called from another thread and makes a running call raise :class:`PortClosedError`.

    Stopping: with a check given to :meth:`stop_when` (the runner gives its stop request's),
    a call whose check turns true makes no further attempt: the attempt in progress ends at
    its deadline, a back-off within :data:`STOP_POLL_S`, and the call raises the error its
    last attempt earned, saying its retries were cut short. Every call still makes its first
    attempt, so the safe stop's writes after a stop request go out.

    Replies: a value a call returns is one its servo sent in answer to that call's request
    (the first attempt or a retry). Before each request the bus drops the input that came
    since the last one; a reply of the wrong size or command (LX) is never decoded; a
    reply the bus gave up on is remembered for ``late_reply_s`` past its deadline, and a
    request it could pass for waits until it came or its time is up
    (:class:`~hil.bus.config.BusConfig`). Dropped frames are counted in :attr:`stats`;
    a call whose replies keep failing raises a :class:`~hil.errors.ServoBusError` after
    its retries, and nothing else leaves the bus for a fault on the wire.
    """

    def __init__(self, transport: Transport, profile: FamilyProfile, model: RobotModel,
                 servo_map: Sequence[ServoSpec] | None = None,
                 config: BusConfig | None = None) -> None:
        self.transport = transport
        self.profile = profile
        self.protocol = profile.protocol
        self.model = model
        self.config = config or BusConfig(baudrate=transport.baudrate)
        self.joint_map = joint_map_for(model, profile, servo_map)
        self._lower, self._upper = model.lower, model.upper  # (n,) rad, built once
        self.stats = BusStats()
        self._parser = self.protocol.parser("host", on_error="count")
        self._lock = threading.RLock()
        self._last_ticks: IntArray | None = None
        self._closed = False
        # Replies given up on that may still arrive, and the number of the call in progress
        # (a late reply to an earlier attempt of the same call answers the same request).
        self._owed: list[_Owed] = []
        self._call = 0
        # A control loop repeats the same few requests: the frame of a sync read with fixed
        # ids and addresses, and the replies a frame draws, are computed once.
        self._frames: dict[tuple[int, int, tuple[int, ...]], bytes] = {}
        self._specs: dict[bytes, ReplySpec] = {}
        self._goal_layout: tuple[int, int, tuple[tuple[int, int, Any], ...]] | None = None
        self._stop_check: Callable[[], bool] | None = None

    # -- lifecycle ----------------------------------------------------------------------
    @property
    def ids(self) -> tuple[int, ...]:
        """Servo ids in the robot's joint order."""
        return self.joint_map.ids

    @property
    def servo_map(self) -> tuple[ServoSpec, ...]:
        return self.joint_map.servos

    def close(self) -> None:
        """Close the port (idempotent; safe from another thread)."""
        self._closed = True
        self.transport.close()

    def stop_when(self, check: Callable[[], bool] | None) -> None:
        """From now on, end a call's retries and back-off as soon as ``check()`` is true (see
        the class docstring); ``None`` lets every call run its retries. ``check`` is called
        between attempts and during back-offs, from the calling thread: it must be cheap and
        must not use the bus (``StopRequest.is_set``, ``threading.Event.is_set``)."""
        self._stop_check = check

    def _stopping(self) -> bool:
        return self._stop_check is not None and self._stop_check()

    def _back_off(self, seconds: float) -> bool:
        """Wait ``seconds`` before a retry; ``False`` (at once, or within
        :data:`STOP_POLL_S`) when the stop check turns true meanwhile."""
        t = self.transport
        if self._stop_check is None:
            t.sleep(seconds)
            return True
        end = t.clock() + seconds
        while not self._stopping():
            left = end - t.clock()
            if left <= 0:
                return True
            t.sleep(min(left, STOP_POLL_S))
        return False

    def __enter__(self) -> ServoBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"ServoBus({self.profile.name}, ids={list(self.ids)}, {self.transport!r})"

    # -- transactions -------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed or not self.transport.is_open:
            raise PortClosedError("the servo bus is closed")

    def _flush_parser_stats(self) -> int:
        """Add the parser's counters to ours and reset it; returns its broken-frame count."""
        ps = self._parser.stats
        s = self.stats
        s.checksum_errors += ps.checksum_errors
        s.length_errors += ps.length_errors
        s.malformed += ps.malformed
        s.garbage_bytes += ps.garbage_bytes
        s.echoes += ps.echoes
        broken = int(ps.errors)
        self._parser.reset()
        return broken

    def _settle_late(self, packet: Reply) -> bool:
        """If ``packet`` is a reply the bus gave up on, forget it and return ``True``."""
        match = None
        for owed in self._owed:
            if owed.frame.accepts(packet) and (match is None or owed.expires < match.expires):
                match = owed
        if match is None:
            return False
        self._owed.remove(match)
        self.stats.late_frames += 1
        return True

    def _drain(self, want: Sequence[ExpectedFrame]) -> None:
        """Before a request that draws ``want``: wait for the late replies of earlier calls
        that could pass for one of those, reading and dropping input until each has come or
        its time (``late_reply_s`` past its deadline) is up."""
        if not self._owed:
            return
        t = self.transport
        now = t.clock()
        self._owed = owed = [o for o in self._owed if o.expires > now]
        waiting = [o for o in owed if o.call != self._call
                   and any(_could_pass_for(o.frame, f) for f in want)]
        if not waiting:
            return
        self.stats.drains += 1
        parser = self._parser
        self._flush_parser_stats()
        while waiting:
            left = max(o.expires for o in waiting) - t.clock()
            if left <= 0:
                break
            # Read until the replies waited for would be complete: a lock-stepped or real
            # port returns as soon as that many bytes came, so the wait ends when they do.
            need = sum(o.frame.length for o in waiting) - parser.buffered
            chunk = t.read(max(1, need), left)
            if not chunk:
                break
            for packet in parser.feed(chunk):
                # Nothing is asked now: every reply on the line is a late one.
                if isinstance(packet, REPLY_TYPES) and not self._settle_late(packet):
                    self.stats.late_frames += 1
            now = t.clock()
            waiting = [o for o in waiting if o in self._owed and o.expires > now]
        self._flush_parser_stats()

    def _attempt(self, frame: bytes, want: Sequence[ExpectedFrame], timeout_s: float, *,
                 open_frame: ExpectedFrame | None = None,
                 count_timeout: bool = True) -> _Attempt:
        """Send ``frame`` once and collect the replies ``want`` (or, with ``open_frame``,
        any number of replies of that shape until the timeout).

        Only a reply that fits its expected frame (servo, size, LX command) is taken; one
        that does not is a late reply to an earlier request (dropped and counted), or
        mismatched. Replies still missing at the deadline are remembered as owed.
        """
        t = self.transport
        self._flush_parser_stats()
        # Drop what came in since the last request: nothing on the line before this request
        # can be its answer.
        t.reset_input_buffer()
        echo_len = 0
        if self.config.echo:
            self._parser.expect_echo(frame)
            echo_len = len(frame)
        t.write(frame)
        self.stats.transactions += 1
        got: dict[int, Reply] = {}
        expect = {f.servo_id: f for f in want}
        pending = set(expect)
        mismatched: set[int] = set()
        open_ended = open_frame is not None
        reply_bytes = sum(f.length for f in want)
        expected = reply_bytes + echo_len
        deadline = t.clock() + timeout_s
        per_frame = reply_bytes // max(1, len(want)) if want else 0
        stats = self.stats
        while open_ended or pending:
            left = deadline - t.clock()
            if left <= 0:
                break
            size = 4096 if open_ended else max(1, expected - self._parser.buffered)
            chunk = t.read(size, left)
            if not chunk:
                break
            for packet in self._parser.feed(chunk):
                if isinstance(packet, Echo):
                    echo_len = 0
                    continue
                if not isinstance(packet, REPLY_TYPES):
                    # A request frame (LX frames say what they are): someone else's traffic,
                    # or an echo we were not told about.
                    stats.wrong_ids += 1
                    continue
                sid = packet.servo_id
                if open_frame is not None:
                    if open_frame.accepts(packet):
                        got.setdefault(sid, packet)
                    elif not self._settle_late(packet):
                        stats.mismatched += 1
                    continue
                exp = expect.get(sid) if sid in pending else None
                if exp is not None and exp.accepts(packet):
                    got[sid] = packet
                    pending.discard(sid)
                elif self._settle_late(packet):
                    pass
                elif exp is not None:
                    # Intact, from a servo asked, but not what was asked: never decoded.
                    stats.mismatched += 1
                    mismatched.add(sid)
                else:
                    stats.wrong_ids += 1
            expected = per_frame * len(pending) + echo_len
        incomplete = self._parser.buffered > 0
        # A reply that came broken has come: it is not owed, and no drain waits for it (the
        # commonest fault costs a retry, not late_reply_s). Trusting the id byte of a broken
        # frame is wrong only when that frame was itself a late one of this call and the
        # servo's new reply is late too: two faults on one servo within one call.
        came_broken = {sid for sid, n in self._parser.broken
                       if sid in pending and n == expect[sid].length}
        broken = self._flush_parser_stats()
        expires = deadline + self.config.late_reply_s
        if pending:
            if count_timeout:
                stats.timeouts += 1
            for sid in pending - came_broken:
                self._owed.append(_Owed(expect[sid], expires, self._call))
        if got and self._owed:
            # A reply taken here may have been the one an earlier attempt of this call gave
            # up on; then this attempt's is still on its way, and owed as long.
            for owed in self._owed:
                if owed.call == self._call and expect.get(owed.frame.servo_id) == owed.frame \
                        and owed.frame.servo_id in got:
                    owed.expires = max(owed.expires, expires)
        return _Attempt(got, broken, incomplete, mismatched & pending)

    def _transact(self, build: Callable[[tuple[int, ...]], bytes], ids: Sequence[int],
                  what: str, *, check_status: bool = True,
                  expect_reply: bool = True) -> dict[int, Reply]:
        """Run one logical transaction with the configured retries.

        ``build(ids)`` encodes the request for the servos still to be heard from (a sync
        read is re-sent for the missing ids only). Returns statuses by id, each the servo's
        answer to this call's request (its first attempt or a retry): late replies to
        earlier calls are waited out or told apart (see :meth:`_drain`, :meth:`_attempt`).
        """
        cfg = self.config
        with self._lock:
            self._check_open()
            t = self.transport
            start = t.clock()
            self._call += 1
            remaining = tuple(ids)
            results: dict[int, Reply] = {}
            attempt = 0
            while True:
                frame = build(remaining)
                if not expect_reply:
                    self._attempt_no_reply(frame)
                    return {}
                spec = self._reply_spec(frame)
                if spec.open_ended:
                    self._drain((spec.open_frame,))
                    out = self._attempt(frame, (), cfg.scan_timeout_s, open_frame=spec.open_frame)
                    return out.got
                timeout = cfg.reply_timeout_s(len(frame), spec.total_length, len(spec.frames),
                                              t.baudrate)
                self._drain(spec.frames)
                out = self._attempt(frame, spec.frames, timeout)
                results.update(out.got)
                remaining = tuple(i for i in remaining if i not in results)
                if not remaining:
                    break
                attempt += 1
                wait = cfg.backoff_before(attempt)
                stopped = self._stopping()
                if stopped or attempt > cfg.retries or \
                        t.clock() - start + wait > cfg.call_budget_s:
                    self.stats.failures += 1
                    raise self._failure(what, remaining, attempt, out, stopped=stopped)
                if not self._back_off(wait):
                    self.stats.failures += 1
                    raise self._failure(what, remaining, attempt, out, stopped=True)
                self.stats.retries += 1
            if self._closed:
                raise PortClosedError("the servo bus was closed")
        if check_status:
            self._check_status(results)
        else:
            self.stats.status_errors += sum(1 for s in results.values()
                                            if int(getattr(s, "error", 0)))
        return results

    def _reply_spec(self, frame: bytes) -> ReplySpec:
        """``protocol.expected_replies(frame)``, cached by the frame's bytes."""
        spec = self._specs.get(frame)
        if spec is None:
            if len(self._specs) >= _CACHE_LIMIT:
                self._specs.clear()
            spec = self._specs[frame] = self.protocol.expected_replies(frame)
        return spec

    def _attempt_no_reply(self, frame: bytes) -> None:
        t = self.transport
        if self.config.echo:
            # Only the echo is read here; without one nothing is, and the next transaction
            # that expects replies drops stale input itself before it writes.
            t.reset_input_buffer()
        t.write(frame)
        self.stats.transactions += 1
        if self.config.echo:
            # Read our own echo back so it cannot be mistaken for the next reply.
            self._flush_parser_stats()
            self._parser.expect_echo(frame)
            timeout = self.config.reply_timeout_s(len(frame), 0, 0, t.baudrate)
            deadline = t.clock() + timeout
            while self._parser.stats.echoes == 0 and (left := deadline - t.clock()) > 0:
                chunk = t.read(len(frame), left)
                if not chunk:
                    break
                self._parser.feed(chunk)
            self._flush_parser_stats()

    def _failure(self, what: str, missing: tuple[int, ...], attempts: int,
                 last: _Attempt, *, stopped: bool = False) -> Exception:
        ids = ", ".join(str(i) for i in missing)
        tries = f"after {attempts} attempt(s)"
        if stopped:
            tries += " (retries cut short: stop requested)"
        broken, incomplete = last.broken, last.incomplete
        if last.mismatched:
            odd = ", ".join(str(i) for i in sorted(last.mismatched))
            return MalformedReplyError(f"{what}: replies from servo(s) {odd} did not fit the "
                                       f"request (wrong size or command) {tries}", missing)
        if broken:
            return ChecksumError(f"{what}: replies from servo(s) {ids} kept arriving broken "
                                 f"({broken} bad frame(s) in the last attempt) {tries}")
        if incomplete:
            return BusTimeoutError(f"{what}: incomplete reply from servo(s) {ids} {tries}",
                                   missing)
        err = MissingServoError(missing[0], f"{what}: servo id(s) {ids} did not answer {tries} "
                                            f"({self.protocol.name} at {self.transport.baudrate} baud)")
        err.servo_ids = missing
        return err

    def _check_status(self, results: Mapping[int, Reply]) -> None:
        bad = [s for s in results.values() if int(getattr(s, "error", 0))]
        if not bad:
            return
        self.stats.status_errors += len(bad)
        if self.config.status_errors == "raise":
            raise ServoStatusError(bad[0].servo_id, getattr(bad[0], "error", 0))

    # -- register access ----------------------------------------------------------------
    @staticmethod
    def _span(regs: Iterable[ControlTable]) -> tuple[int, int]:
        regs = list(regs)
        start = min(r.address for r in regs)
        end = max(r.address + r.size for r in regs)
        return start, end - start

    @staticmethod
    def _layout(*regs: ControlTable | None) -> tuple[int, int, tuple[tuple[int, int, Any], ...]]:
        """``(start, length, ((offset, size, register), ...))`` of the block spanning
        ``regs`` (``None`` entries skipped): how to pack their values into one write."""
        present = [r for r in regs if r is not None]
        if not present:
            return 0, 0, ()
        start, length = ServoBus._span(present)
        return start, length, tuple((r.address - start, r.size, r.register) for r in present)

    def _sync_read_frame(self, address: int, length: int, ids: tuple[int, ...]) -> bytes:
        """SYNC_READ frame for ``ids``, cached: a control loop sends the same one every tick."""
        key = (address, length, ids)
        frame = self._frames.get(key)
        if frame is None:
            if len(self._frames) >= _CACHE_LIMIT:
                self._frames.clear()
            frame = self._frames[key] = self.protocol.sync_read(address, length, ids)
        return frame

    def _read_block(self, ids: Sequence[int], address: int, length: int,
                    what: str, check_status: bool = True) -> dict[int, Reply]:
        """``length`` bytes at ``address`` from each of ``ids``: one sync read
        (a single read for one id)."""
        proto = self.protocol
        if len(ids) == 1 and ids[0] != BROADCAST_ID:
            sid = ids[0]
            return self._transact(lambda _r: proto.read(sid, address, length), ids, what,
                                  check_status=check_status)
        return self._transact(lambda r: self._sync_read_frame(address, length, r), ids, what,
                              check_status=check_status)

    def _write_block(self, address: int, items: Mapping[int, bytes], what: str) -> None:
        """Raw ``items`` (id -> bytes, all one length) at ``address``: one sync write."""
        proto = self.protocol
        self._transact(lambda _r: proto.sync_write(address, items), list(items), what,
                       expect_reply=False)

    def read_register(self, servo_id: int, reg: ControlTable) -> int:
        """Value of register ``reg`` (an enum member of the family's control table)."""
        what = f"read {reg.name}"
        status = self._read_block([servo_id], reg.address, reg.size, what)
        try:
            return self.profile.decode(reg, status[servo_id].params)
        except ProtocolError as err:
            raise _decoded(what, [servo_id], err) from err

    def write_register(self, servo_id: int, reg: ControlTable, value: int) -> None:
        """Write ``value`` to register ``reg`` of one servo (or :data:`BROADCAST_ID`)."""
        if not reg.writable:
            raise ValueError(f"register {reg.name} is read-only")
        data = self.profile.encode(reg, value)
        proto = self.protocol
        expect = self.config.replies_to_writes and servo_id != BROADCAST_ID
        self._transact(lambda _r: proto.write(servo_id, reg.address, data), [servo_id],
                       f"write {reg.name}", expect_reply=expect)

    def sync_read_register(self, reg: ControlTable, ids: Sequence[int] | None = None) -> dict[int, int]:
        """``reg`` of every servo (default: the robot's), one sync read; values by id."""
        ids = list(self.ids if ids is None else ids)
        what = f"sync read {reg.name}"
        res = self._read_block(ids, reg.address, reg.size, what)
        try:
            return {i: self.profile.decode(reg, res[i].params) for i in ids}
        except ProtocolError as err:
            raise _decoded(what, ids, err) from err

    def sync_write_register(self, reg: ControlTable, values: Mapping[int, int]) -> None:
        """Write ``values`` (id -> value) to ``reg`` in one sync write."""
        if not reg.writable:
            raise ValueError(f"register {reg.name} is read-only")
        items = {i: self.profile.encode(reg, v) for i, v in values.items()}
        self._write_block(reg.address, items, f"sync write {reg.name}")

    def register_named(self, name: str) -> Any:
        """The control-table member called ``name`` (``KeyError`` listing the known ones)."""
        table = self.profile.table
        try:
            return table[name.upper()]
        except KeyError:
            known = ", ".join(m.name for m in table)
            raise KeyError(f"{self.profile.name} has no register {name!r}; known: {known}") from None

    def radians_by_id(self, ticks: Mapping[int, int]) -> dict[int, float | None]:
        """Joint angles (rad) of the given present positions by servo id; ``None`` for an
        id that drives none of the robot's joints."""
        out: dict[int, float | None] = {}
        for sid, t in ticks.items():
            if sid not in self.ids:
                out[sid] = None
                continue
            k = self.ids.index(sid)
            full = np.array([s.zero_ticks for s in self.servo_map], dtype=np.int64)
            full[k] = t
            out[sid] = float(self.joint_map.radians_from_ticks(full)[k])
        return out

    # -- discovery ----------------------------------------------------------------------
    def ping(self, servo_id: int, *, retries: bool = False) -> bool:
        """``True`` when ``servo_id`` answers a ping (one attempt unless ``retries``)."""
        proto = self.protocol
        with self._lock:
            self._check_open()
            self._call += 1
            frame = proto.ping(servo_id)
            spec = proto.expected_replies(frame)
            open_frame = spec.open_frame if spec.open_ended else None
            want = spec.frames if open_frame is None else (open_frame,)
            timeout = max(self.config.scan_timeout_s,
                          self.config.reply_timeout_s(len(frame), spec.total_length, 1,
                                                      self.transport.baudrate))
            for k in range(1 + (self.config.retries if retries else 0)):
                if k and self._stopping():
                    break
                self._drain(want)
                # An unanswered ping is an answer (nobody there), not a bus fault.
                out = self._attempt(frame, spec.frames, timeout, open_frame=open_frame,
                                    count_timeout=False)
                answered = bool(out.got) if open_frame is not None else servo_id in out.got
                if answered:
                    return True
            return False

    def scan(self, ids: Iterable[int] = range(0, 253),
             bauds: Iterable[int] | None = None) -> list[ScanHit]:
        """Ping ``ids`` at each of ``bauds`` (default: the current baud rate); the port is
        left at the last baud rate tried that found a servo (or the first one)."""
        ids = list(ids)
        baud_list = list(bauds) if bauds is not None else [self.transport.baudrate]
        hits: list[ScanHit] = []
        found_at: int | None = None
        for baud in baud_list:
            self._set_baudrate(baud)
            for sid in ids:
                if self.ping(sid):
                    hits.append(ScanHit(sid, baud, self._model_number(sid)))
                    found_at = baud
        final = found_at if found_at is not None else baud_list[0]
        if final != self.transport.baudrate:
            self._set_baudrate(final)
        return hits

    def _set_baudrate(self, baud: int) -> None:
        # Replies owed at the old rate reach the port at the new one as noise, never intact.
        self._owed.clear()
        setter = getattr(self.transport, "set_baudrate", None)
        if setter is None:
            if baud != self.transport.baudrate:
                raise ValueError(f"transport {self.transport!r} cannot change its baud rate")
            return
        setter(baud)

    def _model_number(self, servo_id: int) -> int | None:
        try:
            return self.read_register(servo_id, self.profile.model_number_reg)
        except (BusTimeoutError, ChecksumError, ServoStatusError):
            return None

    # -- robot-level reads and writes ---------------------------------------------------
    def read_ticks(self) -> IntArray:
        """Present positions ``(n,)`` in ticks (robot joint order), one sync read."""
        reg = self.profile.present_position
        ids = self.ids
        res = self._read_block(ids, reg.address, reg.size, "read positions")
        decode, endian = reg.register.decode, self.profile.endian
        try:
            ticks = np.array([decode(bytes(res[i].params), endian) for i in ids], dtype=np.int64)
        except ProtocolError as err:  # the replies were checked for size: never expected
            raise _decoded("read positions", ids, err) from err
        self._last_ticks = ticks
        return ticks

    def read_joint_positions(self) -> FloatArray:
        """Present joint angles ``(n,)`` rad in the robot model's convention."""
        return self.joint_map.radians_from_ticks(self.read_ticks())

    def write_ticks(self, ticks: npt.ArrayLike, speeds: npt.ArrayLike | None = None) -> None:
        """Goal positions ``(n,)`` ticks and goal speeds ``(n,)`` in the speed register's
        units (0: the servo's maximum), one sync write."""
        ids = self.ids
        t = np.asarray(ticks, dtype=np.int64).tolist()
        s = [0] * len(ids) if speeds is None else np.asarray(speeds, dtype=np.int64).tolist()
        self._write_goals(ids, t, s, "write goals")

    def _write_goals(self, ids: Sequence[int], ticks: Sequence[int], speeds: Sequence[int],
                     what: str) -> None:
        """Goal position and goal speed of each of ``ids``, one sync write."""
        if self._goal_layout is None:
            self._goal_layout = self._layout(self.profile.goal_position, self.profile.goal_speed)
        start, length, ((p_off, p_size, p_reg), (s_off, s_size, s_reg)) = self._goal_layout
        endian = self.profile.endian
        items: dict[int, bytes] = {}
        for k, sid in enumerate(ids):
            buf = bytearray(length)
            buf[p_off:p_off + p_size] = p_reg.encode(ticks[k], endian)
            buf[s_off:s_off + s_size] = s_reg.encode(speeds[k], endian)
            items[sid] = bytes(buf)
        self._write_block(start, items, what)

    def write_joint_positions(self, q_rad: npt.ArrayLike, move_time: float | None = None) -> None:
        """Command joint angles ``q_rad`` ``(n,)`` rad, clipped to the robot's joint limits.

        ``move_time`` (s): if given, each servo's goal speed is set so that it arrives in
        about that time from its last read position (read now if none was read); ``None``
        lets every servo move at its maximum speed. One sync write of goal and speed.
        """
        q = np.asarray(q_rad, dtype=np.float64)
        if q.shape != (len(self.ids),):
            raise ValueError(f"expected {len(self.ids)} joint angles, got shape {q.shape}")
        if not np.isfinite(q).all():
            raise ValueError(f"joint angles must be finite, got {q}")
        q = np.minimum(np.maximum(q, self._lower), self._upper)
        ticks = self.joint_map.ticks_from_checked_radians(q)
        speeds = None
        if move_time is not None:
            if not math.isfinite(move_time) or move_time <= 0:
                raise ValueError(f"move_time must be > 0 s, got {move_time!r}")
            present = self.read_ticks() if self._last_ticks is None else self._last_ticks
            q_now = self.joint_map.radians_from_ticks(present)
            rad_s = np.abs(q - q_now) / move_time
            speeds = np.maximum(1, np.rint(rad_s / self.profile.speed_unit_rad_s)).astype(np.int64)
            top = (1 << (8 * self.profile.goal_speed.size - 1)) - 1
            speeds = np.minimum(speeds, top)
        self.write_ticks(ticks, speeds)

    def set_torque(self, enabled: bool) -> None:
        """Torque on (hold position) for the joints' servos, or off (limp) for every servo
        on the bus, the held ones (:meth:`hold`) included: one sync write."""
        reg = self.profile.torque_enable
        ids = self.ids if enabled else self.ids + self.held_ids
        self.sync_write_register(reg, {i: int(bool(enabled)) for i in ids})

    @property
    def held_ids(self) -> tuple[int, ...]:
        """Ids of the servos the reach does not move (``model.held``, a gripper)."""
        return tuple(h.id for h in self.model.held)

    def hold(self) -> None:
        """The held servos (``model.held``) to their set angles, with torque on.

        As the joints are enabled: each held servo's present position is written as its
        goal before torque goes on, whatever the family does with a stale goal register at
        torque-on; then the set angle is written at :data:`HOLD_SPEED_RAD_S`, so a gripper
        left open or shut by hand moves there gently. Nothing is sent without held servos.
        """
        goals = held_goal_ticks(self.model, self.profile)
        if not goals:
            return
        ids = list(goals)
        p = self.profile
        present = self.sync_read_register(p.present_position, ids)
        self._write_goals(ids, [present[i] for i in ids], [0] * len(ids), "hold: goals")
        self.sync_write_register(p.torque_enable, {i: 1 for i in ids})
        speed = max(1, round(HOLD_SPEED_RAD_S / p.speed_unit_rad_s))
        self._write_goals(ids, [goals[i] for i in ids], [speed] * len(ids), "hold: set angles")

    def read_health(self, ids: Sequence[int] | None = None) -> dict[int, ServoHealth]:
        """Voltage, temperature, load, position, speed and error flags of every servo (or
        of ``ids``), by id, in one sync read. Error flags are reported here, never raised."""
        p = self.profile
        ids = list(self.ids if ids is None else ids)
        regs = [p.present_position, p.present_speed, p.present_load, p.present_voltage,
                p.present_temperature]
        start, length = self._span(regs)
        res = self._read_block(ids, start, length, "read health", check_status=False)
        out: dict[int, ServoHealth] = {}
        for sid in ids:
            data = res[sid].params

            def value(reg: ControlTable, data: bytes = data) -> int:
                off = reg.address - start
                return p.decode(reg, data[off:off + reg.size])

            try:
                out[sid] = ServoHealth(
                    servo_id=sid,
                    voltage_v=value(p.present_voltage) * p.voltage_unit_v,
                    temperature_c=float(value(p.present_temperature)),
                    load=value(p.present_load) / p.load_full_scale,
                    position_ticks=value(p.present_position),
                    speed_rad_s=value(p.present_speed) * p.speed_unit_rad_s,
                    error=getattr(res[sid], "error", 0),
                )
            except ProtocolError as err:
                raise _decoded("read health", [sid], err) from err
        return out
