"""``fkdrl calibrate ...``: camera intrinsics, extrinsics, checks, block localization, wizard.

Verbs: ``intrinsics`` (from a folder of images or a live camera), ``extrinsics`` (table board
image at a known pose), ``hand-eye`` (a board carried by the arm: images with joint readings,
live, or the mock world), ``check`` (has the camera moved?), ``locate`` (block pose from an
image), ``show`` (print a calibration file), ``board`` (write a printable board image) and
``wizard`` (everything, step by step, on hardware or ``--mock``); ``kinematics`` (a
corrected robot file from recordings: :mod:`hil.cli.kinematics`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from hil.bus.profiles import PROTOCOLS
from hil.cli import (
    SEED,
    CliError,
    calibration_file,
    float_list,
    integer,
    kinematics,
    number,
    out_file,
    robot_arg,
)

BOARD_SIZE = integer(2, 100)
"""Squares (or inner corners) per board side."""
BOARD_LENGTH = number(0.0, 1.0, "m", lo_open=True)
"""A board's square or marker side: positive, and at most a metre (a value in mm is a
mistake)."""
VIEWS = integer(3, 500)
POSES = integer(3, 500)


def board_pose(text: str) -> list[float]:
    """argparse type for ``--board-pose X,Y,YAW[,Z]``: 3 or 4 finite numbers."""
    values = float_list(text)
    if len(values) not in (3, 4):
        raise argparse.ArgumentTypeError(f"expected X,Y,YAW[,Z] (3 or 4 numbers), got "
                                         f"{len(values)} in {text!r}")
    return values

HAND_EYE_EPILOG = """\
sources:
  --images DIR --joints FILE    offline: the images in DIR (sorted by name) and their joints
  --port URL --camera CAM       live: torque off; move the arm, press Enter at each pose
  --mock                        the mock world's arm carries the board

board: by default a ChArUco board of 4 x 4 squares of 30 mm with 22 mm markers from
4X4_50 (print it with `fkdrl calibrate board --pattern charuco --cols 4 --rows 4
--square 0.03 --marker 0.022 --dict 4X4_50`); any other with the board options.

joints file (--joints): one row per image, joint angles in radians in the robot file's
order. CSV: an optional header names the columns (the joints, optionally after an
"image" column that names each row's image file; without it rows go with the images in
sorted order); blank lines and lines starting with # are ignored:
    image,base_yaw,shoulder,elbow,wrist
    pose00.png,0.136,1.155,0.510,-1.250
JSON: [[0.136, 1.155, 0.510, -1.250], ...], or [{"image": "pose00.png", "q": [...]}, ...],
or {"joints": ["base_yaw", ...], "poses": [...]}.

Take 8 or more poses, turning different joints between them (rotations about one axis
only do not determine the camera pose). Calibrate the servos first: joint readings with a
wrong zero offset give a wrong tool pose.

example:
  fkdrl calibrate hand-eye --robot arm4 --intrinsics intrinsics.json \\
      --images poses/ --joints poses/joints.csv --out calibration-arm4.json
"""


def _add_board_args(p: argparse.ArgumentParser, prefix: str = "", *, required: bool = True,
                    what: str = "board", dictionary: str = "5X5_100") -> None:
    """The board options; ``dictionary`` is ``--dict``'s default, the one of the board the
    verb uses when none is given (the tool board's is 4X4_50, the table board's 5X5_100)."""
    d = prefix.replace("-", "_")
    p.add_argument(f"--{prefix}pattern", dest=f"{d}pattern", choices=("chessboard", "charuco"),
                   default=None if required else "charuco",
                   required=required, help=f"{what} kind")
    p.add_argument(f"--{prefix}cols", dest=f"{d}cols", type=BOARD_SIZE, required=required,
                   help="chessboard: inner corners per row; charuco: squares per row")
    p.add_argument(f"--{prefix}rows", dest=f"{d}rows", type=BOARD_SIZE, required=required,
                   help="chessboard: inner corners per column; charuco: squares per column")
    p.add_argument(f"--{prefix}square", dest=f"{d}square", type=BOARD_LENGTH, required=required,
                   metavar="M", help="square side in metres")
    p.add_argument(f"--{prefix}marker", dest=f"{d}marker", type=BOARD_LENGTH, default=None,
                   metavar="M", help="charuco: marker side in metres (default 0.75 x square)")
    p.add_argument(f"--{prefix}dict", dest=f"{d}dict", default=dictionary,
                   help="charuco: ArUco dictionary")
    p.add_argument(f"--{prefix}legacy", dest=f"{d}legacy", action="store_true",
                   help="charuco: pre-OpenCV-4.6 layout (calib.io boards), matters for even rows")


def _board(args: argparse.Namespace, prefix: str = "") -> Any:
    from calibration.boards import BoardSpec

    g = lambda k: getattr(args, f"{prefix}{k}")  # noqa: E731
    kind = g("pattern")
    if kind is None or g("cols") is None:
        return None
    marker = g("marker")
    if kind == "charuco" and marker is None:
        marker = 0.75 * g("square")
    try:
        return BoardSpec(kind, g("cols"), g("rows"), g("square"), marker or 0.0, g("dict"),
                         g("legacy"))
    except ValueError as err:
        raise CliError(str(err)) from err


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    cal = sub.add_parser("calibrate", help="calibrate camera, camera-to-base pose and servos",
                         description="Camera intrinsics, camera pose in the robot base frame, "
                                     "block localization, servo calibration and the wizard. "
                                     "See docs/calibration.md.")
    cs = cal.add_subparsers(dest="calibrate_command", metavar="ACTION", required=True)
    _add_intrinsics(cs)
    _add_extrinsics(cs)
    _add_hand_eye(cs)
    _add_check(cs)
    _add_locate(cs)
    _add_show(cs)
    _add_board(cs)
    _add_wizard(cs)
    kinematics.register(cs)
    from hil.cli.lerobot import register_calibrate  # import-lerobot, export-lerobot
    register_calibrate(cs)


def _add_intrinsics(cs: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = cs.add_parser("intrinsics", help="camera matrix and distortion from board views",
                      description="Zhang's calibration from a folder of images or a live "
                                  "camera; prints RMS, the camera matrix, per-view errors, "
                                  "rejected views and a coverage report.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", type=Path, metavar="DIR", help="folder of board images")
    src.add_argument("--camera", metavar="CAM",
                     help="live camera: device index (0) or capture URL")
    _add_board_args(p)
    p.add_argument("--out", type=out_file, required=True, metavar="FILE",
                   help="intrinsics JSON to write")
    p.add_argument("--views", type=VIEWS, default=15, help="live camera: views to capture")
    p.add_argument("--rational", action="store_true",
                   help="8-coefficient rational distortion model (wide-angle lenses)")
    p.add_argument("--keep-outliers", action="store_true", help="do not drop outlier views")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_intrinsics)


def _add_extrinsics(cs: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = cs.add_parser("extrinsics", help="camera pose in the base frame from a table board",
                      description="solvePnP of a board lying on the table at a known pose; "
                                  "writes (or updates) the robot's calibration file.")
    p.add_argument("--robot", type=robot_arg, required=True)
    p.add_argument("--intrinsics", type=calibration_file, required=True, metavar="FILE",
                   help="intrinsics or calibration file, or a shipped calibration: "
                        "shipped:arm4")
    p.add_argument("--image", type=Path, action="append", required=True,
                   help="image of the table board (repeat for several placements, each with "
                        "its --board-pose)")
    _add_board_args(p)
    p.add_argument("--board-pose", type=board_pose, action="append", required=True,
                   metavar="X,Y,YAW[,Z]",
                   help="board origin (m) and x-axis heading (deg) in the base frame, lying "
                        "face up; Z defaults to the table height")
    p.add_argument("--out", type=out_file, required=True, metavar="FILE",
                   help="calibration file to write or update")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_extrinsics)


def _add_hand_eye(cs: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = cs.add_parser(
        "hand-eye", help="camera pose in the base frame from a board carried by the arm",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Hand-eye (eye-to-hand) extrinsics: a board fixed to the tool, at an "
                    "unknown offset, is seen by the fixed camera at several arm poses; the "
                    "joint readings give the tool poses by forward kinematics. Solves for the "
                    "camera pose in the base frame and the board's mount on the tool, prints "
                    "the residuals (mm mean and max, px RMS), and writes the extrinsics into "
                    "the calibration file --out, keeping its other sections.",
        epilog=HAND_EYE_EPILOG)
    p.add_argument("--robot", type=robot_arg, required=True)
    p.add_argument("--intrinsics", type=calibration_file, metavar="FILE",
                   help="intrinsics or calibration file, or a shipped calibration: "
                        "shipped:arm4 (default: the intrinsics already in --out)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", type=Path, metavar="DIR",
                     help="offline: folder of images, one per pose (with --joints)")
    src.add_argument("--port", metavar="URL",
                     help="live: servo bus port or URL (with --camera); torque is turned off "
                          "and you move the arm, pressing Enter at each pose")
    src.add_argument("--mock", action="store_true",
                     help="the mock world carries the board through poses in view")
    p.add_argument("--joints", type=Path, metavar="FILE",
                   help="offline: joint readings, one row per image (CSV or JSON, below)")
    p.add_argument("--protocol", default=None, choices=PROTOCOLS,
                   help="live/mock: servo protocol (default: the robot's servo family)")
    p.add_argument("--camera", metavar="CAM", help="live: camera index or capture URL")
    p.add_argument("--poses", type=POSES, default=10,
                   help="live/mock: poses to take (live: or fewer, typing done)")
    p.add_argument("--seed", type=SEED, default=0, help="mock: seed of the simulated person")
    _add_board_args(p, required=False, what="board on the tool", dictionary="4X4_50")
    p.add_argument("--out", type=out_file, required=True, metavar="FILE",
                   help="calibration file to write or update")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_hand_eye)


def _add_check(cs: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = cs.add_parser("check", help="do the stored extrinsics still hold?",
                      description="Re-detect the table board and compare with the stored "
                                  "camera pose (exit status 1 when the camera has moved).")
    p.add_argument("--robot", type=robot_arg, required=True)
    p.add_argument("--calibration", type=calibration_file, required=True, metavar="FILE",
                   help="calibration file, or a shipped one: shipped:arm4")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--image", type=Path)
    src.add_argument("--camera", metavar="CAM")
    p.add_argument("--tolerance-px", type=number(0.0, 100.0, "px", lo_open=True), default=2.0)
    p.add_argument("--tolerance-mm", type=number(0.0, 1000.0, "mm", lo_open=True), default=2.0)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_check)


def _add_locate(cs: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = cs.add_parser("locate", help="block pose (and the robot's target pose) from an image")
    p.add_argument("--robot", type=robot_arg, required=True)
    p.add_argument("--calibration", type=calibration_file, required=True, metavar="FILE",
                   help="calibration file, or a shipped one: shipped:arm4")
    p.add_argument("--image", type=Path, required=True)
    p.add_argument("--hsv", action="append", metavar="H0,H1[,S0,S1,V0,V1]",
                   help="colour range(s) in OpenCV HSV (H 0..179); default red (170,10)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_locate)


def _add_show(cs: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = cs.add_parser("show", help="print a calibration file")
    p.add_argument("file", type=calibration_file,
                   help="calibration file, or a shipped one: shipped:arm4")
    p.add_argument("--robot", type=robot_arg, default=None,
                   help="robot to check the file against (default: the robot the file names)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_show)


def _add_board(cs: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = cs.add_parser("board", help="write a printable board image (PNG)")
    _add_board_args(p)
    p.add_argument("--dpi", type=integer(50, 2400, "dpi"), default=300,
                   help="print resolution")
    p.add_argument("--out", type=out_file, required=True)
    p.set_defaults(func=cmd_board)


def _add_wizard(cs: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = cs.add_parser(
        "wizard", help="step-by-step calibration: servos, intrinsics, extrinsics, marker, check",
        description="Walks through servo calibration, camera intrinsics, extrinsics, the tool "
                    "marker's mount and a final check; every step can be skipped, and a "
                    "stopped wizard resumes. "
                    "With --mock the PyBullet mock world plays the person.")
    p.add_argument("--robot", type=robot_arg, required=True)
    p.add_argument("--port", help="servo bus port or URL")
    p.add_argument("--protocol", default=None, choices=PROTOCOLS,
                   help="servo protocol (default: the robot's servo family)")
    p.add_argument("--camera", metavar="CAM", help="camera index, URL, or image folder")
    p.add_argument("--mock", action="store_true", help="run unattended on the mock robot")
    p.add_argument("--seed", type=SEED, default=0, help="mock: seed of the simulated person")
    p.add_argument("--mock-nominal-servos", action="store_true",
                   help="mock: servos mounted exactly as the robot file says (like the demo's "
                        "mock robot); by default they have zero offsets and one is reversed, "
                        "for the servo step to find")
    p.add_argument("--out", type=out_file, default=None, metavar="FILE",
                   help="calibration file (default calibration-ROBOT.json)")
    p.add_argument("--skip", default="", metavar="STEPS", help="comma-separated steps to skip")
    p.add_argument("--redo", default="", metavar="STEPS", help="steps to run again")
    p.add_argument("--fresh", action="store_true", help="start over, replacing FILE")
    p.add_argument("--marker-size", type=number(2.0, 1000.0, "mm"), default=40.0, metavar="MM",
                   help="marker step: side of the tool marker's black square (ArUco 4X4_50 id "
                        "42; default 40 mm, the mock's)")
    p.add_argument("--views", type=VIEWS, default=15, help="intrinsics views to capture")
    _add_board_args(p, "table-", required=False, what="table board")
    p.add_argument("--board-pose", type=board_pose, default=None, metavar="X,Y,YAW[,Z]",
                   help="table board pose (default: centred on the workspace, x along base x)")
    p.add_argument("--extrinsics", choices=("table", "hand-eye"), default="table",
                   help="extrinsics from the table board or from a board carried "
                        "by the arm (the check then lays the table board down to test them)")
    _add_board_args(p, "tool-", required=False, dictionary="4X4_50",
                    what="hand-eye: board on the tool (default: ChArUco 4 x 4 squares of "
                         "30 mm, 22 mm markers, 4X4_50);")
    p.add_argument("--poses", type=POSES, default=10, help="hand-eye: poses to take")
    p.set_defaults(func=cmd_wizard)


# --------------------------------------------------------------------------------------------
# The sequences are hil.app.calibrate_steps'; here they are given the parsed options and
# their results printed.


@contextlib.contextmanager
def _refusals() -> Iterator[None]:
    """A calibration sequence's refusal (:class:`~hil.app.calibrate_steps.CalibrateError`)
    as the CLI's (``fkdrl: error: ...``, exit status 2)."""
    from hil.app.calibrate_steps import CalibrateError

    try:
        yield
    except CalibrateError as err:
        raise CliError(str(err)) from err


def _print_intrinsics(res: Any) -> None:
    import numpy as np

    cam = res.camera
    np.set_printoptions(precision=4, suppress=True)
    print(f"RMS reprojection error: {res.rms:.4f} px over {len(res.view_errors)} views "
          f"({cam.width}x{cam.height})")
    print("camera matrix K =")
    print(cam.K)
    print(f"distortion (k1 k2 p1 p2 k3 ...) = {np.array(cam.dist)}")
    print("per-view RMS (px):")
    for name, e in res.view_errors.items():
        print(f"  {name:<28} {e:.3f}")
    for name, _, why in res.rejected:
        print(f"  rejected {name}: {why}")
    print(res.coverage.text())
    for w in res.coverage.warnings():
        print(f"warning: {w}")


def _flushed(text: str) -> None:
    print(text, flush=True)


def cmd_intrinsics(args: argparse.Namespace) -> int:
    from hil.app import calibrate_steps as steps

    board = _board(args)
    with _refusals():
        if args.images is not None:
            views = steps.intrinsics_views_from_folder(args.images, board, print)
        else:
            views = steps.intrinsics_views_from_camera(args.camera, board, args.views,
                                                       _flushed)
        res = steps.calibrate_intrinsics_into(views, board, args.out, rational=args.rational,
                                              keep_outliers=args.keep_outliers)
    if args.json:
        print(json.dumps(res.to_dict(), indent=2))
    else:
        _print_intrinsics(res)
    print(f"wrote {args.out}")
    return 0


def table_pose(values: list[float], table_height: float) -> Any:
    """``T_base_board`` from ``X,Y,YAW_DEG[,Z]`` for a board lying face up."""
    from hil.app.calibrate_steps import table_pose as pose

    with _refusals():
        return pose(values, table_height)


def _load_cal(path: Path, model: Any) -> Any:
    from hil.app.calibrate_steps import load_cal

    with _refusals():
        return load_cal(path, model, print)


def cmd_extrinsics(args: argparse.Namespace) -> int:
    from hil.app.calibrate_steps import extrinsics_from_images

    board = _board(args)
    with _refusals():
        res = extrinsics_from_images(args.robot, board, args.intrinsics, args.image,
                                     args.board_pose, args.out, print)
    if args.json:
        print(json.dumps({"T_base_cam": res.T_base_cam.tolist(), **res.to_dict()}, indent=2))
    else:
        import numpy as np

        np.set_printoptions(precision=5, suppress=True)
        print("T_base_cam =")
        print(res.T_base_cam)
        print(f"residuals: {res.rms_px:.3f} px RMS, {res.residual_mm:.3f} mm RMS on the board "
              f"(max {res.max_mm:.3f} mm)")
    print(f"wrote {args.out}")
    return 0


def cmd_hand_eye(args: argparse.Namespace) -> int:
    from calibration.boards import default_tool_board
    from hil.app.calibrate_steps import hand_eye

    board = _board(args) or default_tool_board()
    with _refusals():
        got = hand_eye(args.robot, board, args.out, intrinsics=args.intrinsics,
                       images=args.images, joints=args.joints, mock=args.mock, port=args.port,
                       camera=args.camera, protocol=args.protocol, poses=args.poses,
                       seed=args.seed, say=(lambda s: None) if args.json else print,
                       warn=print)
    res = got.result
    if args.json:
        print(json.dumps({"T_base_cam": res.T_base_cam.tolist(), **res.report()}, indent=2))
    else:
        print(res.text())
        if got.truth_mm is not None:
            print(f"mock: the camera is {got.truth_mm:.2f} mm and {got.truth_deg:.3f} deg from "
                  "the simulator's truth")
    print(f"wrote {args.out}")
    return 0


def save_calibration_or_fail(path: Path, cal: Any) -> None:
    from hil.app.calibrate_steps import save_cal

    with _refusals():
        save_cal(path, cal)


def cmd_check(args: argparse.Namespace) -> int:
    from hil.app.calibrate_steps import check_stored_extrinsics

    cal = _load_cal(args.calibration, args.robot)
    with _refusals():
        chk = check_stored_extrinsics(cal, image=args.image, camera=args.camera,
                                      tolerance_px=args.tolerance_px,
                                      tolerance_mm=args.tolerance_mm)
    print(json.dumps(chk.to_dict(), indent=2) if args.json else chk.text())
    return 0 if chk.ok else 1


def cmd_locate(args: argparse.Namespace) -> int:
    from hil.app.calibrate_steps import locate

    cal = _load_cal(args.calibration, args.robot)
    with _refusals():
        det, out = locate(args.robot, cal, args.image, args.hsv)
    if args.json:
        print(json.dumps(out, indent=2))
    elif det.found:
        print(f"block at x={det.xy[0]:.4f} y={det.xy[1]:.4f} z={det.z:.4f} m, yaw "
              f"{math.degrees(det.yaw):+.1f} deg, confidence {det.confidence:.2f}")
        print("target pose (x, y, z, heading, pitch, roll): " +
              " ".join(f"{v:.4f}" for v in out["target_pose"]))
    else:
        print(f"no block: {det.reason}")
    return 0 if det.found else 1


def _named_robot(path: Path) -> Any:
    """The built-in robot a calibration file names (``robot.name``), for ``show`` without
    ``--robot``."""
    from calibration.store import CalibrationFileError, read_json_file
    from policies.robot import RobotModelError, load_robot

    try:
        data = read_json_file(path, "calibration file")
    except CalibrationFileError as err:
        raise CliError(str(err)) from err
    robot = data.get("robot") if isinstance(data, dict) else None
    name = robot.get("name") if isinstance(robot, dict) else None
    if not isinstance(name, str):
        raise CliError(f"{path} names no robot; pass --robot NAME_OR_YAML")
    try:
        return load_robot(name)
    except RobotModelError as err:
        raise CliError(f"{path} is for robot {name!r}, which is not built in; pass --robot "
                       f"with its YAML ({err})") from err


def cmd_show(args: argparse.Namespace) -> int:
    from calibration.store import calibration_to_dict

    cal = _load_cal(args.file, args.robot or _named_robot(args.file))
    if args.json:
        print(json.dumps(calibration_to_dict(cal), indent=2))
        return 0
    print(f"calibration for {cal.robot} ({cal.created}); steps: "
          + ", ".join(f"{k} {v}" for k, v in cal.steps.items()))
    if cal.camera is not None:
        c = cal.camera
        rms = cal.camera_report.get("rms_px")
        print(f"camera {c.width}x{c.height}: fx={c.fx:.2f} fy={c.fy:.2f} cx={c.cx:.2f} "
              f"cy={c.cy:.2f} dist={[round(v, 5) for v in c.dist]}"
              + (f", RMS {rms:.3f} px" if isinstance(rms, float) else ""))
    if cal.T_base_cam is not None:
        t = cal.T_base_cam[:3, 3]
        print(f"camera at ({t[0]:.4f}, {t[1]:.4f}, {t[2]:.4f}) m in the base frame; "
              f"residual {cal.extrinsics_report.get('residual_mm', float('nan')):.2f} mm")
    if cal.servo_map is not None:
        for s in cal.servo_map:
            print(f"servo {s.joint:<10} id {s.id:>3} {s.family}/{s.model} zero {s.zero_ticks} "
                  f"direction {s.direction:+d}")
    print(_marker_line(cal))
    return 0


def _marker_line(cal: Any) -> str:
    """The tool marker of ``cal`` in one line: what to print and where it sits on the tool."""
    m = cal.marker
    if m is None:
        return ("tool marker: none (the wizard's marker step measures it: fkdrl calibrate "
                "wizard --redo marker)")
    t = m.T_tool_marker[:3, 3] * 1000.0
    text = (f"tool marker ArUco {m.dictionary} id {m.id}, {m.size * 1000:.1f} mm; at "
            f"({t[0]:.1f}, {t[1]:.1f}, {t[2]:.1f}) mm in the tool frame")
    rms, views = cal.marker_report.get("rms_px"), cal.marker_report.get("views")
    if isinstance(rms, float) and isinstance(views, int):
        text += f"; RMS {rms:.3f} px over {views} views"
    if cal.steps.get("marker") == "stale":  # calibration.wizard.mark_stale
        text += (" (marker step stale: measured through a step done again since; "
                 "fkdrl calibrate wizard --redo marker)")
    elif cal.steps.get("marker") != "done":
        text += f" (marker step {cal.steps.get('marker', 'pending')}: its mount is not measured)"
    return text


def cmd_board(args: argparse.Namespace) -> int:
    import cv2

    board = _board(args)
    if not cv2.haveImageWriter(str(args.out)):
        raise CliError(f"--out: cannot write an image named {str(args.out)!r}: give a .png "
                       "(or .jpg, .bmp, .tif) file")
    px = max(20, round(board.square / 0.0254 * args.dpi))
    img, _ = board.image(px_per_square=px)
    if not cv2.imwrite(str(args.out), img):
        raise CliError(f"cannot write {args.out}")
    w_mm = img.shape[1] / px * board.square * 1000
    h_mm = img.shape[0] / px * board.square * 1000
    print(f"wrote {args.out}: {img.shape[1]}x{img.shape[0]} px; print at {args.dpi} dpi "
          f"({w_mm:.0f} x {h_mm:.0f} mm), no scaling, and measure a square")
    return 0


def cmd_wizard(args: argparse.Namespace) -> int:
    from calibration.boards import default_table_board, default_tool_board
    from calibration.marker import ToolMarker
    from calibration.store import STEPS
    from calibration.wizard import WizardOptions
    from hil.app import calibrate_steps as steps

    model = args.robot
    out = args.out or Path(f"calibration-{model.name}.json")
    protocol = args.protocol or model.servos[0].family
    for flag in ("skip", "redo"):
        unknown = [st for st in getattr(args, flag).split(",") if st and st not in STEPS]
        if unknown:
            raise CliError(f"--{flag}: unknown step {unknown[0]!r}; the steps are "
                           f"{', '.join(STEPS)}")
    table_board = _board(args, "table_") or default_table_board()
    opts = WizardOptions(
        table_board=table_board,
        extrinsics=args.extrinsics,
        tool_board=_board(args, "tool_") or default_tool_board(),
        hand_eye_poses=args.poses,
        T_base_board=None if args.board_pose is None else table_pose(args.board_pose,
                                                                     model.table_height),
        intrinsics_views=args.views,
        skip=frozenset(s for s in args.skip.split(",") if s),
        redo=frozenset(s for s in args.redo.split(",") if s),
        fresh=args.fresh, tool_marker=ToolMarker(size=args.marker_size / 1000.0))
    with _refusals():
        env = steps.wizard_env(model, protocol, mock=args.mock, seed=args.seed,
                               nominal_servos=args.mock_nominal_servos, port=args.port,
                               camera=args.camera, servo_step="servos" not in opts.skip)
        cal, album = steps.wizard(model, out, env, opts)
    print(f"calibration written to {out}: " + ", ".join(f"{k} {v}" for k, v in cal.steps.items()))
    pictures = album.pictures()
    if pictures:
        print(f"views with their detections drawn: {album.folder}/ ({len(pictures)} pictures)")
    return 0
