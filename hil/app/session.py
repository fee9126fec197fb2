"""A run on an arm as an object: the sequence of ``fkdrl run`` and ``fkdrl demo`` (open the bus,
the calibration and the camera, locate the block, run the episodes, record them, stop safely,
summarise, draw the contact sheet), on its own thread (the page's) or on the caller's
(:meth:`RunSession.run_here`, the command line's, under its signal handlers), with progress,
an event stream and a :meth:`RunSession.stop`.

Where the run happens is a :class:`Rig`: :class:`MockRig` (the mock arm, its virtual camera
and the shipped calibration in this process, blocks placed at random, as ``fkdrl demo``) or
:class:`HardwareRig` (a servo port and a camera, as ``fkdrl run``). The session opens the rig
on its thread, builds the :class:`~hil.runner.PolicyRunner` and drives
:func:`~hil.runner.run_lifecycle`, so every guarantee of the runner holds: a stop, a bus
failure or a bug ends in the runner's safe stop, and the recording's ``run.json`` gets its
summary whatever happened. Each episode's picture is its final frame, marked, with a zoomed
inset at the target (:mod:`hil.app.pictures`), taken before the arm goes home.

Observers never hold the loop up. The recorder the runner writes to is an
:class:`ObservedRecorder`: each tick's row (a fresh dict the runner builds anyway) and the
camera frame it noted go into a :class:`~hil.app.events.LatestSlot` (one assignment), and at
most ``tick_event_hz`` times a second into the :class:`~hil.app.events.EventLog`; episodes
started and finished are events too. Everything costly (JSON, drawing, JPEG) happens on the
reader's thread, from those references.

:meth:`RunSession.stop` is the runner's own :class:`~hil.runner.StopRequest` (the one SIGINT
sets under ``fkdrl run``): the loop takes the safe-stop path at its next tick, the episode in
progress is closed as ``stopped`` and the run summarised.
"""

from __future__ import annotations

import collections
import contextlib
import json
import logging
import math
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from hil.app.events import EventLog, LatestSlot
from hil.camera import Frame
from hil.recorder import EpisodeWriter, RunRecorder, sha256_file
from hil.runner import (
    BUS_FAILURES,
    PROGRAMMING_ERRORS,
    EpisodeResult,
    PolicyRunner,
    RunnerConfig,
    SessionOutcome,
    StopRequest,
    summarize,
)
from hil.safety import SafetyConfig, SafetyError
from hil.timing import normal_priority, real_time_priority
from policies.robot import RobotModel

log = logging.getLogger("hil.app")

TICK_EVENT_HZ = 10.0
"""Tick events a second in the event log (the newest tick is always in the slot)."""

PERIODS_KEPT = 500
"""Recent tick periods kept for the live jitter figure (5 s at 100 Hz)."""

# The states of a session, in the order they can come.
IDLE, STARTING, RUNNING, STOPPING = "idle", "starting", "running", "stopping"
FINISHED, STOPPED, REFUSED, FAILED = "finished", "stopped", "refused", "failed"
ENDED = frozenset({FINISHED, STOPPED, REFUSED, FAILED})
"""``finished``: every episode run; ``stopped``: a safe stop ended the run early (a stop
request, a bus failure, ...); ``refused``: nothing moved (a pose outside the limits, a target
refused, the rig would not open); ``failed``: a bug, after the runner's best-effort stop."""


Guard = Callable[[StopRequest], contextlib.AbstractContextManager[Any]]
"""A context a run's lifecycle runs in, given its stop request
(:func:`hil.runner.stop_on_signals`)."""


class SessionError(Exception):
    """A run cannot be set up (no policy, no calibration, a port that will not open, ...)."""


# -- where a run happens --------------------------------------------------------------------


@dataclass
class RigParts:
    """What an opened rig hands the session: the runner's inputs, the episode hooks and what
    to close. ``target``: a fixed target pose ``(6,)`` (m, rad, base frame), else the camera
    locates the block. ``calibration``: for drawing on the camera's frames (may be ``None``).
    ``summary_extra``: the rig's own figures for the run summary, from the episode results
    (the mock's simulator truth). ``hardware_threads``: threads that stand in for hardware
    (the mock's physics): a loop at real-time priority gives them its own, so that it never
    waits on a lock one of them holds while the machine keeps it from running."""

    model: RobotModel
    policy: Any
    bus: Any
    config: RunnerConfig
    safety: SafetyConfig
    camera: Any = None
    locator: Any = None
    observer: Any = None
    task: Any = None
    calibration: Any = None
    target: Any = None
    before_episode: Callable[[int], None] | None = None
    after_episode: Callable[[EpisodeResult], None] | None = None
    skip_refused: bool = False
    meta: dict[str, Any] = field(default_factory=dict)
    summary_extra: Callable[[list[EpisodeResult]], dict[str, Any]] | None = None
    close: Callable[[], None] = lambda: None
    hardware_threads: list[threading.Thread] = field(default_factory=list)


class Rig:
    """Opens what a run needs; :meth:`open` runs on the session's thread (it may take
    seconds: a mock world, a camera)."""

    name = "rig"

    def check(self) -> None:
        """Read what the rig's files say (policy, calibration, run settings), so a face can
        refuse a bad one before it serves (:class:`SessionError`); opens no device."""

    def open(self, seed: int) -> RigParts:
        raise NotImplementedError

    def with_calibration(self, path: Path) -> Rig:
        """This rig with the calibration file ``path`` instead of its own."""
        raise SessionError(f"the {self.name} rig takes no calibration")


def _load_policy(path: Path, model: RobotModel) -> Any:
    from policies.onnx_policy import OnnxPolicy, PolicyLoadError

    try:
        return OnnxPolicy.load(path, model)
    except PolicyLoadError as err:
        raise SessionError(f"policy refused: {err}") from err


def _load_calibration(path: Path, model: RobotModel, camera: bool) -> Any:
    from calibration.store import CalibrationFileError, load_calibration

    try:
        calib = load_calibration(path, model)
        if camera:
            calib.require_camera()
    except (CalibrationFileError, ValueError, OSError) as err:
        raise SessionError(f"calibration refused: {err}") from err
    return calib


def stale_calibration(calib: Any) -> str | None:
    """What a run should say of a calibration with stale steps (done, but through a step done
    again since: :func:`calibration.wizard.mark_stale`), or ``None``: the run goes on with
    the results as they are, and a person learns which to redo."""
    from calibration.wizard import STALE, rests_on

    stale = [step for step, state in calib.steps.items() if state == STALE]
    if not stale:
        return None
    said = "; ".join(f"{step} through {', '.join(rests_on(calib, step)) or '-'}"
                     for step in stale)
    return (f"calibration: {', '.join(stale)} stale, measured through a step done again since "
            f"({said}); the run uses them as they are; redo them: fkdrl calibrate wizard "
            f"--redo {','.join(stale)}")


def _observer(calib: Any, judge: str) -> Any:
    """The calibration's tool-marker observer (``None`` without a marker; ``judge camera``
    without one is refused)."""
    marker = getattr(calib, "marker", None)
    if marker is None:
        if judge == "camera":
            raise SessionError("--judge camera needs a calibration with the tool marker: run "
                               "`fkdrl calibrate wizard --redo marker` (its marker step)")
        return None
    from calibration.marker import ToolObserver

    cam, T_base_cam = calib.require_camera()
    return ToolObserver(marker, cam, T_base_cam)


def _locator(calib: Any, model: RobotModel) -> Callable[[Any], Any]:
    from calibration.localize import BlockLocator

    return BlockLocator(calib, model)  # picklable: runner.observe_in process sends it away


def _run_config(path: Path | None) -> Any:
    from hil.run_config import RunConfigError, RunConfigFile, load_run_config

    try:
        return RunConfigFile() if path is None else load_run_config(path)
    except RunConfigError as err:
        raise SessionError(f"config: {err}") from err


def _runner_config(file: Any, overrides: Mapping[str, Any],
                   defaults: Mapping[str, Any] | None = None) -> RunnerConfig:
    """The config file's runner section with ``overrides`` (field -> value) on top;
    ``defaults``: values for the fields the file does not set."""
    from hil.fields import ConfigFieldError

    given = file.given.get("runner", frozenset())
    unset = {k: v for k, v in (defaults or {}).items() if k not in given}
    try:
        cfg: RunnerConfig = replace(file.runner, **{**unset, **dict(overrides)})
    except ConfigFieldError as err:
        raise SessionError(f"runner.{err.field}: expected {err.expected}, got "
                           f"{err.value!r}") from err
    except TypeError as err:  # a name that is no RunnerConfig field
        raise SessionError(f"runner settings: {err}") from err
    return cfg


def _probe(policy: Any, model: RobotModel, cfg: RunnerConfig, safety: SafetyConfig,
           spread_deg: float | None, seed: int) -> tuple[Any, dict[str, Any]]:
    """``policy``, or with ``spread_deg`` the probe around it (:mod:`hil.probe`: random safe
    poses within that many degrees per joint of its commands); and what the recording notes."""
    if spread_deg is None:
        return policy, {}
    from hil.probe import ProbePolicy
    from hil.safety import SafetyFilter

    probe = ProbePolicy(policy, SafetyFilter(model, safety, 1.0 / cfg.rate_hz),
                        spread=math.radians(spread_deg), seed=seed)
    return probe, {"probe": probe.describe()}


def _bus_config(file: Any, baud: int | None, protocol: str) -> Any:
    """The file's bus section at ``baud``, else at the file's baud rate, else at the
    protocol family's usual one."""
    from hil.bus import default_baud

    if baud is None and "baudrate" not in file.given.get("bus", ()):
        baud = default_baud(protocol)
    return file.bus if baud is None else replace(file.bus, baudrate=baud)


# Where the mock arm waits while its camera looks for the block: folded upright, out of the
# view of the mock world's default camera (which looks at the workspace from the -y side).
MOCK_OBSERVE_POSES: dict[str, tuple[float, ...]] = {
    "arm4": (0.0, math.pi / 2, 0.0, 0.0),
    "arm7": (0.0,) * 7,
    # Turned away from the workspace, the upper arm back and the forearm up: clear of the
    # table and of itself (the wrist camera meets the upper arm in a tighter fold), and
    # 29 px or more outside the image of the workspace.
    "so101": (-1.57, -1.49, 0.0, 0.0, 0.0),
}


def mock_runner_config(cfg: RunnerConfig, given: frozenset[str] | set[str],
                       model: RobotModel) -> RunnerConfig:
    """``cfg`` for the mock's virtual camera, which needs the arm out of its view and renders
    slowly on a CPU: the mock's observation pose, a 2 s frame age and a 5 s observation
    timeout, each unless the config file's runner section (``given``) sets it."""
    if "observe_pose" not in given:
        cfg = replace(cfg, observe_pose=MOCK_OBSERVE_POSES.get(model.name))
    if "max_frame_age" not in given:
        cfg = replace(cfg, max_frame_age=2.0)
    if "observe_timeout" not in given:
        cfg = replace(cfg, observe_timeout=5.0)
    return cfg


def _say(text: str) -> None:
    log.info("%s", text)


def _demo_servo_map(calib: Any, model: RobotModel, note: Callable[[str], None]) -> Any:
    """The calibration's servo map, if it fits the mock (servos mounted as the robot file
    says: same directions, zeros within 50 ticks); else ``None`` (the robot file's), with a
    note. A calibration made on a mock with deliberate servo faults (``wizard --mock`` without
    ``--mock-nominal-servos``) describes another arm."""
    cal_map = getattr(calib, "servo_map", None)
    if not cal_map:
        return None
    fits = all(c.direction == s.direction and abs(c.zero_ticks - s.zero_ticks) <= 50
               for c, s in zip(cal_map, model.servos, strict=True))
    if not fits:
        note("note: the calibration's servo map is not this mock's (made with servo faults?); "
             "using the robot file's servo map")
        return None
    return cal_map


def _stats(values: list[Any]) -> dict[str, float | None]:
    vals = [float(v) for v in values if v is not None and math.isfinite(v)]
    return {"mean": float(np.mean(vals)) if vals else None,
            "median": float(np.median(vals)) if vals else None}


@dataclass
class MockRig(Rig):
    """The mock arm in this process (``fkdrl demo``'s world): its virtual camera, the given or
    shipped calibration and policy, a block placed at random (``seed``) before each episode.
    Needs the ``sim`` extra. ``realtime``: wall-clock physics (as a person watches it); False,
    the lock-stepped mock (faster than real time).

    ``arm``: the robot the mock is built from, when the runner is given a corrected robot
    file (``model``) of the same arm; ``faults``: the mock's bus faults
    (:class:`hil.mock.FaultConfig`); ``realism``, ``realism_seed``: how far the simulated arm
    departs from its robot file. ``calibrate_into``: where the wizard writes a calibration
    of this mock when none is given or shipped (``None``: refused). ``runner_overrides``:
    runner settings (field -> value) over the config file's; ``runner_defaults``: under it
    (for the fields it does not set). ``probe_deg``: probe the arm
    instead of reaching (:func:`_probe`). ``note``: where the rig's remarks go."""

    model: RobotModel
    protocol: str = "feetech"
    policy_path: Path | None = None
    calibration_path: Path | None = None
    config_path: Path | None = None
    realtime: bool = True
    arm: RobotModel | None = None
    faults: Any = None
    realism: str = "ideal"
    realism_seed: int = 0
    calibrate_into: Path | None = None
    runner_overrides: Mapping[str, Any] = field(default_factory=dict)
    runner_defaults: Mapping[str, Any] = field(default_factory=dict)
    probe_deg: float | None = None
    note: Callable[[str], None] = field(default=_say, compare=False)
    name = "mock"

    def _policy_path(self) -> Path:
        from policies.assets import shipped_policy_for

        policy_path = self.policy_path or shipped_policy_for(self.model.name)
        if policy_path is None or not Path(policy_path).is_file():
            raise SessionError(f"no policy at {policy_path}: no {self.model.name} policy is "
                               "shipped with this installation; give a policy file (an "
                               "fkdrl export)")
        return Path(policy_path)

    def _calibration_path(self) -> tuple[Path | None, str]:
        """The calibration to use and where it comes from (``given``, ``shipped``,
        ``wizard``: to be made); ``None`` when none can be had."""
        from policies.assets import shipped_calibration_for

        if self.calibration_path is not None:
            return Path(self.calibration_path), "given"
        shipped = shipped_calibration_for(self.model.name)
        if shipped is not None:
            return Path(shipped), "shipped"
        if self.calibrate_into is not None:
            return Path(self.calibrate_into), "wizard"
        return None, "none"

    def check(self) -> None:
        model = self.model
        _load_policy(self._policy_path(), model)
        cal_path, source = self._calibration_path()
        if cal_path is None:
            raise SessionError(f"no {model.name} calibration is shipped with this "
                               "installation; give one (fkdrl calibrate wizard --mock)")
        if source != "wizard":
            _load_calibration(cal_path, model, camera=True)
        _run_config(self.config_path)

    def with_calibration(self, path: Path) -> Rig:
        return replace(self, calibration_path=path)

    def _calibrate(self, path: Path) -> None:
        """Calibrate this mock's world now, into ``path`` (``fkdrl calibrate wizard --mock
        --mock-nominal-servos``: servos, intrinsics, extrinsics, check)."""
        from calibration.wizard import WizardOptions, run_wizard
        from hil.sim.wizard_mock import MockEnv

        self.note("calibrating (fkdrl calibrate wizard --mock --mock-nominal-servos: servos, "
                  "intrinsics, extrinsics, check) ...")
        t0 = time.monotonic()
        path.parent.mkdir(parents=True, exist_ok=True)
        env: Any = MockEnv(self.model, self.protocol, seed=0, print_fn=lambda _t: None,
                           servo_faults=False)
        try:
            run_wizard(self.model, path, env, WizardOptions(fresh=True))
        finally:
            env.close()
        self.note(f"  calibrated in {time.monotonic() - t0:.0f} s -> {path}")

    def open(self, seed: int) -> RigParts:
        from hil.bus import default_baud, open_bus
        from hil.mock import FaultConfig, MockRobot
        from hil.sim.camera import default_virtual_camera, virtual_camera_feed
        from policies.targets import sample_blocks, target_pose_for_block
        from policies.task import ReachTask

        model = self.model
        policy_path = self._policy_path()
        policy = _load_policy(policy_path, model)
        cal_path, cal_source = self._calibration_path()
        if cal_path is None:
            raise SessionError(f"no {model.name} calibration is shipped with this "
                               "installation; give one (fkdrl calibrate wizard --mock)")
        if cal_source == "wizard":
            self._calibrate(cal_path)
        calib = _load_calibration(cal_path, model, camera=True)
        stale = stale_calibration(calib)
        if stale is not None:
            self.note(stale)
        servo_map = _demo_servo_map(calib, model, self.note)
        file = _run_config(self.config_path)
        cfg = mock_runner_config(_runner_config(file, self.runner_overrides,
                                                self.runner_defaults),
                                 file.given.get("runner", frozenset()), model)
        faults = self.faults if self.faults is not None else FaultConfig()
        task = ReachTask(model, policy.task_config)
        policy, probe_meta = _probe(policy, model, cfg, file.safety, self.probe_deg, seed)
        # The arm itself is its robot file's (with its realism); the runner may be given a
        # corrected file of the same arm (`fkdrl improve` after an identification).
        mock = MockRobot(self.arm or model, self.protocol, faults=faults, seed=seed,
                         realtime=self.realtime, realism=self.realism,
                         realism_seed=self.realism_seed)
        try:
            vcam = default_virtual_camera(mock.world, lock=mock.world_lock, mirror=True)
            # On the mock's clock: a lock-stepped mock's frames are taken in simulated time.
            camera = virtual_camera_feed(vcam, mock, max_age=cfg.max_frame_age).start()
            # The mock's servos listen at the family's usual baud rate: the bus section's
            # other settings apply, its baud rate does not.
            bus = open_bus(mock.url, self.protocol, model, servo_map=servo_map,
                           config=_bus_config(file, default_baud(self.protocol), self.protocol))
        except BaseException:
            mock.close()
            raise
        rng = np.random.default_rng(seed)
        blocks: dict[int, tuple[float, float, float]] = {}

        def place(i: int) -> None:
            xy, yaw = sample_blocks(model, rng)
            blocks[i] = (float(xy[0]), float(xy[1]), float(yaw))
            with mock.world_lock:
                mock.world.place_block(*blocks[i])

        def truth(result: EpisodeResult) -> None:  # the simulator's own view of the episode
            with mock.world_lock:
                true_pose = mock.world.tool_pose()
            pos, rot = task.errors(true_pose, np.array(result.target))
            block = blocks.get(result.index)
            det = result.detection or {}
            loc_err = (float(np.hypot(det["xy"][0] - block[0], det["xy"][1] - block[1]))
                       if det.get("xy") and block is not None else math.nan)
            # The located target is what the runner reached for; the true block's says
            # whether that was the block: a mislocated block is a miss the truth above
            # (against the located target) cannot show.
            to_block = (float(np.linalg.norm(true_pose[:3] - target_pose_for_block(
                model, np.array(block[:2]), block[2])[:3])) if block is not None else math.nan)
            result.extra.update(
                true_pos_error=float(pos), true_rot_error=float(rot),
                true_pos_error_to_block=to_block,
                true_success=bool(task.success(task.distance(true_pose,
                                                             np.array(result.target)))),
                true_tool_pose=true_pose.tolist(), block_true=list(block or ()),
                localization_error_m=loc_err)
            if result.extra.get("obs_pose") is not None:  # the camera's own error on the tool
                result.extra["camera_tool_error_m"] = float(np.linalg.norm(
                    np.asarray(result.extra["obs_pose"][:3]) - true_pose[:3]))

        def figures(results: list[EpisodeResult]) -> dict[str, Any]:
            """The simulator's truth and the localization's error, beside the runner's."""
            out: dict[str, Any] = {
                "robot": model.name, "policy": str(policy_path), "calibration": str(cal_path),
                "calibration_source": cal_source,
                "final_pos_error_true_m": _stats([r.extra.get("true_pos_error")
                                                  for r in results]),
                "final_rot_error_true_rad": _stats([r.extra.get("true_rot_error")
                                                    for r in results]),
                "true_success_rate": (sum(bool(r.extra.get("true_success")) for r in results)
                                      / len(results)) if results else None,
                "localization_error_m": _stats([r.extra.get("localization_error_m")
                                                for r in results]),
                "final_pos_error_to_block_m": _stats([r.extra.get("true_pos_error_to_block")
                                                      for r in results]),
                "per_episode": [{"index": r.index, "status": r.status, "steps": r.steps,
                                 "pos_error_fk_m": r.pos_error, "rot_error_fk_rad": r.rot_error,
                                 "pos_error_true_m": r.extra.get("true_pos_error"),
                                 "true_success": r.extra.get("true_success"),
                                 "localization_error_m": r.extra.get("localization_error_m"),
                                 "pos_error_to_block_m": r.extra.get("true_pos_error_to_block")}
                                for r in results],
            }
            # How far the camera's tool pose (the marker's) lay from the simulator's true one
            # at the episode ends: what the camera's error to the target adds to the true one.
            camera_errors = [r.extra["camera_tool_error_m"] for r in results
                             if "camera_tool_error_m" in r.extra]
            if camera_errors:
                out["camera_tool_error_m"] = {
                    **_stats(camera_errors), "max": max(camera_errors)}
            return out

        return RigParts(
            model=model, policy=policy, bus=bus, config=cfg, safety=file.safety,
            camera=camera, locator=_locator(calib, model), observer=_observer(calib, cfg.judge),
            task=task, calibration=calib, before_episode=place, after_episode=truth,
            skip_refused=True, close=mock.close, summary_extra=figures,
            hardware_threads=[] if mock.physics_thread is None else [mock.physics_thread],
            meta={"rig": "mock", "protocol": self.protocol, "seed": seed,
                  "faults": faults.as_dict(), "calibration_source": cal_source,
                  "realism": {"profile": self.realism, "seed": self.realism_seed},
                  "calibration": _file_ref(cal_path), "calibration_stale": stale,
                  "config_file": _file_ref(file.path), "bus": bus.config.as_dict(),
                  **probe_meta})


@dataclass
class HardwareRig(Rig):
    """An arm on a servo port (``fkdrl run``): ``port`` (a path or pyserial URL), its
    ``protocol`` and ``baud``; the block located by ``camera`` (a device index, a file,
    ``mock``: the world of an in-process ``simservo://`` mock, or ``None``) through the
    calibration, or a fixed ``target`` pose ``(6,)`` (m, rad). ``runner_overrides``: runner
    settings (field -> value) over the config file's; ``runner_defaults``: under it (for the
    fields it does not set); ``note``: where the rig's remarks go (a stale calibration);
    ``probe_deg``: probe the arm instead of
    reaching (:func:`_probe`, seeded by the plan's seed)."""

    model: RobotModel
    port: str
    protocol: str
    policy_path: Path
    calibration_path: Path | None = None
    camera: str | None = None
    target: tuple[float, ...] | None = None
    baud: int | None = None
    config_path: Path | None = None
    runner_overrides: Mapping[str, Any] = field(default_factory=dict)
    runner_defaults: Mapping[str, Any] = field(default_factory=dict)
    probe_deg: float | None = None
    note: Callable[[str], None] = field(default=_say, compare=False)
    name = "hardware"

    def _files(self) -> tuple[Any, Any, Any]:
        """``(policy, calibration or None, run config file)``."""
        if self.target is None and self.camera is None:
            raise SessionError("give --target, --block, or --camera (with --calibration) to "
                               "locate the block")
        if self.camera is not None and self.calibration_path is None:
            raise SessionError("--camera needs --calibration (camera intrinsics and "
                               "extrinsics)")
        policy = _load_policy(self.policy_path, self.model)
        calib = None if self.calibration_path is None else _load_calibration(
            self.calibration_path, self.model, camera=self.camera is not None)
        return policy, calib, _run_config(self.config_path)

    def check(self) -> None:
        self._files()

    def with_calibration(self, path: Path) -> Rig:
        return replace(self, calibration_path=path)

    def _runner_config(self, file: Any) -> RunnerConfig:
        cfg = _runner_config(file, self.runner_overrides, self.runner_defaults)
        if self.camera == "mock" and "observe_timeout" not in file.given.get("runner", ()):
            cfg = replace(cfg, observe_timeout=5.0)  # the mock's CPU renderer: seconds a frame
        return cfg

    def open(self, seed: int) -> RigParts:
        from hil.bus import open_bus
        from hil.errors import PortOpenError, ServoBusError

        model = self.model
        policy, calib, file = self._files()
        stale = None if calib is None else stale_calibration(calib)
        if stale is not None:
            self.note(stale)
        cfg = self._runner_config(file)
        try:
            bus = open_bus(self.port, self.protocol, model,
                           servo_map=getattr(calib, "servo_map", None),
                           config=_bus_config(file, self.baud, self.protocol))
        except PortOpenError as err:  # it names the port and why
            raise SessionError(str(err)) from err
        except (ServoBusError, ValueError) as err:
            raise SessionError(f"cannot open {self.port!r}: {err}") from err
        camera = locator = observer = None
        try:
            if self.camera is not None:
                observer = _observer(calib, cfg.judge)
                camera = _open_camera(self.camera, bus, cfg.max_frame_age)
                if self.target is None:
                    locator = _locator(calib, model)
            elif cfg.judge == "camera":
                raise SessionError("--judge camera needs --camera (and --calibration with the "
                                   "tool marker) to see the tool")
            policy, probe_meta = _probe(policy, model, cfg, file.safety, self.probe_deg, seed)
        except BaseException:
            if camera is not None:
                camera.stop()
            bus.close()
            raise
        return RigParts(
            model=model, policy=policy, bus=bus, config=cfg, safety=file.safety, camera=camera,
            locator=locator, observer=observer, calibration=calib,
            target=None if self.target is None else np.array(self.target, dtype=float),
            meta={"rig": "hardware", "port": self.port, "protocol": self.protocol,
                  "calibration": _file_ref(self.calibration_path),
                  "calibration_stale": stale,
                  "config_file": _file_ref(file.path), "bus": bus.config.as_dict(),
                  **probe_meta})


def _open_camera(spec: str, bus: Any, max_age: float) -> Any:
    """The camera ``spec`` in its thread; ``mock`` renders the world of an in-process
    ``simservo://`` mock robot with the mock world's default camera, on the mock's clock (a
    lock-stepped mock's frames taken in simulated time, as the demo's)."""
    from hil.camera import CameraError, ThreadedCamera, open_source

    if spec == "mock":
        robot = getattr(getattr(bus.transport, "port", None), "robot", None)
        if robot is None or not hasattr(robot, "world"):
            raise SessionError("--camera mock needs the mock robot in this process: a "
                               "simservo:// port (or use fkdrl demo)")
        from hil.sim.camera import default_virtual_camera, virtual_camera_feed

        vcam = default_virtual_camera(robot.world, lock=robot.world_lock, mirror=True)
        return virtual_camera_feed(vcam, robot, max_age=max(max_age, 2.0)).start()
    try:
        return ThreadedCamera(open_source(spec), fps=15.0, max_age=max_age).start()
    except CameraError as err:
        raise SessionError(str(err)) from err


def _file_ref(path: Path | None) -> dict[str, str] | None:
    return None if path is None else {"path": str(path), "sha256": sha256_file(path)}


# -- a loop at real-time priority ------------------------------------------------------------

R = TypeVar("R", bound=Rig)


def real_time_rig(rig: R) -> R:
    """``rig`` for a loop at real-time priority: the camera's tracker in a process of its own
    (``runner.observe_in: process``) where the config file does not say where. A tracker
    thread would share the loop's interpreter lock at normal priority: where the machine
    keeps that thread from running while it holds the lock, the loop waits for it, whatever
    its own priority (docs/ui.md has the figures)."""
    defaults = getattr(rig, "runner_defaults", None)
    if defaults is None:
        return rig
    return replace(rig, runner_defaults={"observe_in": "process", **defaults})  # type: ignore[type-var]


def loop_at_priority(session: RunSession, priority: int,
                     also: Sequence[threading.Thread] = ()) -> Guard:
    """A guard for :meth:`RunSession.run_here`, on the loop's thread: asks for real-time
    ``priority`` (:func:`hil.timing.real_time_priority`) for it, for the rig's
    ``hardware_threads`` and for ``also`` once the rig's threads run (so they keep their
    own), says what the kernel granted in a note, a ``note`` event and the recording's
    ``run.json`` (``loop_priority``), and gives normal priority back when the run ends."""

    @contextlib.contextmanager
    def guard(stop: StopRequest) -> Iterator[None]:
        del stop
        parts = session.parts
        said = real_time_priority(priority, [*also, *([] if parts is None else
                                                     parts.hardware_threads)])
        session.note(said)
        session.events.publish("note", {"text": said})
        if parts is not None:  # before the recording's header is written
            parts.meta["loop_priority"] = said
        try:
            yield
        finally:
            normal_priority()

    return guard


def with_guards(*guards: Guard | None) -> Guard:
    """One guard that enters ``guards`` in order (``None`` s left out) and leaves them in
    reverse."""

    @contextlib.contextmanager
    def guard(stop: StopRequest) -> Iterator[None]:
        with contextlib.ExitStack() as stack:
            for g in guards:
                if g is not None:
                    stack.enter_context(g(stop))
            yield

    return guard


# -- the tap on the recording -----------------------------------------------------------------


@dataclass(frozen=True)
class TickView:
    """The newest tick: the runner's row (``q``, ``command`` in rad; ``p_e``, ``p_g`` (m, rad,
    base frame); ``t`` and the ``t_<phase>`` durations in s; see
    :class:`policies.episodes.Tick`), the camera frame it noted (or ``None``) and the
    episode it belongs to."""

    episode: int
    row: dict[str, Any]
    frame: Frame | None


class TickTap:
    """What the recorder tells the session, called on the loop's thread: cheap and
    non-blocking (see the module docstring)."""

    def __init__(self, events: EventLog, every_s: float,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.events = events
        self.latest: LatestSlot[TickView] = LatestSlot()
        self.every_s = every_s
        self.clock = clock
        self._next = 0.0
        self._last_t: float | None = None
        self._lock = threading.Lock()
        self._periods: collections.deque[float] = collections.deque(maxlen=PERIODS_KEPT)
        self.finished: list[dict[str, Any]] = []

    def episode_started(self, index: int, info: dict[str, Any]) -> None:
        self._last_t = None  # the ticks between episodes (going home) are not recorded
        self.events.publish("episode_started", {"index": index, **info})

    def tick(self, episode: int, row: dict[str, Any], frame: Frame | None) -> None:
        t = row.get("t")
        if isinstance(t, float):
            if self._last_t is not None:
                with self._lock:
                    self._periods.append(t - self._last_t)
            self._last_t = t
        self.latest.put(TickView(episode, row, frame))
        now = self.clock()
        if now >= self._next:
            self._next = now + self.every_s
            self.events.publish("tick", row)

    def episode_finished(self, index: int, status: str, summary: dict[str, Any],
                         cause: str | None, rows: int) -> None:
        entry = {"index": index, "status": status, "cause": cause, "rows": rows,
                 "summary": summary}
        self.finished.append(entry)
        self.events.publish("episode_finished", entry)

    def periods(self) -> list[float]:
        """The recent tick periods (s), oldest first: a copy."""
        with self._lock:
            return list(self._periods)


class ObservedEpisodeWriter(EpisodeWriter):
    """An episode writer that also shows each row to a :class:`TickTap`."""

    def __init__(self, run: RunRecorder, index: int, info: dict[str, Any], *, tap: TickTap,
                 **kwargs: Any) -> None:
        super().__init__(run, index, info, **kwargs)
        self.tap = tap

    def append(self, row: Any, frame: Frame | None = None) -> None:
        super().append(row, frame)
        if isinstance(row, dict):
            self.tap.tick(self.index, row, frame)

    def close(self, status: str, summary: Any = None, cause: str | None = None) -> Path:
        was_closed = self.closed
        path = super().close(status, summary, cause)
        if not was_closed:
            self.tap.episode_finished(self.index, status, dict(summary or {}), cause, self.rows)
        return path


class ObservedRecorder(RunRecorder):
    """A :class:`~hil.recorder.RunRecorder` whose episodes show their rows to ``tap``."""

    def __init__(self, directory: Path, n_joints: int, metadata: dict[str, Any], *,
                 tap: TickTap, video: bool = True) -> None:
        # The rows go to disk on a thread of their own: the loop never waits on an fsync.
        super().__init__(directory, n_joints, metadata, video=video, background=True)
        self.tap = tap

    def episode(self, index: int, info: Any = None, *,
                clock: Callable[[], float] | None = None) -> EpisodeWriter:
        writer = ObservedEpisodeWriter(self, index, dict(info or {}), tap=self.tap,
                                       flush_every=self.flush_every,
                                       flush_interval=self.flush_interval,
                                       clock=clock or self.clock, video=self.video,
                                       background=self.background)
        self.tap.episode_started(index, dict(info or {}))
        return writer


def _recorder_class() -> type[ObservedRecorder]:
    """:class:`ObservedRecorder` over the recorder :mod:`hil.recorder` holds when the run
    starts (looked up then, as the lifecycle is: a stand-in put there for a test reaches
    the session)."""
    import hil.recorder

    base = hil.recorder.RunRecorder
    if base is RunRecorder:
        return ObservedRecorder
    return type("ObservedRecorder", (ObservedRecorder, base), {})


# -- the session ------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunPlan:
    """What one run does: ``episodes`` reach episodes, ``seed`` of the mock's block
    placements, going home after each, and the camera's frames stored in the recording."""

    episodes: int = 10
    seed: int = 0
    return_home: bool = True
    video: bool = True
    torque_off_at_end: bool = False

    def __post_init__(self) -> None:
        if not 1 <= self.episodes <= 10_000:
            raise ValueError(f"episodes must be in [1, 10000], got {self.episodes!r}")


def servo_gains(bus: Any, model: RobotModel) -> dict[str, int] | None:
    """The P register of each joint's servo (joint name -> value), read once before the run;
    ``None`` where the family has no P register (Feetech only) or it could not be read (the
    sag under a load goes as 1/P: a recording says which loop it was made with)."""
    from hil.errors import ServoBusError

    profile = getattr(bus, "profile", None)
    reg = getattr(getattr(profile, "table", None), "P_COEFFICIENT", None)
    if reg is None or getattr(profile, "bus_kind", "") != "register":
        return None
    try:
        values = bus.sync_read_register(reg, [s.id for s in model.servos])
    except (ServoBusError, ValueError):
        return None
    return {s.joint: int(values[s.id]) for s in model.servos}


def close_bus(bus: Any, runner: PolicyRunner) -> bool:
    """Close the servo port at the end of a run; a failure is recorded as a safe stop of the
    runner (nothing more can be done on a port that will not close). Whether it closed."""
    port_failures: tuple[type[Exception], ...] = (*BUS_FAILURES, OSError)
    try:
        bus.close()
    except PROGRAMMING_ERRORS:
        raise
    except port_failures as err:
        runner.safe_stop(f"closing the port failed: {type(err).__name__}: {err}",
                         bus_alive=False)
        return False
    return True


class SessionState:
    """A run's state as its observers read it, each change published as a ``state`` event."""

    events: EventLog
    _state: str

    @property
    def state(self) -> str:
        return self._state

    @property
    def ended(self) -> bool:
        return self._state in ENDED

    def _set_state(self, state: str, **data: Any) -> None:
        self._state = state
        self.events.publish("state", {"state": state, **data})


class RunSession(SessionState):
    """One run of ``plan`` on ``rig``, recorded into ``out``; see the module docstring.

    :meth:`start` it, follow :meth:`status`, :attr:`events` and :meth:`latest_tick`,
    :meth:`stop` it, :meth:`join` it; or :meth:`run_here` on the caller's thread (a command
    line's). One session is one run.

    ``picture``: where the run's contact sheet goes (:mod:`hil.app.pictures`; default
    ``out/contact_sheet.png``), made when the rig has a camera.
    ``on_episode``: called with each episode's result once the rig has added its figures
    (the command line prints a line); ``note``: where the session's remarks go;
    ``summary_file``: a JSON file the summary is also written to (``fkdrl demo``'s
    ``summary.json``), however the run ends."""

    def __init__(self, rig: Rig, plan: RunPlan, out: Path, *,
                 tick_event_hz: float = TICK_EVENT_HZ, events: EventLog | None = None,
                 verb: str = "ui", picture: Path | None = None,
                 on_episode: Callable[[EpisodeResult], None] | None = None,
                 note: Callable[[str], None] = _say,
                 summary_file: Path | None = None) -> None:
        self.rig = rig
        self.plan = plan
        self.out = Path(out)
        self.verb = verb
        self.picture = self.out / "contact_sheet.png" if picture is None else Path(picture)
        self.on_episode = on_episode
        self.note = note
        self.summary_file = summary_file
        self.events = events or EventLog()
        self.tap = TickTap(self.events, 1.0 / tick_event_hz)
        self.stop_request = StopRequest()
        self.runner: PolicyRunner | None = None
        self.parts: RigParts | None = None
        self.recorder: RunRecorder | None = None
        self.outcome = SessionOutcome()
        self.summary: dict[str, Any] | None = None
        self.error: str | None = None
        self._state = IDLE
        self._started_at: float | None = None
        self._thread: threading.Thread | None = None

    # -- control ------------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is not None or self._state != IDLE:
            raise SessionError("this session was already started; one session is one run")
        self._set_state(STARTING)
        self._started_at = time.monotonic()
        self._thread = threading.Thread(target=self._main, name="fkdrl-run", daemon=True)
        self._thread.start()

    def run_here(self, guard: Guard | None = None
                 ) -> str:
        """The run on the caller's thread; its final state. ``guard(stop_request)``: a
        context the lifecycle runs in, entered once the runner exists (before the recording)
        and left once the summary is written: :func:`hil.runner.stop_on_signals`, so SIGINT
        and SIGTERM are the runner's stop request while the arm may move, and interrupt the
        rig's opening as they interrupt any command. A run that cannot be set up raises
        :class:`SessionError` (state ``refused``); a bug propagates after the runner's safe
        stop (state ``failed``), the summary written."""
        if self._thread is not None or self._state != IDLE:
            raise SessionError("this session was already started; one session is one run")
        self._set_state(STARTING)
        self._started_at = time.monotonic()
        try:
            state = self._run(guard)
        except SessionError as err:
            self.error = str(err)
            self._set_state(REFUSED, error=self.error)
            raise
        except BaseException as err:
            self.error = f"{type(err).__name__}: {err}"
            self._set_state(FAILED, error=self.error)
            raise
        self._set_state(state, error=self.error)
        return state

    def stop(self, reason: str = "stop requested") -> None:
        """Ask the loop to stop safely at its next tick (the runner's stop request)."""
        if self._state in ENDED or self.stop_request.is_set():
            return
        self.stop_request.request(reason)
        self._set_state(STOPPING)

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the run to end; whether it has."""
        if self._thread is not None:
            self._thread.join(timeout)
        return self._state in ENDED or self._thread is None

    def run(self) -> dict[str, Any]:
        """Start and wait: the run on the caller's thread's behalf; returns :meth:`status`."""
        self.start()
        self.join()
        return self.status()

    # -- what observers read --------------------------------------------------------------

    def latest_tick(self) -> TickView | None:
        return self.tap.latest.get()

    def latest_frame(self) -> Frame | None:
        """The camera's newest frame (also between episodes), else the newest tick's."""
        parts = self.parts
        camera = None if parts is None else parts.camera
        if camera is not None:
            frame: Frame | None = camera.peek()
            if frame is not None:
                return frame
        view = self.latest_tick()
        return None if view is None else view.frame

    def episodes(self) -> list[dict[str, Any]]:
        """The episodes finished so far (complete or stopped), in order."""
        return list(self.tap.finished)

    def loop_timing(self) -> dict[str, Any]:
        """The recent tick periods: rate, and jitter (the period's distance from the
        requested one) p50/p99, in s."""
        periods = np.array(self.tap.periods(), dtype=float)
        runner = self.runner
        requested = runner.config.rate_hz if runner is not None else None
        out: dict[str, Any] = {"requested_hz": requested, "ticks": int(periods.size)}
        if periods.size and requested:
            jitter = np.abs(periods - 1.0 / requested)
            out.update(period_median_s=float(np.median(periods)),
                       achieved_hz=float(1.0 / np.mean(periods)),
                       jitter_p50_s=float(np.percentile(jitter, 50)),
                       jitter_p99_s=float(np.percentile(jitter, 99)))
        return out

    def snapshot(self) -> dict[str, Any] | None:
        """The newest tick for a reader: joints commanded and measured (rad, in the order of
        ``joints``), the tool by kinematics, the target and the tool seen (m, rad, base
        frame), the tool's error to the target (m), the tick's phases (s) and the loop's
        recent timing; ``None`` before the first tick."""
        from hil.app.views import tool_error_m

        view = self.latest_tick()
        if view is None:
            return None
        row = view.row
        return {
            "episode": view.episode, "step": row.get("step"), "tick": row.get("tick"),
            "t": row.get("t"), "q": row.get("q"), "command": row.get("command"),
            "joints": None if self.parts is None else list(self.parts.model.joint_names),
            "p_e": row.get("p_e"), "p_g": row.get("p_g"), "p_obs": row.get("p_obs"),
            "tool_error_m": tool_error_m(row), "d": row.get("d"), "fault": row.get("fault"),
            "frame_seq": row.get("frame_seq"),
            "phases_s": {k[2:]: v for k, v in row.items()
                         if k.startswith("t_") and isinstance(v, float) and math.isfinite(v)},
            "loop": self.loop_timing()}

    def frame_marks(self) -> tuple[int, Any, dict[str, Any] | None, Any] | None:
        """The camera's newest frame's number and image, with the tick row and the block's
        detection to mark on it; ``None`` before the first frame. The marks are the newest
        tick's when that tick saw this frame; a frame captured after it (between episodes,
        the arm on its way to look for the next block) has none."""
        frame = self.latest_frame()
        if frame is None:
            return None
        view = self.latest_tick()
        runner = self.runner
        row = detection = None
        if view is not None and frame.seq <= view.row.get("frame_seq", -1):
            row = {**view.row, "episode": view.episode}
            detection = None if runner is None else runner.last_detection
        return frame.seq, frame.image, row, detection

    def run_view(self) -> tuple[int, Any] | None:
        """The camera's newest frame drawn for a person (:func:`hil.app.views.draw_run_view`,
        the marks of :meth:`frame_marks`) and its number; ``None`` before the first frame.
        Runs on the caller's thread."""
        from hil.app.views import draw_run_view

        marks = self.frame_marks()
        if marks is None:
            return None
        seq, image, row, detection = marks
        parts = self.parts
        return seq, draw_run_view(image, None if parts is None else parts.calibration, row,
                                  detection)

    def status(self) -> dict[str, Any]:
        episodes = self.episodes()
        view = self.latest_tick()
        frame = self.latest_frame()
        runner = self.runner
        return {
            "state": self._state, "rig": self.rig.name,
            "robot": None if self.parts is None else self.parts.model.name,
            "episodes_planned": self.plan.episodes, "episodes_done": len(episodes),
            "successes": sum(1 for e in episodes if e["summary"].get("success")),
            "episode": None if view is None else view.episode,
            "elapsed_s": None if self._started_at is None else
            time.monotonic() - self._started_at,
            "stop_requested": self.stop_request.reason or None,
            "safe_stops": [] if runner is None else list(runner.stops),
            "error": self.error, "recording": str(self.out),
            "calibration": None if self.parts is None else
            (self.parts.meta.get("calibration") or {}).get("path"),
            "frame_seq": None if frame is None else frame.seq,
            "tick": None if view is None else view.row.get("tick"),
            "last_event": self.events.last_seq,
            "loop": self.loop_timing(), "summary": self.summary,
        }

    # -- the run, on its thread ------------------------------------------------------------

    def _main(self) -> None:
        try:
            state = self._run(None)
        except SessionError as err:
            self.error = str(err)
            state = REFUSED
        except BaseException as err:  # a bug: the runner stopped the arm; say what it was
            log.exception("the run failed")
            self.error = f"{type(err).__name__}: {err}"
            state = FAILED
        self._set_state(state, error=self.error)

    def _run(self, guard: Guard | None) -> str:
        # Looked up when the run starts (a stand-in for the lifecycle reaches this one).
        from hil.runner import run_lifecycle

        parts = self.parts = self.rig.open(self.plan.seed)
        if self.stop_request.is_set():  # stopped while the rig opened: touch nothing
            self._close_parts(parts)
            self.error = f"stopped before the arm was enabled: {self.stop_request.reason}"
            return STOPPED
        try:
            runner = self.runner = PolicyRunner(
                parts.bus, parts.model, parts.policy, config=parts.config,
                safety=parts.safety, camera=parts.camera, locator=parts.locator,
                task=parts.task, observer=parts.observer, stop=self.stop_request)
        except BaseException:
            self._close_parts(parts)
            raise
        if self._state == STARTING:
            self._set_state(RUNNING)
        sheet = None
        if parts.camera is not None:
            from hil.app.pictures import ContactSheet

            sheet = ContactSheet(self.picture)

        def after(result: EpisodeResult) -> None:
            if parts.after_episode is not None:
                parts.after_episode(result)
            if self.on_episode is not None:
                self.on_episode(result)
            if sheet is not None:
                self._add_tile(sheet, parts, runner, result)

        # Whatever happens from here (a safe stop, a refusal, even a bug), the arm is stopped
        # safely and run.json gets its summary before this returns or the error propagates.
        outcome = self.outcome
        with contextlib.ExitStack() as stack:
            if guard is not None:
                stack.enter_context(guard(self.stop_request))
            try:
                self.recorder = runner.recorder = _recorder_class()(
                    self.out, parts.model.n_joints, self._metadata(parts), tap=self.tap,
                    video=self.plan.video)
                run_lifecycle(runner, self.plan.episodes, target=parts.target,
                              before_episode=parts.before_episode, after_episode=after,
                              return_home=self.plan.return_home,
                              skip_refused=parts.skip_refused,
                              torque_off_at_end=self.plan.torque_off_at_end, outcome=outcome)
            finally:
                port_ok = self._close_parts(parts, runner)
                self.summary = self._summarize(parts, runner, sheet)
                if self.recorder is not None:
                    self.recorder.finish(self.summary)
                if self.summary_file is not None:
                    with open(self.summary_file, "w", encoding="utf-8") as f:
                        json.dump(self.summary, f, indent=2)
        if isinstance(outcome.refusal, SafetyError):
            self.error = f"not enabling torque: {outcome.refusal}"
            return REFUSED
        if outcome.refusal is not None:
            self.error = f"target refused: {outcome.refusal}"
            return REFUSED
        return STOPPED if outcome.stop is not None or not port_ok else FINISHED

    def _summarize(self, parts: RigParts, runner: PolicyRunner,
                   sheet: Any) -> dict[str, Any]:
        """The runner's summary, the recording, the rig's figures and the contact sheet."""
        from hil.recorder import _clean

        outcome = self.outcome
        summary = summarize(outcome.results, runner, outcome.refused)
        summary["recording"] = str(self.out)
        summary["per_episode"] = [{"index": r.index, "status": r.status, "steps": r.steps,
                                   "pos_error_fk_m": r.pos_error,
                                   **{k: r.extra[k] for k in ("true_pos_error",
                                                              "true_success") if k in r.extra}}
                                  for r in outcome.results]
        if parts.summary_extra is not None:
            summary.update(parts.summary_extra(outcome.results))
        if sheet is not None:
            try:
                path = sheet.write()
            except (OSError, ValueError) as err:  # the picture is a by-product
                self.note(f"  (no contact sheet: {err})")
                path = None
            if path is not None:
                summary["picture"] = str(path)
        cleaned: dict[str, Any] = _clean(summary)
        return cleaned

    def _add_tile(self, sheet: Any, parts: RigParts, runner: PolicyRunner,
                  result: EpisodeResult) -> None:
        """The episode's tile on the contact sheet: the camera's frame now (the arm at its
        final pose, before it goes home), else the last one the loop saw."""
        from hil.app.pictures import episode_lines, episode_tile

        camera = parts.camera
        frame = None
        try:
            if not self.stop_request.is_set():  # a stop goes home at once, unwaited
                clock = getattr(camera, "clock", time.monotonic)
                frame = camera.wait_for_frame(
                    after=clock(), timeout=10.0 if getattr(camera, "triggered", False) else 2.0)
        except Exception as err:  # the picture is a by-product; never lose the run over it
            self.note(f"  (no final frame: {err})")
        frame = frame or runner.last_frame
        if frame is None:
            return
        view = self.tap.latest.get()
        row = view.row if view is not None and view.episode == result.index else {}
        extra = result.extra
        true_tool = extra.get("true_tool_pose")
        judge = parts.config.judge
        lines = episode_lines(
            result.index, result.status, result.success, result.steps,
            judge=judge, true_m=extra.get("true_pos_error"),
            judged_m=extra.get("obs_pos_error") if judge == "camera" else result.pos_error,
            seen_m=extra.get("obs_pos_error"))
        try:
            sheet.add(episode_tile(
                frame.image, parts.calibration, target_m=result.target[:3],
                tool_m=true_tool[:3] if true_tool is not None else row.get("p_e"),
                seen_m=extra.get("obs_pose") or row.get("p_obs"),
                detection=result.detection or runner.last_detection, lines=lines))
        except Exception as err:  # the picture is a by-product; never lose the run over it
            self.note(f"  (no picture of episode {result.index}: {err})")

    def _close_parts(self, parts: RigParts, runner: PolicyRunner | None = None) -> bool:
        if parts.camera is not None:
            parts.camera.stop()
        try:
            if runner is not None:
                return close_bus(parts.bus, runner)
            parts.bus.close()
            return True
        finally:
            parts.close()

    def _metadata(self, parts: RigParts) -> dict[str, Any]:
        """run.json's header: the robot, the policy, the calibration, the settings, the
        command line, the servos' P gains; then what the rig says of itself, the verb and
        the plan."""
        policy = parts.policy
        return {
            "robot": {"name": parts.model.name, "sha256": parts.model.sha256,
                      "source": parts.model.source, "joints": list(parts.model.joint_names)},
            "policy": {"path": str(policy.path), "sha256": sha256_file(policy.path),
                       "metadata": policy.metadata.to_props()},
            "calibration": None, "runner": asdict(parts.config),
            "safety": asdict(parts.safety), "argv": sys.argv[1:],
            "servo_p_gain": servo_gains(parts.bus, parts.model),
            **parts.meta, "verb": self.verb, "plan": asdict(self.plan),
        }
