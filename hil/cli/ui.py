"""``fkdrl ui``: the local web page (Run, Recordings) on the mock or on an arm.

The page and its ``/api/...`` drive :mod:`hil.app` (docs/ui.md); this module only parses the
options, builds the rig and serves. Needs the ``ui`` extra (FastAPI, uvicorn); ``--mock``
also the ``sim`` extra.
"""

from __future__ import annotations

import argparse
import ipaddress
import secrets
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from hil.cli import (
    SEED,
    CliError,
    baud_arg,
    calibration_file,
    floats,
    integer,
    policy_file,
    robot_arg,
)
from hil.cli.run import add_loop_priority

if TYPE_CHECKING:
    from hil.app.calibrate import WizardController
    from hil.app.session import HardwareRig, MockRig

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
SWITCH_INTERVAL_S = 0.0005


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from hil.bus.profiles import PROTOCOLS

    ui = subparsers.add_parser(
        "ui", help="a local web page: watch a run live and stop it, calibrate, browse "
                   "recordings",
        description="Serves the Run page (the live camera with block, target and tool drawn, "
                    "joints commanded against measured, the tool's error, loop timing, a "
                    "Stop button that takes the runner's safe stop, the episodes as they "
                    "finish), the Calibrate page (the wizard's steps on the mock or on the "
                    "arm, the camera with the detections drawn, the joints live, each view "
                    "with its error) and the Recordings page (episodes, plots, diagnosis), "
                    "with the same state as JSON under /api/. Bound to 127.0.0.1; any other address "
                    "needs a token (--token, or one generated and printed once). Needs the "
                    "ui extra: pip install 'fkdrl-hil[ui]'.")
    ui.add_argument("--robot", type=robot_arg, default=None, help="robot (default arm4)")
    where = ui.add_argument_group("the arm: --mock, or a servo port (as fkdrl run)")
    where.add_argument("--mock", action="store_true",
                       help="the mock arm and its virtual camera in this process, blocks placed "
                            "at random (as fkdrl demo; needs the sim extra)")
    where.add_argument("--clock", choices=("wall", "sim"), default="wall",
                       help="with --mock, the mock's clock (as fkdrl demo's): wall, real time "
                            "as a person watches it; sim, lock-step simulated time (tests): the "
                            "servos move only as the loop's clock does, so a busy machine "
                            "cannot make them lag the loop")
    where.add_argument("--port-device", metavar="PORT",
                       help="serial port or pyserial URL of the servo bus (fkdrl run's --port)")
    where.add_argument("--protocol", default=None, choices=PROTOCOLS,
                       help="servo protocol (default: the robot's servo family)")
    where.add_argument("--baud", type=baud_arg, default=None,
                       help="baud rate (default: the family's usual one)")
    where.add_argument("--camera", help="camera: device index, image/folder/video path "
                                        "(locates the block with --calibration; the "
                                        "Calibrate page's wizard takes its views)")
    where.add_argument("--target", type=floats(6), metavar="X,Y,Z,HEADING,PITCH,ROLL",
                       help="fixed target pose in the base frame (m, rad) instead of the camera")
    where.add_argument("--block", type=floats(3), metavar="X,Y,YAW",
                       help="a block pose (m, rad) turned into the target by the robot's rule")
    ui.add_argument("--policy", type=policy_file,
                    help="policy file or shipped name (default: the robot's shipped policy)")
    ui.add_argument("--calibration", type=calibration_file,
                    help="calibration file or shipped name (default with --mock: the robot's "
                         "shipped one)")
    ui.add_argument("--config", type=Path, metavar="YAML",
                    help="run settings: sections runner, safety, bus (see docs/runner.md)")
    ui.add_argument("--seed", type=SEED, default=0,
                    help="seed of the mock's block placements (each run the next seed)")
    ui.add_argument("--runs", type=Path, default=Path("runs"), metavar="DIR",
                    help="folder each run is recorded in (ui-TIME) and the Recordings page "
                         "lists")
    loop = ui.add_argument_group("the control loop")
    loop.add_argument("--run-in", choices=("process", "thread"), default="process",
                      help="where a run's loop goes: process, a child process of "
                           "its own, so that the page's requests never take the loop's "
                           "interpreter; thread, a thread of the server (no start-up wait; "
                           "the page then costs the loop up to a switch interval a tick)")
    add_loop_priority(loop, "with --run-in process: ")
    web = ui.add_argument_group("the web server")
    web.add_argument("--host", default=DEFAULT_HOST,
                     help="address to listen on; any but the loopback needs a token")
    web.add_argument("--port", type=integer(1, 65535), default=DEFAULT_PORT,
                     help="HTTP port of the page")
    web.add_argument("--token", help="the token every request must carry (default on a "
                                     "non-loopback address: one generated and printed once)")
    ui.set_defaults(func=cmd_ui, extra="ui")


def _loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _calibrating(args: argparse.Namespace) -> bool:
    """An arm and a camera without a calibration: the page is there to make one (a run
    refuses until it takes the Calibrate page's)."""
    return bool(args.port_device and args.camera and args.calibration is None
                and args.target is None and args.block is None)


def _rig(args: argparse.Namespace) -> MockRig | HardwareRig:
    from hil.app.session import HardwareRig, MockRig
    from policies.assets import shipped_policy_for
    from policies.robot import load_robot

    model = args.robot or load_robot("arm4")
    protocol = args.protocol or model.servos[0].family
    if args.mock:
        if args.port_device or args.camera or args.target or args.block:
            raise CliError("--mock runs the mock arm and its virtual camera: leave out "
                           "--port-device, --camera, --target and --block")
        import pybullet  # noqa: F401 - refused here, naming the sim extra, not in the page

        return MockRig(model, protocol=protocol, policy_path=args.policy,
                       calibration_path=args.calibration, config_path=args.config,
                       realtime=args.clock == "wall")
    if args.clock != "wall":
        raise CliError(f"--clock {args.clock} is the mock's: an arm on a port runs in wall time")
    if not args.port_device:
        raise CliError("give --mock, or --port-device PORT (the servo bus, as fkdrl run's "
                       "--port)")
    policy = args.policy or shipped_policy_for(model.name)
    if policy is None:
        raise CliError(f"no {model.name} policy is shipped: give --policy FILE")
    target = args.target
    if target is None and args.block is not None:
        import numpy as np

        from policies.targets import target_pose_for_block

        target = target_pose_for_block(model, np.array(args.block[:2]), args.block[2]).tolist()
    if target is None and args.camera is None:
        raise CliError("give --target, --block, or --camera (with --calibration) to locate "
                       "the block")
    if args.camera is not None and args.calibration is None and not _calibrating(args):
        raise CliError("--camera needs --calibration (camera intrinsics and extrinsics)")
    return HardwareRig(model, port=args.port_device, protocol=protocol,
                       policy_path=Path(policy), calibration_path=args.calibration,
                       camera=args.camera, baud=args.baud, config_path=args.config,
                       target=None if target is None else tuple(target))


def _wizard(rig: MockRig | HardwareRig, args: argparse.Namespace) -> WizardController:
    """The Calibrate page's wizard, its calibration files (and their views) written to
    ``--runs``: on the mock, its own mock arm and camera; on an arm, the bus on
    ``--port-device`` and ``--camera``, the person's steps asked on the page."""
    from hil.app.calibrate import hardware_wizard, mock_wizard
    from hil.app.session import MockRig

    if isinstance(rig, MockRig):
        return mock_wizard(rig.model, rig.protocol, args.runs, seed=args.seed)
    return hardware_wizard(rig.model, rig.port, rig.protocol, args.camera, args.runs,
                           baud=args.baud)


def cmd_ui(args: argparse.Namespace) -> int:
    import uvicorn

    from hil.app.controller import RunController
    from hil.ui.server import create_app

    if args.loop_priority is not None and args.run_in != "process":
        raise CliError("--loop-priority is for --run-in process (a thread of the server "
                       "shares its interpreter: a priority would not keep the page away)")
    token = args.token
    if token is None and not _loopback(args.host):
        token = secrets.token_urlsafe(16)
    from hil.app.session import SessionError

    rig = _rig(args)
    try:
        if _calibrating(args):  # no calibration to check yet: the policy and --config
            from dataclasses import replace

            from hil.app.session import HardwareRig

            assert isinstance(rig, HardwareRig)
            # Without the camera, a fixed target (never reached: this rig does not run) lets
            # the check read the policy and the config without a calibration.
            replace(rig, camera=None, target=(0.0,) * 6).check()
            print("fkdrl ui: no --calibration: a run takes the one the Calibrate page makes",
                  file=sys.stderr, flush=True)
        else:
            rig.check()  # a bad policy, calibration or --config refused now, not on the page
    except SessionError as err:
        raise CliError(str(err)) from err
    controller = RunController(rig, args.runs, seed=args.seed, run_in=args.run_in,
                               loop_priority=args.loop_priority)
    app = create_app(controller, token=token, wizard=_wizard(rig, args))
    shown = f"[{args.host}]" if ":" in args.host else args.host
    url = f"http://{shown}:{args.port}/run" + (f"?token={token}" if token else "")
    print(f"fkdrl ui: {rig.name} {rig.model.name} at {url}", flush=True)
    print("fkdrl ui: Ctrl-C ends the server (a run going stops safely first)",
          file=sys.stderr, flush=True)
    if args.run_in == "thread":
        # The loop and the server then share this process and its GIL. A thread that wants
        # the GIL gets it once the holder has run for the switch interval (5 ms by default):
        # half a control period of 100 Hz. At 0.5 ms, the server's Python (JSON, routing)
        # delays a tick by at most that (bench/bench_ui.py measures both ways).
        sys.setswitchinterval(SWITCH_INTERVAL_S)
    server = uvicorn.Server(uvicorn.Config(app, host=args.host, port=args.port,
                                           log_level="warning", access_log=False))
    server.run()
    controller.shutdown()
    return 0
