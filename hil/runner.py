"""The on-robot policy runner: an exported reach policy driving a servo bus, safe by default.

Lifecycle (as ros2_control's hardware lifecycle): :meth:`PolicyRunner.connect` reads the arm
with torque still off and refuses a pose outside the limits; :meth:`PolicyRunner.enable` reads
again, writes the encoder reading itself as the goal and only then turns torque on, so nothing
jumps (whatever the servo map says), then ramps a pose outside the filter's margined limits
inside them at the filter's speed; :meth:`PolicyRunner.run_episode` runs one reach episode;
:meth:`PolicyRunner.go_home` ramps home; :meth:`PolicyRunner.close` disables as configured.
:func:`run_lifecycle` does all of it with the safe-stop guarantee below.

One episode: the target ``p_g`` comes from the camera (the block located in the latest fresh
frame, turned into a pose by the robot's target rule) or is given; it is refused if it lies
outside the workspace or no joint configuration reaches it within the policy's ``eps``. Then,
per MDP step: read the joints (one sync read), ``p_e`` by forward kinematics, the observation
``[q, p_e, p_g]``, one policy inference (absolute joint targets), and servo ticks at the fixed
loop rate: each tick reads the joints, passes the policy's target through the
:class:`~hil.safety.SafetyFilter` (which ramps toward it within the step and speed limits) and
writes the result. The step ends when the joints have settled as the policy's
:class:`~policies.task.StepSemantics` say (the criterion the PyBullet environment used), so an
MDP step on the robot matches one in training. Reward and success (``d < eps``) are the task's.

Settling with quantised encoders: a velocity from two successive reads is too noisy (one
tick of a 4096-tick encoder in 10 ms reads as 0.15 rad/s against a threshold of 0.02 rad/s),
so the runner calls the joints settled when, over the last ``settle_window`` seconds, no joint
moved more than ``settle_velocity * window`` or two encoder ticks, whichever is larger, or (for
encoders that flicker by more than that) when the mean readings of the older and the newer half
of the window differ by no more than ``settle_velocity * window / 2`` plus one tick.

The camera as a sensor (``observe_in="thread"``, the default): a :class:`hil.tracker.ToolTracker`
locates the tool marker and the block in every frame the camera delivers, on its own thread,
and publishes the newest result with its frame's time (:meth:`PolicyRunner.newest_observation`
gives it with its age); the loop only reads that slot. The episode's target is the tracker's
block on a frame captured after the target was asked for.

Seeing the tool: with an ``observer`` (the tool marker, :class:`calibration.marker.ToolObserver`)
and a camera, the runner looks at the tool once the episode's first reading is in and after
every MDP step has ended: it asks for a frame captured after that moment and keeps ticking,
holding the arm where it is (the rows keep the step's action), until the frame arrives or
``observe_timeout`` has passed; the tick that gets it locates the marker in its camera phase
(so ``t_camera`` is the cost), searching near where the forward kinematics of that tick's
reading puts it, and records the observed tool pose (``p_obs``, orientation ``NaN`` when only
the position is known) and its reprojection error (``obs_err_px``) beside ``p_e``. A marker not
seen is null, never a pose. That tick ends the step.

Judging (``judge``): ``"fk"`` (the paper, and the default) computes the step's distance,
reward and success from the forward kinematics of the readings; ``"camera"`` from the observed
tool (with the orientation of the forward kinematics where the marker gave the position only).
A step with no observation under ``"camera"`` cannot succeed; its distance and reward fall
back to the forward kinematics, and it is counted in the episode's ``unobserved_steps``. Both
poses are recorded whichever judges.

Tracking: after every read the measured joints are compared with the range of commands sent
over the last ``tracking_lag_s`` (:meth:`PolicyRunner.tracking_error`); a joint outside it by
more than ``tracking_error_rad`` for ``tracking_timeout_s`` on the runner's clock has stalled.

Safe stop: ``max_bus_failures`` consecutive failed bus calls (:data:`BUS_FAILURES`) of one
operation, anywhere from connect to close, a closed or vanished port, a servo reporting
over-temperature / under-voltage / overload (or a configured temperature / voltage threshold),
a non-finite policy output, ``max_rejections`` consecutive commands refused by the safety
filter, a stalled joint, a camera that fails, or a :class:`StopRequest` (SIGINT/SIGTERM through
:func:`stop_on_signals`) raise :class:`SafeStop` after the configured action (``hold``: write
the measured pose as the goal, torque stays on; ``torque_off``). The cause is logged, stored in
the episode file and in ``run.json``; the episode in progress is closed as ``stopped`` so its
rows are on disk. A programming error (:data:`PROGRAMMING_ERRORS`) propagates, after a
best-effort safe stop.
"""

from __future__ import annotations

import collections
import contextlib
import functools
import logging
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import asdict, dataclass, field
from types import FrameType
from typing import Any, ClassVar, Literal, NoReturn, Protocol

import numpy as np
import numpy.typing as npt

from firmware_protocol.errors import ProtocolError
from hil.bus.config import BusStats
from hil.bus.core import ServoHealth
from hil.bus.profiles import hazard_names
from hil.camera import Camera, CameraError, Frame, StaleFrameError
from hil.errors import PortClosedError, ServoBusError, ServoStatusError
from hil.fields import Choice, Number, Numbers, Rule, check_fields
from hil.joint_map import JointMap
from hil.recorder import RunRecorder
from hil.safety import Flag, SafetyConfig, SafetyError, SafetyFilter, check_measured_pose
from hil.timing import Clock, PhaseTimer, RateScheduler, Sleep
from hil.tracker import ProcessTracker, ToolTracker, Tracked
from policies.closed_loop import CORRECTIONS, CameraOffset, Correction, correct, measured_pose
from policies.episodes import STATUS_COMPLETE, STATUS_STOPPED
from policies.ik import solve_ik
from policies.kinematics import FloatArray
from policies.robot import RobotModel
from policies.targets import target_pose_for_block
from policies.task import ReachTask, StepSemantics, TaskConfig

log = logging.getLogger("hil.runner")


BUS_FAILURES: tuple[type[Exception], ...] = (ServoBusError, ProtocolError, ValueError)
"""Exceptions a bus call may raise that count as a *bus failure*: the typed errors of the bus
(:class:`hil.errors.ServoBusError`) and, defensively, those a malformed reply can raise while it
is decoded (:class:`firmware_protocol.errors.ProtocolError`, whose ``EncodeError`` and
``DecodeError`` are ``ValueError``s, and any other ``ValueError``). The runner validates what
it hands the bus (finite, right shape), so a ``ValueError`` from inside a bus call comes from
the bytes on the wire, not from the runner. Each is counted; ``max_bus_failures`` in a row of
one operation are a safe stop."""

PROGRAMMING_ERRORS: tuple[type[BaseException], ...] = (
    TypeError, AttributeError, AssertionError, NameError, LookupError, NotImplementedError)
"""Exceptions that mean a bug in our code, wherever they come from: they propagate (a
traceback) after a best-effort safe stop. Any other exception from a bus call (an ``OSError``,
``termios.error`` when an adapter vanishes) means the port is gone: a safe stop at once."""


class RunnerError(Exception):
    """The runner cannot start or go on (torque refused, nothing to locate, ...)."""


class TargetRefused(RunnerError):
    """A target pose is outside the workspace or unreachable; the message says which."""


class SafeStop(RunnerError):
    """The loop was stopped for safety; ``cause`` says why, ``action`` what was done."""

    def __init__(self, cause: str, action: str = "") -> None:
        super().__init__(cause if not action else f"{cause} (safe stop: {action})")
        self.cause = cause
        self.action = action
        #: The stopped episode's result, when the stop happened inside an episode.
        self.result: EpisodeResult | None = None


class Policy(Protocol):
    """What the runner uses of a policy (:class:`policies.onnx_policy.OnnxPolicy`)."""

    def act(self, obs: npt.ArrayLike) -> FloatArray:
        """Absolute joint targets ``(n,)`` rad for one observation (``policies.task`` layout)."""
        ...

    @property
    def step(self) -> StepSemantics:
        """When one MDP step is over (the settle criterion the policy was validated with)."""
        ...

    @property
    def task_config(self) -> TaskConfig:
        """The reach task the policy was trained on (``eps``, ``T1``, reward weights)."""
        ...


class Bus(Protocol):
    """What the runner uses of a servo bus (:class:`hil.bus.ServoBus`)."""

    @property
    def joint_map(self) -> JointMap:
        """Ticks <-> radians of the servos on this bus (its ``servos`` give the encoder step)."""
        ...

    @property
    def stats(self) -> BusStats:
        """Transaction and fault counters, for the run summary."""
        ...

    def read_ticks(self) -> npt.NDArray[np.int64]:
        """Present positions ``(n,)`` ticks, robot joint order."""
        ...

    def write_ticks(self, ticks: npt.ArrayLike) -> None:
        """Goal positions ``(n,)`` ticks, unconverted (the torque-on hold goal, the ramp into
        the limits, the safe-stop hold)."""
        ...

    def write_joint_positions(self, q_rad: npt.ArrayLike) -> None:
        """Goal joint angles ``(n,)`` rad (every filtered command)."""
        ...

    def set_torque(self, enabled: bool) -> None:
        """Torque on for the joints' servos, or off for every servo (the held ones too)."""
        ...

    def hold(self) -> None:
        """The servos the reach does not move (a gripper) to their set angles, torque on."""
        ...

    def read_health(self) -> Mapping[int, ServoHealth]:
        """Voltage, temperature and error flags by servo id."""
        ...


class Detection(Protocol):
    """What a locator returns (:class:`calibration.localize.BlockDetection`): whether one
    block was found (else ``reason`` says why), its centre ``xy`` ``(2,)`` in the base frame
    (m) and ``yaw`` (rad), and a JSON-ready view for the recording."""

    @property
    def found(self) -> bool: ...

    @property
    def xy(self) -> FloatArray: ...

    @property
    def yaw(self) -> float: ...

    @property
    def reason(self) -> str: ...

    def to_dict(self) -> dict[str, Any]: ...


Locator = Callable[[npt.NDArray[np.uint8]], Detection]
"""``locate(image_bgr) -> detection``; see :func:`calibration.localize.locate_block`."""


class Observation(Protocol):
    """What an observer returns (:class:`calibration.marker.ToolObservation`): the observed
    tool pose ``(6,)`` in the base frame (``p_e``'s layout, orientation ``NaN`` when unknown)
    and the reprojection error (RMS px)."""

    @property
    def pose(self) -> FloatArray: ...

    @property
    def err_px(self) -> float: ...


Observer = Callable[[npt.NDArray[np.uint8], FloatArray | None],
                    "tuple[Observation | None, str]"]
"""``observe(image_bgr, T_base_tool_expected (4, 4) | None) -> (observation | None, why)``;
see :class:`calibration.marker.ToolObserver`."""

JUDGES = ("fk", "camera")
OBSERVE_IN = ("thread", "process", "tick")
"""Where the camera's frames are located: beside the loop on a thread, in a process of their
own, or in the control tick (:attr:`RunnerConfig.observe_in`)."""

MAX_BUS_FAILURES = 100
"""Most consecutive failed bus calls of one operation :attr:`RunnerConfig.max_bus_failures` may
allow before a safe stop (``--max-bus-failures`` takes the same range)."""


class StopRequest:
    """A request to stop the loop safely at its next tick, and why (set by a signal handler,
    :func:`stop_on_signals`, or by another thread). Thread-safe; set once, first reason wins."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self._reason = ""
        self._lock = threading.Lock()

    def request(self, reason: str) -> None:
        with self._lock:
            if not self._event.is_set():
                self._reason = reason
                self._event.set()

    def is_set(self) -> bool:
        return self._event.is_set()

    @property
    def reason(self) -> str:
        """Why the stop was requested (``""`` while none was)."""
        return self._reason


@dataclass(frozen=True)
class RunnerConfig:
    """How the runner drives the arm (seconds, radians, metres unless stated).

    ``rate_hz``: servo loop rate. ``max_steps``: MDP steps per episode (``None``: the policy's
    ``T1``). ``safe_stop``: ``"hold"`` or ``"torque_off"``. ``max_bus_failures``: consecutive
    failed bus calls before a safe stop. ``max_rejections``: consecutive commands refused by
    the safety filter before a safe stop. ``health_every``: ticks between health reads (0:
    never). ``max_temperature_c`` / ``min_voltage_v``: extra thresholds on the health read
    (``None``: only the servos' own flags). ``settle_window``: see the module docstring.
    ``max_frame_age``: stale-frame limit for the camera. ``target_margin``: how far outside
    the workspace rectangle a block may be. ``reach_factor``: a target is reachable if inverse
    kinematics gets within ``reach_factor * eps`` of it. ``home_tolerance``: joints within
    this of home end :meth:`PolicyRunner.go_home`. ``home_timeout``: most seconds it may take.
    ``observe_pose``: joint angles (rad) the arm moves to before the camera looks for the
    block, so that the arm does not hide it (it then goes home, where the policy's episodes
    start); ``None`` locates from wherever the arm is.

    Tracking monitor (see :meth:`PolicyRunner._check_tracking`): a joint farther than
    ``tracking_error_rad`` from every command sent to it in the last ``tracking_lag_s`` (the
    servo's response lag), continuously for ``tracking_timeout_s``, is a safe stop: stalled,
    blocked or overloaded. ``tracking_error_rad = None`` switches the monitor off.

    ``judge``: what success and reward are computed from, ``"fk"`` (forward kinematics of the
    readings) or ``"camera"`` (the tool marker); ``observe_timeout``: most seconds (of the
    camera's clock) the runner waits, ticking, for the frame of an observation (see the module
    docstring).

    ``correction``: ``"none"`` sends the policy's command every step; ``"dls"`` closes the loop
    (:mod:`policies.closed_loop`): from the second step on, the last command moved by a
    damped-least-squares step from the measured tool pose (the camera's where it saw the
    tool, else the forward kinematics of the readings) to the goal; judged by the camera, a
    corrected episode then ends on a success where the observed pose lies within ``eps``
    less ``correction_margin`` (m of pose distance, the camera's own error), at its last
    step within ``eps`` (:meth:`policies.closed_loop.Correction.judged_success`).

    ``observe_in``: where the tool marker and the block are located, ``"thread"`` (a
    :class:`hil.tracker.ToolTracker` beside the loop, on every frame the camera delivers:
    the episode's target and each observation are then the tracker's results on a frame
    captured after they were asked for) or ``"tick"`` (the marker in the camera phase of the
    tick that gets the frame, which then overruns; the block in the control thread before
    the episode); ``"process"``: as ``"thread"``, the localization in a child process
    (:class:`hil.tracker.ProcessTracker`, for an observer and locator that can be pickled),
    so that it never holds the loop's interpreter lock. A camera on a simulated clock (:class:`hil.camera.LockstepCamera`) is
    always read as ``"tick"``: in lock-step, a thread beside the loop would see the world at
    a moment set by the machine's speed.
    """

    rate_hz: float = 100.0
    max_steps: int | None = None
    safe_stop: Literal["hold", "torque_off"] = "hold"
    max_bus_failures: int = 5
    max_rejections: int = 25
    health_every: int = 20
    max_temperature_c: float | None = 70.0
    min_voltage_v: float | None = None
    settle_window: float = 0.1
    max_frame_age: float = 0.5
    target_margin: float = 0.01
    reach_factor: float = 0.8
    home_tolerance: float = math.radians(2.0)
    home_timeout: float = 10.0
    observe_pose: tuple[float, ...] | None = None
    tracking_error_rad: float | None = 0.1
    tracking_timeout_s: float = 0.5
    tracking_lag_s: float = 0.1
    judge: Literal["fk", "camera"] = "fk"
    observe_timeout: float = 1.0
    correction: Literal["none", "dls"] = "none"
    correction_margin: float = 0.002
    observe_in: Literal["thread", "process", "tick"] = "thread"

    # Every number within a stated range: a limit past its end is no limit (a million bus
    # failures, an hour to go home) and a run configured so would never stop on its own.
    FIELD_RULES: ClassVar[dict[str, Rule]] = {
        "rate_hz": Number(ge=1, le=1000),
        "max_steps": Number(ge=1, le=100_000, integer=True, optional=True),
        "safe_stop": Choice(("hold", "torque_off")),
        "max_bus_failures": Number(ge=1, le=MAX_BUS_FAILURES, integer=True),
        "max_rejections": Number(ge=1, le=10_000, integer=True),
        "health_every": Number(ge=0, le=100_000, integer=True),
        "max_temperature_c": Number(ge=0, le=150, optional=True),
        "min_voltage_v": Number(ge=0, le=50, optional=True),
        "settle_window": Number(gt=0, le=10),
        "max_frame_age": Number(gt=0, le=60),
        "target_margin": Number(ge=0, le=1),
        "reach_factor": Number(gt=0, le=10),
        "home_tolerance": Number(gt=0, le=math.pi),
        "home_timeout": Number(gt=0, le=600),
        "observe_pose": Numbers(optional=True),
        "tracking_error_rad": Number(gt=0, le=math.pi, optional=True),
        "tracking_timeout_s": Number(gt=0, le=60),
        "tracking_lag_s": Number(ge=0, le=10),
        "judge": Choice(JUDGES),
        "observe_timeout": Number(gt=0, le=60),
        "correction": Choice(CORRECTIONS),
        "correction_margin": Number(ge=0, le=0.01),
        "observe_in": Choice(OBSERVE_IN),
    }

    def __post_init__(self) -> None:
        check_fields(self, self.FIELD_RULES)


@dataclass
class EpisodeResult:
    """Outcome of one episode; errors are measured by FK from the final joint reading."""

    index: int
    status: str
    success: bool
    steps: int
    ticks: int
    distance: float
    pos_error: float
    rot_error: float
    target: list[float]
    final_q: list[float]
    duration_s: float
    faults: dict[str, int] = field(default_factory=dict)
    stop_cause: str | None = None
    detection: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@contextlib.contextmanager
def stop_on_signals(stop: StopRequest,
                    signals: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)) -> Iterator[None]:
    """Turn SIGINT/SIGTERM into ``stop.request("SIGTERM received")`` while the block runs (main
    thread only), so the loop stops safely at its next tick instead of dying mid-transaction."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {}

    def handler(signum: int, frame: FrameType | None) -> None:
        del frame
        stop.request(f"{signal.Signals(signum).name} received")

    for s in signals:
        previous[s] = signal.signal(s, handler)
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _hazard(flags: Any) -> str | None:
    """Names of the hazard bits (the family's, from the servo registry) set in ``flags``."""
    return hazard_names(flags)


class PolicyRunner:
    """Runs ``policy`` on ``bus`` for ``model``; see the module docstring."""

    def __init__(self, bus: Bus, model: RobotModel, policy: Policy, *,
                 config: RunnerConfig | None = None, safety: SafetyConfig | None = None,
                 recorder: RunRecorder | None = None, camera: Camera | None = None,
                 locator: Locator | None = None, task: ReachTask | None = None,
                 clock: Clock | None = None, sleep: Sleep | None = None,
                 stop: StopRequest | None = None, observer: Observer | None = None) -> None:
        # Time runs on the bus transport's clock unless given: wall time on a real port,
        # simulated time on a lock-stepped simservo:// mock, whose arm moves only while the
        # host waits on it (on the wall clock it would look stalled).
        transport = getattr(bus, "transport", None)
        if clock is None:
            clock = getattr(transport, "clock", time.monotonic)
        if sleep is None:
            sleep = getattr(transport, "sleep", time.sleep)
        self.bus = bus
        self.model = model
        self.policy = policy
        self.config = config or RunnerConfig()
        self.dt = 1.0 / self.config.rate_hz
        self.safety = SafetyFilter(model, safety, self.dt)
        self.recorder = recorder
        self.camera = camera
        self.locator = locator
        self.observer = observer
        if self.config.judge == "camera" and (observer is None or camera is None):
            raise RunnerError("judge 'camera' needs a camera and a tool marker (observer) to "
                              "see the tool")
        self.task = task or ReachTask(model, policy.task_config)
        self.step_semantics: StepSemantics = policy.step
        self.max_steps = self.config.max_steps or self.task.config.max_steps
        # A policy whose commands are not attempts at the goal (a probe session's poses)
        # says so, and is never corrected.
        self.correction = Correction(self.config.correction if getattr(
            policy, "correctable", True) else "none", margin=self.config.correction_margin)
        if self.correction.active and self.config.correction_margin >= self.task.config.eps:
            raise RunnerError(f"correction_margin={self.config.correction_margin!r} leaves "
                              f"nothing of the policy's eps={self.task.config.eps!r}")
        #: Corrected steps of the episode in progress, by the pose they followed.
        self.corrections: dict[str, int] = {"camera": 0, "carried": 0, "fk": 0}
        #: The camera's tool pose less the readings' FK at the last observation the
        #: correction would follow, carried to the steps the camera does not see.
        self.camera_offset: CameraOffset | None = None
        self.clock = clock
        self.sleep = sleep
        self.stop = stop or StopRequest()
        # A stop request also cuts short the bus call in progress (no more retries, no more
        # back-off: hil.bus.ServoBus.stop_when), so a failing bus cannot hold the loop past it.
        stop_when = getattr(bus, "stop_when", None)
        if stop_when is not None:
            stop_when(self.stop.is_set)
        self.scheduler = RateScheduler(self.config.rate_hz, clock=clock, sleep=sleep)
        self.phases = PhaseTimer(clock=clock)
        self.t_origin = clock()
        self.q_measured: FloatArray | None = None
        self.ticks_measured: npt.NDArray[np.int64] | None = None
        self.q_command: FloatArray | None = None
        self.enabled = False
        self.faults: dict[str, int] = {}
        self.stops: list[dict[str, Any]] = []
        self.health: dict[int, Any] = {}
        self.last_frame: Frame | None = None
        self.last_detection: dict[str, Any] | None = None
        #: The last observation of the tool (``None``: not seen) and why there was none.
        self.last_observation: Observation | None = None
        self.last_observation_reason = ""
        #: Seconds (camera clock) from the capture of the last observation's frame to the
        #: tick that used it.
        self.last_observation_age = math.nan
        self.observations_tried = 0
        self.tracker: ToolTracker | None = None
        # The camera as a sensor: the tool and the block located on every frame beside the
        # loop. Not for a camera on a simulated clock (LockstepCamera): its frames are taken
        # and located in this thread, so that the simulated moment of each is the clock's
        # alone, not the machine's speed.
        if camera is not None and not camera.synchronous and \
                self.config.observe_in != "tick" and (observer or locator) is not None:
            from policies.kinematics import transform_from_pose

            def expected() -> FloatArray | None:
                q = self.q_measured  # replaced, never changed in place: safe to read here
                return None if q is None else transform_from_pose(self.task.tool_pose(q))

            kind = ProcessTracker if self.config.observe_in == "process" else ToolTracker
            try:
                self.tracker = kind(camera, observer, expected, locator=locator)
            except ValueError as err:
                raise RunnerError(f"observe_in 'process': {err}") from err
        self.observations_seen = 0
        self._unobserved = 0
        self._consecutive_failures: dict[str, int] = {}
        self._consecutive_rejections = 0
        self._error_stopped: BaseException | None = None
        self._tick_in_run = 0
        self._episode_tick0 = 0
        # The encoder step of the servos actually on the bus (an SCS bus adapts the robot
        # file's map to its coarser resolution), for the settle test.
        servos = bus.joint_map.servos
        tick_rad = [2 * math.pi / s.ticks_per_rev for s in servos]
        self._quantum = float(max(tick_rad)) if tick_rad else 0.0
        # Tracking monitor state: commands sent, as (clock time, (n,) rad), over the lag
        # window; per joint the clock time since which it has been off its commands (NaN:
        # on track); the largest tracking error seen (rad), for the summary.
        self._sent: collections.deque[tuple[float, FloatArray]] = collections.deque()
        self._off_since = np.full(model.n_joints, np.nan)
        self.tracking_error_peak = np.zeros(model.n_joints)

    # -- bus access with fault accounting ----------------------------------------------

    def _count(self, kind: str) -> None:
        self.faults[kind] = self.faults.get(kind, 0) + 1

    def _bus_call(self, what: str, fn: Callable[[], Any]) -> tuple[Any, str | None]:
        """Run one bus call; returns ``(result, None)`` or ``(None, fault text)``. Raises
        :class:`SafeStop` (after the safe-stop action) when the fault calls for one."""
        try:
            result = fn()
        except PortClosedError as err:
            self._count("port_closed")
            self.safe_stop_and_raise(f"{what}: port closed ({err})", bus_alive=False)
        except ServoStatusError as err:
            hazard = _hazard(err.flags)
            self._count("status_error")
            if hazard:
                self.safe_stop_and_raise(f"servo {err.servo_id} reports {hazard}")
            return None, self._failure(what, err)
        except BUS_FAILURES as err:
            self._count(type(err).__name__)
            return None, self._failure(what, err)
        except PROGRAMMING_ERRORS:
            raise  # a bug: run_lifecycle / run_episode stop the arm, then it propagates
        except Exception as err:
            # An untyped error from below the bus (an OSError, or termios.error when a
            # pseudo-terminal or USB adapter vanishes): the port's state is unknown, stop now.
            self._count("port_error")
            self.safe_stop_and_raise(f"{what}: port failed ({type(err).__name__}: {err})",
                                      bus_alive=False)
        self._consecutive_failures[what] = 0
        return result, None

    def _failure(self, what: str, err: Exception) -> str:
        # Counted per operation: a sync write (broadcast, no reply) that goes through must
        # not hide sync reads that keep failing.
        count = self._consecutive_failures.get(what, 0) + 1
        self._consecutive_failures[what] = count
        text = f"{what}: {type(err).__name__}: {err}"
        log.warning("bus fault (%d in a row): %s", count, text)
        if count >= self.config.max_bus_failures:
            self.safe_stop_and_raise(f"{count} consecutive bus failures, last: {text}")
        return text

    def _read(self) -> tuple[npt.NDArray[np.int64], FloatArray] | None:
        ticks, fault = self._bus_call("read positions", self.bus.read_ticks)
        if fault is not None:
            return None
        q = self.bus.joint_map.radians_from_ticks(ticks)
        self.ticks_measured = np.asarray(ticks, dtype=np.int64)
        self.q_measured = np.asarray(q, dtype=np.float64)
        return self.ticks_measured, self.q_measured

    def _check_health(self) -> None:
        health, fault = self._bus_call("read health", self.bus.read_health)
        if fault is not None or health is None:
            return
        self.health = dict(health)
        cfg = self.config
        for sid, h in self.health.items():
            hazard = _hazard(h.error)
            if hazard:
                self._count("hazard")
                self.safe_stop_and_raise(f"servo {sid} reports {hazard}")
            temp = h.temperature_c
            if cfg.max_temperature_c is not None and temp > cfg.max_temperature_c:
                self._count("hazard")
                self.safe_stop_and_raise(f"servo {sid} at {temp:.0f} degC, over the "
                                          f"{cfg.max_temperature_c:.0f} degC limit")
            volt = h.voltage_v
            if cfg.min_voltage_v is not None and volt < cfg.min_voltage_v:
                self._count("hazard")
                self.safe_stop_and_raise(f"servo {sid} at {volt:.1f} V, under the "
                                          f"{cfg.min_voltage_v:.1f} V limit")

    # -- tracking monitor ------------------------------------------------------------

    def _start_tracking(self) -> None:
        """Forget earlier commands: the servos now hold ``q_command`` (torque just went on)."""
        assert self.q_command is not None
        self._sent.clear()
        self._off_since[:] = np.nan
        self._note_command(self.q_command)

    def _note_command(self, q: FloatArray) -> None:
        """Command ``q`` ``(n,)`` rad was written now."""
        now = self.clock()
        self._sent.append((now, np.array(q, dtype=np.float64)))
        # Keep the window, and the last command before it (in force at its start).
        horizon = now - self.config.tracking_lag_s
        while len(self._sent) > 1 and self._sent[1][0] <= horizon:
            self._sent.popleft()

    def tracking_error(self, q: FloatArray, now: float) -> FloatArray:
        """How far each measured joint angle of ``q`` ``(n,)`` rad lies outside the range of
        the commands sent to it over the last ``tracking_lag_s`` (``(n,)`` rad, 0 inside).

        A servo follows a moving goal some time behind it; a healthy one is at or between
        goals it was sent within its lag, so the allowance grows with the commanded speed
        (the filter's ramp), and shrinks to the command itself once the command stands
        still. A stalled joint falls out of that range as soon as its command moves on."""
        horizon = now - self.config.tracking_lag_s
        recent = [c for t, c in self._sent if t > horizon]
        older = [c for t, c in self._sent if t <= horizon]
        window = np.array(([older[-1]] if older else []) + recent)
        lo, hi = window.min(axis=0), window.max(axis=0)
        return np.maximum(np.maximum(lo - q, q - hi), 0.0)

    def _check_tracking(self, q: FloatArray) -> None:
        """Safe stop when a joint has been more than ``tracking_error_rad`` off its commands
        (:meth:`tracking_error`) for ``tracking_timeout_s`` without a break, on the runner's
        clock. Called after every successful read while torque is on."""
        cfg = self.config
        if cfg.tracking_error_rad is None or not self._sent:
            return
        now = self.clock()
        err = self.tracking_error(q, now)
        np.maximum(self.tracking_error_peak, err, out=self.tracking_error_peak)
        off = err > cfg.tracking_error_rad
        self._off_since[~off] = np.nan
        self._off_since[off & np.isnan(self._off_since)] = now
        duration = np.where(off, now - self._off_since, 0.0)
        j = int(np.argmax(duration))
        if duration[j] >= cfg.tracking_timeout_s:
            self._count("tracking")
            self.safe_stop_and_raise(
                f"joint {self.model.joint_names[j]!r} is {err[j]:.3f} rad "
                f"({math.degrees(err[j]):.1f} deg) from its command and has been more than "
                f"{cfg.tracking_error_rad:.3f} rad off for {duration[j]:.2f} s (limit "
                f"{cfg.tracking_timeout_s:.2f} s): stalled, blocked or overloaded")

    # -- safe stop -------------------------------------------------------------------

    def safe_stop(self, cause: str, bus_alive: bool = True) -> str:
        """Do the configured safe-stop action; returns what was done. Never raises."""
        action = self.config.safe_stop
        done = "none (port closed)"
        if bus_alive and self.enabled:
            try:
                if action == "torque_off":
                    self.bus.set_torque(False)
                    self.enabled = False
                    done = "torque off"
                elif self.ticks_measured is not None and self.q_measured is not None:
                    # The encoder reading itself as the goal: exact whatever the servo map.
                    self.bus.write_ticks(self.ticks_measured)
                    self.q_command = self.q_measured.copy()
                    self._start_tracking()
                    done = "holding the measured pose"
                elif self.q_command is not None:
                    self.bus.write_joint_positions(self.q_command)
                    done = "holding the last command"
            except Exception as err:  # a safe stop must never raise
                done = f"{action} failed: {type(err).__name__}: {err}"
        elif bus_alive:
            done = "none (torque not enabled by the runner)"
        entry = {"cause": cause, "action": done, "t": self.clock() - self.t_origin}
        self.stops.append(entry)
        log.error("SAFE STOP: %s; action: %s", cause, done)
        return done

    def safe_stop_and_raise(self, cause: str, bus_alive: bool = True) -> NoReturn:
        """:meth:`safe_stop`, then raise :class:`SafeStop` with the cause and what was done."""
        done = self.safe_stop(cause, bus_alive)
        raise SafeStop(cause, done)

    def stop_after_error(self, err: BaseException) -> None:
        """Best-effort safe stop for an unexpected error ``err`` (a bug, an interrupt), once
        per error however many layers see it go by; the caller re-raises ``err``."""
        if self._error_stopped is err:
            return
        self._error_stopped = err
        self.safe_stop(f"unexpected error: {type(err).__name__}: {err}")

    def _check_stop_request(self) -> None:
        if self.stop.is_set():
            self.safe_stop_and_raise(self.stop.reason or "stop requested")

    # -- lifecycle -------------------------------------------------------------------

    def _retry(self, what: str, fn: Callable[[], Any]) -> Any:
        """One bus operation, tried until it succeeds; ``max_bus_failures`` failures in a row
        are a :class:`SafeStop` (raised by :meth:`_failure`), and so is a failure after a stop
        request."""
        while True:
            result, fault = self._bus_call(what, fn)
            if fault is None:
                return result
            self._check_stop_request()

    def connect(self) -> FloatArray:
        """Read the arm with torque untouched; refuse (:class:`SafetyError`) a measured pose
        outside the limits. Returns the measured joint angles (rad). A bus that keeps failing
        is a :class:`SafeStop` (nothing was enabled)."""
        ticks = self._retry("read positions", self.bus.read_ticks)
        self.ticks_measured = np.asarray(ticks, dtype=np.int64)
        self.q_measured = np.asarray(self.bus.joint_map.radians_from_ticks(ticks), dtype=float)
        check_measured_pose(self.safety, self.q_measured)
        if self.config.health_every:
            self._check_health()
        return self.q_measured

    def enable(self) -> None:
        """Torque on without a jump, then into the limits at the filter's speed.

        The joints are read again (an arm with torque off may have sagged since
        :meth:`connect`) and checked; the encoder reading itself is written as the goal, in
        ticks, so whatever the servo map says (a wrong direction or zero makes the measured
        angles wrong, not the ticks) each servo's first goal is where it stands. Then torque
        goes on, the servos the reach does not move (a gripper) go to their set angles
        (:meth:`hil.bus.ServoBus.hold`), and a pose outside the filter's margined limits is
        ramped inside them within the per-tick step limit. A bus failure is a :class:`SafeStop`; a pose outside the
        limits is refused (:class:`SafetyError`) before torque goes on; so is a stop requested
        before torque goes on (a Ctrl-C between connect and enable): torque stays off.
        """
        self._check_stop_request()
        ticks = np.asarray(self._retry("read positions", self.bus.read_ticks), dtype=np.int64)
        q = np.asarray(self.bus.joint_map.radians_from_ticks(ticks), dtype=np.float64)
        self.ticks_measured, self.q_measured = ticks, q
        check_measured_pose(self.safety, q)
        q_in = np.clip(q, self.safety.lower, self.safety.upper)
        if self.safety.pose_violations(q_in):
            raise SafetyError(f"the measured pose moved inside the limits (limit_margin "
                              f"{self.safety.config.limit_margin} rad) fails the table or "
                              "workspace check: move the arm toward home by hand (torque off)")
        self._retry("write goals", lambda: self.bus.write_ticks(ticks))
        self._check_stop_request()
        # From the first torque-on attempt the torque state is unknown (a sync write that
        # failed may have reached some servos): count the arm as enabled, so that a safe
        # stop acts on it.
        self.enabled = True
        self.q_command = q.copy()
        self._retry("torque on", lambda: self.bus.set_torque(True))
        self._retry("hold the held servos", self.bus.hold)
        self._start_tracking()
        if np.any(q_in != q):
            self._ramp_in(q_in)
        self.q_command = q_in
        log.info("torque on, holding %s rad", np.round(q_in, 3).tolist())

    def _ramp_in(self, q_in: FloatArray) -> None:
        """From a measured pose outside the margined limits to ``q_in`` inside them, one
        step-limited waypoint per tick. The waypoints lie outside the limits the filter (and
        the bus, which clips every goal in radians to the joint limits) would enforce, so they
        are written as ticks; each is within the step limit of the one before."""
        assert self.q_command is not None
        limit = self.safety.step_limit
        self.scheduler.start()
        while np.any(self.q_command != q_in):
            self._check_stop_request()
            self.scheduler.wait()
            reading = self._read()
            if reading is not None:
                self._check_tracking(reading[1])
            delta = q_in - self.q_command
            # The last step lands exactly on q_in (a + (b - a) need not equal b in floats).
            waypoint = np.where(np.abs(delta) <= limit, q_in,
                                self.q_command + np.sign(delta) * limit)
            goal = self.bus.joint_map.ticks_from_radians(waypoint)
            _, fault = self._bus_call("write goals", functools.partial(self.bus.write_ticks, goal))
            if fault is None:  # a failed write is tried again from the last goal sent
                self.q_command = waypoint
                self._note_command(waypoint)

    def close(self, torque_off: bool = False) -> None:
        """End of the run: torque off if asked (else the arm keeps holding). A bus failure
        turning torque off is a :class:`SafeStop`."""
        if self.tracker is not None:
            self.tracker.stop()
        if torque_off and self.enabled:
            self._retry("torque off", lambda: self.bus.set_torque(False))
            self.enabled = False

    # -- targets ---------------------------------------------------------------------

    def locate_target(self, after: float | None = None, timeout: float = 10.0
                      ) -> tuple[FloatArray, dict[str, Any], Frame]:
        """Locate the block in a fresh camera frame (captured at or after ``after`` on the
        camera's clock, default now, and no older than ``max_frame_age`` when used): returns the target pose
        ``(6,)`` by the robot's target rule, the detection as a dict, and the frame. A stop
        request during the wait (up to ``timeout`` s) is a :class:`SafeStop` within a control
        period."""
        if self.camera is None or self.locator is None:
            raise RunnerError("no camera/locator configured: give a target pose instead")
        self._check_stop_request()
        # Frame times are on the camera's clock (wall time), which need not be the loop's
        # (simulated time with a lock-stepped mock).
        start = self.camera.clock() if after is None else after
        tracker = self.tracker if self.tracker is not None and \
            self.tracker.locator is not None else None
        tracked: Tracked | None = None
        try:
            if tracker is not None:
                tracked = self._wait_for_located(tracker, start, timeout)
                frame = tracked.frame
            else:
                frame = self._wait_for_frame(start, timeout)
            age = frame.age(self.camera.clock())
            if age > self.config.max_frame_age:
                raise StaleFrameError(f"frame is {age * 1e3:.0f} ms old when used (limit "
                                      f"{self.config.max_frame_age * 1e3:.0f} ms)")
        except StaleFrameError as err:
            self._count("stale_frame")
            raise RunnerError(f"camera: {err}") from err
        except CameraError as err:
            raise RunnerError(f"camera failed: {err}") from err
        if tracked is not None:  # located beside the loop, on the tracker's thread
            det = tracked.detection
            info = det.to_dict()
            info["locate_s"] = tracked.seconds
        else:
            with self.phases.phase("locate"):
                det = self.locator(frame.image)
            info = det.to_dict()
        info["frame_seq"] = frame.seq
        info["frame_age"] = age
        self.last_frame, self.last_detection = frame, info
        if not det.found:
            raise TargetRefused(f"block not located: {det.reason or 'no block'}")
        xy = np.asarray(det.xy, dtype=np.float64)
        p_g = target_pose_for_block(self.model, xy, float(det.yaw))
        return p_g, info, frame

    def _wait_for_located(self, tracker: ToolTracker, after: float, timeout: float) -> Tracked:
        """The tracker's first result on a frame captured at or after ``after`` (camera
        clock), waited for in slices of a control period with the stop request checked
        between them (one capture asked of a triggered camera)."""
        assert self.camera is not None
        tracker.start()
        self.camera.request()
        deadline = time.monotonic() + timeout
        poll = min(self.dt, 0.05)
        while True:
            self._check_stop_request()
            try:
                tracked = tracker.result_after(after)
            except RuntimeError as err:
                raise CameraError(str(err)) from err
            if tracked is not None and tracked.detection is not None:
                return tracked
            if time.monotonic() >= deadline:
                raise StaleFrameError(f"{self.camera.name}: no frame located within "
                                      f"{timeout:.1f} s")
            if self.camera.stopped:
                raise CameraError(f"{self.camera.name} is stopped")
            time.sleep(poll)

    def newest_observation(self) -> tuple[Tracked | None, float]:
        """What the camera saw last, located beside the loop (the block, the tool), and its
        age in seconds of the camera's clock: ``(None, nan)`` before the first result or
        without a tracker. A read of one slot, for the loop or a policy between ticks."""
        if self.tracker is None or self.camera is None:
            return None, math.nan
        tracked = self.tracker.newest()
        return (None, math.nan) if tracked is None else \
            (tracked, tracked.age(self.camera.clock()))

    def _wait_for_frame(self, after: float, timeout: float) -> Frame:
        """:meth:`ThreadedCamera.wait_for_frame` in slices of a control period (at most 50
        ms), checking the stop request between them: one capture asked of a triggered camera,
        then every frame it delivers looked at until one is captured at or after ``after``."""
        assert self.camera is not None
        cam = self.camera
        cam.request()  # no effect on a free-running camera
        deadline = time.monotonic() + timeout
        poll = min(self.dt, 0.05)
        seq = -1
        while True:
            self._check_stop_request()
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise StaleFrameError(f"{cam.name}: no new frame within {timeout:.1f} s")
            frame = cam.next_frame(seq, min(poll, remaining))
            if frame is None:
                if cam.stopped:  # no frame will come: do not spin until the deadline
                    raise CameraError(f"{cam.name} is stopped")
                continue
            if frame.timestamp >= after:
                return frame
            seq = frame.seq

    def check_target(self, p_g: npt.ArrayLike) -> FloatArray:
        """Refuse (:class:`TargetRefused`) a target pose ``(6,)`` (m, rad, base frame) that
        is not finite, lies outside the workspace rectangle (plus ``target_margin``) or below
        the table, or that no safe joint configuration reaches within
        ``reach_factor * eps``. Returns the best IK solution (rad)."""
        p = np.asarray(p_g, dtype=np.float64)
        m = self.model
        if p.shape != (6,) or not np.all(np.isfinite(p)):
            raise TargetRefused(f"target must be 6 finite numbers (x, y, z, heading, pitch, "
                                f"roll), got {p.tolist()}")
        ws, tm = m.workspace, self.config.target_margin
        if not (ws.x[0] - tm <= p[0] <= ws.x[1] + tm and ws.y[0] - tm <= p[1] <= ws.y[1] + tm):
            raise TargetRefused(
                f"target x={p[0]:.3f} m, y={p[1]:.3f} m is outside the {m.name} workspace "
                f"x [{ws.x[0]:.3f}, {ws.x[1]:.3f}] m, y [{ws.y[0]:.3f}, {ws.y[1]:.3f}] m "
                f"(margin {tm * 1e3:.0f} mm)")
        if p[2] < m.table_height:
            raise TargetRefused(f"target z={p[2]:.3f} m is below the table "
                                f"({m.table_height:.3f} m)")
        rng = np.random.default_rng(0)
        starts = [m.home_q] + ([self.q_measured] if self.q_measured is not None else [])
        starts += [rng.uniform(m.lower, m.upper) for _ in range(6)]
        q = solve_ik(m, np.broadcast_to(p, (len(starts), 6)), np.array(starts),
                     rot_weight=self.task.config.rot_weight)
        pe = self.task.tool_pose(q)
        d = self.task.distance(pe, p)
        safe = np.array([self.safety.is_safe(qi) for qi in q])
        limit = self.config.reach_factor * self.task.config.eps
        ok = safe & (d < limit)
        if not np.any(ok):
            best = int(np.argmin(np.where(safe, d, np.inf))) if np.any(safe) else \
                int(np.argmin(d))
            pos, rot = self.task.errors(pe[best], p)
            extra = "" if safe[best] else " and only through an unsafe pose"
            raise TargetRefused(
                f"target {np.round(p, 3).tolist()} is unreachable for {m.name}: the closest "
                f"joint solution leaves the tool {pos * 1e3:.1f} mm and "
                f"{math.degrees(rot):.1f} deg away (pose distance {d[best]:.4f}; success needs "
                f"< {self.task.config.eps}){extra}")
        return np.asarray(q[int(np.argmin(np.where(ok, d, np.inf)))])

    # -- the loop --------------------------------------------------------------------

    def _settled(self, history: list[tuple[float, FloatArray]], now: float) -> bool:
        sem = self.step_semantics
        window = max(self.config.settle_window, sem.settle_time, 2 * self.dt)
        if not history or now - history[0][0] < window:
            return False
        recent = np.array([q for t, q in history if now - t <= window + 1e-9])
        if len(recent) < 2:
            return False
        span = np.max(recent.max(axis=0) - recent.min(axis=0))
        if span <= max(sem.settle_velocity * window, 2 * self._quantum) + 1e-12:
            return True
        # Noisy encoders flicker by a tick or more, so the span of a still joint's readings
        # exceeds two ticks; the drift between the mean readings of the older and the newer
        # half of the window does not (the noise averages out of the half-means).
        half = len(recent) // 2
        if half < 2:
            return False
        drift = np.max(np.abs(recent[-half:].mean(axis=0) - recent[:half].mean(axis=0)))
        return bool(drift <= sem.settle_velocity * window / 2 + self._quantum + 1e-12)

    def _tick(self, target: FloatArray, p_g: FloatArray, writer: Any, step: int,
              episode: int, extra: Mapping[str, Any], *, hold: bool = False,
              observe: Frame | None = None, tracked: Tracked | None = None
              ) -> tuple[FloatArray | None, str | None, Flag]:
        """One servo tick: read, FK, camera, filter, write, (health). Returns the measured
        joint angles (``None`` if the read failed), a fault text and the filter flags.

        ``hold``: command the present command instead of ``target`` (still recorded as the
        action). ``observe``: locate the tool marker in this frame during the camera phase
        (:attr:`last_observation`); ``tracked``: or record what the tracker located in its
        frame."""
        assert self.q_command is not None
        self._check_stop_request()
        t_start = self.scheduler.wait()
        self.phases.reset_last()
        fault: str | None = None
        with self.phases.phase("read"):
            reading = self._read()
        if reading is None:
            fault = "read failed"
            ticks = q = None
        else:
            ticks, q = reading
            self._check_tracking(q)
        with self.phases.phase("fk"):
            p_e = self.task.tool_pose(q) if q is not None else np.full(6, np.nan)
        frame_seq, frame_age = -1, math.nan
        fr: Frame | None = None  # the frame this tick notes, for the recording's video
        p_obs: list[float] | None = None
        obs_err = math.nan
        if self.camera is not None:
            # The target was fixed from a fresh frame at the start of the episode; each tick
            # only notes the newest frame (the camera may be triggered and idle meanwhile),
            # but the one that observes the tool.
            with self.phases.phase("camera"):
                fr = observe if observe is not None else (
                    tracked.frame if tracked is not None else self.camera.peek())
                if fr is not None:
                    frame_seq, frame_age = fr.seq, fr.age(self.camera.clock())
                if observe is not None:
                    p_obs, obs_err = self._locate_tool(observe, q)
                elif tracked is not None:
                    p_obs, obs_err = self._note_observation(tracked.observation,
                                                            tracked.reason)
                if observe is not None or tracked is not None:
                    self.last_observation_age = frame_age
        with self.phases.phase("filter"):
            out = self.safety.filter(self.q_command if hold else target, self.q_command)
        if out.flags & Flag.NOT_FINITE:
            self.safe_stop_and_raise("the policy produced a non-finite joint target")
        if out.accepted:
            self._consecutive_rejections = 0
        else:
            self._consecutive_rejections += 1
            self._count("rejected")
            if self._consecutive_rejections >= self.config.max_rejections:
                self.safe_stop_and_raise(
                    f"safety filter refused {self._consecutive_rejections} commands in a row "
                    f"({out.describe()})")
        with self.phases.phase("write"):
            _, wfault = self._bus_call("write goals",
                                       lambda: self.bus.write_joint_positions(out.q))
        if wfault is None:
            self.q_command = out.q
            self._note_command(out.q)
        fault = wfault or fault
        self._tick_in_run += 1
        if self.config.health_every and self._tick_in_run % self.config.health_every == 0:
            with self.phases.phase("health"):
                self._check_health()
        if writer is not None:
            last = self.phases.last
            row = {
                "step": step, "tick": self._tick_in_run, "t": t_start - self.t_origin,
                **{f"t_{p}": last.get(p, math.nan) for p in
                   ("read", "fk", "camera", "inference", "filter", "write", "health")},
                "ticks": None if ticks is None else ticks.tolist(),
                "q": None if q is None else q.tolist(),
                "action_raw": np.asarray(target, dtype=float).tolist(),
                "command": out.q.tolist(), "filter_flags": int(out.flags),
                "p_e": p_e.tolist(), "p_g": np.asarray(p_g).tolist(),
                "d": float(self.task.distance(p_e, p_g)) if q is not None else math.nan,
                "reward": math.nan, "step_end": False, "success": False,
                "bus_errors": int(sum(self.faults.values())), "fault": fault,
                "frame_seq": frame_seq, "frame_age": frame_age,
                "p_obs": p_obs, "obs_err_px": obs_err, **extra,
            }
            writer.append(row, frame=fr)
        return q, fault, out.flags

    def _locate_tool(self, frame: Frame, q: FloatArray | None
                     ) -> tuple[list[float] | None, float]:
        """The observer on ``frame``, expecting the tool where the forward kinematics of ``q``
        (else of the last reading) puts it: ``(p_obs or None, err px or NaN)``."""
        from policies.kinematics import transform_from_pose

        assert self.observer is not None
        q_ref = q if q is not None else self.q_measured
        expected = None if q_ref is None else transform_from_pose(self.task.tool_pose(q_ref))
        return self._note_observation(*self.observer(frame.image, expected))

    def _note_observation(self, obs: Observation | None, why: str
                          ) -> tuple[list[float] | None, float]:
        """Count an observation (``None``: not seen, ``why``) and keep it as the last one;
        ``(p_obs or None, err px or NaN)`` for the tick's row."""
        self.observations_tried += 1
        self.last_observation, self.last_observation_reason = obs, why
        if obs is None:
            return None, math.nan
        self.observations_seen += 1
        return [float(v) for v in obs.pose], float(obs.err_px)

    @property
    def observing(self) -> bool:
        return self.observer is not None and self.camera is not None

    def _observe(self, target: FloatArray, goal: FloatArray, writer: Any, step: int,
                 episode: int) -> tuple[FloatArray | None, Observation | None]:
        """Hold the arm, ticking, until a frame captured from now on arrives (at most
        ``observe_timeout``), and locate the tool in it on the tick that gets it. Returns the
        last reading taken meanwhile (``None``: none) and the observation (``None``: not
        seen, or no frame in time)."""
        assert self.camera is not None
        q_last: FloatArray | None = None
        # On the camera's clock, like the frames' times: a lock-stepped mock's loop clock runs
        # ahead of the wall time a render takes.
        t_req = self.camera.clock()
        self.camera.request()
        deadline = t_req + self.config.observe_timeout
        if self.tracker is not None and self.tracker.observer is not None:
            return self._observe_tracked(target, goal, writer, step, episode, t_req, deadline)
        while True:
            fr = self.camera.peek()
            fresh = fr is not None and fr.timestamp >= t_req
            if not fresh and self.camera.clock() >= deadline:
                self._observe_timed_out(episode, step)
                return q_last, None
            q, _, _ = self._tick(target, goal, writer, step, episode, {}, hold=True,
                                 observe=fr if fresh else None)
            if q is not None:
                q_last = q
            if fresh:
                return q_last, self.last_observation

    def _observe_timed_out(self, episode: int, step: int) -> None:
        self._count("observe_timeout")
        self.last_observation = None
        self.last_observation_age = math.nan
        self.last_observation_reason = f"no camera frame within {self.config.observe_timeout:g} s"
        log.warning("episode %d step %d: %s", episode, step, self.last_observation_reason)

    def _observe_tracked(self, target: FloatArray, goal: FloatArray, writer: Any, step: int,
                         episode: int, t_req: float, deadline: float
                         ) -> tuple[FloatArray | None, Observation | None]:
        """:meth:`_observe` with the tracker: tick, holding, until it has located the tool
        in a frame captured from ``t_req`` on (or ``deadline`` passes)."""
        assert self.tracker is not None and self.camera is not None
        self.tracker.start()
        q_last: FloatArray | None = None
        while True:
            try:
                tracked = self.tracker.result_after(t_req)
            except RuntimeError as err:
                self.safe_stop_and_raise(str(err))
            if tracked is None and self.camera.clock() >= deadline:
                self._observe_timed_out(episode, step)
                return q_last, None
            q, _, _ = self._tick(target, goal, writer, step, episode, {}, hold=True,
                                 tracked=tracked)
            if q is not None:
                q_last = q
            if tracked is not None:
                return q_last, self.last_observation

    def _judged(self, q: FloatArray, obs: Observation | None, goal: FloatArray
                ) -> tuple[float, bool]:
        """The step's distance by the configured judge and whether it may count as a success
        (see the module docstring)."""
        task = self.task
        pe = task.tool_pose(q)
        if self.config.judge == "fk":
            return float(task.distance(pe, goal)), True
        if obs is None:
            return float(task.distance(pe, goal)), False
        p = np.asarray(obs.pose, dtype=np.float64).copy()
        if not np.isfinite(p[3:]).all():
            p[3:] = pe[3:]
        return float(task.distance(p, goal)), True

    def run_episode(self, index: int, p_g: npt.ArrayLike | None = None,
                    detection: Mapping[str, Any] | None = None) -> EpisodeResult:
        """One reach episode toward ``p_g`` (``(6,)``; ``None``: locate the block with the
        camera). Raises :class:`TargetRefused` before moving for a bad target, and
        :class:`SafeStop` after recording the episode as stopped."""
        if not self.enabled or self.q_command is None:
            raise RunnerError("enable() the arm before running an episode")
        frame = None
        if p_g is None:
            p_g, detection, frame = self.locate_target()
        goal = np.asarray(p_g, dtype=np.float64)
        self.check_target(goal)
        faults_before = dict(self.faults)
        writer = None
        if self.recorder is not None:
            writer = self.recorder.episode(index, {
                "target": goal.tolist(), "detection": dict(detection or {}),
                "rate_hz": self.config.rate_hz, "max_steps": self.max_steps,
                "eps": self.task.config.eps, "frame_seq": None if frame is None else frame.seq,
                "judge": self.config.judge},
                clock=self.clock)
        t0 = self.clock()
        self._episode_tick0 = self._tick_in_run
        self.scheduler.start()
        self._consecutive_rejections = 0
        sem = self.step_semantics
        task = self.task
        steps = 0
        success = False
        d = math.nan
        q_last: FloatArray | None = None
        status = "timeout"
        self._unobserved = 0
        self.last_observation = None
        self.last_observation_reason = ""
        self.last_observation_age = math.nan
        try:
            q_last = self._settle_read(goal, writer, 0, index)
            view = None
            if self.observing:
                q_obs, view = self._observe(self.q_command.copy(), goal, writer, 0, index)
                q_last = q_obs if q_obs is not None else q_last
                self._carry_camera_offset(q_last, view)
            d_prev, _ = self._judged(q_last, view, goal)
            self.corrections = {"camera": 0, "carried": 0, "fk": 0}
            for step in range(1, self.max_steps + 1):
                obs = task.observation(q_last, goal)
                with self.phases.phase("inference"):
                    action = np.asarray(self.policy.act(obs), dtype=np.float64)
                    if step > 1 and self.correction.active:
                        pose, source = measured_pose(
                            task.model, q_last, None if view is None else view.pose,
                            self.correction.camera_gate, self.camera_offset)
                        action = correct(task.model, self.correction, self.q_command, q_last,
                                         goal, pose, task.config.rot_weight)
                        self.corrections[source] += 1
                infer_t = self.phases.last["inference"]
                t_step = self.clock()
                history: list[tuple[float, FloatArray]] = []
                first = True
                while True:
                    extra = {"t_inference": infer_t} if first else {}
                    first = False
                    q, _, _ = self._tick(action, goal, writer, step, index, extra)
                    now = self.clock()
                    if q is not None:
                        q_last = q
                        history.append((now, q))
                        history = [(t, h) for t, h in history
                                   if now - t <= 2 * self.config.settle_window + sem.settle_time]
                    elapsed = now - t_step
                    ramp_done = bool(np.allclose(self.q_command, np.clip(
                        action, self.safety.lower, self.safety.upper), atol=1e-9))
                    if elapsed >= sem.max_time:
                        break
                    if ramp_done and elapsed >= sem.min_time and self._settled(history, now):
                        break
                steps = step
                assert q_last is not None
                view = None
                if self.observing:
                    q_obs, view = self._observe(action, goal, writer, step, index)
                    q_last = q_obs if q_obs is not None else q_last
                    self._carry_camera_offset(q_last, view)
                d, may_succeed = self._judged(q_last, view, goal)
                if not may_succeed:
                    self._unobserved += 1
                reward = float(task.reward(d, d_prev))
                d_prev = d
                success = bool(task.success(d)) and may_succeed
                if success and self.config.judge == "camera":
                    # Inside eps but not by the camera's own error: corrected again.
                    success = self.correction.judged_success(d, task.config.eps,
                                                             step == self.max_steps)
                if writer is not None:
                    self._mark_step_end(writer, d, reward, success)
                if success:
                    status = "success"
                    break
        except SafeStop as stop:
            result = self._result(index, "stopped", False, steps, goal, q_last, t0,
                                  faults_before, detection, stop.cause)
            stop.result = result
            if writer is not None:
                writer.close(STATUS_STOPPED, result.as_dict(), cause=stop.cause)
            raise
        except BaseException as err:
            # Anything unexpected still stops the arm and leaves the rows on disk, marked
            # stopped.
            cause = f"{type(err).__name__}: {err}"
            self.stop_after_error(err)
            if writer is not None:
                result = self._result(index, "stopped", False, steps, goal, q_last, t0,
                                      faults_before, detection, cause)
                writer.close(STATUS_STOPPED, result.as_dict(), cause=cause)
            raise
        result = self._result(index, status, success, steps, goal, q_last, t0, faults_before,
                              detection, None)
        if writer is not None:
            writer.close(STATUS_COMPLETE, result.as_dict())
        return result

    def _carry_camera_offset(self, q: FloatArray, view: Observation | None) -> None:
        """Keep the camera-minus-readings offset of an observation the correction follows
        (:class:`policies.closed_loop.CameraOffset`)."""
        if not self.correction.active or view is None:
            return
        pose, source = measured_pose(self.task.model, q, view.pose, self.correction.camera_gate)
        if source == "camera":
            self.camera_offset = CameraOffset.between(self.task.model, q, pose)

    def _settle_read(self, goal: FloatArray, writer: Any, step: int, episode: int) -> FloatArray:
        """Hold the current command until a reading succeeds: the episode's first state."""
        assert self.q_command is not None
        hold = self.q_command.copy()
        for _ in range(self.config.max_bus_failures + 1):
            q, _, _ = self._tick(hold, goal, writer, step, episode, {})
            if q is not None:
                return q
        self.safe_stop_and_raise("no joint reading at the start of the episode")

    @staticmethod
    def _mark_step_end(writer: Any, d: float, reward: float, success: bool) -> None:
        # Amends the step's last row and flushes the step to disk.
        writer.end_step(d=d, reward=reward, success=success)

    def _result(self, index: int, status: str, success: bool, steps: int, goal: FloatArray,
                q_last: FloatArray | None, t0: float, faults_before: Mapping[str, int],
                detection: Mapping[str, Any] | None, cause: str | None) -> EpisodeResult:
        if q_last is not None:
            pe = self.task.tool_pose(q_last)
            d = float(self.task.distance(pe, goal))
            pos, rot = (float(v) for v in self.task.errors(pe, goal))
            final_q = q_last.tolist()
        else:
            d = pos = rot = math.nan
            final_q = []
        faults = {k: v - faults_before.get(k, 0) for k, v in self.faults.items()
                  if v - faults_before.get(k, 0)}
        extra: dict[str, Any] = {"judge": self.config.judge}
        if self.correction.active:
            extra["corrected_steps"] = dict(self.corrections)
        if self.observing:
            obs = self.last_observation
            extra["observed"] = obs is not None
            extra["obs_pose"] = None if obs is None else [float(v) for v in obs.pose]
            extra["obs_reason"] = self.last_observation_reason
            extra["obs_age_s"] = self.last_observation_age
            extra["unobserved_steps"] = self._unobserved
            if obs is not None:
                po = np.asarray(obs.pose, dtype=np.float64)
                extra["obs_pos_error"] = float(np.linalg.norm(po[:3] - goal[:3]))
                extra["obs_rot_error"] = float(self.task.errors(po, goal)[1]) \
                    if np.isfinite(po[3:]).all() else math.nan
        return EpisodeResult(index=index, status=status, success=success, steps=steps,
                             ticks=self._tick_in_run - self._episode_tick0, distance=d,
                             pos_error=pos, rot_error=rot, target=goal.tolist(),
                             final_q=final_q, duration_s=self.clock() - t0, faults=faults,
                             stop_cause=cause, detection=dict(detection) if detection else None,
                             extra=extra)

    def go_home(self) -> bool:
        """Ramp to the home pose through the safety filter; True when the joints arrived
        within ``home_tolerance`` before ``home_timeout``."""
        return self.move_to(self.model.home_q)

    def move_to(self, q_goal: npt.ArrayLike) -> bool:
        """Ramp to ``q_goal`` (rad) through the safety filter, unrecorded."""
        if not self.enabled:
            raise RunnerError("enable() the arm before moving it")
        goal = np.clip(np.asarray(q_goal, dtype=np.float64), self.safety.lower,
                       self.safety.upper)
        if not self.safety.is_safe(goal):
            raise TargetRefused(f"joint goal {np.round(goal, 3).tolist()} is not a safe pose")
        self.scheduler.start()
        t0 = self.clock()
        history: list[tuple[float, FloatArray]] = []
        while self.clock() - t0 < self.config.home_timeout:
            q, _, _ = self._tick(goal, np.zeros(6), None, -1, -1, {})
            now = self.clock()
            if q is not None:
                history.append((now, q))
                if np.max(np.abs(q - goal)) <= self.config.home_tolerance and \
                        self._settled(history, now):
                    return True
        return False

    def loop_stats(self) -> dict[str, Any]:
        """Timing of every tick so far: achieved rate, jitter, overruns, phase durations."""
        return self.scheduler.stats(self.phases).as_dict()


def summarize(results: list[EpisodeResult], runner: PolicyRunner,
              refused: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """Run summary: success rate, mean steps, final errors, loop timing, faults, stops.

    Refused episodes (no block found, unreachable target) count as attempted and failed."""
    refused = list(refused or [])
    attempted = len(results) + len(refused)
    done = [r for r in results if r.status != "stopped"]
    succ = [r for r in results if r.success]

    def mean(values: list[float]) -> float | None:
        vals = [v for v in values if v is not None and math.isfinite(v)]
        return float(np.mean(vals)) if vals else None

    def median(values: list[float]) -> float | None:
        vals = [v for v in values if v is not None and math.isfinite(v)]
        return float(np.median(vals)) if vals else None

    bus = runner.bus.stats.as_dict()
    return {
        "episodes": attempted,
        "completed": len(done),
        "refused": refused,
        "successes": len(succ),
        "success_rate": len(succ) / attempted if attempted else 0.0,
        "mean_steps": mean([float(r.steps) for r in results]),
        "mean_steps_success": mean([float(r.steps) for r in succ]),
        "final_pos_error_fk_m": {"mean": mean([r.pos_error for r in results]),
                                 "median": median([r.pos_error for r in results])},
        "final_rot_error_fk_rad": {"mean": mean([r.rot_error for r in results]),
                                   "median": median([r.rot_error for r in results])},
        "judge": runner.config.judge,
        "loop": runner.loop_stats(),
        "faults": dict(runner.faults),
        "tracking_error_peak_rad": dict(zip(runner.model.joint_names,
                                            runner.tracking_error_peak.tolist(), strict=True)),
        "bus": bus,
        "safe_stops": list(runner.stops),
        **_observation_summary(results, runner, mean, median),
    }


def _observation_summary(results: list[EpisodeResult], runner: PolicyRunner,
                         mean: Callable[[list[float]], float | None],
                         median: Callable[[list[float]], float | None]) -> dict[str, Any]:
    """The camera's view of the tool over the run (nothing when nothing was observed)."""
    if runner.observer is None or not runner.observations_tried:
        return {}
    pos = [r.extra.get("obs_pos_error", math.nan) for r in results]
    rot = [r.extra.get("obs_rot_error", math.nan) for r in results]
    return {
        "observations": {"tried": runner.observations_tried, "seen": runner.observations_seen,
                         "rate": runner.observations_seen / runner.observations_tried},
        "final_pos_error_obs_m": {"mean": mean(pos), "median": median(pos),
                                  "episodes": sum(1 for v in pos if math.isfinite(v))},
        "final_rot_error_obs_rad": {"mean": mean(rot), "median": median(rot)},
    }


@dataclass
class SessionOutcome:
    """Results of :func:`run_session`: finished episodes, the stop that ended the session
    early, refused episodes, and the refusal that ended it (a :class:`TargetRefused`, or a
    :class:`~hil.safety.SafetyError` from :meth:`PolicyRunner.connect`: nothing moved)."""

    results: list[EpisodeResult] = field(default_factory=list)
    stop: SafeStop | None = None
    refused: list[dict[str, Any]] = field(default_factory=list)
    refusal: Exception | None = None


def run_session(runner: PolicyRunner, episodes: int, *,
                target: npt.ArrayLike | None = None,
                before_episode: Callable[[int], None] | None = None,
                after_episode: Callable[[EpisodeResult], None] | None = None,
                return_home: bool = True, skip_refused: bool = False,
                outcome: SessionOutcome | None = None) -> SessionOutcome:
    """Run ``episodes`` episodes on an enabled arm: the loop of ``fkdrl run`` and ``fkdrl demo``.

    ``target``: a fixed target pose ``(6,)``, else each episode locates the block.
    ``before_episode(i)`` runs before episode ``i`` is located (the demo places a block
    there); ``after_episode(result)`` right after it ends, before the arm goes home (the demo
    reads the simulator's true tool pose there). A :class:`SafeStop` ends the session (the
    stopped episode is on disk), and so does a camera that fails (after a safe stop); a
    :class:`TargetRefused` ends it too (``outcome.refusal``) unless ``skip_refused``.
    ``outcome``: filled in place (so a caller keeps the results when an error propagates).
    """
    outcome = outcome if outcome is not None else SessionOutcome()
    observe = runner.config.observe_pose
    for i in range(episodes):
        if before_episode is not None:
            before_episode(i)
        try:
            goal, detection = (None if target is None else np.asarray(target)), None
            if goal is None and runner.camera is not None:
                if observe is not None:
                    runner.move_to(observe)
                try:
                    goal, detection, _ = runner.locate_target()
                except (TargetRefused, SafeStop):
                    raise
                except RunnerError as err:  # the camera failed: the arm must not wait on it
                    runner.safe_stop_and_raise(f"episode {i}: {err}")
                if observe is not None:
                    runner.go_home()
            result = runner.run_episode(i, goal, detection)
        except SafeStop as stop:
            outcome.stop = stop
            if stop.result is not None:
                outcome.results.append(stop.result)
            return outcome
        except TargetRefused as err:
            log.warning("episode %d refused: %s", i, err)
            outcome.refused.append({"index": i, "reason": str(err)})
            if not skip_refused:
                outcome.refusal = err
                return outcome
            continue
        if after_episode is not None:
            after_episode(result)
        outcome.results.append(result)
        if return_home:
            try:
                if not runner.go_home():
                    log.warning("did not reach home within %.1f s", runner.config.home_timeout)
            except SafeStop as stop:
                outcome.stop = stop
                return outcome
    return outcome


def run_lifecycle(runner: PolicyRunner, episodes: int, *,
                  target: npt.ArrayLike | None = None,
                  before_episode: Callable[[int], None] | None = None,
                  after_episode: Callable[[EpisodeResult], None] | None = None,
                  return_home: bool = True, skip_refused: bool = False,
                  torque_off_at_end: bool = False,
                  outcome: SessionOutcome | None = None) -> SessionOutcome:
    """Connect, enable, :func:`run_session`, close: the whole run, with the safe-stop guarantee.

    Every bus failure, wherever it happens (connect, enable, an episode, going home, close),
    ends as ``outcome.stop`` after the safe-stop action; a pose outside the limits at connect
    or a refused target ends as ``outcome.refusal``. Anything else (a bug, an interrupt)
    propagates, after a best-effort safe stop; ``outcome`` (filled in place when given) keeps
    what was done until then.
    """
    outcome = outcome if outcome is not None else SessionOutcome()
    try:
        try:
            runner.connect()
            runner.enable()
        except SafetyError as err:
            outcome.refusal = err
            return outcome
        except SafeStop as stop:
            outcome.stop = stop
            return outcome
        run_session(runner, episodes, target=target, before_episode=before_episode,
                    after_episode=after_episode, return_home=return_home,
                    skip_refused=skip_refused, outcome=outcome)
        try:
            runner.close(torque_off=torque_off_at_end)
        except SafeStop as stop:
            outcome.stop = outcome.stop or stop
    except BaseException as err:
        runner.stop_after_error(err)
        raise
    return outcome
