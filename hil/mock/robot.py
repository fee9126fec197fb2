"""The mock robot: a PyBullet arm behind a chain of simulated servos, on a modelled UART line.

Timing model (``timing=True``): a request of ``n`` bytes is complete ``n * 10 / baud``
seconds after the host wrote it; each reply then follows the previous one on the line after
its servo's return delay and its own byte time. Replies are handed to the host at the moment
their last byte would arrive. ``timing=False`` answers at once.

Clocks: ``realtime=True`` runs on :func:`time.monotonic` and a background thread keeps the
physics in step with it. ``realtime=False`` is lock-step: a simulated clock that moves only
when the host waits (a read that times out, :meth:`MockRobot.sleep`), so tests run as fast
as the CPU allows and are deterministic. In both modes the simulated time since creation is
``world.sim_time`` (the world is stepped up to the clock in whole physics steps).

Threads: everything that touches :attr:`MockRobot.world` holds :attr:`MockRobot.world_lock`
(an ``RLock``); so must a caller rendering or reading the world from another thread.

Realism (``realism="worn"``, ``realism_seed``, or a :class:`~policies.realism.Realism`): the
arm behind the servos is not the robot file's. Its body is built from perturbed link lengths,
its servos have zero offsets, a finite-gain position loop that sags under load, friction,
backlash, a deadband and encoder noise (:mod:`policies.realism`). The servo faults of
:class:`~hil.mock.faults.FaultConfig` add to the profile's errors in one servo model. The bus
sees only what real servos would show (ticks, speeds, loads); the truth is in
:attr:`MockRobot.truth` and the simulator (``world.tool_pose()``, :meth:`joint_positions`).
``realism=None`` (or ``"ideal"``) is the mock as it always was, byte for byte.

Under ``worn`` the position loops are the identified STS3215 model
(:mod:`policies.servo_model`), and the Feetech STS servos' P register (``P_Coefficient``,
factory 32) is the model's P: a bus write to it changes the loop's stiffness (LeRobot's SO-101
setup writes 16, which doubles the sag). Other families' gain registers are not modelled; the
ideal arm ignores the register.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import threading
import time
import weakref
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from firmware_protocol.lx import LxReply
from firmware_protocol.packets import Echo, Status
from firmware_protocol.tables import ControlTable
from hil.bus.profiles import FamilyProfile, default_baud, joint_map_for, profile_for
from hil.joint_map import JointMap
from hil.mock.chain import MockServo, ServoChain
from hil.mock.faults import FaultConfig
from hil.mock.lx_chain import LxChain, LxServo
from hil.mock.registers import FACTORY_P_GAIN, factory_registers
from policies.kinematics import FloatArray
from policies.realism import Realism, ServoErrors, resolve_realism
from policies.robot import RobotModel, ServoSpec, load_robot
from policies.world import SimWorld, WorldConfig

_REGISTRY: weakref.WeakValueDictionary[str, MockRobot] = weakref.WeakValueDictionary()
_COUNTER = itertools.count(1)

BITS_PER_BYTE = 10
SPIN_S = 0.0002
"""A realtime read spins (rather than sleeps) through the last this many seconds before
its bytes are due: a timed sleep would overshoot them by the OS timer slack."""
AMBIENT_C = 30.0


@dataclass(frozen=True)
class Answer:
    """One reply frame a mock servo sent, kept for tests that check what the host made of it.

    ``request_no``: the request it answers (:attr:`MockRobot.requests` once that request was
    counted: 1 for the first); ``request``: that request, decoded; ``frame``: the reply as
    the servo encoded it, before any wire fault; ``faults``: the wire faults that hit it
    (``"dropped"``, ``"corrupted"``, ``"garbage"``, ``"delayed"``; empty when it went out
    intact).
    """

    request_no: int
    request: Any
    servo_id: int
    frame: bytes
    faults: tuple[str, ...] = ()


@dataclass(frozen=True)
class MockTruth:
    """What the mock knows and its bus never says: the arm as built.

    ``realism``: the profile draw asked for; ``model``: the robot model the simulated body was
    built from (the robot file's, with the link errors); ``servos``: every servo imperfection
    in effect, the profile's and the servo faults' combined, with the zero offsets and
    deadbands as the servos realise them (whole ticks); ``zero_offset_ticks``: those offsets
    in ticks. The true joint angles and tool pose are the simulator's
    (:meth:`MockRobot.joint_positions`, ``world.tool_pose()``).
    """

    realism: Realism
    model: RobotModel
    servos: ServoErrors
    zero_offset_ticks: tuple[int, ...]


def attached(key: str) -> MockRobot:
    """The live :class:`MockRobot` registered under ``key`` (the host of its :attr:`url`)."""
    robot = _REGISTRY.get(key)
    if robot is None:
        raise LookupError(f"no mock robot {key!r} is running in this process")
    return robot


class MockRobot:
    """A simulated arm that answers servo-bus requests byte for byte.

    Args:
        model: robot model (or built-in name such as ``"arm4"``).
        protocol: ``"feetech"``, ``"scs"``, ``"dynamixel"`` or ``"lx"``.
        faults: injected faults (:class:`FaultConfig`), deterministic given ``seed``.
        seed: seed of the fault generator.
        realtime: wall-clock time with a physics thread, or lock-step (see module doc).
        baud: line rate the servos listen at (bit/s; default 1 Mbaud, LX 115200); a host at
            another rate is not heard.
        timing: model byte and return-delay times (``False``: replies are immediate).
        servo_map: the servos' true map (defaults to the robot model's); the fault
            ``zero_offset`` and the realism's zero offsets are added on top of it.
        torque_on: servos start with torque enabled, holding the home pose.
        world_config: physics settings of the :class:`SimWorld`.
        record_answers: keep every reply frame the servos send in :attr:`answers`
            (ground truth for tests; the reader clears the list as it goes).
        realism: how the simulated arm departs from its robot file: a profile name
            (``"ideal"``, ``"worn"``) drawn with ``realism_seed``, or a
            :class:`~policies.realism.Realism`; ``None`` is ``"ideal"`` (see module doc).
        realism_seed: seed of the profile draw (one seed, one arm).
    """

    def __init__(self, model: RobotModel | str, protocol: str = "feetech", *,
                 faults: FaultConfig | None = None, seed: int = 0, realtime: bool = True,
                 baud: int | None = None, timing: bool = True,
                 servo_map: Sequence[ServoSpec] | None = None, torque_on: bool = True,
                 world_config: WorldConfig | None = None,
                 record_answers: bool = False, realism: Realism | str | None = None,
                 realism_seed: int = 0) -> None:
        self.model = load_robot(model) if isinstance(model, str) else model
        self.protocol_name = protocol
        self.profile: FamilyProfile = profile_for(protocol)
        self.faults = faults or FaultConfig()
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.realtime = realtime
        self.baud = int(baud) if baud is not None else default_baud(protocol)
        self.timing = timing
        n = self.model.n_joints

        self.realism = resolve_realism(self.model, realism, realism_seed)
        servo_errors = self.realism.servos

        # The servos' true map: nominal map plus the zero offsets (fault and realism).
        nominal = joint_map_for(self.model, self.profile, servo_map)
        tick = np.array([2.0 * math.pi / s.ticks_per_rev for s in nominal.servos])
        direction = np.array([s.direction for s in nominal.servos], dtype=np.float64)
        offsets = tuple(
            int(f) + round(d * r / k) for f, d, r, k in zip(
                self._zero_offsets(n), direction, servo_errors.zero_offset, tick, strict=True))
        true_specs = tuple(
            _with_zero(s, (s.zero_ticks + int(off)) % s.ticks_per_rev)
            for s, off in zip(nominal.servos, offsets, strict=True))
        self.zero_offset_ticks = offsets
        """Zero offset of each servo (ticks): the fault's plus the realism's, rounded."""
        self.true_map = JointMap(true_specs, nominal.tick_ranges, nominal.centers)

        # The encoder side of the servo model, in the servos' ticks: deadband and noise.
        self._deadband = np.maximum(
            self.faults.deadband, np.rint(servo_errors.array("deadband") / tick)).astype(np.int64)
        self._deadband_l = self._deadband.tolist()
        self._noise = np.hypot(self.faults.encoder_noise,
                               servo_errors.array("encoder_noise") / tick)
        self._noisy = bool(np.any(self._noise))
        # The position loop (sag, friction, backlash, torque limit) runs in the world.
        loop = servo_errors.combined(self.faults.servo_errors(
            self.model, [s.ticks_per_rev for s in nominal.servos]))
        realised = ServoErrors.from_arrays(
            zero_offset=direction * np.array(offsets) * tick,
            backlash=loop.backlash, sag=loop.sag, friction=loop.friction,
            friction_load=loop.friction_load, torque_limit=loop.torque_limit,
            deadband=self._deadband * tick,
            encoder_noise=self._noise * tick)
        world_realism = self.realism.with_servos(realised)
        f = self.faults
        if world_realism.servo_model is not None and (f.sag or f.friction or f.backlash):
            # The identified servo model has no knob for extra sag, friction or play: servo
            # faults of the loop run it as the hand-derived loop, with the values in truth.
            world_realism = replace(world_realism, servo_model=None)

        # Everything above validates the arguments; the simulator starts only now.
        self.world_lock = threading.RLock()
        self.world = SimWorld(self.model, world_config, world_realism)
        self.truth = MockTruth(self.realism, self.world.body_model, realised, offsets)
        """The arm as built (see :class:`MockTruth`); never visible on the bus."""
        self._line = threading.Condition(threading.RLock())
        self._closed = False

        present_specs = [(j, spec) for j, spec in enumerate(true_specs)
                         if spec.id not in self.faults.missing]
        # Servos the reach does not move (a gripper) answer behind the joints' servos, with
        # "joint" indices n, n+1, ...: ideal servos that hold their goal, outside the physics.
        held = [(n + k, h) for k, h in enumerate(self.model.held)
                if h.id not in self.faults.missing]
        self._held_tick = [2.0 * math.pi / nominal.servos[0].ticks_per_rev] * len(self.model.held)
        self._held_goal = [self._held_ticks(k, h.angle) for k, h in enumerate(self.model.held)]
        self._held_torque = [bool(torque_on)] * len(self.model.held)
        self.chain: ServoChain | LxChain
        if self.profile.bus_kind == "command":
            # The LX mock serves the joints' servos only.
            self.chain = LxChain(self, [LxServo(j, spec.id) for j, spec in present_specs])
        else:
            servos = [MockServo(j, factory_registers(self.profile, spec.id, self.baud))
                      for j, spec in present_specs]
            servos += [MockServo(j, factory_registers(self.profile, h.id, self.baud))
                       for j, h in held]
            self.chain = ServoChain(self.profile, servos, self._refresh_registers, self._on_write)
        self._parser = self.profile.protocol.parser("servo", on_error="count")
        # The position loop's P register (Feetech STS): the servo model honours it.
        self._p_gain_reg = (getattr(self.profile.table, "P_COEFFICIENT", None)
                            if self.profile.bus_kind == "register" else None)
        self._p_gain = np.full(n, float(FACTORY_P_GAIN))
        if self._p_gain_reg is not None and self.profile.model == "sts3215":
            self.world.set_servo_gains(self._p_gain)

        # Servo state that lives outside the registers.
        self._target = self.model.home_q.copy()      # rad, position target per joint
        self._speed = self.model.max_speed.copy()    # rad/s
        self._enabled = np.full(n, bool(torque_on))
        self._stalled_at: FloatArray | None = None
        self._tau = np.zeros(n)
        self._motors_dirty = False
        speed_reg = self.profile.present_speed
        self._speed_top = (1 << (8 * speed_reg.size - 1)) - 1 if self.profile.bus_kind == "register" else 0
        # What each read refreshes, bound once (the register families only).
        self._directions = [s.direction for s in true_specs]
        self._max_effort = [j.max_effort for j in self.model.joints]
        p = self.profile
        self._present_regs = tuple(
            reg.register for reg in (p.present_position, p.present_speed, p.present_load,
                                     p.present_temperature, p.moving)) if p.bus_kind == "register" else ()

        # The line: bytes on their way to the host, as (arrival time, bytes).
        self._rx: deque[tuple[float, bytearray]] = deque()
        self._line_free = 0.0
        self._t0 = time.monotonic()
        self._now = 0.0  # lock-step clock
        self.requests = 0
        self.replies = 0
        self.injected = {"dropped": 0, "corrupted": 0, "garbage": 0, "delayed": 0}
        """How many reply frames each wire fault has hit so far."""
        self.record_answers = record_answers
        self.answers: list[Answer] = []
        """Every reply sent since the list was last cleared (with ``record_answers``)."""

        home_ticks = np.concatenate([self.true_map.ticks_from_radians(self.model.home_q),
                                     np.array(self._held_goal, dtype=np.int64)])
        self.chain.power_up(home_ticks, torque_on, self.profile.supply_v, AMBIENT_C)
        with self.world_lock:
            self._apply_motors()

        self.key = f"mock{next(_COUNTER)}"
        _REGISTRY[self.key] = self
        self._physics: threading.Thread | None = None
        if realtime:
            self._physics = threading.Thread(target=self._physics_loop, name=f"{self.key}-physics",
                                             daemon=True)
            self._physics.start()

    @property
    def physics_thread(self) -> threading.Thread | None:
        """The thread that keeps a real-time mock's physics in step with the clock (``None``
        lock-stepped)."""
        return self._physics

    def _held_ticks(self, k: int, angle: float) -> int:
        """Ticks of held servo ``k`` at ``angle`` (rad), within its limits."""
        h = self.model.held[k]
        a = min(max(angle, h.lower), h.upper)
        return round(h.zero_ticks + h.direction * a / self._held_tick[k])

    def held_angles(self) -> FloatArray:
        """Angles (rad) the held servos (``model.held``) stand at: their goals, since they are
        ideal servos outside the physics."""
        return np.array([h.direction * (g - h.zero_ticks) * t for h, g, t in
                         zip(self.model.held, self._held_goal, self._held_tick, strict=True)])

    def held_torque(self) -> npt.NDArray[np.bool_]:
        """Torque state of the held servos (``model.held`` order)."""
        return np.array(self._held_torque, dtype=bool)

    def _zero_offsets(self, n: int) -> tuple[int, ...]:
        f = self.faults
        if f.zero_offset:
            if len(f.zero_offset) != n:
                raise ValueError(f"zero_offset needs one value per joint ({n}), got {len(f.zero_offset)}")
            return tuple(int(v) for v in f.zero_offset)
        if f.zero_offset_max:
            rng = np.random.default_rng([self.seed, 1])
            return tuple(int(v) for v in rng.integers(-f.zero_offset_max, f.zero_offset_max + 1, n))
        return (0,) * n

    # -- identity -------------------------------------------------------------------------
    @property
    def url(self) -> str:
        """``simservo://@<key>``: opens a port onto this very instance (same process)."""
        return f"simservo://@{self.key}"

    @property
    def ids(self) -> tuple[int, ...]:
        """Ids of the servos present on the line: the joints' (robot joint order), then the held
        servos' (``model.held``)."""
        return tuple(s.servo_id for s in self.chain.servos)

    def __repr__(self) -> str:
        mode = "realtime" if self.realtime else "lock-step"
        return f"MockRobot({self.model.name}, {self.protocol_name}, {mode}, ids={list(self.ids)})"

    # -- clock ----------------------------------------------------------------------------
    def clock(self) -> float:
        """Seconds since the mock was created, on its own clock (see module doc)."""
        if self.realtime:
            return time.monotonic() - self._t0
        with self._line:
            return self._now

    def sleep(self, seconds: float) -> None:
        """Wait ``seconds``: a real sleep, or (lock-step) move the simulated clock."""
        if seconds <= 0:
            return
        if self.realtime:
            time.sleep(seconds)
            return
        with self._line:
            self._now += seconds
            self._advance_world(self._now)

    def advance(self, seconds: float) -> None:
        """Let ``seconds`` of simulated time pass (lock-step; a sleep in real time)."""
        self.sleep(seconds)

    def _physics_loop(self) -> None:
        dt = self.world.config.time_step
        while not self._closed:
            with self.world_lock:
                if self._closed:
                    break
                self._advance_world(self.clock())
            time.sleep(dt)

    def _advance_world(self, t: float) -> None:
        with self.world_lock:
            if self._closed:
                return
            dt = self.world.config.time_step
            steps = math.floor((t - self.world.sim_time) / dt + 1e-9)
            if steps > 0 and self._motors_dirty:
                # New goals reach the motors before the next physics step, not per request:
                # the host's bus call does not wait for the simulator's motor updates.
                self._motors_dirty = False
                self._apply_motors()
            for _ in range(max(0, steps)):
                self.world.step()
                if self.faults.stall:
                    self._apply_motors()

    # -- servo physics --------------------------------------------------------------------
    def present(self) -> tuple[npt.NDArray[np.int64], FloatArray, FloatArray]:
        """What the encoders and current sensors report now: positions ``(n,)`` ticks (with
        the encoder-noise fault), velocities ``(n,)`` rad/s and torques ``(n,)`` N m."""
        p = self.profile
        with self.world_lock:
            q, dq, tau = self.world.joint_state()
        self._tau = tau
        ticks = self.true_map.ticks_from_radians(q)
        if self._noisy:
            ticks = ticks + np.rint(self.rng.normal(0.0, self._noise)).astype(np.int64)
            lo, hi = p.position_range
            if self.true_map.servos[0].ticks_per_rev == hi - lo + 1:
                ticks = lo + np.mod(ticks - lo, hi - lo + 1)
        return ticks, dq, tau

    def _refresh_registers(self) -> None:
        """Present position, speed, load, voltage and temperature from the world."""
        p = self.profile
        ticks, dq, tau = self.present()
        speed_top = self._speed_top
        speed_unit, full_scale = p.speed_unit_rad_s, p.load_full_scale
        position, speed_reg, load_reg, temperature, moving = self._present_regs
        assert isinstance(self.chain, ServoChain)
        # Plain floats and ints from here: one conversion per array, not per element.
        ticks_l, dq_l, tau_l = ticks.tolist(), dq.tolist(), tau.tolist()
        n = len(ticks_l)
        for servo in self.chain.servos:
            j = servo.joint
            regs = servo.regs
            if j >= n:  # a held servo: standing at its goal, unloaded
                regs.set_register(position, self._held_goal[j - n])
                regs.set_register(speed_reg, 0)
                regs.set_register(load_reg, 0)
                regs.set_register(temperature, round(AMBIENT_C))
                regs.set_register(moving, 0)
                continue
            d = self._directions[j]
            regs.set_register(position, ticks_l[j])
            speed = round(d * dq_l[j] / speed_unit)
            regs.set_register(speed_reg, min(max(speed, -speed_top), speed_top))
            load = min(max(d * tau_l[j] / self._max_effort[j], -1.0), 1.0)
            regs.set_register(load_reg, round(load * full_scale))
            regs.set_register(temperature, round(AMBIENT_C + 10.0 * abs(load)))
            regs.set_register(moving, int(abs(dq_l[j]) > 0.02))

    def command_goal(self, joint: int, goal_ticks: int, move_time_s: float | None = None) -> None:
        """A servo's new goal: joint ``joint`` drives to ``goal_ticks`` (through the true
        map; the deadband fault may hold it), in ``move_time_s`` if given."""
        q_goal = self.true_map.joint_radians(joint, goal_ticks)
        deadband = self._deadband_l[joint]
        if deadband or move_time_s:
            with self.world_lock:
                q_now = self.world.joint_state()[0]
        if deadband:
            present = int(self.true_map.ticks_from_radians(q_now)[joint])
            if _tick_distance(goal_ticks, present, self.true_map.servos[joint].ticks_per_rev) <= deadband:
                q_goal = float(q_now[joint])
        spec = self.model.joints[joint]
        self._target[joint] = min(max(q_goal, spec.lower), spec.upper)
        if move_time_s is not None:
            top = spec.max_speed
            self._speed[joint] = top if not move_time_s else min(
                top, max(1e-3, abs(self._target[joint] - float(q_now[joint])) / move_time_s))
        self._motors_dirty = True

    def command_speed(self, joint: int, rad_s: float) -> None:
        """Speed limit of joint ``joint`` (rad/s; 0 means the servo's maximum)."""
        top = self.model.joints[joint].max_speed
        self._speed[joint] = top if rad_s <= 0 else min(top, rad_s)
        self._motors_dirty = True

    def command_torque(self, joint: int, enabled: bool) -> None:
        self._enabled[joint] = bool(enabled)
        self._motors_dirty = True

    def command_stop(self, joint: int) -> None:
        """Hold joint ``joint`` where it is now."""
        with self.world_lock:
            self._target[joint] = float(self.world.joint_state()[0][joint])
        self._motors_dirty = True

    def _on_write(self, servo: MockServo, touched: list[ControlTable]) -> None:
        p = self.profile
        k = servo.joint - self.model.n_joints
        if k >= 0:  # a held servo: a goal within its limits, reached at once
            if p.goal_position in touched and self._held_torque[k]:
                h = self.model.held[k]
                goal = servo.regs.get(p.goal_position)
                self._held_goal[k] = self._held_ticks(
                    k, h.direction * (goal - h.zero_ticks) * self._held_tick[k])
            if p.torque_enable in touched:
                self._held_torque[k] = bool(servo.regs.get(p.torque_enable) & 1)
            return
        if self._p_gain_reg is not None and self._p_gain_reg in touched:
            self._p_gain[servo.joint] = servo.regs.get(self._p_gain_reg)
            with self.world_lock:
                self.world.set_servo_gains(self._p_gain)
        if p.goal_position in touched:
            self.command_goal(servo.joint, servo.regs.get(p.goal_position))
        if p.goal_speed in touched:
            raw = abs(servo.regs.get(p.goal_speed))
            self.command_speed(servo.joint, raw * p.speed_unit_rad_s)
        if p.torque_enable in touched:
            self.command_torque(servo.joint, bool(servo.regs.get(p.torque_enable) & 1))

    def _apply_motors(self) -> None:
        target = self._target.copy()
        f = self.faults
        if f.stall and self.world.sim_time >= f.stall_after_s:
            if self._stalled_at is None:
                self._stalled_at = self.world.joint_state()[0]
            for servo in self.chain.servos:
                if self.true_map.servos[servo.joint].id in f.stall:
                    target[servo.joint] = self._stalled_at[servo.joint]
        # Sag, friction, backlash and the torque limit act in the world, every physics step.
        self.world.set_joint_motors(target, self._speed, self._enabled)

    # -- the line (host side) --------------------------------------------------------------
    def _byte_time(self, n: int) -> float:
        return n * BITS_PER_BYTE / self.baud if self.timing else 0.0

    def host_write(self, data: bytes, baud: int | None = None) -> None:
        """The host transmits ``data`` now (at line rate ``baud``; ``None``: the servos')."""
        with self._line:
            if self._closed:
                raise OSError("mock robot is closed")
            # Half duplex: the request goes out once the line is free of earlier traffic.
            t_end = max(self.clock(), self._line_free) + self._byte_time(len(data))
            self._line_free = t_end
            if self.faults.echo:
                self._rx.append((t_end, bytearray(data)))
            if baud is not None and baud != self.baud:
                return  # at the wrong baud rate the servos hear only noise
            if not self.realtime:
                self._advance_world(t_end)
            for request in self._parser.feed(bytes(data)):
                if isinstance(request, Status | LxReply | Echo):
                    continue  # another device's reply on the line: not for the servos
                self.requests += 1
                self._answer(request, t_end)
            self._line.notify_all()

    def _answer(self, request: Any, t_request_end: float) -> None:
        # The servo state the physics thread reads changes here: hold the world lock.
        with self.world_lock:
            replies = self.chain.handle(request)
        t = max(t_request_end, self._line_free)
        f = self.faults
        for servo, frame in replies:
            t += servo.return_delay_s if self.timing else 0.0
            t += self._byte_time(len(frame))
            self._line_free = t
            if f.wire_faults:
                frame_bytes, extra_delay, hit = self._inject(frame)
            else:
                frame_bytes, extra_delay, hit = bytearray(frame), 0.0, ()
            if self.record_answers:
                self.answers.append(Answer(self.requests, request, servo.servo_id, bytes(frame),
                                           hit))
            if frame_bytes is None:
                continue
            self.replies += 1
            self._rx.append((t + extra_delay, frame_bytes))
        # A delayed reply arrives after the ones sent behind it.
        if f.delay:
            self._rx = deque(sorted(self._rx, key=lambda item: item[0]))

    def _inject(self, frame: bytes) -> tuple[bytearray | None, float, tuple[str, ...]]:
        """Apply the wire faults to one reply frame: the bytes that go on the line (``None``
        when it is dropped), its extra delay (s) and the names of the faults that hit it."""
        f = self.faults
        u = self.rng.random(4)
        if u[0] < f.drop:
            self.injected["dropped"] += 1
            return None, 0.0, ("dropped",)
        out = bytearray(frame)
        hit: list[str] = []
        if u[1] < f.corrupt:
            k = int(self.rng.integers(len(out)))
            out[k] ^= int(self.rng.integers(1, 256))
            hit.append("corrupted")
        if u[2] < f.garbage:
            junk = self.rng.integers(0, 256, int(self.rng.integers(1, 9)), dtype=np.uint8)
            out[:0] = bytes(junk)
            hit.append("garbage")
        delay = 0.0
        if u[3] < f.delay:
            delay = f.delay_s
            hit.append("delayed")
        for name in hit:
            self.injected[name] += 1
        return out, delay, tuple(hit)

    def host_read(self, size: int, timeout_s: float) -> bytes:
        """Up to ``size`` bytes for the host: as soon as that many arrived, or what arrived
        within ``timeout_s``."""
        out = bytearray()
        if self.realtime:
            return self._host_read_realtime(out, size, timeout_s)
        with self._line:
            if self._closed:
                raise OSError("mock robot is closed")
            horizon = self._now + max(0.0, timeout_s)
            last = self._take(out, size, horizon)
            self._now = max(self._now, last) if len(out) >= size else horizon
            self._advance_world(self._now)
            return bytes(out)

    def _host_read_realtime(self, out: bytearray, size: int, timeout_s: float) -> bytes:
        # One wait for the whole read: until the byte that completes ``size`` is due (or
        # the deadline), not once per reply frame. A timed condition wait overshoots by
        # the kernel's timer slack (about 50-150 us on Linux), which is longer than a
        # reply's byte time at 1 Mbaud, so the last stretch is a short spin instead.
        deadline = self.clock() + max(0.0, timeout_s)
        while True:
            with self._line:
                if self._closed:
                    raise OSError("mock robot is closed")
                now = self.clock()
                self._take(out, size, now)
                if len(out) >= size or now >= deadline:
                    return bytes(out)
                due = self._due(size - len(out))
                until = deadline if due is None else min(due, deadline)
                if until - now > SPIN_S:
                    # Woken early by new bytes or close(); the loop looks again.
                    self._line.wait(until - now - SPIN_S)
                    continue
            # Outside the lock, so that close() and writers from other threads go ahead.
            clock = self.clock
            while clock() < until and not self._closed:
                pass

    def _due(self, need: int) -> float | None:
        """Arrival time of the ``need``-th byte queued for the host (``None`` if fewer
        are queued)."""
        have = 0
        due = 0.0
        for t, chunk in self._rx:
            have += len(chunk)
            due = max(due, t)
            if have >= need:
                return due
        return None

    def _take(self, out: bytearray, size: int, until: float) -> float:
        """Move bytes that arrived by ``until`` into ``out`` (up to ``size``); returns the
        arrival time of the last byte taken."""
        last = 0.0
        while self._rx and len(out) < size and self._rx[0][0] <= until:
            t, chunk = self._rx[0]
            need = size - len(out)
            out += chunk[:need]
            last = t
            if need >= len(chunk):
                self._rx.popleft()
            else:
                del chunk[:need]
        return last

    def host_in_waiting(self) -> int:
        """Bytes that have arrived and not been read yet."""
        with self._line:
            now = self.clock()
            return sum(len(c) for t, c in self._rx if t <= now)

    def host_reset_input(self) -> None:
        """Drop the bytes that have already arrived (later ones are still on the wire)."""
        with self._line:
            now = self.clock()
            while self._rx and self._rx[0][0] <= now:
                self._rx.popleft()

    def next_arrival(self) -> float | None:
        """Clock time of the next byte due for the host, if any (for the pty server)."""
        with self._line:
            return self._rx[0][0] if self._rx else None

    def pop_arrived(self) -> bytes:
        """Every byte that has arrived by now (the pty server forwards them)."""
        out = bytearray()
        with self._line:
            self._take(out, 1 << 30, self.clock())
        return bytes(out)

    # -- truth, for tests and the demo ----------------------------------------------------
    def joint_positions(self) -> FloatArray:
        """True joint angles ``(n,)`` rad of the simulated arm."""
        with self.world_lock:
            return self.world.joint_state()[0]

    def joint_targets(self) -> FloatArray:
        """Position targets ``(n,)`` rad the servos are driving to."""
        with self.world_lock:
            return self._target.copy()

    def torque_enabled(self) -> npt.NDArray[np.bool_]:
        """Torque state ``(n,)`` per joint."""
        return self._enabled.copy()

    def set_servo_error(self, servo_id: int, error: int) -> None:
        """Make servo ``servo_id`` answer with status error byte ``error`` (the family's
        flags, e.g. ``FeetechStatus.OVERLOAD``) until set back to 0."""
        with self._line:
            servo = self.chain.by_id(servo_id)
            if servo is None:
                raise LookupError(f"no servo {servo_id} on the mock line")
            servo.error = int(error)

    def reset_joints(self, q: npt.ArrayLike) -> None:
        """Teleport the arm to ``q`` (rad) and make that every servo's goal."""
        qa = np.asarray(q, dtype=np.float64)
        with self._line, self.world_lock:
            self.world.reset_joints(qa)
            self._target = qa.copy()
            self.chain.set_goals(np.concatenate([self.true_map.ticks_from_radians(qa),
                                                 np.array(self._held_goal, dtype=np.int64)]))
            self._apply_motors()

    # -- lifecycle ------------------------------------------------------------------------
    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        with self._line:
            if self._closed:
                return
            self._closed = True
            self._line.notify_all()
        if self._physics is not None and self._physics is not threading.current_thread():
            self._physics.join(timeout=2.0)
        with self.world_lock, contextlib.suppress(Exception):
            self.world.close()
        _REGISTRY.pop(self.key, None)

    def __enter__(self) -> MockRobot:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _with_zero(spec: ServoSpec, zero: int) -> ServoSpec:
    return ServoSpec(spec.joint, spec.id, spec.family, spec.model, spec.ticks_per_rev,
                     spec.direction, zero)


def _tick_distance(a: int, b: int, tpr: int) -> int:
    d = abs(a - b) % tpr
    return min(d, tpr - d)
