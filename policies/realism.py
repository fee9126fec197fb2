"""The reality gap: a seeded model of how a built arm differs from its robot file.

A robot file describes the arm as designed; the arm on the table is not that arm. A
:class:`Realism` holds, per joint and per D-H row, how one particular simulated arm differs,
drawn from a seed within the magnitudes of a named :class:`RealismProfile`:

* **link geometry** (:class:`LinkErrors`): every D-H ``a`` and ``d`` (and the tool row's) off
  by a few tenths of a millimetre to a millimetre. The simulated body is built from
  :meth:`Realism.true_model`, a perturbed copy of the robot model, so the physics (and a
  camera) see a body that forward kinematics on the robot file does not describe.
* **servos** (:class:`ServoErrors`), the one model of an imperfect servo that the mock's
  servo faults also feed (``hil.mock.faults.FaultConfig``):

  - ``zero_offset`` (rad): the encoder reads ``q_true + zero_offset``, the servo drives its
    *reading* to the goal, so the link settles ``zero_offset`` away from where the robot file
    puts it. Nothing on the bus can reveal it.
  - ``sag`` (rad per N m): the position loop is proportional with finite gain, so under a
    static load ``tau`` it settles ``sag * tau`` short (``1 / sag`` is the loop stiffness).
    The encoder sits on the output shaft (STS3215, Dynamixel X), so the reading shows the sag.
  - ``torque_limit`` (N m): where the loop's torque saturates; above it the joint is pulled
    down by its load.
  - ``friction`` (N m, Coulomb, seen by the loop) and ``friction_load`` (N m per N m of
    static load: gear friction grows with the torque the gears carry): the loop stops once
    what is left of its torque cannot beat them, so it stops up to ``(friction +
    friction_load * |load|) * sag`` short of where it is driving, on the side it came from
    (a direction-dependent stop that widens with the load).
  - ``backlash`` (rad, total free play in the gears): the link sits against the gear on the
    side its load pushes it to when the load exceeds ``friction``; otherwise where the last
    motion left it. Either way the encoder on the output sees the link where it is.
  - ``deadband`` (rad): a goal within this of the present reading does not move the servo.
  - ``encoder_noise`` (rad, standard deviation) on every reading, before quantisation to
    the encoder's ticks.

:class:`ServoLoop` is the per-physics-step part of the servo model (sag, friction stop,
backlash, torque limit), shared by the mock robot and the PyBullet environment through
:class:`policies.world.SimWorld`. The encoder side (zero offset, deadband, noise,
quantisation) belongs to whoever reads the joints: the mock's servos in ticks, the PyBullet
environment in radians.

Profiles: ``ideal`` changes nothing (the simulator is the robot file); ``worn`` has the
magnitudes measured on Feetech STS3215 hobby servos and printed arms, each derived and
sourced in ``docs/reality-gap.md``; its position loop is the STS3215 model identified from
bench recordings (:mod:`policies.servo_model`), and the sag, friction band and its growth
that :class:`ServoErrors` records for it are what that model does holding a load
(:func:`policies.servo_model.hold_figures`: per N m of the servo's own torque, not of the
robot file's ``max_effort``). ``worn-x2`` doubles every magnitude: its loop is
:class:`ServoLoop` with the model's sag doubled (so its band too). Per-joint values are drawn uniformly within each range
(signed quantities with a random sign), from ``numpy.random.default_rng(seed)`` in a fixed
order, so a seed names one arm.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from policies.robot import RobotModel
from policies.servo_model import hold_figures, load_servo_params

FloatArray = npt.NDArray[np.float64]

STS3215_TICK = 2.0 * math.pi / 4096.0
"""One step of the STS3215's 12-bit magnetic encoder (rad, 0.088 deg)."""


class RealismError(ValueError):
    """A realism profile or model that cannot be used; the message names the field."""


def _range(value: Any, where: str) -> tuple[float, float]:
    lo, hi = (float(v) for v in value)
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo < 0 or hi < lo:
        raise RealismError(f"realism profile {where}: expected 0 <= low <= high, got {value!r}")
    return lo, hi


@dataclass(frozen=True)
class RealismProfile:
    """Magnitudes of the imperfections of one kind of arm (see the module docstring).

    Signed quantities give the largest magnitude (values are drawn in ``[-m, m]``); the
    others give a ``(low, high)`` range. Units: rad, m, and for ``error_at_torque_limit``
    the position error (rad) the loop needs to produce the joint's full torque (so
    ``sag = error_at_torque_limit / torque_limit``); ``stop_band`` is the largest
    direction-dependent stop (rad) of the loop (so ``friction = stop_band / sag``);
    ``torque_limit`` is a fraction of the robot file's ``max_effort``. ``quantise``: the
    PyBullet environment reads the joints through encoder ticks (the robot file's
    ``ticks_per_rev``), as the mock's servos always do.
    """

    name: str
    zero_offset: float = 0.0
    link_error: float = 0.0
    backlash: tuple[float, float] = (0.0, 0.0)
    error_at_torque_limit: tuple[float, float] = (0.0, 0.0)
    stop_band: tuple[float, float] = (0.0, 0.0)
    torque_limit: tuple[float, float] = (1.0, 1.0)
    deadband: tuple[float, float] = (0.0, 0.0)
    encoder_noise: tuple[float, float] = (0.0, 0.0)
    quantise: bool = False
    servo_model: str | None = None
    """The servo type whose identified model (:mod:`policies.servo_model`, parameters in
    ``policies/servos/<name>.json``) runs the position loops in the simulator; ``None``: the
    loop is :class:`ServoLoop` with the drawn sag, friction, backlash and torque limit."""
    loop_from: str | None = None
    """Without a ``servo_model``: the servo type whose identified model's hold figures
    (sag, friction band and its growth with the load, no free play) set :class:`ServoLoop`,
    the sag times ``loop_scale``, instead of the hand-derived ``error_at_torque_limit``,
    ``stop_band`` and ``backlash``."""
    loop_scale: float = 1.0

    def __post_init__(self) -> None:
        for name in ("zero_offset", "link_error", "loop_scale"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise RealismError(f"realism profile {self.name}.{name} must be >= 0, got {v!r}")
        for f in fields(self):
            if f.name in ("backlash", "error_at_torque_limit", "stop_band", "torque_limit",
                          "deadband", "encoder_noise"):
                object.__setattr__(self, f.name, _range(getattr(self, f.name),
                                                        f"{self.name}.{f.name}"))
        lo, hi = self.torque_limit
        if not 0 < lo <= hi <= 1:
            raise RealismError(f"realism profile {self.name}.torque_limit is a fraction of "
                               f"max_effort in (0, 1], got {self.torque_limit!r}")
        if self.stop_band[1] > 0 and self.error_at_torque_limit[0] <= 0:
            raise RealismError(f"realism profile {self.name}: a stop_band needs a finite loop "
                               "gain (error_at_torque_limit > 0)")


IDEAL = RealismProfile("ideal")

WORN = RealismProfile(
    "worn",
    # Servo zero after calibration by eye: about a degree (docs/reality-gap.md, zero offset).
    zero_offset=math.radians(1.0),
    # Printed or cut links against their CAD lengths: up to a millimetre.
    link_error=1.0e-3,
    # STS3215 free play, measured 0.8-0.9 deg, about 1 deg, 1.3 deg at the output.
    backlash=(math.radians(0.8), math.radians(1.3)),
    # 20-30 counts of error holding 1.04 N m on a 2.9-3.4 N m servo, less the half of the
    # free play that the load also takes up, scaled to full torque.
    error_at_torque_limit=(0.061, 0.121),
    # Bidirectional repeatability +-0.3 mm at a 10 cm lever with the slack taken out: at
    # most 3 mrad; at least the encoder step.
    stop_band=(STS3215_TICK, 3.0e-3),
    # Max_Torque_Limit at its factory 100 % (the bus never lowers it).
    torque_limit=(1.0, 1.0),
    # CW/CCW dead zone registers: 1-2 steps.
    deadband=(STS3215_TICK, 2 * STS3215_TICK),
    # A settled magnetic encoder flickers by one step at most.
    encoder_noise=(0.3 * STS3215_TICK, 0.6 * STS3215_TICK),
    quantise=True,
    # The position loop: the STS3215 model identified from bench recordings
    # (bench/fit_servo.py, docs/reality-gap.md).
    servo_model="sts3215",
)

def scaled(profile: RealismProfile, factor: float, name: str) -> RealismProfile:
    """``profile`` with every magnitude times ``factor`` (zero offsets, link errors, free
    play, sag, friction band, deadband, encoder noise; the torque limit, a rating, stays).
    An identified servo model cannot be scaled: the scaled profile's loop is
    :class:`ServoLoop` with that model's hold figures, the sag times ``factor``
    (:attr:`RealismProfile.loop_from`)."""
    def times(r: tuple[float, float]) -> tuple[float, float]:
        return (r[0] * factor, r[1] * factor)

    return replace(profile, name=name, zero_offset=profile.zero_offset * factor,
                   link_error=profile.link_error * factor, backlash=times(profile.backlash),
                   error_at_torque_limit=times(profile.error_at_torque_limit),
                   stop_band=times(profile.stop_band), deadband=times(profile.deadband),
                   encoder_noise=times(profile.encoder_noise), servo_model=None,
                   loop_from=profile.servo_model or profile.loop_from,
                   loop_scale=profile.loop_scale * factor)


WORN_X2 = scaled(WORN, 2.0, "worn-x2")
"""``worn`` with every magnitude doubled: an arm worse than any the measurements describe (its
loop :class:`ServoLoop` with the STS3215 model's hold figures, the sag doubled; not the servo
model itself)."""

PROFILES: dict[str, RealismProfile] = {p.name: p for p in (IDEAL, WORN, WORN_X2)}
"""The named profiles: ``ideal`` (the robot file exactly), ``worn`` (a real hobby arm) and
``worn-x2`` (its magnitudes doubled)."""


def _tuple(values: npt.ArrayLike) -> tuple[float, ...]:
    return tuple(float(v) for v in np.asarray(values, dtype=np.float64).ravel())


@dataclass(frozen=True)
class ServoErrors:
    """Per-joint imperfections of the servos, each ``(n,)`` in SI units (module docstring)."""

    zero_offset: tuple[float, ...]
    backlash: tuple[float, ...]
    sag: tuple[float, ...]
    friction: tuple[float, ...]
    torque_limit: tuple[float, ...]
    deadband: tuple[float, ...]
    encoder_noise: tuple[float, ...]
    friction_load: tuple[float, ...] = ()
    """N m of friction per N m of static load (empty: none on any joint)."""

    def __post_init__(self) -> None:
        n = len(self.zero_offset)
        if not self.friction_load:
            object.__setattr__(self, "friction_load", (0.0,) * n)
        for f in fields(self):
            value = _tuple(getattr(self, f.name))
            object.__setattr__(self, f.name, value)
            if len(value) != n:
                raise RealismError(f"servo errors: {f.name} has {len(value)} values, "
                                   f"zero_offset {n}")
            if not all(math.isfinite(v) for v in value):
                raise RealismError(f"servo errors: {f.name} must be finite, got {value}")
            if f.name != "zero_offset" and any(v < 0 for v in value):
                raise RealismError(f"servo errors: {f.name} must be >= 0, got {value}")

    @classmethod
    def from_arrays(cls, **values: npt.ArrayLike) -> ServoErrors:
        """From per-joint arrays (any array-like), one keyword per field."""
        return cls(**{k: _tuple(v) for k, v in values.items()})

    @classmethod
    def none(cls, model: RobotModel) -> ServoErrors:
        """Servos as the robot file says: no errors, the full ``max_effort``."""
        z = (0.0,) * model.n_joints
        return cls(z, z, z, z, tuple(j.max_effort for j in model.joints), z, z)

    @property
    def n(self) -> int:
        return len(self.zero_offset)

    def array(self, name: str) -> FloatArray:
        """One field as a ``(n,)`` float array."""
        return np.array(getattr(self, name), dtype=np.float64)

    def loop_is_ideal(self, model: RobotModel) -> bool:
        """Whether the position loop is the simulator's stiff motor (no sag, friction,
        backlash, and the full torque of the robot file)."""
        return (not any(self.backlash) and not any(self.sag) and not any(self.friction)
                and not any(self.friction_load)
                and self.torque_limit == tuple(j.max_effort for j in model.joints))

    def combined(self, other: ServoErrors) -> ServoErrors:
        """Both sets of errors on one servo: offsets, free play, compliances and friction
        add (they act in series), the lower torque limit and the wider deadband hold,
        independent noises add in quadrature."""
        if other.n != self.n:
            raise RealismError(f"servo errors for {other.n} joints cannot combine with {self.n}")
        a, b = self, other
        return ServoErrors.from_arrays(
            zero_offset=a.array("zero_offset") + b.array("zero_offset"),
            backlash=a.array("backlash") + b.array("backlash"),
            sag=a.array("sag") + b.array("sag"),
            friction=a.array("friction") + b.array("friction"),
            friction_load=a.array("friction_load") + b.array("friction_load"),
            torque_limit=np.minimum(a.array("torque_limit"), b.array("torque_limit")),
            deadband=np.maximum(a.array("deadband"), b.array("deadband")),
            encoder_noise=np.hypot(a.array("encoder_noise"), b.array("encoder_noise")),
        )


@dataclass(frozen=True)
class LinkErrors:
    """Errors of the D-H lengths ``a`` and offsets ``d`` (m), one per joint row plus the
    tool row, ``(n + 1,)`` each: true value = robot file value + error."""

    a: tuple[float, ...]
    d: tuple[float, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "a", _tuple(self.a))
        object.__setattr__(self, "d", _tuple(self.d))
        if len(self.a) != len(self.d):
            raise RealismError(f"link errors: a has {len(self.a)} rows, d {len(self.d)}")

    @classmethod
    def none(cls, model: RobotModel) -> LinkErrors:
        z = (0.0,) * (model.n_joints + 1)
        return cls(z, z)

    @property
    def is_ideal(self) -> bool:
        return not any(self.a) and not any(self.d)


@dataclass(frozen=True)
class Realism:
    """One simulated arm's departures from its robot file: a profile drawn with a seed."""

    profile: str
    seed: int
    servos: ServoErrors
    links: LinkErrors
    quantise: bool = False
    servo_model: str | None = None
    """The servo type whose identified model runs the position loops (see
    :attr:`RealismProfile.servo_model`); ``None``: :class:`ServoLoop`."""

    @classmethod
    def ideal(cls, model: RobotModel) -> Realism:
        """No departures: the simulator is the robot file."""
        return cls("ideal", 0, ServoErrors.none(model), LinkErrors.none(model), False)

    @classmethod
    def draw(cls, model: RobotModel, profile: str | RealismProfile = "worn",
             seed: int = 0) -> Realism:
        """Per-joint values within ``profile``'s magnitudes, drawn from ``seed``."""
        prof = PROFILES.get(profile) if isinstance(profile, str) else profile
        if prof is None:
            raise RealismError(f"unknown realism profile {profile!r}; known: {sorted(PROFILES)}")
        n = model.n_joints
        rng = np.random.default_rng(seed)
        effort = np.array([j.max_effort for j in model.joints], dtype=np.float64)

        def within(lo_hi: tuple[float, float], count: int = n) -> FloatArray:
            return rng.uniform(lo_hi[0], lo_hi[1], count)

        # A fixed order of draws: the same seed gives the same arm under any profile shape.
        zero = rng.uniform(-prof.zero_offset, prof.zero_offset, n)
        backlash = within(prof.backlash)
        e_limit = within(prof.error_at_torque_limit)
        band = within(prof.stop_band)
        limit = within(prof.torque_limit) * effort
        deadband = within(prof.deadband)
        noise = within(prof.encoder_noise)
        da = rng.uniform(-prof.link_error, prof.link_error, n + 1)
        dd = rng.uniform(-prof.link_error, prof.link_error, n + 1)
        sag = e_limit / limit
        friction = np.divide(band, sag, out=np.zeros(n), where=sag > 0)
        friction_load = np.zeros(n)
        loop_from = prof.servo_model or prof.loop_from
        if loop_from is not None:
            # The loop is (or is set from) the identified servo model: what it does, not the
            # draws (drawn all the same, so that a seed names the same links, offsets and
            # encoders).
            sag, friction, friction_load, backlash = _model_loop(loop_from, n)
            sag = sag * (1.0 if prof.servo_model else prof.loop_scale)
        servos = ServoErrors.from_arrays(
            zero_offset=zero, backlash=backlash, sag=sag, friction=friction, torque_limit=limit,
            deadband=deadband, encoder_noise=noise, friction_load=friction_load)
        return cls(prof.name, int(seed), servos, LinkErrors(_tuple(da), _tuple(dd)),
                   prof.quantise, prof.servo_model)

    @property
    def is_ideal(self) -> bool:
        return (self.links.is_ideal and not any(self.servos.zero_offset)
                and not any(self.servos.deadband) and not any(self.servos.encoder_noise)
                and not any(self.servos.backlash) and not any(self.servos.sag)
                and not any(self.servos.friction) and not any(self.servos.friction_load)
                and not self.quantise
                and self.servo_model is None)

    PARTS = ("zero_offset", "links", "loop", "backlash", "deadband", "encoder")
    """The separable parts of a realism, for :meth:`only`: ``loop`` is the position loop
    (sag, friction, torque limit), ``encoder`` its noise and quantisation."""

    def only(self, *parts: str) -> Realism:
        """This arm with only the named :attr:`PARTS` of its departures kept (the others as
        the robot file says), to see what each costs alone. The torque limit stays as drawn
        (it is the servo's rating); friction stays with the loop or the backlash (it decides
        on which side of its play a lightly loaded gear rests); the servo model stays with
        the loop."""
        unknown = sorted(set(parts) - set(self.PARTS))
        if unknown:
            raise RealismError(f"unknown realism part(s) {unknown}; known: {list(self.PARTS)}")
        s, n = self.servos, self.servos.n
        zero = (0.0,) * n
        keep = set(parts)
        servos = ServoErrors(
            zero_offset=s.zero_offset if "zero_offset" in keep else zero,
            backlash=s.backlash if "backlash" in keep else zero,
            sag=s.sag if "loop" in keep else zero,
            friction=s.friction if keep & {"loop", "backlash"} else zero,
            friction_load=s.friction_load if keep & {"loop", "backlash"} else zero,
            torque_limit=s.torque_limit,
            deadband=s.deadband if "deadband" in keep else zero,
            encoder_noise=s.encoder_noise if "encoder" in keep else zero)
        links = self.links if "links" in keep else LinkErrors((0.0,) * len(self.links.a),
                                                              (0.0,) * len(self.links.d))
        return replace(self, servos=servos, links=links, quantise=self.quantise and "encoder" in keep,
                       servo_model=self.servo_model if "loop" in keep else None)

    def with_servos(self, servos: ServoErrors | None = None, **changes: Any) -> Realism:
        """This arm with other servo errors (``servos``, or single fields replaced by
        ``changes``; values per joint)."""
        base = servos or self.servos
        return replace(self, servos=replace(base, **changes) if changes else base)

    def true_model(self, model: RobotModel) -> RobotModel:
        """The arm as built: ``model`` with the link errors added to its D-H rows. Its
        ``source`` says so and its ``sha256`` is empty (it is no robot file)."""
        n = model.n_joints
        if len(self.links.a) != n + 1 or self.servos.n != n:
            raise RealismError(f"realism drawn for {self.servos.n} joints cannot describe "
                               f"{model.name} ({n} joints)")
        if self.links.is_ideal:
            return model
        return replace(model.with_link_errors(self.links.a, self.links.d),
                       source=f"{model.source} as built (realism {self.profile}, seed {self.seed})",
                       sha256="")

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: profile, seed, and every per-joint value (SI units)."""
        out = asdict(self)
        out["servos"] = {k: list(v) for k, v in out["servos"].items()}
        out["links"] = {k: list(v) for k, v in out["links"].items()}
        return out


@functools.lru_cache(maxsize=8)
def _hold(servo: str) -> tuple[float, float, float]:
    h = hold_figures(load_servo_params(servo))
    return h.sag, h.friction, h.friction_load


def _model_loop(servo: str, n: int) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Sag, friction, friction growth and backlash ``(n,)`` each, as a servo model holds a
    static load at its factory P register (:func:`policies.servo_model.hold_figures`: loads
    of the servo's own torque range, so the sag is per N m of what the servo carries, not a
    share of the robot file's ``max_effort``), and no free play (its encoder is on the output
    shaft, so the reading shows the link). The torque limit stays the drawn share of the
    robot file's ``max_effort``: with a servo model it is the share of the duty the loop may
    use."""
    sag, friction, friction_load = _hold(servo)
    return np.full(n, sag), np.full(n, friction), np.full(n, friction_load), np.zeros(n)


def resolve_realism(model: RobotModel, realism: Realism | str | None,
                    seed: int = 0) -> Realism:
    """``realism`` as a :class:`Realism` for ``model``: ``None`` is ``ideal``, a profile name
    is drawn with ``seed``, a :class:`Realism` is checked against the model's joint count."""
    if realism is None:
        return Realism.ideal(model)
    if isinstance(realism, str):
        return Realism.ideal(model) if realism == "ideal" else Realism.draw(model, realism, seed)
    if realism.servos.n != model.n_joints or len(realism.links.a) != model.n_joints + 1:
        raise RealismError(f"realism drawn for {realism.servos.n} joints cannot describe "
                           f"{model.name} ({model.n_joints} joints)")
    return realism


def apply_deadband(goal: npt.ArrayLike, present: npt.ArrayLike,
                   deadband: npt.ArrayLike) -> FloatArray:
    """Goals ``(n,)`` (rad) after each servo's deadband: a goal within ``deadband`` of the
    ``present`` reading is replaced by the reading (the servo does not move)."""
    g = np.asarray(goal, dtype=np.float64)
    p = np.asarray(present, dtype=np.float64)
    out: FloatArray = np.where(np.abs(g - p) <= np.asarray(deadband, dtype=np.float64), p, g)
    return out


_LOAD_EPS = 1e-9
"""N m: loads below this are rounding, not a load (see :class:`ServoLoop`)."""


class ServoLoop:
    """The position loops of the servos, one physics step at a time (module docstring).

    :meth:`link_targets` turns the goals (rad, in the true joint frame) and the static load
    on each joint (N m, gravity at the present pose) into the angles the simulator's stiff
    joint motors should hold. State: where each loop stopped (``rest``, the friction stop)
    and where each link sits in its gear play (``link``).
    """

    def __init__(self, servos: ServoErrors, q0: npt.ArrayLike) -> None:
        self.servos = servos
        self._sag = servos.array("sag")
        self._friction = servos.array("friction")
        self._friction_load = servos.array("friction_load")
        self._band = self._friction * self._sag
        self._band_load = self._friction_load * self._sag
        # A load must beat friction to pick the gear's flank; a frictionless gear needs a load
        # above the inverse dynamics' rounding (a vertical axis carries 1e-16 N m or so).
        self._hold = np.maximum(self._friction, _LOAD_EPS)
        self._half_play = servos.array("backlash") / 2.0
        self.rest = np.array(q0, dtype=np.float64)
        self.link = self.rest.copy()

    def reset(self, q: npt.ArrayLike) -> None:
        """At rest at ``q`` (rad): a teleported arm, its gears centred."""
        self.rest = np.array(q, dtype=np.float64)
        self.link = self.rest.copy()

    def link_targets(self, goal: npt.ArrayLike, load: npt.ArrayLike) -> FloatArray:
        """Angles ``(n,)`` (rad) the links settle at for ``goal`` ``(n,)`` under ``load``
        ``(n,)`` (N m, the torque the servo must supply to hold the link still)."""
        g = np.asarray(goal, dtype=np.float64)
        tau = np.asarray(load, dtype=np.float64)
        # Proportional loop: it settles sag * load short of the goal...
        centre = g - self._sag * tau
        # ...and stops as soon as friction holds it, on the side it came from (the gears'
        # friction grows with the load they carry).
        band = self._band + self._band_load * np.abs(tau)
        self.rest = np.clip(self.rest, centre - band, centre + band)
        # Gear play: a load that beats friction holds the link on its side of the gap (a
        # motor pushing up, tau > 0, carries the link on the gear's low flank); a smaller
        # one leaves it where the last motion pushed it.
        hp = self._half_play
        played = np.clip(self.link, self.rest - hp, self.rest + hp)
        self.link = np.where(tau > self._hold, self.rest - hp,
                             np.where(tau < -self._hold, self.rest + hp, played))
        return self.link.copy()
