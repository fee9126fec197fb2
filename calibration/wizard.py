"""``fkdrl calibrate wizard``: servos, camera intrinsics, extrinsics and a final check, in one
calibration file.

Steps run in the order of :data:`calibration.store.STEPS`. The file is written after every
step, with each step's status (``done``, ``skipped``, ``pending``), so an interrupted wizard
resumes where it stopped; ``skip`` leaves a step out, ``redo`` runs a finished one again.
The extrinsics come from a board lying on the table (``extrinsics="table"``) or from a board
carried by the arm (``extrinsics="hand-eye"``, :mod:`calibration.handeye`); after hand-eye
extrinsics the check lays the table board down and compares, an independent test.

The wizard talks to the world only through a :class:`WizardEnv`: :class:`HardwareEnv` (a real
servo bus, a real camera and a person at the terminal) or :class:`MockEnv`, where the mock
robot's PyBullet world plays the person: it turns the limp joints, holds the board in front of
the virtual camera, lays the table board down and puts the block on the table, so the whole
wizard runs unattended. Only :class:`MockEnv` imports pybullet.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from calibration.boards import (
    BoardSpec,
    default_intrinsics_board,
    default_table_board,
    default_tool_board,
    face_up_board_pose,
)
from calibration.camera import FloatArray
from calibration.extrinsics import check_extrinsics, extrinsics_from_table_boards
from calibration.handeye import HandEyeSample, calibrate_hand_eye
from calibration.intrinsics import calibrate_intrinsics, capture_views, detect_board
from calibration.servos import Operator, calibrate_servos
from calibration.store import (
    STEPS,
    Calibration,
    CalibrationFileError,
    TableBoard,
    load_calibration,
    save_calibration,
)
from policies.robot import RobotModel, ServoSpec


class WizardError(RuntimeError):
    """A step could not be completed; the message says what to do."""


class WizardEnv(Protocol):
    """What the wizard needs from the world."""

    operator: Operator

    def say(self, text: str) -> None: ...

    def confirm(self, question: str) -> bool: ...

    def open_bus(self, model: RobotModel, servo_map: Sequence[ServoSpec] | None = None
                 ) -> Any: ...

    def intrinsics_frames(self, board: BoardSpec) -> Iterable[npt.NDArray[np.uint8]]: ...

    def table_board_frame(self, board: BoardSpec, T_base_board: FloatArray
                          ) -> npt.NDArray[np.uint8]: ...

    def check_frame(self, board: BoardSpec, T_base_board: FloatArray
                    ) -> npt.NDArray[np.uint8]: ...

    def hand_eye_samples(self, model: RobotModel, board: BoardSpec,
                         servo_map: Sequence[ServoSpec] | None) -> Iterator[HandEyeSample]: ...

    def close(self) -> None: ...


def centred_table_board_pose(board: BoardSpec, model: RobotModel) -> FloatArray:
    """``T_base_board`` of ``board`` lying face up, centred on the robot's workspace, its ``x``
    axis along the base ``x`` axis (so its ``y`` axis points to base ``-y``)."""
    x0, y0, x1, y1 = board.extent()
    ws = model.workspace
    cx, cy = sum(ws.x) / 2.0, sum(ws.y) / 2.0
    return face_up_board_pose(cx - (x0 + x1) / 2.0, cy + (y0 + y1) / 2.0, 0.0, model.table_height)


EXTRINSICS_METHODS = ("table", "hand-eye")


@dataclass
class WizardOptions:
    """``extrinsics``: ``"table"`` (board lying at ``T_base_board``) or ``"hand-eye"``
    (``tool_board`` carried by the arm through ``hand_eye_poses`` poses)."""

    intrinsics_board: BoardSpec = field(default_factory=default_intrinsics_board)
    table_board: BoardSpec = field(default_factory=default_table_board)
    T_base_board: FloatArray | None = None
    intrinsics_views: int = 15
    extrinsics: str = "table"
    tool_board: BoardSpec = field(default_factory=default_tool_board)
    hand_eye_poses: int = 10
    skip: frozenset[str] = frozenset()
    redo: frozenset[str] = frozenset()
    fresh: bool = False


def run_wizard(model: RobotModel, out: str | Path, env: WizardEnv,
               options: WizardOptions | None = None) -> Calibration:
    """Run (or resume) the wizard; returns the calibration as saved to ``out``."""
    opts = options or WizardOptions()
    if opts.extrinsics not in EXTRINSICS_METHODS:
        raise WizardError(f"unknown extrinsics method {opts.extrinsics!r}; use "
                          + " or ".join(EXTRINSICS_METHODS))
    for name in (*opts.skip, *opts.redo):
        if name not in STEPS:
            raise WizardError(f"unknown step {name!r}; the steps are {', '.join(STEPS)}")
    path = Path(out)
    if path.exists() and not opts.fresh:
        try:
            cal = load_calibration(path, model)
        except CalibrationFileError as err:
            raise WizardError(f"{err}\n(start over with --fresh to replace the file)") from err
        env.say(f"Resuming {path}: " + ", ".join(f"{k} {v}" for k, v in cal.steps.items()))
    else:
        cal = Calibration.empty(model)
    T_base_board = opts.T_base_board if opts.T_base_board is not None else \
        centred_table_board_pose(opts.table_board, model)
    runners: dict[str, Callable[[Calibration], Calibration]] = {
        "servos": lambda c: _step_servos(c, model, env),
        "intrinsics": lambda c: _step_intrinsics(c, env, opts),
        "extrinsics": (lambda c: _step_hand_eye(c, env, model, opts))
        if opts.extrinsics == "hand-eye" else
        (lambda c: _step_extrinsics(c, env, opts.table_board, T_base_board)),
        "check": lambda c: _step_check(c, env, model, opts.table_board, T_base_board),
    }
    for i, step in enumerate(STEPS, 1):
        status = cal.steps.get(step, "pending")
        title = f"[{i}/{len(STEPS)}] {step}"
        if step in opts.skip:
            if status != "done":
                cal = cal.with_step(step, "skipped")
            env.say(f"{title}: skipped")
            save_calibration(path, cal)
            continue
        if status == "done" and step not in opts.redo:
            env.say(f"{title}: already done (redo it with --redo {step})")
            continue
        if not env.confirm(f"{title}: run this step now?"):
            cal = cal.with_step(step, "skipped")
            env.say(f"{title}: skipped")
            save_calibration(path, cal)
            continue
        env.say(f"{title}")
        cal = runners[step](cal)
        save_calibration(path, cal)
        env.say(f"{title}: done, saved to {path}")
    return cal


# --------------------------------------------------------------------------------------------
# Steps
# --------------------------------------------------------------------------------------------


def _step_servos(cal: Calibration, model: RobotModel, env: WizardEnv) -> Calibration:
    bus = env.open_bus(model)
    try:
        result = calibrate_servos(bus, model, env.operator)
    finally:
        bus.close()
    for w in result.warnings:
        env.say(f"  warning: {w}")
    for j in result.joints:
        lo, hi = (math.degrees(v) for v in j.range_rad)
        env.say(f"  {j.spec.joint:<10} id {j.spec.id:>3}  zero {j.spec.zero_ticks:>5} ticks  "
                f"direction {j.spec.direction:+d}  range {lo:+7.1f} .. {hi:+7.1f} deg")
    # Verify: with the new map, the reference pose must read as itself.
    q_ref = np.array(result.q_ref)
    bus = env.open_bus(model, result.servo_map)
    try:
        env.operator.hold_reference_pose(q_ref)
        q = np.asarray(bus.read_joint_positions())
    finally:
        bus.close()
    err = float(np.degrees(np.max(np.abs(q - q_ref))))
    env.say(f"  check: the reference pose reads within {err:.2f} deg with the new servo map")
    report = result.report()
    report["reference_check_deg"] = err
    return cal.with_step("servos", "done", servo_map=result.servo_map, servo_report=report)


def _step_intrinsics(cal: Calibration, env: WizardEnv, opts: WizardOptions) -> Calibration:
    board = opts.intrinsics_board
    env.say(f"  Hold the {board.kind} ({board.cols} x {board.rows}, {board.square * 1000:.0f} "
            "mm squares) in front of the camera: all over the image, near and far, tilted up "
            "to 45 degrees. Each view is taken when the board is still.")
    views = []
    last = ""
    for state, kept, msg in capture_views(env.intrinsics_frames(board), board,
                                          target_views=opts.intrinsics_views):
        if kept is not None:
            views = list(state.views)
            env.say(f"  {msg}")
        elif msg != last and state.frames_seen % 30 == 1:
            env.say(f"  {msg}")
        last = msg
    if len(views) < 4:
        raise WizardError(f"only {len(views)} views captured; at least 4 are needed")
    res = calibrate_intrinsics(views, board)
    env.say(f"  RMS {res.rms:.3f} px from {len(res.view_errors)} views"
            + (f", rejected {', '.join(n for n, _, _ in res.rejected)}" if res.rejected else ""))
    env.say("  " + res.coverage.text().replace("\n", "\n  "))
    for w in res.coverage.warnings():
        env.say(f"  warning: {w}")
    return cal.with_step("intrinsics", "done", camera=res.camera, camera_report=res.to_dict())


def _step_extrinsics(cal: Calibration, env: WizardEnv, board: BoardSpec,
                     T_base_board: FloatArray) -> Calibration:
    if cal.camera is None:
        raise WizardError("extrinsics need the camera intrinsics: run the intrinsics step "
                          "first (or --redo intrinsics)")
    img = env.table_board_frame(board, T_base_board)
    view = detect_board(img, board, "table")
    if view is None:
        raise WizardError("the table board was not found in the camera image")
    res = extrinsics_from_table_boards([view], [T_base_board], cal.camera)
    env.say(f"  camera at {np.round(res.T_base_cam[:3, 3], 4).tolist()} m (base frame); "
            f"residual {res.rms_px:.2f} px, {res.residual_mm:.2f} mm RMS "
            f"(max {res.max_mm:.2f} mm)")
    return cal.with_step("extrinsics", "done", T_base_cam=res.T_base_cam,
                         extrinsics_report=res.to_dict(),
                         table_board=TableBoard(board, T_base_board))


def _step_hand_eye(cal: Calibration, env: WizardEnv, model: RobotModel,
                   opts: WizardOptions) -> Calibration:
    from calibration.extrinsics import ExtrinsicsError

    if cal.camera is None:
        raise WizardError("extrinsics need the camera intrinsics: run the intrinsics step "
                          "first (or --redo intrinsics)")
    if cal.servo_map is None:
        env.say("  warning: the servos are not calibrated; the joint readings use the robot "
                "file's servo map, and a wrong zero offset biases the camera pose")
    board = opts.tool_board
    env.say(f"  Fix the {board.kind} board ({board.cols} x {board.rows}, "
            f"{board.square * 1000:.0f} mm squares) firmly to the tool, then show it to the "
            f"camera at {opts.hand_eye_poses} poses, turning different joints between them.")
    try:
        res = calibrate_hand_eye(env.hand_eye_samples(model, board, cal.servo_map), board,
                                 model, cal.camera, max_views=opts.hand_eye_poses,
                                 on_view=env.say)
    except ExtrinsicsError as err:
        raise WizardError(f"hand-eye calibration failed: {err}") from err
    env.say("  " + res.text().replace("\n", "\n  "))
    return cal.with_step("extrinsics", "done", T_base_cam=res.T_base_cam,
                         extrinsics_report=res.report())


def _step_check(cal: Calibration, env: WizardEnv, model: RobotModel, board: BoardSpec,
                T_base_board: FloatArray) -> Calibration:
    if cal.camera is None or cal.T_base_cam is None:
        raise WizardError("the check needs intrinsics and extrinsics")
    if cal.table_board is None:
        # Extrinsics from the board on the arm: the table board, laid at a known pose, is an
        # independent test of them, and stays recorded for `fkdrl calibrate check`.
        tb = TableBoard(board, T_base_board)
        img = env.table_board_frame(tb.board, tb.T_base_board)
    else:
        tb = cal.table_board
        img = env.check_frame(tb.board, tb.T_base_board)
    view = detect_board(img, tb.board, "check")
    if view is None:
        raise WizardError("the table board was not found for the check")
    chk = check_extrinsics(view, tb.T_base_board, cal.camera, cal.T_base_cam)
    env.say("  " + chk.text().replace("\n", "\n  "))
    report = dict(cal.extrinsics_report)
    report["check"] = chk.to_dict()
    extra = getattr(env, "block_check", None)
    if extra is not None:
        block = extra(cal, model)
        env.say(f"  block localization on {block['placements']} placements: mean error "
                f"{block['mean_mm']:.2f} mm, median yaw error {block['median_yaw_deg']:.2f} deg")
        report["block_check"] = block
    if not chk.ok:
        raise WizardError("the check failed: " + chk.text())
    return cal.with_step("check", "done", extrinsics_report=report, table_board=tb)


# --------------------------------------------------------------------------------------------
# Hardware
# --------------------------------------------------------------------------------------------


STILL_TOLERANCE_DEG = 0.5
"""Largest change of a joint reading while a hand-eye view is taken."""


class HardwareEnv:
    """A real bus on ``port`` (``protocol``), a camera from ``camera`` (see
    :func:`hil.camera.open_source`) and a person at the terminal."""

    def __init__(self, port: str | None, protocol: str, camera: str | None,
                 input_fn: Callable[[str], str] = input,
                 print_fn: Callable[[str], None] = print) -> None:
        from calibration.servos import TerminalOperator

        self.port, self.protocol, self.camera = port, protocol, camera
        self.input, self.print = input_fn, print_fn
        self.operator: Operator = TerminalOperator(input_fn=input_fn, print_fn=print_fn)
        self._source: Any = None

    def say(self, text: str) -> None:
        self.print(text)

    def confirm(self, question: str) -> bool:
        answer = self.input(f"{question} [Y/n] ").strip().lower()
        return answer in ("", "y", "yes")

    def open_bus(self, model: RobotModel, servo_map: Sequence[ServoSpec] | None = None) -> Any:
        from hil.bus import open_bus

        if not self.port:
            raise WizardError("the servo step needs --port (or skip it with --skip servos)")
        return open_bus(self.port, self.protocol, model, servo_map)

    def _frames(self) -> Iterator[npt.NDArray[np.uint8]]:
        from hil.camera import open_source

        if not self.camera:
            raise WizardError("camera steps need --camera (or skip them)")
        if self._source is None:
            self._source = open_source(self.camera)
        misses = 0
        while misses < 100:
            frame = self._source.read()
            misses = 0 if frame is not None else misses + 1
            if frame is not None:
                yield frame
        raise WizardError(f"camera {self.camera!r} stopped giving frames")

    def intrinsics_frames(self, board: BoardSpec) -> Iterable[npt.NDArray[np.uint8]]:
        return self._frames()

    def _board_frame(self, board: BoardSpec, tries: int = 100) -> npt.NDArray[np.uint8]:
        for k, frame in enumerate(self._frames()):
            if detect_board(frame, board) is not None or k >= tries:
                return frame
        raise WizardError("camera stopped")

    def table_board_frame(self, board: BoardSpec, T_base_board: FloatArray
                          ) -> npt.NDArray[np.uint8]:
        o = T_base_board[:3, 3]
        ax = T_base_board[:3, 0]
        self.input(f"Lay the {board.kind} board face up with its origin corner at x={o[0]:.3f}, "
                   f"y={o[1]:.3f} m and its x axis towards ({ax[0]:+.2f}, {ax[1]:+.2f}) in the "
                   "base frame (see docs/calibration.md), then press Enter ")
        return self._board_frame(board)

    def check_frame(self, board: BoardSpec, T_base_board: FloatArray) -> npt.NDArray[np.uint8]:
        self.input("Leave (or put back) the table board where it was, then press Enter ")
        return self._board_frame(board)

    def _fresh_frame(self, flush: int = 5) -> npt.NDArray[np.uint8]:
        """A frame taken now: cameras queue a few frames, so the oldest ones are dropped."""
        frames = self._frames()
        frame = next(frames)
        for _ in range(flush):
            frame = next(frames)
        return frame

    def hand_eye_samples(self, model: RobotModel, board: BoardSpec,
                         servo_map: Sequence[ServoSpec] | None) -> Iterator[HandEyeSample]:
        """Torque off; at each Enter, a fresh frame and the joint readings (read before and
        after the frame: a pose whose readings differ by more than
        :data:`STILL_TOLERANCE_DEG` was not held still and is taken again). Ends on ``done``."""
        bus = self.open_bus(model, servo_map)
        try:
            bus.set_torque(False)
            self.print("Torque is off: move the arm by hand (the board fixed to the tool) so "
                       "that the camera sees the whole board, and hold it still.")
            k = 0
            while True:
                answer = self.input(f"pose {k + 1}: press Enter to take it, or type done ")
                if answer.strip().lower() in ("done", "d", "q", "quit"):
                    return
                q0 = np.asarray(bus.read_joint_positions(), dtype=np.float64)
                frame = self._fresh_frame()
                q1 = np.asarray(bus.read_joint_positions(), dtype=np.float64)
                moved = float(np.degrees(np.max(np.abs(q1 - q0))))
                if moved > STILL_TOLERANCE_DEG:
                    self.print(f"  the arm moved {moved:.1f} deg while the view was taken: "
                               "hold it still and press Enter again")
                    continue
                yield HandEyeSample(f"pose{k:02d}", frame, (q0 + q1) / 2.0)
                k += 1
        finally:
            bus.close()

    def close(self) -> None:
        if self._source is not None:
            self._source.close()


# --------------------------------------------------------------------------------------------
# Mock: the PyBullet world plays the person
# --------------------------------------------------------------------------------------------


class MockOperator:
    """Turns the limp joints of the mock robot the way a person would (and says nothing)."""

    def __init__(self, mock: Any, say: Callable[[str], None], step_deg: float = 2.0) -> None:
        self.mock = mock
        self.model: RobotModel = mock.model
        self._say = say
        self.step = math.radians(step_deg)
        self.q = self.model.home_q.copy()

    def say(self, text: str) -> None:
        self._say(f"  (mock) {text}")

    def _put(self, q: npt.NDArray[np.float64]) -> None:
        # The person holds the arm still at q; with the physics not stepping in lock-step
        # mode, the joints stay exactly where they were put.
        self.q = np.asarray(q, dtype=np.float64).copy()
        with self.mock.world_lock:
            self.mock.world.reset_joints(self.q)
            self.mock.world.set_joint_motors(self.mock.joint_targets(), self.model.max_speed,
                                             self.mock.torque_enabled())

    def _path(self, j: int, to: float, sample: Callable[[], None]) -> None:
        start = self.q[j]
        n = max(1, math.ceil(abs(to - start) / self.step))
        for a in np.linspace(start, to, n + 1)[1:]:
            q = self.q.copy()
            q[j] = a
            self._put(q)
            sample()

    def hold_reference_pose(self, q_ref: npt.NDArray[np.float64]) -> None:
        self._put(q_ref)

    def hold_pose(self, q: npt.NDArray[np.float64]) -> None:
        """Move the limp arm to ``q`` (rad) and hold it there."""
        self._put(q)

    def turn_positive(self, joint: int, name: str, sample: Callable[[], None]) -> None:
        upper = self.model.joints[joint].upper
        self._path(joint, min(self.q[joint] + math.radians(25.0), upper - 1e-3), sample)

    def sweep(self, joint: int, name: str, lower: float, upper: float,
              sample: Callable[[], None]) -> None:
        start = self.q[joint]
        self._path(joint, lower, sample)
        self._path(joint, upper, sample)
        self._path(joint, start, sample)

    def park(self) -> None:
        """Out of the camera's way: the arm folded up and turned away from the workspace."""
        q = self.model.home_q.copy()
        q[0] = self.model.joints[0].upper * 0.95
        self._put(q)


class MockEnv:
    """The mock robot (lock-step) and the mock world's virtual camera, with lens distortion
    (:func:`hil.sim.camera.default_virtual_camera`). With ``servo_faults`` the servos have
    random zero offsets and the last one is mounted reversed, so the servo step has something
    to find; without, they are mounted as the robot file says (like the demo's mock robot).
    ``true_*`` attributes hold what the calibration should recover."""

    def __init__(self, model: RobotModel, protocol: str = "feetech", seed: int = 0,
                 print_fn: Callable[[str], None] = print, *, servo_faults: bool = True,
                 block_placements: int = 10) -> None:
        from hil.mock import FaultConfig, MockRobot
        from hil.sim.camera import default_virtual_camera

        rng = np.random.default_rng(seed)
        n = model.n_joints
        nominal = model.servos
        if servo_faults:
            offsets = tuple(int(v) for v in rng.integers(-300, 301, n))
            flipped = n - 1  # the last servo is mounted the other way round
        else:
            offsets, flipped = (0,) * n, -1
        self.true_servo_map = tuple(
            ServoSpec(s.joint, s.id, s.family, s.model, s.ticks_per_rev,
                      -s.direction if k == flipped else s.direction,
                      (s.zero_ticks + offsets[k]) % s.ticks_per_rev)
            for k, s in enumerate(nominal))
        base_map = tuple(ServoSpec(s.joint, s.id, s.family, s.model, s.ticks_per_rev,
                                   t.direction, s.zero_ticks)
                         for s, t in zip(nominal, self.true_servo_map, strict=True))
        self.mock = MockRobot(model, protocol, realtime=False, timing=False, seed=seed,
                              servo_map=base_map, faults=FaultConfig(zero_offset=offsets))
        self.model = model
        self.protocol = protocol
        self.print = print_fn
        self.rng = rng
        self.block_placements = block_placements
        self.operator = MockOperator(self.mock, self.say)
        self.camera = default_virtual_camera(self.mock.world, lock=self.mock.world_lock)
        self.true_camera = self.camera.intrinsics
        self.true_T_base_cam = self.camera.T_base_cam
        self._boards: dict[BoardSpec, Any] = {}

    def say(self, text: str) -> None:
        self.print(text)

    def confirm(self, question: str) -> bool:
        return True

    def open_bus(self, model: RobotModel, servo_map: Sequence[ServoSpec] | None = None) -> Any:
        from hil.bus import open_bus

        return open_bus(self.mock.url, self.protocol, model, servo_map)

    def _board(self, board: BoardSpec) -> Any:
        if board not in self._boards:
            far = np.eye(4)
            far[:3, 3] = [0.0, 0.0, -50.0]
            from hil.sim.camera import SimBoard

            self._boards[board] = SimBoard(self.mock.world, board, far, self.mock.world_lock)
        return self._boards[board]

    def _hide_boards(self) -> None:
        for b in self._boards.values():
            b.hide()

    def intrinsics_frames(self, board: BoardSpec) -> Iterator[npt.NDArray[np.uint8]]:
        from hil.sim.camera import random_board_poses

        self.operator.park()
        self._hide_boards()
        sb = self._board(board)
        for T in random_board_poses(self.camera.intrinsics.without_distortion(),
                                    self.camera.T_base_cam, board, 200, self.rng):
            sb.set_pose(T)
            img = self.camera.render()
            for _ in range(3):  # held still for three frames
                yield img
        sb.hide()

    def table_board_frame(self, board: BoardSpec, T_base_board: FloatArray
                          ) -> npt.NDArray[np.uint8]:
        from hil.sim.camera import PAPER_THICKNESS

        self.operator.park()
        self._hide_boards()
        T = np.asarray(T_base_board, dtype=np.float64).copy()
        T[2, 3] += PAPER_THICKNESS
        self._board(board).set_pose(T)
        with self.mock.world_lock:
            self.mock.world.place_block(3.0, 3.0, 0.0)  # far off the table, out of view
        return self.camera.render()

    def check_frame(self, board: BoardSpec, T_base_board: FloatArray) -> npt.NDArray[np.uint8]:
        return self.table_board_frame(board, T_base_board)

    def hand_eye_samples(self, model: RobotModel, board: BoardSpec,
                         servo_map: Sequence[ServoSpec] | None) -> Iterator[HandEyeSample]:
        """The person carries ``board`` on the tool (:func:`hil.sim.camera.tool_board_mount`)
        through poses that keep it in view (:func:`hil.sim.camera.carried_board_poses`);
        the joints are read through the servo bus with ``servo_map``, as on the real arm."""
        from hil.sim.camera import carried_board_poses, tool_board_mount
        from policies.kinematics import fk

        self._hide_boards()
        with self.mock.world_lock:
            self.mock.world.place_block(3.0, 3.0, 0.0)  # far off the table, out of view
        T_ee_board = tool_board_mount()
        sb = self._board(board)
        bus = self.open_bus(model, servo_map)
        try:
            bus.set_torque(False)
            poses = carried_board_poses(model, self.camera.intrinsics, self.camera.T_base_cam,
                                        board, T_ee_board, self.rng)
            for k, q in enumerate(poses):
                self.operator.hold_pose(q)
                sb.set_pose(fk(model, q) @ T_ee_board)
                image = self.camera.render()
                yield HandEyeSample(f"pose{k:02d}", image,
                                    np.asarray(bus.read_joint_positions(), dtype=np.float64))
        finally:
            bus.close()
            sb.hide()
            self.operator.park()

    def block_check(self, cal: Calibration, model: RobotModel) -> dict[str, Any]:
        """Block localization with the calibration just made, against the simulator's truth."""
        from calibration.localize import locate_block
        from policies.targets import fold_quarter_turn, sample_blocks

        self._hide_boards()
        self.operator.park()
        errs, yaws, found = [], [], 0
        xy, yaw = sample_blocks(model, self.rng, self.block_placements)
        for p, a in zip(xy, yaw, strict=True):
            with self.mock.world_lock:
                self.mock.world.place_block(float(p[0]), float(p[1]), float(a))
            det = locate_block(self.camera.render(), cal, model)
            if det.found:
                found += 1
                errs.append(float(np.linalg.norm(det.xy - p)) * 1000.0)
                yaws.append(abs(math.degrees(float(fold_quarter_turn(det.yaw - a)))))
        return {"placements": len(xy), "found": found,
                "mean_mm": float(np.mean(errs)) if errs else float("nan"),
                "max_mm": float(np.max(errs)) if errs else float("nan"),
                "median_yaw_deg": float(np.median(yaws)) if yaws else float("nan")}

    def close(self) -> None:
        self.mock.close()
