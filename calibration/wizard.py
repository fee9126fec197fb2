"""``fkdrl calibrate wizard``: servos, camera intrinsics, extrinsics, the tool marker and a
final check, in one calibration file.

Steps run in the order of :data:`calibration.store.STEPS`. The file is written after every
step, with each step's status (``done``, ``skipped``, ``pending``, ``stale``), so an
interrupted wizard resumes where it stopped; ``skip`` leaves a step out, ``redo`` runs a
finished one again. A step done again makes ``stale`` each done step measured through it
(:data:`DEPENDS_ON`, :func:`mark_stale`): the marker's mount after the intrinsics or the
extrinsics, say. A stale step keeps its result and runs again like a pending one; skipped or
declined, it stays stale (and a done one done), never "skipped" while its result is there.
The extrinsics come from a board lying on the table (``extrinsics="table"``) or from a board
carried by the arm (``extrinsics="hand-eye"``, :mod:`calibration.handeye`); after hand-eye
extrinsics the check lays the table board down and compares, an independent test. The marker
step learns where the tool marker sits on the last link (:mod:`calibration.marker`): the arm,
limp, shows it to the calibrated camera at several poses, and its mount is the one that
reprojects the marker's corners best through the forward kinematics of the readings.

The wizard talks to the world only through a :class:`WizardEnv`. The application provides two:
:class:`hil.wizard_hardware.HardwareEnv` (a real servo bus, a real camera and a person at the
terminal) and :class:`hil.sim.wizard_mock.MockEnv`, where the mock robot's PyBullet world plays
the person: it turns the limp joints, holds the board in front of the virtual camera, lays the
table board down and puts the block on the table, so the whole wizard runs unattended.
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
from calibration.marker import MarkerDetector, MarkerError, ToolMarker, solve_marker_mount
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

    def marker_samples(self, model: RobotModel, marker: ToolMarker,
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

DEPENDS_ON: dict[str, tuple[str, ...]] = {
    "servos": (),
    "intrinsics": (),
    "extrinsics": ("servos", "intrinsics"),  # the servos only for hand-eye (rests_on)
    "marker": ("servos", "intrinsics", "extrinsics"),
    "check": ("intrinsics", "extrinsics"),
}
"""The steps whose results each step's result is measured through: the camera pose is solved
with the intrinsics (and, from a board on the arm, the joints read through the servo map);
the marker's mount through the camera and the joints; the check reprojects the table board
through the intrinsics and the extrinsics."""
STALE = "stale"
KEPT = ("done", STALE)
"""The states a skipped or declined step keeps: its result is in the file."""


def rests_on(cal: Calibration, step: str) -> tuple[str, ...]:
    """The steps ``step``'s result in ``cal`` was measured through (:data:`DEPENDS_ON`; the
    extrinsics from a board lying on the table read no joints, so not the servos)."""
    deps = DEPENDS_ON[step]
    if step == "extrinsics" and cal.extrinsics_report.get("method") != "hand_eye":
        deps = tuple(d for d in deps if d != "servos")
    return deps


def mark_stale(cal: Calibration, changed: str) -> tuple[Calibration, list[str]]:
    """``cal`` with each done step that rests on ``changed`` (just done again, or changed by
    a dropped view), directly or through another step, marked :data:`STALE`; and those
    steps, in order."""
    hit = {changed}
    stale = []
    for step in STEPS:  # a step rests only on steps before it
        if step not in hit and any(d in hit for d in rests_on(cal, step)):
            hit.add(step)
            if cal.steps.get(step) == "done":
                cal = cal.with_step(step, STALE)
                stale.append(step)
    return cal, stale


def say_stale(env: WizardEnv, changed: str, stale: Sequence[str]) -> None:
    """Tell the person which steps ``changed`` made stale, and how to bring them back."""
    for step in stale:
        env.say(f"  {step}: stale now, it was measured through the {changed} done again "
                f"(its result is kept; redo it: --redo {step})")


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
    tool_marker: ToolMarker = field(default_factory=ToolMarker)
    marker_poses: int = 12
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
        "marker": lambda c: _step_marker(c, env, model, opts),
        "check": lambda c: _step_check(c, env, model, opts.table_board, T_base_board),
    }
    for i, step in enumerate(STEPS, 1):
        status = cal.steps.get(step, "pending")
        title = f"[{i}/{len(STEPS)}] {step}"
        if step in opts.skip:
            cal = _skipped(cal, step, status, env, title)
            save_calibration(path, cal)
            continue
        if status == "done" and step not in opts.redo:
            env.say(f"{title}: already done (redo it with --redo {step})")
            continue
        if not env.confirm(f"{title}: run this step now?"):
            cal = _skipped(cal, step, status, env, title)
            save_calibration(path, cal)
            continue
        env.say(f"{title}")
        cal = runners[step](cal)
        cal, stale = mark_stale(cal, step)
        save_calibration(path, cal)
        env.say(f"{title}: done, saved to {path}")
        say_stale(env, step, stale)
    return cal


def _skipped(cal: Calibration, step: str, status: str, env: WizardEnv, title: str
             ) -> Calibration:
    """``step`` left out (``--skip``, or the person said no): ``skipped`` where it has no
    result; a done or stale one keeps its state, and the person is told which."""
    if status not in KEPT:
        env.say(f"{title}: skipped")
        return cal.with_step(step, "skipped")
    if status == STALE:
        env.say(f"{title}: skipped, left stale (measured through "
                f"{', '.join(rests_on(cal, step))}, changed since: redo it with --redo {step})")
    else:
        env.say(f"{title}: skipped, left done")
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


def _step_marker(cal: Calibration, env: WizardEnv, model: RobotModel,
                 opts: WizardOptions) -> Calibration:
    from policies.kinematics import fk

    if cal.camera is None or cal.T_base_cam is None:
        # Not an error: a calibration without a camera has nothing to see a marker with.
        env.say("  skipped: the marker step needs the camera intrinsics and extrinsics")
        return cal.with_step("marker", "skipped")
    marker = opts.tool_marker
    env.say(f"  Fix the ArUco marker {marker.dictionary} id {marker.id} ({marker.size * 1000:.0f} "
            f"mm black square, printed with a white margin) flat on the last link, near the "
            f"tool tip, then show it to the camera at {opts.marker_poses} poses, turning the "
            "wrist and the other joints between them.")
    detector = MarkerDetector(marker)
    views: list[tuple[str, FloatArray, FloatArray]] = []
    skipped: list[tuple[str, str]] = []
    source = iter(env.marker_samples(model, marker, cal.servo_map))
    try:
        for s in source:
            corners, why = detector.detect(s.image)
            if corners is None:
                skipped.append((s.name, why))
                env.say(f"  {s.name}: skipped, {why}")
                continue
            views.append((s.name, fk(model, s.q), corners))
            env.say(f"  {s.name}: marker found, joints "
                    + " ".join(f"{math.degrees(v):+.1f}" for v in s.q) + " deg")
            if len(views) >= opts.marker_poses:
                break
    finally:
        close = getattr(source, "close", None)
        if close is not None:
            close()
    try:
        res = solve_marker_mount(views, marker, cal.camera, cal.T_base_cam)
    except MarkerError as err:
        raise WizardError(f"the marker's mount could not be measured: {err}") from err
    env.say("  " + res.text().replace("\n", "\n  "))
    report = res.report()
    report["skipped"] += [list(x) for x in skipped]
    return cal.with_step("marker", "done", marker=res.marker, marker_report=report)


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
