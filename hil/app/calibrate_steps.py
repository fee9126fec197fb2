"""The calibration sequences of ``fkdrl calibrate``'s verbs, for any face: intrinsics from a
folder or a live camera, extrinsics from table boards, hand-eye from a board carried by the
arm (offline, live, or on the mock), the check of stored extrinsics, the block's location,
and the wizard in the caller's thread.

Each function takes what the person chose (parsed already), talks through ``say`` (one line
of progress at a time) and returns the result for the face to print; a refusal is a
:class:`CalibrateError` whose message says what to do. Files are written here, as each verb
has always written them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from calibration.boards import BoardSpec
from policies.robot import RobotModel

Say = Callable[[str], None]

MAX_MISSED_FRAMES = 100
"""A live camera that gives no frame this many times in a row has stopped."""


class CalibrateError(Exception):
    """A calibration sequence refused or failed; the message says why and what to do."""


def _quiet(text: str) -> None:
    pass


# -- files ----------------------------------------------------------------------------------


def read_image(path: Path) -> Any:
    """A BGR image from ``path``."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise CalibrateError(f"cannot read image {path}")
    return img


def load_cal(path: Path, model: RobotModel, say: Say = _quiet) -> Any:
    """The calibration file ``path`` for ``model``; each of its warnings said."""
    from calibration.store import CalibrationFileError, load_calibration

    try:
        cal = load_calibration(path, model)
    except CalibrationFileError as err:
        raise CalibrateError(str(err)) from err
    for w in cal.warnings:
        say(f"warning: {w}")
    return cal


def load_camera(path: Path) -> tuple[Any, Any]:
    """Intrinsics and their report from an intrinsics or calibration file."""
    from calibration.store import CalibrationFileError, load_intrinsics

    try:
        return load_intrinsics(path)
    except CalibrationFileError as err:
        raise CalibrateError(str(err)) from err


def save_cal(path: Path, cal: Any) -> None:
    from calibration.store import save_calibration

    try:
        save_calibration(path, cal)
    except OSError as err:
        raise CalibrateError(f"cannot write {path}: {err}") from err


def require_camera(cal: Any) -> Any:
    """``(camera, T_base_cam)`` of ``cal``, refused when it lacks either."""
    from calibration.store import CalibrationFileError

    try:
        return cal.require_camera()
    except CalibrationFileError as err:
        raise CalibrateError(str(err)) from err


def table_pose(values: Sequence[float], table_height: float) -> Any:
    """``T_base_board`` from ``X,Y,YAW_DEG[,Z]`` for a board lying face up."""
    from calibration.boards import face_up_board_pose

    if len(values) not in (3, 4):
        raise CalibrateError(f"--board-pose needs X,Y,YAW[,Z], got {list(values)}")
    x, y, yaw = values[:3]
    z = values[3] if len(values) == 4 else table_height
    return face_up_board_pose(x, y, math.radians(yaw), z)


# -- intrinsics -----------------------------------------------------------------------------


def intrinsics_views_from_folder(folder: Path, board: BoardSpec, say: Say) -> list[Any]:
    """The board views in the images of ``folder``; says how many and each image skipped."""
    from calibration.intrinsics import detect_in_files, list_images

    try:
        paths = list_images(folder)
    except FileNotFoundError as err:
        raise CalibrateError(str(err)) from err
    if not paths:
        raise CalibrateError(f"no images in {folder}")
    views, skipped = detect_in_files(paths, board)
    say(f"board found in {len(views)} of {len(paths)} images")
    for name, why in skipped:
        say(f"  skipped {name}: {why}")
    return list(views)


def intrinsics_views_from_camera(camera: str, board: BoardSpec, wanted: int,
                                 say: Say) -> list[Any]:
    """Views captured live from ``camera`` (:func:`calibration.intrinsics.capture_views`)
    until ``wanted`` are kept; a Ctrl-C ends the capture with the views taken so far."""
    from calibration.intrinsics import capture_views, coverage_of
    from hil.camera import CameraError, open_source

    try:
        source = open_source(camera)
    except CameraError as err:
        raise CalibrateError(str(err)) from err

    def frames() -> Iterator[Any]:
        misses = 0
        while misses < MAX_MISSED_FRAMES:
            f = source.read()
            misses = 0 if f is not None else misses + 1
            if f is not None:
                yield f
        raise CalibrateError(f"camera {camera!r} gave no frame {MAX_MISSED_FRAMES} times in "
                             "a row")

    views: list[Any] = []
    try:
        last = ""
        for state, kept, msg in capture_views(frames(), board, target_views=wanted):
            if kept is not None or msg != last:
                say(f"[{len(state.views):2d}/{wanted}] {msg}")
            last = msg
            if kept is not None:
                cov = coverage_of([v.image_points for v in state.views], kept.image_size)
                say(cov.text())
            views = list(state.views)
    except KeyboardInterrupt:
        say(f"stopped: calibrating from the {len(views)} views captured")
    finally:
        source.close()
    return views


def calibrate_intrinsics_into(views: Sequence[Any], board: BoardSpec, out: Path, *,
                              rational: bool = False, keep_outliers: bool = False) -> Any:
    """Zhang's calibration of ``views``, written to ``out`` (an intrinsics file); the
    :class:`~calibration.intrinsics.IntrinsicsResult`."""
    import cv2

    from calibration.intrinsics import CalibrationFailed, calibrate_intrinsics
    from calibration.store import save_intrinsics

    flags = cv2.CALIB_RATIONAL_MODEL if rational else 0
    try:
        res = calibrate_intrinsics(views, board, reject_outliers=not keep_outliers,
                                   flags=flags)
    except CalibrationFailed as err:
        raise CalibrateError(str(err)) from err
    save_intrinsics(out, res.camera, res.to_dict())
    return res


# -- extrinsics -----------------------------------------------------------------------------


def extrinsics_from_images(model: RobotModel, board: BoardSpec, intrinsics: Path,
                           images: Sequence[Path], board_poses: Sequence[Sequence[float]],
                           out: Path, say: Say) -> Any:
    """The camera pose from images of ``board`` lying at ``board_poses`` (``X,Y,YAW[,Z]``),
    written into the calibration file ``out`` (created, or updated keeping its other
    sections); the :class:`~calibration.extrinsics.ExtrinsicsResult`."""
    from calibration.extrinsics import ExtrinsicsError, extrinsics_from_table_boards
    from calibration.intrinsics import detect_board
    from calibration.store import Calibration, TableBoard, save_calibration
    from calibration.wizard import mark_stale

    if len(images) != len(board_poses):
        raise CalibrateError("give one --board-pose per --image")
    cam, cam_report = load_camera(intrinsics)
    views, poses = [], []
    for img_path, pose in zip(images, board_poses, strict=True):
        view = detect_board(read_image(img_path), board, img_path.name)
        if view is None:
            raise CalibrateError(f"board not found in {img_path}")
        views.append(view)
        poses.append(table_pose(pose, model.table_height))
    try:
        res = extrinsics_from_table_boards(views, poses, cam)
    except ExtrinsicsError as err:
        raise CalibrateError(str(err)) from err
    cal = load_cal(out, model, say) if out.exists() else Calibration.empty(model)
    if cal.camera is None or cal.camera != cam:
        cal = cal.with_step("intrinsics", "done", camera=cam, camera_report=cam_report)
    cal = cal.with_step("extrinsics", "done", T_base_cam=res.T_base_cam,
                        extrinsics_report=res.to_dict(),
                        table_board=TableBoard(board, poses[0]))
    cal, _ = mark_stale(cal, "extrinsics")  # the marker and the check rest on the old pose
    save_calibration(out, cal)
    return res


@dataclass
class HandEyeOutcome:
    """A hand-eye calibration written: its result and, on the mock, how far the camera it
    found is from the simulator's (mm and degrees; ``None`` elsewhere)."""

    result: Any
    truth_mm: float | None = None
    truth_deg: float | None = None


def hand_eye(model: RobotModel, board: BoardSpec, out: Path, *, intrinsics: Path | None,
             images: Path | None = None, joints: Path | None = None, mock: bool = False,
             port: str | None = None, camera: str | None = None, protocol: str | None = None,
             poses: int = 10, seed: int = 0, say: Say = _quiet, warn: Say = _quiet
             ) -> HandEyeOutcome:
    """Hand-eye extrinsics from ``board`` on the tool: offline (``images`` with
    ``joints``), on the mock, or live (``port`` and ``camera``, the person moving the limp
    arm at the terminal); written into ``out`` keeping its other sections (a check and a
    marker measured through the camera pose replaced are pending again). ``say``: progress;
    ``warn``: what is said however quiet the face is."""
    import numpy as np

    from calibration.extrinsics import ExtrinsicsError
    from calibration.handeye import HandEyeInputError, calibrate_hand_eye, samples_from_folder
    from calibration.intrinsics import list_images
    from calibration.store import Calibration
    from calibration.wizard import mark_stale
    from hil.errors import ServoBusError

    if images is not None and joints is None:
        raise CalibrateError("--images needs --joints FILE (the joint readings of each image)")
    if port is not None and camera is None:
        raise CalibrateError("--port needs --camera CAM (the fixed camera)")
    if joints is not None and images is None:
        raise CalibrateError("--joints goes with --images DIR")
    cal = load_cal(out, model, warn) if out.exists() else Calibration.empty(model)
    if intrinsics is not None:
        cam, cam_report = load_camera(intrinsics)
    elif cal.camera is not None:
        cam, cam_report = cal.camera, cal.camera_report
    else:
        raise CalibrateError("no camera intrinsics: give --intrinsics FILE (from `fkdrl "
                             "calibrate intrinsics`, or a calibration file that has them); "
                             f"{out} " + ("has none" if out.exists() else "does not exist yet"))
    protocol = protocol or model.servos[0].family
    env: Any = None
    truth = None
    try:
        if images is not None:
            try:
                paths = list_images(images)
            except FileNotFoundError as err:
                raise CalibrateError(str(err)) from err
            assert joints is not None  # refused above without
            samples = samples_from_folder(paths, joints, model)
            max_views = None
        elif mock:
            from hil.sim.wizard_mock import MockEnv

            env = MockEnv(model, protocol, seed=seed, print_fn=say, servo_faults=False)
            samples = env.hand_eye_samples(model, board, None)
            max_views = poses
        else:
            from hil.wizard_hardware import HardwareEnv

            if cal.servo_map is None:
                warn(f"warning: {out} has no servo calibration; the joints are read with the "
                     "robot file's servo map")
            env = HardwareEnv(port, protocol, camera)
            samples = env.hand_eye_samples(model, board, cal.servo_map)
            max_views = poses
        res = calibrate_hand_eye(samples, board, model, cam, max_views=max_views, on_view=say)
    except HandEyeInputError as err:
        raise CalibrateError(str(err)) from err
    except ExtrinsicsError as err:
        raise CalibrateError(f"hand-eye calibration failed: {err}") from err
    except ServoBusError as err:
        raise CalibrateError(f"servo bus: {err}") from err
    finally:
        if env is not None:
            truth = getattr(env, "true_T_base_cam", None)
            env.close()
    if cal.camera is None or cal.camera != cam:
        cal = cal.with_step("intrinsics", "done", camera=cam, camera_report=cam_report)
    cal = cal.with_step("extrinsics", "done", T_base_cam=res.T_base_cam,
                        extrinsics_report=res.report())
    cal, _ = mark_stale(cal, "extrinsics")  # the marker and the check were measured through
    save_cal(out, cal)  # the camera pose replaced here: stale, the wizard runs them again
    outcome = HandEyeOutcome(res)
    if truth is not None:
        outcome.truth_mm = float(np.linalg.norm(res.T_base_cam[:3, 3] - truth[:3, 3]) * 1000.0)
        R = res.T_base_cam[:3, :3].T @ truth[:3, :3]
        outcome.truth_deg = math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(R)) - 1)
                                                              / 2))))
    return outcome


# -- check and locate -----------------------------------------------------------------------


def check_stored_extrinsics(cal: Any, *, image: Path | None = None, camera: str | None = None,
                            tolerance_px: float = 2.0, tolerance_mm: float = 2.0) -> Any:
    """The table board of ``cal`` seen again (in ``image``, or the first of 30 frames of
    ``camera`` that shows it) against its stored extrinsics; the
    :class:`~calibration.extrinsics.ExtrinsicsCheck`."""
    from calibration.extrinsics import check_extrinsics
    from calibration.intrinsics import detect_board

    cam, T = require_camera(cal)
    if cal.table_board is None:
        raise CalibrateError("the calibration has no table board to look for (extrinsics "
                             "were not made from a table board)")
    tb = cal.table_board
    if image is not None:
        img = read_image(image)
    elif camera is None:
        raise CalibrateError("give an image or a camera to look for the table board in")
    else:
        from hil.camera import open_source

        src = open_source(camera)
        try:
            img = None
            for _ in range(30):
                img = src.read()
                if img is not None and detect_board(img, tb.board) is not None:
                    break
        finally:
            src.close()
        if img is None:
            raise CalibrateError("no frame from the camera")
    view = detect_board(img, tb.board, "check")
    if view is None:
        raise CalibrateError("the table board was not found in the image: is it where it was "
                             "during calibration?")
    return check_extrinsics(view, tb.T_base_board, cam, T, tolerance_px, tolerance_mm)


def locate(model: RobotModel, cal: Any, image: Path, hsv: Sequence[str] | None = None
           ) -> tuple[Any, dict[str, Any]]:
    """The block in ``image`` located with ``cal`` (colour ranges ``hsv``, default red):
    the detection and its object, with the robot's ``target_pose`` when found."""
    from calibration.localize import RED, HsvRange, locate_block

    require_camera(cal)
    ranges: HsvRange | tuple[HsvRange, ...] = RED
    if hsv:
        try:
            ranges = tuple(HsvRange.parse(h) for h in hsv)
        except ValueError as err:
            raise CalibrateError(f"--hsv: expected H0,H1[,S0,S1,V0,V1] (OpenCV HSV, H 0..179), "
                                 f"got {' '.join(hsv)!r}: {err}") from err
    det = locate_block(read_image(image), cal, model, hsv=ranges)
    out = det.to_dict()
    if det.found:
        out["target_pose"] = det.target_pose(model).tolist()
    return det, out


# -- the wizard -----------------------------------------------------------------------------


def wizard_env(model: RobotModel, protocol: str, *, mock: bool, seed: int = 0,
               nominal_servos: bool = False, port: str | None = None,
               camera: str | None = None, servo_step: bool = True) -> Any:
    """The wizard's world: the mock (its world plays the person; with ``nominal_servos`` the
    servos are mounted as the robot file says) or the arm on ``port`` with ``camera`` and
    the person at the terminal."""
    if mock:
        from hil.sim.wizard_mock import MockEnv

        return MockEnv(model, protocol, seed=seed, servo_faults=not nominal_servos)
    if not port and servo_step:
        raise CalibrateError("--port is needed for the servo step (or --skip servos, or "
                             "--mock)")
    from hil.wizard_hardware import HardwareEnv

    return HardwareEnv(port, protocol, camera)


def wizard(model: RobotModel, out: Path, env: Any, options: Any) -> tuple[Any, Any]:
    """The wizard in this thread into ``out`` (:func:`hil.app.calibrate.run_wizard_here`):
    the calibration and the :class:`~hil.app.calibrate_views.ViewAlbum` of its views.
    ``env`` is closed at the end; a failure says that the steps done are saved."""
    from calibration.wizard import WizardError
    from hil.app.calibrate import run_wizard_here
    from hil.errors import ServoBusError

    try:
        return run_wizard_here(model, out, env, options)
    except (WizardError, ServoBusError) as err:
        raise CalibrateError(f"{err}\n(the steps done so far are saved in {out}; run again "
                             "to resume)") from err
    except EOFError as err:  # stdin closed or not a terminal: nobody to answer the questions
        raise CalibrateError(f"no answer on stdin: the wizard asks a person at a terminal (or "
                             f"runs unattended with --mock); the steps done so far are saved "
                             f"in {out}") from err
