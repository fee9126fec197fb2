"""A bus servo as its firmware drives it: one joint per servo, stepped at the physics rate.

The form follows what recordings of a real STS3215 on a pendulum bench show (kscalelabs/sysid,
fitted by ``bench/fit_servo.py``, figures in ``docs/reality-gap.md``):

* **position loop in firmware units.** The firmware reads its encoder in ticks and drives the
  motor with a PWM duty ``u = gain * (P * e + D * de + I * sum e)``, ``e`` the goal minus the
  reading in ticks, clipped to the torque limit. On the bench the position error times ``P``
  is constant under a given load (P 4-32): the motor torque is proportional to ``P * e`` until
  the duty saturates. Within ``deadband_ticks`` of the goal the duty is zero (the firmware's
  dead zone: the zero-load stop is a tick or so from the goal); outside it the duty is at
  least ``startup_duty`` (the Minimum Startup Force register). Towards full duty it rounds
  off, ``x / (1 + |x| ** duty_knee) ** (1 / duty_knee)``, rather than clipping at once (a
  90 deg step at P 16 runs slower than at P 32 on the bench, though both ask for full
  duty). The loop reads an angle ``sense_delay_s`` old (the firmware's sampling and
  filtering, lumped): with the back-EMF's
  damping instantaneous and the loop's correction late, a stiff loop overshoots (at P 32 the
  90 deg steps overshoot 1-3 deg on the bench, at P 16 hardly). The bench ran D = I = 0, so
  the D and I terms use the same gain per unit with the error change per millisecond and the
  error sum over milliseconds: an assumed form, not identified.
* **torque-speed curve.** A DC motor behind an H-bridge: ``tau = stall_torque * (u - b * w /
  no_load_speed)`` with ``b = brake + (1 - brake) * |u|``: at full duty the line from stall to
  the no-load speed (peak speeds on the bench are set by this curve and the load, not by a
  firmware cap); at low duty only the ``brake`` share of the back-EMF damping (a bridge that
  coasts between pulses damps less). The torque follows the loop's duty with a first-order
  lag (``duty_lag_s``: the current's build-up). The current limit rounds the torque off
  towards ``torque_max``: ``tau / (1 + |tau / torque_max| ** torque_knee) ** (1 /
  torque_knee)``. It binds where the current is large, held against a load (the bench's sag
  grows faster than the load: 1.32 deg at 0.54 N m, 4.66 deg at 1.75 N m, P 32), not at
  speed, where the back-EMF keeps the current down (the speed at a large error still grows
  with P: 3.3 rad/s at P 4, 5.5-6.7 at P 32). While the motor brakes the joint (its torque
  against the motion) the limit is ``torque_braking`` times ``torque_max``.
* **reflected inertia** (``armature``, kg m2, at the output) added to the link's own.
* **friction** (Coulomb, at the output): ``friction_on + friction_load * |tau_gear|`` while
  torque is on (gear friction grows with the torque it transmits: the error approaching
  against gravity is several times the one approaching with it; ``tau_gear`` is the motor's
  torque less what accelerates the rotor, whose reflected inertia the gears do not carry,
  so at rest the load and while the motor speeds the rotor up much less than its torque),
  ``friction_limp`` when torque is off (the motor then coasts), and ``viscous`` always. A
  sliding joint feels ``friction_moving`` times the Coulomb friction that holds a joint at
  rest (fitted 1.7: the gears lose more turning than they hold still), and
  ``friction_braking`` times that again while the motor brakes it (gears driven back by the
  load lose less).
* **set point**: the firmware moves its set point towards the goal at most
  ``setpoint_speed`` (rad/s), even with the goal-speed register at 0 (the bench wrote raw
  goals): after a 90 deg step the loop's error grows over the first tens of milliseconds
  instead of at once, so its duty rises at a rate that grows with P. On the bench the steps
  from rest start later and build speed more slowly the lower P is (0.5 deg of motion after
  55-65 ms and 5 deg after 85-95 ms at P 32; 80-130 and 145-200 ms at P 4), while a joint
  already moving follows a goal change within about 20 ms: replayed through the model without
  this limit, the goal delay that best fits the 90 deg steps of one P was 33-42 ms at P 32, 58
  at P 16 and 75 or more at P 8, against 17, 25 and 42 ms on the fast sine
  (``sin_time_square``); with the set point limited to 6.5 rad/s the steps' best delays were
  17, 17 and 25 ms.
* **goal write to motion**: a goal (or a torque switch) takes effect ``delay_s + delay_p_s /
  P`` after it was written (the bus, the firmware's loop period and the time the motor needs
  to build current, lumped; the share that falls as ``1 / P`` is what the residuals of the
  runs at P 4-32 ask for beside the set point's limit).

Overshoot at high P is no separate term: the stiff loop acting on a late reading, the inertia
and a damping that only the back-EMF provides ring on a step (on the bench 1-3 deg on a 90 deg
step at P 32, hardly any at P 16).

State per joint: angle ``q`` (rad), speed ``w`` (rad/s), the goal in effect, the error sum,
the readings the loop has yet to see, the lagged duty. One step for 6 servos costs a few hundred
microseconds of numpy (``bench/fit_servo.py`` measures it), under a millisecond of each 10 ms
tick of a 100 Hz loop at the simulator's 240 Hz.
Angles are the servo's output angle in the joint's frame; the encoder's tick is
``2 pi / ticks_per_rev``. The integration is semi-implicit (damping and Coulomb friction
implicit, as in MuJoCo's frictionloss), so it is stable at the simulator's 240 Hz.

Pure numpy, no I/O: the PyBullet world, the mock robot and the fit share this code.
"""

from __future__ import annotations

import json
import math
from collections import deque
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

SERVO_DIR = Path(__file__).resolve().parent / "servos"
"""Where the parameters of each servo type live (``sts3215.json``)."""

FIRMWARE_MS = 1.0e-3
"""Period (s) the D and I terms are counted in (assumed: a 1 kHz firmware loop)."""


KNEE_MAX = 50.0
"""Sharpest round-off a knee may ask for (50 is a clip to within 1.4 %)."""
_ROUND_OFF_CAP = 1.0e6
"""Arguments of the round-offs are capped here, so that ``cap ** KNEE_MAX`` stays finite."""


class ServoModelError(ValueError):
    """A servo parameter file or value that cannot be used; the message names the field."""


@dataclass(frozen=True)
class ServoParams:
    """Parameters of one servo type (SI units at the output shaft; see the module docstring).

    ``duty_per_p_tick``: PWM duty (1 = full) per unit of the P register per tick of error.
    ``stall_torque`` (N m) at ``supply_v``; ``no_load_speed`` (rad/s) at ``supply_v``;
    ``armature`` (kg m2); ``friction_on``, ``friction_limp`` (N m); ``friction_load`` (N m per
    N m the gears carry); ``viscous`` (N m s/rad); ``torque_max`` (N m, the current limit)
    and ``torque_knee`` (how sharply it binds); ``startup_duty`` (duty) and ``duty_knee``
    (how sharply the duty rounds off towards full); ``sense_delay_s``
    (s, the loop's feedback); ``delay_s`` (s, goal write to effect) and ``delay_p_s`` (s x P:
    its share that falls as ``1 / P``); ``torque_braking`` (the current limit while braking,
    a multiple of ``torque_max``); ``setpoint_speed`` (rad/s, 0: none) the fastest the
    firmware moves its set point towards the goal; ``deadband_ticks``
    (ticks); ``p_gain`` the factory P register. ``source`` says where the values come from.
    """

    name: str
    ticks_per_rev: int
    duty_per_p_tick: float
    stall_torque: float
    no_load_speed: float
    armature: float
    friction_on: float
    friction_load: float
    friction_limp: float
    viscous: float
    friction_moving: float
    brake: float
    duty_lag_s: float
    friction_braking: float
    torque_max: float
    torque_knee: float
    startup_duty: float
    duty_knee: float
    sense_delay_s: float
    delay_s: float
    deadband_ticks: float
    delay_p_s: float = 0.0
    setpoint_speed: float = 0.0
    torque_braking: float = 1.0
    p_gain: int = 32
    supply_v: float = 12.0
    source: str = ""

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name in ("name", "source"):
                continue
            v = getattr(self, f.name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ServoModelError(f"servo {self.name}.{f.name} must be a finite number "
                                      f">= 0, got {v!r}")
        for name in ("ticks_per_rev", "stall_torque", "no_load_speed", "duty_per_p_tick",
                     "torque_max", "torque_knee", "duty_knee", "torque_braking"):
            if getattr(self, name) <= 0:
                raise ServoModelError(f"servo {self.name}.{name} must be > 0")
        for name in ("torque_knee", "duty_knee"):
            if getattr(self, name) > KNEE_MAX:
                raise ServoModelError(f"servo {self.name}.{name} must be <= {KNEE_MAX:g}, got "
                                      f"{getattr(self, name)!r}")

    @property
    def tick(self) -> float:
        """One encoder step (rad)."""
        return 2.0 * math.pi / self.ticks_per_rev

    def stiffness(self, p_gain: float | None = None) -> float:
        """Slope (N m/rad) of motor torque against position error below saturation."""
        p = self.p_gain if p_gain is None else p_gain
        return self.stall_torque * self.duty_per_p_tick * p / self.tick

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ServoParams:
        """From a parameter file's mapping; unknown or missing fields are named."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ServoModelError(f"servo parameters: unknown field(s) {unknown}")
        try:
            return cls(**data)
        except TypeError as err:
            raise ServoModelError(f"servo parameters: {err}") from err


def load_servo_params(name: str) -> ServoParams:
    """The shipped parameters of servo type ``name`` (``"sts3215"``:
    ``policies/servos/sts3215.json``, written by ``bench/fit_servo.py``)."""
    path = SERVO_DIR / f"{name.lower()}.json"
    if not path.is_file():
        raise ServoModelError(f"no servo parameters for {name!r} (looked for {path})")
    data = json.loads(path.read_text(encoding="utf-8"))
    return ServoParams.from_dict(data.get("params", data))


class ServoModel:
    """``n`` servos of one type, each driving one joint (see the module docstring).

    Args:
        params: the servo type.
        q0: ``(n,)`` starting angles (rad), at rest; the goals start there.
        p_gain, d_gain, i_gain: the P, D, I registers (firmware units), scalars or ``(n,)``.
        torque_limit: fraction (0..1) of the duty the loop may use (the torque-limit
            register), scalar or ``(n,)``.
    """

    def __init__(self, params: ServoParams, q0: npt.ArrayLike, *,
                 p_gain: npt.ArrayLike | None = None, d_gain: npt.ArrayLike = 0.0,
                 i_gain: npt.ArrayLike = 0.0, torque_limit: npt.ArrayLike = 1.0) -> None:
        self.params = params
        self.q: FloatArray = np.array(q0, dtype=np.float64).ravel()
        n = self.q.size
        self.n = n
        self.w: FloatArray = np.zeros(n)
        self.t = 0.0
        self.p_gain = np.broadcast_to(np.asarray(
            params.p_gain if p_gain is None else p_gain, dtype=np.float64), (n,)).copy()
        self.d_gain = np.broadcast_to(np.asarray(d_gain, dtype=np.float64), (n,)).copy()
        self.i_gain = np.broadcast_to(np.asarray(i_gain, dtype=np.float64), (n,)).copy()
        self.torque_limit = np.broadcast_to(np.asarray(torque_limit, dtype=np.float64),
                                            (n,)).copy()
        self.goal: FloatArray = self.q.copy()
        self.setpoint: FloatArray = self.q.copy()
        """Where the loop drives now: the goal, or on its way there at :attr:`speed_limit`
        or ``params.setpoint_speed``, whichever is lower."""
        self.speed_limit: FloatArray = np.full(n, np.inf)
        """The goal-speed register (rad/s, ``inf``: none): the firmware moves its set point
        towards the goal at this speed (acceleration not modelled)."""
        self.enabled = np.ones(n, dtype=bool)
        self.tau_motor: FloatArray = np.zeros(n)
        self._e_prev: FloatArray | None = None
        self._e_sum: FloatArray = np.zeros(n)
        self._u: FloatArray = np.zeros(n)
        # Writes in flight: (time written, goals, torque states).
        self._pending: deque[tuple[float, FloatArray, npt.NDArray[np.bool_]]] = deque()
        self._last_goal = self.goal.copy()
        self._last_enabled = self.enabled.copy()
        self._damping = params.stall_torque / params.no_load_speed
        # The angles the loop has yet to see (its reading lags by sense_delay_s).
        self._sensed: deque[FloatArray] = deque()

    def reset(self, q: npt.ArrayLike) -> None:
        """At rest at ``q`` (rad), holding it; writes in flight are dropped."""
        self.q = np.array(q, dtype=np.float64).ravel()
        self.w = np.zeros(self.n)
        self.goal = self.q.copy()
        self.setpoint = self.q.copy()
        self._last_goal = self.goal.copy()
        self._pending.clear()
        self._e_prev = None
        self._e_sum = np.zeros(self.n)
        self._u = np.zeros(self.n)
        self.tau_motor = np.zeros(self.n)
        self._sensed.clear()

    def command(self, goal: npt.ArrayLike | None = None,
                enabled: npt.ArrayLike | None = None) -> None:
        """Write goals ``(n,)`` (rad) and/or torque states ``(n,)`` now; they take effect
        :meth:`delays` later. ``None`` keeps the last written value."""
        if goal is not None:
            self._last_goal = np.array(goal, dtype=np.float64).ravel()
        if enabled is not None:
            self._last_enabled = np.array(enabled, dtype=bool).ravel()
        self._pending.append((self.t, self._last_goal.copy(),
                              self._last_enabled.copy()))

    def delays(self) -> FloatArray:
        """``(n,)`` seconds from a write to its effect at each servo's P register."""
        return self.params.delay_s + self.params.delay_p_s / np.maximum(self.p_gain, 1.0)

    def _take_writes(self) -> None:
        """The writes whose delay has passed take effect (each servo at its own delay)."""
        pending = self._pending
        if self.params.delay_p_s == 0.0:
            due = self.t - self.params.delay_s + 1e-9
            while pending and pending[0][0] <= due:
                _, self.goal, self.enabled = pending.popleft()
            return
        due_at = self.t - self.delays() + 1e-9  # (n,): writes at or before this are in effect
        first = float(due_at.min())
        # A write that every servo has passed on to the next one is done with.
        while len(pending) > 1 and pending[1][0] <= first:
            pending.popleft()
        last = float(due_at.max())
        goal, enabled = self.goal, self.enabled
        for written, g, on in pending:
            if written > last:
                break
            now = written <= due_at
            goal, enabled = np.where(now, g, goal), np.where(now, on, enabled)
        self.goal, self.enabled = goal, enabled
        if len(pending) == 1 and pending[0][0] <= first:
            pending.popleft()

    def set_state(self, q: npt.ArrayLike, w: npt.ArrayLike) -> None:
        """Angles and speeds as the simulator realised them (a collision may have stopped a
        joint); the loop's own state stays."""
        self.q = np.array(q, dtype=np.float64).ravel()
        self.w = np.array(w, dtype=np.float64).ravel()

    def step(self, dt: float, tau_ext: npt.ArrayLike, inertia: npt.ArrayLike = 0.0) -> FloatArray:
        """Advance ``dt`` seconds under the external torque ``tau_ext`` ``(n,)`` (N m, at the
        output: gravity and the rest of the arm) with the link's own inertia ``inertia``
        ``(n,)`` (kg m2, the armature is added). Returns the new speeds ``(n,)`` rad/s (the
        angles are :attr:`q`, the motor torques :attr:`tau_motor`)."""
        p = self.params
        if self._pending:
            self._take_writes()
        enabled = self.enabled
        all_on = bool(enabled.all())
        # A limp servo's set point follows the joint; a speed limit moves it at that speed.
        # (The common case, every servo on and no limit, skips the arithmetic: same result.)
        if all_on and p.setpoint_speed == 0.0 and not np.isfinite(self.speed_limit).any():
            self.setpoint = self.goal
        else:
            speed = self.speed_limit if p.setpoint_speed == 0.0 else np.minimum(
                self.speed_limit, p.setpoint_speed)
            step = speed * dt
            self.setpoint = np.where(enabled, np.minimum(np.maximum(
                self.goal, self.setpoint - step), self.setpoint + step), self.q)
        tick = p.tick
        # The firmware's view: whole ticks of error, from a reading sense_delay_s old.
        q_seen = self.q
        if p.sense_delay_s > 0.0:
            self._sensed.append(self.q)
            keep = round(p.sense_delay_s / dt) + 1
            while len(self._sensed) > keep:
                self._sensed.popleft()
            q_seen = self._sensed[0]
        e = np.rint(self.setpoint / tick) - np.rint(q_seen / tick)
        e[np.abs(e) <= p.deadband_ticks] = 0.0
        drive = self.p_gain * e
        if self.d_gain.any() or self.i_gain.any():
            if self._e_prev is None:
                self._e_prev = e
            de = (e - self._e_prev) * (FIRMWARE_MS / dt)
            self._e_sum = np.where(enabled, self._e_sum + e * (dt / FIRMWARE_MS), 0.0)
            drive = drive + self.d_gain * de + self.i_gain * self._e_sum * 1e-3
        self._e_prev = e
        # The minimum startup force: outside the dead band the duty is at least this much;
        # the duty rounds off towards full (duty_knee: how sharply), then the torque limit.
        x = p.duty_per_p_tick * drive + p.startup_duty * np.sign(e)
        x = x * (1.0 + np.minimum(np.abs(x), _ROUND_OFF_CAP) ** p.duty_knee) \
            ** (-1.0 / p.duty_knee)
        u = np.minimum(np.maximum(x, -self.torque_limit), self.torque_limit)
        if not all_on:
            u = np.where(enabled, u, 0.0)
        self._u = self._u + (u - self._u) * (dt / (p.duty_lag_s + dt))
        u = self._u
        tau_u = p.stall_torque * u
        damping = self._damping * (p.brake + (1.0 - p.brake) * np.abs(u))
        if not all_on:
            damping = damping * enabled
        w = self.w
        # The current limit: what the voltage drives, rounded off towards torque_max (at
        # speed the back-EMF keeps the current below it; held against a load it binds).
        # Both the drive and its back-EMF damping scale by the same share, so the implicit
        # damping below stays stable.
        tau_free = tau_u - damping * w
        limit: float | FloatArray = p.torque_max
        if p.torque_braking != 1.0:
            limit = np.where(tau_free * w < 0.0, p.torque_max * p.torque_braking, p.torque_max)
        share = (1.0 + np.minimum(np.abs(tau_free / limit),
                                  _ROUND_OFF_CAP) ** p.torque_knee) ** (-1.0 / p.torque_knee)
        tau_u = tau_u * share
        damping = damping * share
        j_link = np.asarray(inertia, dtype=np.float64)
        j = p.armature + j_link
        ext = np.asarray(tau_ext, dtype=np.float64)
        # Friction from the torque the gears carry: the motor's (back-EMF included) less what
        # accelerates the rotor's own inertia, which does not pass through the gears
        # (``armature * acc``, ``acc = (tau_motor + tau_ext) / j``); at rest the load's.
        tau_now = tau_u - damping * w
        tau_gear = (j_link * tau_now - p.armature * ext) / j
        friction = p.friction_on + p.friction_load * np.abs(tau_gear)
        if not all_on:
            friction = np.where(enabled, friction, p.friction_limp)
        # Sliding, the gears lose friction_moving times that; while the motor brakes the
        # joint (its torque against the motion: the load drives the gears), friction_braking
        # times it again.
        sliding = np.where(tau_now * w < 0.0, p.friction_moving * p.friction_braking,
                           p.friction_moving)
        friction = np.where(w != 0.0, friction * sliding, friction)
        c = damping + p.viscous
        # Semi-implicit: damping and Coulomb friction at the new speed.
        w_star = w + dt / j * (tau_u + ext)
        grip = dt / j * friction
        w_new = np.where(np.abs(w_star) <= grip, 0.0,
                         (w_star - np.sign(w_star) * grip) / (1.0 + dt * c / j))
        self.tau_motor = tau_u - damping * w_new
        self.w = w_new
        self.q = self.q + dt * w_new
        self.t += dt
        return w_new.copy()


@dataclass(frozen=True)
class HoldFigures:
    """How a servo holds a static load, read off its model (see :func:`hold_figures`): it
    settles ``sag * load`` short of the goal, give or take a direction-dependent band of
    ``sag * (friction + friction_load * load)`` (short by more when it approached lifting
    the load, by less when the load helped it there)."""

    sag: float
    """rad per N m of static load."""
    friction: float
    """N m: the band's part that does not grow with the load."""
    friction_load: float
    """N m per N m: the band's growth with the load."""
    p_gain: float


HOLD_LOADS = (0.6, 0.9, 1.2, 1.5, 1.75)
"""Static loads (N m) :func:`hold_figures` holds: the bench's range, 0.2-0.6 of the STS3215's
2.94 N m stall torque."""


def hold_figures(params: ServoParams, p_gain: float | None = None,
                 loads: tuple[float, ...] = HOLD_LOADS) -> HoldFigures:
    """The model's static figures at P register ``p_gain`` (default the factory's): each of
    ``loads`` (N m) held at a goal where it acts in full (a pendulum at 90 deg, link inertia
    0.012 kg m2), approached slowly from 30 deg below (lifting it) and from 30 deg above (the
    load helping); the centre of the two stops against the load is ``sag * load``, half their
    distance the band, both fitted as straight lines in the load (least squares)."""
    d = np.array(loads * 2, dtype=np.float64)
    k = len(loads)
    goal = math.pi / 2
    start = np.concatenate([np.full(k, goal - math.radians(30.0)),
                            np.full(k, goal + math.radians(30.0))])
    p = params.p_gain if p_gain is None else p_gain
    m = ServoModel(params, start, p_gain=p)
    dt = 1.0 / 240.0
    ramp = np.linspace(0.0, 1.0, 480)
    for s in ramp * ramp * (3.0 - 2.0 * ramp):
        m.command(start + (goal - start) * s)
        m.step(dt, -d * np.sin(m.q), 0.012)
    for _ in range(240):
        m.step(dt, -d * np.sin(m.q), 0.012)
    short = goal - m.q  # > 0: below the goal
    centre = 0.5 * (short[:k] + short[k:])
    band = 0.5 * (short[:k] - short[k:])
    load = d[:k]
    sag = float(load @ centre / (load @ load))
    slope, intercept = np.polyfit(load, band, 1)
    return HoldFigures(sag=sag, friction=max(0.0, float(intercept)) / sag,
                       friction_load=max(0.0, float(slope)) / sag, p_gain=float(p))
