"""``fkdrl demo``: the mock arm, its virtual camera and the shipped policy, end to end.

The demo hosts the mock robot in this process and so imports pybullet, never torch; it runs
the episodes through the same runner as ``fkdrl run``. The run is the application layer's
(:class:`hil.app.session.RunSession` on a :class:`~hil.app.session.MockRig`); this verb parses
the arguments into its rig and plan and prints.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.app import pictures
from hil.cli import (
    EXIT_SAFE_STOP,
    SEED,
    CliError,
    add_realism_options,
    calibration_file,
    policy_file,
    robot_arg,
)
from hil.cli.run import (
    _add_loop_options,
    _add_probe_option,
    _configs,
    _default_out,
    _json_ready,
    _runner_overrides,
    _setup_logging,
    loop_guard,
    print_summary,
)

if TYPE_CHECKING:
    from hil.app.session import RunSession


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    demo = subparsers.add_parser(
        "demo", help="the mock arm, its virtual camera and the shipped policy, end to end",
        description="Starts the mock robot and its virtual camera in this process, loads the "
                    "shipped policy, calibrates the virtual camera (or uses --calibration), "
                    "places blocks at random and runs the episodes through the same runner as "
                    "fkdrl run. Prints success rate, steps, final errors by FK and by the "
                    "simulator's true tool pose, loop timing and faults; writes the recording "
                    "and a contact sheet.")
    demo.add_argument("--robot", type=robot_arg, default=None, help="robot (default arm4)")
    demo.add_argument("--policy", type=policy_file,
                      help="policy file or shipped name (default: the robot's shipped policy)")
    demo.add_argument("--calibration", type=calibration_file,
                      help="calibration file or shipped name (default: the robot's shipped "
                           "calibration, else calibrate the virtual camera now)")
    demo.add_argument("--protocol", default="feetech", choices=("feetech", "scs", "dynamixel"))
    demo.add_argument("--seed", type=SEED, default=0, help="seed of the block placements")
    demo.add_argument("--faults", default="", metavar="OPTS",
                      help="mock fault options, e.g. 'drop=0.02,corrupt=0.05'")
    demo.add_argument("--clock", choices=("wall", "sim"), default="wall",
                      help="the mock's clock: wall, real time as a person watches "
                      "it; sim, lock-step simulated time (tests, CI): the servos move only as "
                      "the loop's clock does, so a busy machine cannot make them lag the "
                      "loop (a false stall); the camera still renders in wall time, so the "
                      "ticks spent waiting for a frame vary from run to run")
    add_realism_options(demo)
    _add_loop_options(demo, 100.0, judge_camera_needs="the demo's virtual camera; a "
                      "--calibration without the tool marker is refused, the shipped ones "
                      "have it")
    _add_probe_option(demo)
    demo.set_defaults(func=cmd_demo, episodes=10)


# -- fkdrl demo -------------------------------------------------------------------------------

def _parse_faults(text: str) -> dict[str, str]:
    """``"drop=0.02,corrupt=0.05,zero_offset=10,0,-5,0"`` -> options (a bare value after a
    comma continues the previous option's list)."""
    out: dict[str, str] = {}
    last: str | None = None
    for token in (t.strip() for t in text.split(",")):
        if not token:
            continue
        if "=" in token:
            last, value = token.split("=", 1)
            out[last.strip()] = value.strip()
        elif last is not None:
            out[last] += "," + token
        else:
            raise CliError(f"--faults: expected NAME=VALUE, got {token!r}")
    return out


# The demo's pictures are the application layer's (kept here under their old names).
TILE_WIDTH = pictures.TILE_WIDTH
_caption = pictures.caption
_mark_target = pictures.mark_target


def _note(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _episode_line(result: Any) -> str:
    """The line printed as each episode ends: its outcome, the final errors by FK, by the
    camera and by the simulator, and how far from the truth the block was located."""
    verdict = f"success in {result.steps} steps" if result.success else \
        f"{result.status} after {result.steps} steps"
    obs = result.extra.get("obs_pos_error", math.nan)
    seen = f"camera {obs * 1e3:.1f} mm, " if math.isfinite(obs) else ""
    pos = result.extra.get("true_pos_error", math.nan)
    loc_err = result.extra.get("localization_error_m", math.nan)
    return (f"episode {result.index}: {verdict}; final error FK {result.pos_error * 1e3:.1f} "
            f"mm, {seen}simulator {pos * 1e3:.1f} mm; block located {loc_err * 1e3:.1f} mm "
            "from truth")


def demo_session(args: argparse.Namespace, arm: Any = None) -> tuple[RunSession, Path]:
    """The demo's :class:`~hil.app.session.RunSession` from its arguments, and the folder it
    writes into (the recording in ``recording/``, the contact sheet and ``summary.json``
    beside it). ``arm``: the robot the mock is built from (default ``args.robot``), when the
    runner is given a corrected robot file of the same arm."""
    from hil.app.session import MockRig, RunPlan, RunSession, real_time_rig
    from hil.mock import FaultConfig
    from policies.robot import load_robot

    model = args.robot or load_robot("arm4")
    _configs(args, model)  # the runner flags, checked by name
    overrides = _runner_overrides(args)
    try:
        faults = FaultConfig.from_options(_parse_faults(args.faults))
    except ValueError as err:
        raise CliError(f"--faults: {err}") from err
    out = args.out or _default_out("demo")
    rig = MockRig(model, protocol=args.protocol, policy_path=args.policy,
                  calibration_path=args.calibration, config_path=args.config,
                  realtime=args.clock == "wall", arm=arm, faults=faults,
                  realism=args.realism, realism_seed=args.realism_seed,
                  calibrate_into=out / "calibration.json", runner_overrides=overrides,
                  probe_deg=getattr(args, "probe", None), note=_note)
    if getattr(args, "loop_priority", None) is not None:
        rig = real_time_rig(rig)
    plan = RunPlan(episodes=args.episodes, seed=args.seed, return_home=not args.no_home,
                   video=not args.no_video)
    session = RunSession(rig, plan, out / "recording", verb="demo",
                         picture=out / "contact_sheet.png", summary_file=out / "summary.json",
                         on_episode=lambda r: _note(_episode_line(r)), note=_note)
    return session, out


def run_demo(args: argparse.Namespace, arm: Any = None) -> tuple[dict[str, Any], int]:
    """The demo end to end; returns the summary and the exit status. ``arm``: the robot the
    mock is built from (default ``args.robot``), when the runner is given a corrected robot
    file of the same arm."""
    import pybullet  # noqa: F401  (the mock's physics: a missing sim extra before anything is written)

    from hil.app.session import REFUSED, STOPPED, SessionError

    session, out = demo_session(args, arm)
    try:
        session.rig.check()  # the policy and a given calibration, before anything is written
    except SessionError as err:
        raise CliError(str(err)) from err
    out.mkdir(parents=True, exist_ok=True)
    # Whatever happens, the arm is stopped safely and the summary is written (run.json and
    # summary.json) before this returns or an error propagates. The signal handlers go in
    # before the recording exists and stay until its summary is written: a SIGINT or SIGTERM
    # in between is the runner's stop request, never a KeyboardInterrupt that leaves a
    # run.json without its summary.
    try:
        state = session.run_here(guard=loop_guard(session, args))
    except SessionError as err:
        raise CliError(str(err)) from err
    if state == REFUSED:
        raise CliError(session.error or "refused")
    summary = session.summary or {}
    return summary, EXIT_SAFE_STOP if state == STOPPED else 0


def cmd_demo(args: argparse.Namespace) -> int:
    _setup_logging(args.verbose)
    summary, code = run_demo(args)
    if args.json:
        print(json.dumps(_json_ready(summary), indent=2))
    else:
        print_summary(summary, f"fkdrl demo: {summary['robot']} on the mock robot, policy "
                               f"{summary['policy']}, calibration {summary['calibration_source']}")
    return code
