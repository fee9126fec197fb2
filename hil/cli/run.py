"""``fkdrl run``: an exported policy on an arm, and the pieces the runner verbs share (loop
options, the runner flags over the config file, the printed summary). The run itself is the
application layer's (:class:`hil.app.session.RunSession` on a
:class:`~hil.app.session.HardwareRig`); this verb parses the arguments into its rig and plan
and prints.

``fkdrl run`` imports neither torch nor pybullet (it may talk to ``fkdrl mock serve`` in
another process). Heavy imports stay inside the handlers.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.cli import (
    EXIT_SAFE_STOP,
    SEED,
    CliError,
    add_bus_options,
    calibration_file,
    float_list,
    floats,
    integer,
    number,
    out_dir,
    policy_file,
    robot_arg,
)

if TYPE_CHECKING:
    from hil.app.session import RunSession

JUDGE_CAMERA_NEEDS = "needs --camera and a calibration with the marker"
"""What ``--judge camera`` needs in ``fkdrl run`` (the demo has its own camera)."""


def add_loop_priority(p: Any, where: str = "") -> None:
    """``--loop-priority N`` on ``p`` (a parser or a group); ``where``: the condition it
    holds under, said first in its help."""
    p.add_argument("--loop-priority", type=integer(1, 99), default=None, metavar="N",
                   help=f"{where}ask the kernel for real-time priority N (SCHED_FIFO) for "
                        "the loop's thread, so that other programs on the machine cannot "
                        "delay its ticks; the camera's tracker then runs in a process of its "
                        "own unless the --config file says where (runner.observe_in). Needs "
                        "root or CAP_SYS_NICE, else the run says it was refused and goes on "
                        "at normal priority; run.json records which (default: none, normal "
                        "priority; docs/ui.md)")


def _add_loop_options(p: argparse.ArgumentParser, rate: float, *,
                      judge_camera_needs: str = JUDGE_CAMERA_NEEDS) -> None:
    # The flags that set a RunnerConfig field default to None: given, they override the
    # --config file; not given, the file's value (or the RunnerConfig default) holds.
    p.add_argument("--config", type=Path, metavar="YAML",
                   help="run settings: sections runner, safety, bus (see docs/runner.md); "
                        "the flags below override it")
    p.add_argument("--episodes", type=integer(1, 10_000), default=1,
                   help="episodes to run")
    p.add_argument("--rate", type=number(1.0, 1000.0, "Hz"),
                   help=f"servo loop rate, Hz (default {rate:g})")
    p.add_argument("--max-steps", type=integer(1, 10_000),
                   help="MDP steps per episode (default: the policy's T1)")
    p.add_argument("--safe-stop", choices=("hold", "torque_off"),
                   help="what a safe stop does (default hold: keep torque, hold the measured pose)")
    p.add_argument("--max-bus-failures", type=integer(1, 100),  # RunnerConfig's range
                   help="consecutive failed bus calls before a safe stop (default 5)")
    p.add_argument("--judge", choices=("fk", "camera"),
                   help="what success and reward are judged by: fk, the forward kinematics of "
                        "the measured joints (the paper; default), or camera, the tool pose "
                        f"the camera observes through the tool marker ({judge_camera_needs}; "
                        "a step where the marker is not seen cannot succeed, and its reward "
                        "comes from fk). Both are recorded whichever judges")
    p.add_argument("--correction", choices=("none", "dls"),
                   help="close the loop: dls moves each later step's command by a damped-"
                        "least-squares step from where the tool was measured (the camera's "
                        "tool marker where seen, else the forward kinematics of the readings "
                        "moved by the offset the camera saw last) to the goal; judged by the "
                        "camera, a corrected episode ends where the tool is seen inside eps "
                        "less the camera's own error "
                        "(runner.correction_margin, default 2 mm), at its last step inside "
                        "eps; none (default) sends the policy's command every step "
                        "(docs/finetune.md)")
    add_loop_priority(p)
    p.add_argument("--no-home", action="store_true", help="do not return home after episodes")
    p.add_argument("--no-video", action="store_true",
                   help="do not store the camera's frames in the recording (stored by default "
                        "when there is a camera: episode_NNNN.video.mkv, see docs/robots.md)")
    p.add_argument("--out", type=out_dir, help="recording directory (default runs/<verb>-<time>)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("-v", "--verbose", action="store_true", help="log each fault and stop")


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    run = subparsers.add_parser(
        "run", help="run an exported policy on an arm (safe by default)",
        description="Connects read-only, refuses a pose outside the limits, enables torque "
                    "holding the measured pose, then runs reach episodes: the block located "
                    "by the camera (or --target), the policy stepped at the servo loop rate "
                    "through the safety filter. Every episode is recorded (Parquet + "
                    "run.json). Exit status 3 after a safe stop.")
    run.add_argument("--robot", type=robot_arg, required=True, help="built-in robot or robot YAML")
    add_bus_options(run, robot=False, protocol_from_robot=True)
    run.add_argument("--policy", type=policy_file, required=True,
                     help="exported .onnx policy, or a shipped one: shipped:arm4")
    run.add_argument("--calibration", type=calibration_file,
                     help="calibration file (servo map; camera for block localization)")
    run.add_argument("--camera", help="camera: device index, image/folder/video path, or "
                                      "'mock' (only with an in-process simservo:// port); "
                                      "locates the block, and, when the calibration holds "
                                      "the tool marker, sees the tool after every step "
                                      "(also with --target)")
    run.add_argument("--target", type=floats(6), metavar="X,Y,Z,HEADING,PITCH,ROLL",
                     help="fixed target pose in the base frame (m, rad) instead of the camera")
    run.add_argument("--block", type=floats(3), metavar="X,Y,YAW",
                     help="a block pose (m, rad) turned into the target by the robot's rule")
    run.add_argument("--observe-pose", type=float_list, metavar="Q1,...,QN",
                     help="joint angles (rad) to move to while the camera looks for the block, "
                          "so the arm does not hide it (then home, where episodes start)")
    run.add_argument("--torque-off-at-end", action="store_true",
                     help="turn torque off when the run ends (the arm goes limp)")
    _add_loop_options(run, 100.0)
    _add_probe_option(run)
    run.add_argument("--seed", type=SEED, default=0, help="with --probe: seed of its poses")
    run.set_defaults(func=cmd_run)


# -- shared pieces ----------------------------------------------------------------------------


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    logging.getLogger("hil.runner").addFilter(_reported_refusal)


REFUSAL_LOG = "episode %d refused: %s"
"""The runner's log message for a refused episode (:func:`hil.runner.run_session`)."""


def _reported_refusal(record: logging.LogRecord) -> bool:
    """Drop the runner's warning of a refused episode: the verb reports every refusal
    itself, as its error (``target refused: ...``) or in the summary (``refused episode
    N: ...``), and the same sentence twice read as two refusals."""
    return not (record.name == "hil.runner" and record.msg == REFUSAL_LOG)


def _default_out(verb: str) -> Path:
    return Path("runs") / f"{verb}-{time.strftime('%Y%m%d-%H%M%S')}"


def _add_probe_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--probe", type=number(0.1, 45.0, "deg"), metavar="DEG",
                   help="probe the arm instead of reaching: the first step of an episode and "
                        "half the later ones command a random safe pose within DEG degrees "
                        "per joint of the policy's command for a random block placement (e.g. "
                        "10), the others small moves within 2 degrees of the last pose; the "
                        "recording is for identifying the arm (fkdrl finetune --probes, fkdrl "
                        "improve --probe-episodes), not for fine-tuning")


def _fmt(v: Any, scale: float = 1.0, digits: int = 1) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v * scale:.{digits}f}"


def print_summary(summary: dict[str, Any], title: str) -> None:
    """Human-readable run summary (the same figures as ``--json``)."""
    print(title)
    print(f"  episodes       {summary['episodes']} run, {summary['successes']} succeeded: "
          f"success rate {summary['success_rate'] * 100:.0f}%")
    print(f"  mean steps     {_fmt(summary['mean_steps'], 1, 2)} "
          f"(successful episodes: {_fmt(summary['mean_steps_success'], 1, 2)})")
    pe = summary["final_pos_error_fk_m"]
    re_ = summary["final_rot_error_fk_rad"]
    print(f"  final error FK position mean {_fmt(pe['mean'], 1e3)} mm, median "
          f"{_fmt(pe['median'], 1e3)} mm; orientation mean {_fmt(re_['mean'], 180 / math.pi)} deg")
    if summary.get("final_pos_error_obs_m"):
        po = summary["final_pos_error_obs_m"]
        ro = summary.get("final_rot_error_obs_rad") or {}
        ob = summary.get("observations") or {}
        print(f"  final error camera (tool marker) position mean {_fmt(po['mean'], 1e3)} mm, "
              f"median {_fmt(po['median'], 1e3)} mm; orientation mean "
              f"{_fmt(ro.get('mean'), 180 / math.pi)} deg; marker seen "
              f"{ob.get('seen', 0)}/{ob.get('tried', 0)} times")
    if "final_pos_error_true_m" in summary:
        pt = summary["final_pos_error_true_m"]
        rt = summary["final_rot_error_true_rad"]
        print(f"  final error simulator (true tool pose) position mean {_fmt(pt['mean'], 1e3)} "
              f"mm, median {_fmt(pt['median'], 1e3)} mm; orientation mean "
              f"{_fmt(rt['mean'], 180 / math.pi)} deg")
    if "camera_tool_error_m" in summary:
        ct = summary["camera_tool_error_m"]
        print(f"  camera vs true tool marker pose mean {_fmt(ct['mean'], 1e3)} mm, median "
              f"{_fmt(ct['median'], 1e3)} mm, max {_fmt(ct['max'], 1e3)} mm from the true tool "
              "(the camera's own error: it adds to the camera's figure above)")
        if summary.get("true_success_rate") is not None:
            print(f"  true success   {summary['true_success_rate'] * 100:.0f}% (the simulator's "
                  "tool pose within the task's eps)")
    print(f"  judged by      {summary.get('judge', 'fk')}")
    loop = summary["loop"]
    ph = loop.get("phases_s", {})
    phase_txt = ", ".join(f"{k} {_fmt(v['median'], 1e3, 2)}" for k, v in ph.items())
    print(f"  loop           requested {loop['requested_hz']:.0f} Hz, achieved "
          f"{_fmt(loop['achieved_hz'], 1, 1)} Hz over {loop['ticks']} ticks, jitter p50 "
          f"{_fmt(loop['jitter_p50_s'], 1e3, 2)} ms p99 {_fmt(loop['jitter_p99_s'], 1e3, 2)} ms, "
          f"overruns {loop['overruns']}")
    print(f"  phase medians  (ms) {phase_txt}")
    faults = summary.get("faults") or {}
    bus = summary.get("bus") or {}
    bus_err = {k: v for k, v in bus.items() if v and k not in ("transactions",)}
    print(f"  faults         runner: {faults or 'none'}; bus: {bus.get('transactions', 0)} "
          f"transactions, {bus_err or 'no errors'}")
    for s in summary.get("safe_stops", []):
        print(f"  SAFE STOP      {s['cause']} -> {s['action']}")
    for r in summary.get("refused", []):
        print(f"  refused        episode {r['index']}: {r['reason']}")
    if summary.get("recording"):
        print(f"  recording      {summary['recording']}")
    if summary.get("picture"):
        print(f"  picture        {summary['picture']}")


# The flags that override a runner setting of the config file: flag -> RunnerConfig field.
RUNNER_FLAGS = {"--rate": "rate_hz", "--max-steps": "max_steps", "--safe-stop": "safe_stop",
                "--max-bus-failures": "max_bus_failures", "--observe-pose": "observe_pose",
                "--judge": "judge", "--correction": "correction"}


def _configs(args: argparse.Namespace, model: Any) -> tuple[Any, Any, Any]:
    """``(RunnerConfig, SafetyConfig, RunConfigFile)``: the ``--config`` file (or the
    defaults) with the runner flags that were given on top."""
    from dataclasses import replace

    from hil.fields import ConfigFieldError
    from hil.run_config import RunConfigError, RunConfigFile, load_run_config

    try:
        file = RunConfigFile() if args.config is None else load_run_config(args.config)
    except RunConfigError as err:
        raise CliError(f"--config: {err}") from err
    flags = {flag: getattr(args, flag[2:].replace("-", "_"), None) for flag in RUNNER_FLAGS}
    given = {flag: value for flag, value in flags.items() if value is not None}
    try:
        cfg = replace(file.runner, **{RUNNER_FLAGS[f]: v for f, v in given.items()})
    except ConfigFieldError as err:
        flag = next(f for f, name in RUNNER_FLAGS.items() if name == err.field)
        raise CliError(f"{flag}: expected {err.expected}, got {err.value!r}") from err
    observe = cfg.observe_pose
    if observe is not None and len(observe) != model.n_joints:
        where = "--observe-pose" if "--observe-pose" in given else "runner.observe_pose"
        raise CliError(f"{where} needs {model.n_joints} joint angles for {model.name}, got "
                       f"{len(observe)}")
    return cfg, file.safety, file


def _runner_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The runner settings the flags give (RunnerConfig field -> value), over the config
    file's (checked by :func:`_configs`)."""
    flags = {flag: getattr(args, flag[2:].replace("-", "_"), None) for flag in RUNNER_FLAGS}
    return {RUNNER_FLAGS[flag]: value for flag, value in flags.items() if value is not None}


# -- fkdrl run --------------------------------------------------------------------------------


def run_session(args: argparse.Namespace) -> tuple[RunSession, Path]:
    """``fkdrl run``'s :class:`~hil.app.session.RunSession` from its arguments, and the
    recording folder."""
    import numpy as np

    from hil.app.session import HardwareRig, RunPlan, RunSession, real_time_rig
    from policies.targets import target_pose_for_block

    model = args.robot
    _configs(args, model)  # the runner flags, checked by name
    target = None
    if args.target is not None:
        target = tuple(float(v) for v in args.target)
    elif args.block is not None:
        target = tuple(target_pose_for_block(model, np.array(args.block[:2]),
                                             args.block[2]).tolist())
    out = args.out or _default_out("run")
    rig = HardwareRig(model, port=args.port, protocol=args.protocol, policy_path=args.policy,
                      calibration_path=args.calibration, camera=args.camera, target=target,
                      baud=args.baud, config_path=args.config,
                      runner_overrides=_runner_overrides(args),
                      probe_deg=getattr(args, "probe", None), note=_note)
    if getattr(args, "loop_priority", None) is not None:
        rig = real_time_rig(rig)
    plan = RunPlan(episodes=args.episodes, seed=args.seed, return_home=not args.no_home,
                   video=not args.no_video, torque_off_at_end=args.torque_off_at_end)
    return RunSession(rig, plan, out, verb="run", note=_note), out


def loop_guard(session: RunSession, args: argparse.Namespace) -> Any:
    """The guard a command's run goes under: SIGINT and SIGTERM as the runner's stop
    request, and the loop at ``--loop-priority`` when given."""
    from hil.app.session import loop_at_priority, with_guards
    from hil.runner import stop_on_signals

    priority = getattr(args, "loop_priority", None)
    return with_guards(stop_on_signals, None if priority is None else
                       loop_at_priority(session, priority))


def _note(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def cmd_run(args: argparse.Namespace) -> int:
    _setup_logging(args.verbose)
    from hil.app.session import REFUSED, STOPPED, SessionError

    session, out = run_session(args)
    # Whatever happens once the runner exists (a safe stop, a refusal, even a bug), the arm
    # is stopped safely and run.json gets its summary before this returns or the error
    # propagates. The signal handlers go in before the recording exists and stay until its
    # summary is written: a SIGINT or SIGTERM in between is the runner's stop request, never
    # a KeyboardInterrupt that leaves a run.json without its summary.
    try:
        state = session.run_here(guard=loop_guard(session, args))
    except SessionError as err:
        raise CliError(str(err)) from err
    if state == REFUSED:
        if args.out is None and session.recorder is not None:
            _drop_unused_folder(out, session.recorder)
        raise CliError(session.error or "refused")
    summary = session.summary or {}
    if args.json:
        print(json.dumps(_json_ready(summary), indent=2))
    else:
        print_summary(summary, f"fkdrl run: {args.robot.name}, policy {args.policy}")
    return EXIT_SAFE_STOP if state == STOPPED else 0


def _drop_unused_folder(out: Path, recorder: Any) -> None:
    """Remove the default recording folder (``runs/run-TIME``, not one the user named) of a
    run refused before its first episode: it would hold only a ``run.json`` with no
    episode, one more empty folder per refused try."""
    from policies.episodes import RUN_FILE

    if recorder.meta.get("episodes") or sorted(p.name for p in out.iterdir()) != [RUN_FILE]:
        return
    (out / RUN_FILE).unlink()
    out.rmdir()


def _json_ready(obj: Any) -> Any:
    from hil.recorder import _clean

    return _clean(obj)
