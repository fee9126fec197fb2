"""A bus servo as its firmware drives it: one joint per servo, stepped at the physics rate.

The form follows what recordings of a real STS3215 on a pendulum bench show (kscalelabs/sysid,
fitted by ``bench/fit_servo.py``, figures in ``docs/reality-gap.md``):

* **position loop in firmware units.** The firmware reads its encoder in ticks and drives the
  motor with a PWM duty ``u = gain * (P * e + D * de + I * sum e)``, ``e`` the goal minus the
  reading in ticks, clipped to the torque limit. On the bench the position error times ``P``
  is constant under a given load (P 4-32): the motor torque is proportional to ``P * e`` until
  the duty saturates. Within ``deadband_ticks`` of the goal the duty is zero (the firmware's
  dead zone: the zero-load stop is a tick or so from the goal). The bench ran D = I = 0, so
  the D and I terms use the same gain per unit with the error change per millisecond and the
  error sum over milliseconds: an assumed form, not identified.
* **torque-speed curve.** A DC motor behind an H-bridge: ``tau = stall_torque * (u - b * w /
  no_load_speed)`` with ``b = brake + (1 - brake) * |u|``: at full duty the line from stall to
  the no-load speed (peak speeds on the bench are set by this curve and the load, not by a
  firmware cap); at low duty only the ``brake`` share of the back-EMF damping (a bridge that
  coasts between pulses damps less). The torque follows the loop's duty with a first-order
  lag (``duty_lag_s``: the current's build-up and the firmware's filtering, lumped); a lag
  inside the loop is what makes a stiff loop overshoot.
* **reflected inertia** (``armature``, kg m2, at the output) added to the link's own.
* **friction** (Coulomb, at the output): ``friction_on + friction_load * |tau_motor|`` while
  torque is on (gear friction grows with the torque it transmits: the error approaching
  against gravity is several times the one approaching with it), ``friction_limp`` when torque
  is off (the motor then coasts), and ``viscous`` always. A sliding joint feels
  ``friction_moving`` times the Coulomb friction that holds a joint at rest (stiction: the
  steps overshoot although the stops are wide), and ``friction_braking`` times that again
  while the motor brakes it (gears driven back by the load lose less).
* **goal write to motion**: a goal (or a torque switch) takes effect ``delay_s`` after it was
  written (the bus, the firmware's loop period and the time the motor needs to build current,
  lumped).

Overshoot at high P is no separate effect: the stiff loop, the inertia and a damping that only
the back-EMF provides ring on a step (about 2-4 deg on a 90 deg step at P 32, none at P 16).

State per joint: angle ``q`` (rad), speed ``w`` (rad/s), the goal in effect, the error sum.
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


class ServoModelError(ValueError):
    """A servo parameter file or value that cannot be used; the message names the field."""


@dataclass(frozen=True)
class ServoParams:
    """Parameters of one servo type (SI units at the output shaft; see the module docstring).

    ``duty_per_p_tick``: PWM duty (1 = full) per unit of the P register per tick of error.
    ``stall_torque`` (N m) at ``supply_v``; ``no_load_speed`` (rad/s) at ``supply_v``;
    ``armature`` (kg m2); ``friction_on``, ``friction_limp`` (N m); ``friction_load`` (N m per
    N m of motor torque); ``viscous`` (N m s/rad); ``delay_s`` (s); ``deadband_ticks``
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
    delay_s: float
    deadband_ticks: float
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
        for name in ("ticks_per_rev", "stall_torque", "no_load_speed", "duty_per_p_tick"):
            if getattr(self, name) <= 0:
                raise ServoModelError(f"servo {self.name}.{name} must be > 0")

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
        """Where the loop drives now: the goal, or on its way there at :attr:`speed_limit`."""
        self.speed_limit: FloatArray = np.full(n, np.inf)
        """The goal-speed register (rad/s, ``inf``: none): the firmware moves its set point
        towards the goal at this speed (acceleration not modelled)."""
        self.enabled = np.ones(n, dtype=bool)
        self.tau_motor: FloatArray = np.zeros(n)
        self._e_prev: FloatArray | None = None
        self._e_sum: FloatArray = np.zeros(n)
        self._u: FloatArray = np.zeros(n)
        # Writes in flight: (time they take effect, goals, torque states).
        self._pending: deque[tuple[float, FloatArray, npt.NDArray[np.bool_]]] = deque()
        self._last_goal = self.goal.copy()
        self._last_enabled = self.enabled.copy()
        self._damping = params.stall_torque / params.no_load_speed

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

    def command(self, goal: npt.ArrayLike | None = None,
                enabled: npt.ArrayLike | None = None) -> None:
        """Write goals ``(n,)`` (rad) and/or torque states ``(n,)`` now; they take effect
        ``params.delay_s`` later. ``None`` keeps the last written value."""
        if goal is not None:
            self._last_goal = np.array(goal, dtype=np.float64).ravel()
        if enabled is not None:
            self._last_enabled = np.array(enabled, dtype=bool).ravel()
        self._pending.append((self.t + self.params.delay_s - 1e-9, self._last_goal.copy(),
                              self._last_enabled.copy()))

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
        while self._pending and self._pending[0][0] <= self.t:
            _, self.goal, self.enabled = self._pending.popleft()
        enabled = self.enabled
        all_on = bool(enabled.all())
        # A limp servo's set point follows the joint; a speed limit moves it at that speed.
        # (The common case, every servo on and no limit, skips the arithmetic: same result.)
        if all_on and not np.isfinite(self.speed_limit).any():
            self.setpoint = self.goal
        else:
            step = self.speed_limit * dt
            self.setpoint = np.where(enabled, np.minimum(np.maximum(
                self.goal, self.setpoint - step), self.setpoint + step), self.q)
        tick = p.tick
        # The firmware's view: whole ticks of error.
        e = np.rint(self.setpoint / tick) - np.rint(self.q / tick)
        e[np.abs(e) <= p.deadband_ticks] = 0.0
        drive = self.p_gain * e
        if self.d_gain.any() or self.i_gain.any():
            if self._e_prev is None:
                self._e_prev = e
            de = (e - self._e_prev) * (FIRMWARE_MS / dt)
            self._e_sum = np.where(enabled, self._e_sum + e * (dt / FIRMWARE_MS), 0.0)
            drive = drive + self.d_gain * de + self.i_gain * self._e_sum * 1e-3
        self._e_prev = e
        u = np.minimum(np.maximum(p.duty_per_p_tick * drive, -self.torque_limit),
                       self.torque_limit)
        if not all_on:
            u = np.where(enabled, u, 0.0)
        self._u = self._u + (u - self._u) * (dt / (p.duty_lag_s + dt))
        u = self._u
        tau_u = p.stall_torque * u
        damping = self._damping * (p.brake + (1.0 - p.brake) * np.abs(u))
        if not all_on:
            damping = damping * enabled
        w = self.w
        # Friction from the torque the gears carry (the motor's, back-EMF included).
        tau_now = tau_u - damping * w
        friction = p.friction_on + p.friction_load * np.abs(tau_now)
        if not all_on:
            friction = np.where(enabled, friction, p.friction_limp)
        # Sliding, the gears lose friction_moving times that; while the motor brakes the
        # joint (its torque against the motion: the load drives the gears), friction_braking
        # times it again.
        sliding = np.where(tau_now * w < 0.0, p.friction_moving * p.friction_braking,
                           p.friction_moving)
        friction = np.where(w != 0.0, friction * sliding, friction)
        j = p.armature + np.asarray(inertia, dtype=np.float64)
        c = damping + p.viscous
        # Semi-implicit: damping and Coulomb friction at the new speed.
        w_star = w + dt / j * (tau_u + np.asarray(tau_ext, dtype=np.float64))
        grip = dt / j * friction
        w_new = np.where(np.abs(w_star) <= grip, 0.0,
                         (w_star - np.sign(w_star) * grip) / (1.0 + dt * c / j))
        self.tau_motor = tau_u - damping * w_new
        self.w = w_new
        self.q = self.q + dt * w_new
        self.t += dt
        return w_new.copy()
