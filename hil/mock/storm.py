"""A fault storm: the servo bus driven against a lock-stepped mock robot under wire faults,
every value the bus returns checked against what the mock's servos answered.

The mock records each reply frame its servos send (:attr:`MockRobot.answers`, before the
wire faults), so every bus call has its ground truth: the values the servos reported to the
requests written during that call, the first attempt and its retries. A value the bus
returns is *right* when it is one of those for its servo and quantity; otherwise it is
*wrong*, and *stale* if an earlier call's answers held it (a late reply taken for a new one).
Every exception that leaves the bus should be a :class:`~hil.errors.ServoBusError`; anything
else is an *escape*.

The workload mixes the reads and writes a control loop and a health monitor make (position
reads, health reads, single-register reads, goal writes that keep the arm moving,
acknowledged register writes), so that replies of one shape arrive late during requests of
another. Encoder noise makes the positions of two answers differ even where the arm stands
still, so a stale value is seen as one.

Used by ``tests/hil/test_bus_storm.py`` and ``bench/bench_fault_storm.py``. Lock-step and
seeded: the same arguments give the same report, whatever the machine and its load (but for
``wall_s``).
"""

from __future__ import annotations

import time
from collections import Counter, deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from firmware_protocol.lx import COMMANDS, LxReply
from firmware_protocol.packets import Read, Status, SyncRead
from hil.bus import BusConfig, ServoBus, open_bus
from hil.bus.profiles import default_baud
from hil.errors import ServoBusError
from hil.mock.faults import FaultConfig
from hil.mock.robot import Answer, MockRobot
from policies.kinematics import FloatArray
from policies.robot import RobotModel, load_robot

STORM_FAULTS = FaultConfig(drop=0.02, corrupt=0.05, garbage=0.02, delay=0.01, delay_s=0.05,
                           encoder_noise=1.0)
"""The issue's hostile mix, per reply frame: 2 % dropped, 5 % with one byte flipped, 2 % with
1-8 random bytes in front, 1 % arriving 50 ms late (long after the bus gave up on it); plus
encoder noise (1 tick standard deviation) so that no two position answers are alike."""

ROBOT_FOR = {"feetech": "arm4", "scs": "arm4", "dynamixel": "arm7", "lx": "arm4"}

OPERATIONS = ("read_ticks", "read_health", "read_register", "write_ticks", "write_register")
_WEIGHTS = {"read_ticks": 0.40, "read_health": 0.20, "read_register": 0.15, "write_ticks": 0.20,
            "write_register": 0.05}
_HISTORY_CALLS = 400
"""Calls whose answers are kept to tell a stale wrong value from a foreign one."""

_Values = dict[tuple[int, str], set[int]]
"""``(servo id, role) -> raw values``: what the servos answered during one call."""
_Got = tuple[int, str, int | float, bool]
"""``(servo id, role, value, raw)``: one value a bus call returned, as the register value
(``raw``) or in the bus's units (positions in ticks, voltages in V, ...)."""


@dataclass
class StormReport:
    """What one storm did and found.

    ``transactions``: requests the bus wrote (retries included); ``calls``: bus calls made,
    ``ok``: those that returned; ``errors``: typed errors raised, by class name;
    ``escapes``: exceptions that were not :class:`ServoBusError`, by ``"Type: message"``;
    ``checked``: values compared with the mock's answers; ``wrong``: values that matched
    none of the servo's answers to the call, of which ``stale`` matched an earlier call's;
    ``worst_ticks``: the largest position error among the wrong values; ``examples``: a few
    wrong values, described; ``stats``: the bus's :class:`~hil.bus.BusStats`;
    ``injected``: reply frames hit by each wire fault; ``sim_s``: simulated seconds;
    ``wall_s``: wall-clock seconds.
    """

    protocol: str
    robot: str
    seed: int
    faults: dict[str, Any]
    transactions: int = 0
    calls: int = 0
    ok: int = 0
    errors: Counter[str] = field(default_factory=Counter)
    escapes: Counter[str] = field(default_factory=Counter)
    checked: int = 0
    wrong: int = 0
    stale: int = 0
    worst_ticks: int = 0
    examples: list[str] = field(default_factory=list)
    stats: dict[str, int] = field(default_factory=dict)
    injected: dict[str, int] = field(default_factory=dict)
    sim_s: float = 0.0
    wall_s: float = 0.0

    @property
    def escaped(self) -> int:
        return sum(self.escapes.values())


class _Truth:
    """The register values in the answers the mock recorded, by servo and role."""

    def __init__(self, bus: ServoBus) -> None:
        p = bus.profile
        self.profile = p
        self.lx = p.bus_kind == "command"
        self._parser = p.protocol.parser("host", on_error="count")
        self._roles = {"position": p.present_position, "speed": p.present_speed,
                       "load": p.present_load, "voltage": p.present_voltage,
                       "temperature": p.present_temperature}
        # LX: which read command reports which role, at which place among its values.
        self._lx_roles: dict[Any, tuple[str, int]] = {}
        if self.lx:
            for role, reg in self._roles.items():
                entry = reg.value
                if entry.read is not None:
                    self._lx_roles[entry.read] = (role, COMMANDS[entry.read].fields.index(entry.field))

    def reported(self, role: str, raw: int) -> int | float:
        """A raw value of ``role`` in the units the bus returns (the bus's own arithmetic)."""
        p = self.profile
        if role == "voltage":
            return raw * p.voltage_unit_v
        if role == "temperature":
            return float(raw)
        if role == "load":
            return raw / p.load_full_scale
        if role == "speed":
            return raw * p.speed_unit_rad_s
        return raw

    def values(self, answers: Iterable[Answer]) -> _Values:
        out: _Values = {}
        for answer in answers:
            packets = self._parser.feed(answer.frame)
            self._parser.reset()
            for role, raw in self._raw(answer, packets):
                out.setdefault((answer.servo_id, role), set()).add(raw)
        return out

    def _raw(self, answer: Answer, packets: list[Any]) -> list[tuple[str, int]]:
        if len(packets) != 1:
            return []
        packet = packets[0]
        if isinstance(packet, LxReply):
            role_at = self._lx_roles.get(packet.command)
            return [] if role_at is None else [(role_at[0], int(packet.values()[role_at[1]]))]
        req = answer.request
        if not isinstance(packet, Status) or not isinstance(req, Read | SyncRead):
            return []
        out = []
        for role, reg in self._roles.items():
            off = reg.address - req.address
            if off >= 0 and off + reg.size <= req.length:
                data = packet.params[off:off + reg.size]
                out.append((role, self.profile.decode(reg, data)))
        return out


def run_storm(protocol: str, transactions: int, *, seed: int = 0,
              faults: FaultConfig = STORM_FAULTS, robot: RobotModel | str | None = None,
              config: BusConfig | None = None, seconds: float | None = None) -> StormReport:
    """Drive a bus of ``protocol`` against a lock-stepped, recording mock until it has
    written ``transactions`` requests (or ``seconds`` of wall time passed, if given) and
    check every returned value; see the module docstring."""
    model = load_robot(robot or ROBOT_FOR[protocol]) if not isinstance(robot, RobotModel) else robot
    report = StormReport(protocol, model.name, seed, faults.as_dict())
    rng = np.random.default_rng([seed, 7])
    cfg = config or BusConfig(baudrate=default_baud(protocol))
    wall0 = time.perf_counter()
    with MockRobot(model, protocol, faults=faults, seed=seed, realtime=False,
                   baud=cfg.baudrate, record_answers=True) as mock, \
            open_bus(mock.url, protocol, model, config=cfg) as bus:
        truth = _Truth(bus)
        history: deque[_Values] = deque(maxlen=_HISTORY_CALLS)
        ops = [op for op in OPERATIONS if not (truth.lx and op == "write_register")]
        weights = np.array([_WEIGHTS[op] for op in ops])
        weights /= weights.sum()
        lo, hi = model.lower, model.upper
        center, half = (lo + hi) / 2.0, (hi - lo) / 2.0
        p = bus.profile
        single_regs = [p.present_position, p.present_voltage, p.present_temperature]
        while bus.stats.transactions < transactions:
            if seconds is not None and time.perf_counter() - wall0 > seconds:
                break
            op = ops[int(rng.choice(len(ops), p=weights))]
            sid = int(bus.ids[int(rng.integers(len(bus.ids)))])
            reg = single_regs[int(rng.integers(len(single_regs)))]
            goal = center + 0.6 * half * rng.uniform(-1.0, 1.0, len(center))
            mock.answers.clear()
            report.calls += 1
            try:
                got = _call(bus, op, sid, reg, goal)
            except ServoBusError as err:
                report.errors[type(err).__name__] += 1
                got = None
            except Exception as err:  # counting what escapes the bus is the point
                report.escapes[f"{type(err).__name__}: {err}"] += 1
                got = None
            answered = truth.values(mock.answers)
            if got is not None:
                report.ok += 1
                _check(report, truth, got, answered, history)
            history.append(answered)
        report.transactions = bus.stats.transactions
        report.stats = bus.stats.as_dict()
        report.injected = dict(mock.injected)
        report.sim_s = mock.clock()
    report.wall_s = time.perf_counter() - wall0
    return report


def _call(bus: ServoBus, op: str, sid: int, reg: Any, goal: FloatArray) -> list[_Got]:
    """Run one bus call ``op``; the values it returned as ``(servo id, role, value)``."""
    p = bus.profile
    if op == "read_ticks":
        ticks = bus.read_ticks()
        return [(i, "position", int(t), True) for i, t in zip(bus.ids, ticks.tolist(), strict=True)]
    if op == "read_health":
        out: list[_Got] = []
        for i, h in bus.read_health().items():
            out.append((i, "position", h.position_ticks, True))
            out.append((i, "voltage", h.voltage_v, False))
            out.append((i, "temperature", h.temperature_c, False))
            if p.bus_kind == "register":
                out.append((i, "load", h.load, False))
                out.append((i, "speed", h.speed_rad_s, False))
        return out
    if op == "read_register":
        role = {p.present_position: "position", p.present_voltage: "voltage",
                p.present_temperature: "temperature"}[reg]
        return [(sid, role, bus.read_register(sid, reg), True)]
    if op == "write_ticks":
        bus.write_joint_positions(goal)
        return []
    # write_register: one acknowledged write (a status reply without data)
    ticks = bus.joint_map.ticks_from_radians(goal)[bus.ids.index(sid)]
    bus.write_register(sid, p.goal_position, int(ticks))
    return []


def _check(report: StormReport, truth_of: _Truth, got: list[_Got], answered: _Values,
           history: Iterable[_Values]) -> None:
    def said(values: _Values, sid: int, role: str, raw: bool) -> set[int | float]:
        found = values.get((sid, role), set())
        return set(found) if raw else {truth_of.reported(role, v) for v in found}

    for sid, role, value, raw in got:
        report.checked += 1
        truth = said(answered, sid, role, raw)
        if value in truth:
            continue
        report.wrong += 1
        stale = any(value in said(past, sid, role, raw) for past in history)
        report.stale += stale
        off = ""
        if role == "position" and truth:
            ticks = min(abs(int(value) - int(t)) for t in truth)
            report.worst_ticks = max(report.worst_ticks, ticks)
            off = f", {ticks} ticks off"
        if len(report.examples) < 5:
            answer = sorted(truth) if truth else "nothing"
            report.examples.append(f"call {report.calls}: servo {sid} {role} {value!r}, the servo "
                                   f"answered {answer}{' (stale)' if stale else ''}{off}")
