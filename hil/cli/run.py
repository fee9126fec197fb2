"""``fkdrl run``: an exported policy on an arm, and the pieces the runner verbs share (loop
options, policy and calibration loading, run metadata, the printed summary).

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
from typing import Any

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

JUDGE_CAMERA_NEEDS = "needs --camera and a calibration with the marker"
"""What ``--judge camera`` needs in ``fkdrl run`` (the demo has its own camera)."""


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
                        "tool marker where seen, else the forward kinematics of the readings) "
                        "to the goal; none (default) sends the policy's command every step "
                        "(docs/finetune.md)")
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


def _probe_policy(policy: Any, model: Any, cfg: Any, safety: Any,
                  args: argparse.Namespace) -> tuple[Any, dict[str, Any]]:
    """``policy``, or with ``--probe`` the probe around it; and what the recording notes."""
    if getattr(args, "probe", None) is None:
        return policy, {}
    from hil.probe import ProbePolicy
    from hil.safety import SafetyFilter

    probe = ProbePolicy(policy, SafetyFilter(model, safety, 1.0 / cfg.rate_hz),
                        spread=math.radians(args.probe), seed=getattr(args, "seed", 0))
    return probe, {"probe": probe.describe()}


def _load_policy(path: Path, model: Any) -> Any:
    from policies.onnx_policy import OnnxPolicy, PolicyLoadError

    try:
        return OnnxPolicy.load(path, model)
    except PolicyLoadError as err:
        raise CliError(f"policy refused: {err}") from err


def _run_metadata(model: Any, policy: Any, calibration: Path | None, config: Any,
                  safety: Any, extra: dict[str, Any], bus: Any = None) -> dict[str, Any]:
    from dataclasses import asdict

    from hil.recorder import sha256_file

    meta: dict[str, Any] = {
        "robot": {"name": model.name, "sha256": model.sha256, "source": model.source,
                  "joints": list(model.joint_names)},
        "policy": {"path": str(policy.path), "sha256": sha256_file(policy.path),
                   "metadata": policy.metadata.to_props()},
        "calibration": None if calibration is None else
        {"path": str(calibration), "sha256": sha256_file(calibration)},
        "runner": asdict(config), "safety": asdict(safety), "argv": sys.argv[1:],
    }
    if bus is not None:
        from hil.app.session import servo_gains

        meta["servo_p_gain"] = servo_gains(bus, model)
    meta.update(extra)
    return meta


def _file_ref(path: Path | None) -> dict[str, str] | None:
    from hil.recorder import sha256_file

    return None if path is None else {"path": str(path), "sha256": sha256_file(path)}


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


def _bus_config(file: Any, baud: int | None, protocol: str) -> Any:
    """The file's bus section at ``--baud``, else at the file's baud rate, else at the
    protocol family's usual one."""
    from dataclasses import replace

    from hil.bus import default_baud

    if baud is None and "baudrate" not in file.given.get("bus", ()):
        baud = default_baud(protocol)
    return file.bus if baud is None else replace(file.bus, baudrate=baud)


def _draw_detection(image: Any, det: dict[str, Any] | None, label: str) -> Any:
    import cv2

    img = image.copy()
    if det:
        uv = det.get("pixel") or det.get("center_px") or det.get("uv")
        if uv is None and "u" in det and "v" in det:
            uv = (det["u"], det["v"])
        if uv is not None:
            u, v = (round(float(c)) for c in uv[:2])
            cv2.drawMarker(img, (u, v), (0, 255, 0), cv2.MARKER_CROSS, 24, 2)
            cv2.circle(img, (u, v), 14, (0, 255, 0), 1)
        xy = det.get("xy") or [det.get("x", float("nan")), det.get("y", float("nan"))]
        txt = f"block x {float(xy[0]):.3f} m, y {float(xy[1]):.3f} m"
        cv2.putText(img, txt, (6, img.shape[0] - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (0, 255, 0), 1, cv2.LINE_AA)
    del label
    return img


# -- fkdrl run --------------------------------------------------------------------------------


def cmd_run(args: argparse.Namespace) -> int:
    _setup_logging(args.verbose)
    import numpy as np

    from hil.bus import open_bus
    from hil.errors import PortOpenError, ServoBusError
    from hil.recorder import RunRecorder
    from hil.runner import (
        PolicyRunner,
        SessionOutcome,
        run_lifecycle,
        stop_on_signals,
        summarize,
    )
    from hil.safety import SafetyError
    from policies.targets import target_pose_for_block

    model = args.robot
    policy = _load_policy(args.policy, model)
    cfg, safety, config_file = _configs(args, model)
    if args.camera == "mock" and "observe_timeout" not in config_file.given.get("runner", ()):
        from dataclasses import replace

        cfg = replace(cfg, observe_timeout=5.0)  # the mock's CPU renderer: up to seconds a frame
    servo_map = None
    calib = None
    if args.calibration is not None:
        calib = _load_calibration(args.calibration, model)
        servo_map = getattr(calib, "servo_map", None)
    target = None
    if args.target is not None:
        target = np.array(args.target)
    elif args.block is not None:
        target = target_pose_for_block(model, np.array(args.block[:2]), args.block[2])
    out = args.out or _default_out("run")
    try:
        bus = open_bus(args.port, args.protocol, model, servo_map=servo_map,
                       config=_bus_config(config_file, args.baud, args.protocol))
    except PortOpenError as err:  # it names the port and why
        raise CliError(str(err)) from err
    except (ServoBusError, ValueError) as err:
        raise CliError(f"cannot open {args.port!r}: {err}") from err
    camera = locator = observer = None
    try:
        if target is None and args.camera is None:
            raise CliError("give --target, --block, or --camera (with --calibration) to "
                           "locate the block")
        if args.camera is not None and calib is None:
            raise CliError("--camera needs --calibration (camera intrinsics and extrinsics)")
        observer = _make_observer(calib, cfg.judge, args.camera is not None)
        if args.camera is not None:
            camera = _open_camera(args.camera, bus, cfg.max_frame_age)
            if target is None:
                locator = _make_locator(calib, model)
    except BaseException:
        bus.close()
        raise
    policy, probe_meta = _probe_policy(policy, model, cfg, safety, args)
    meta = _run_metadata(
        model, policy, args.calibration, cfg, safety,
        {"port": args.port, "protocol": args.protocol, "verb": "run",
         "bus": bus.config.as_dict(), "config_file": _file_ref(config_file.path),
         **probe_meta}, bus=bus)
    # The transport's clock: wall time on a real port, simulated time on a lock-stepped
    # simservo:// mock (whose world only moves while the host waits on it). The recorder
    # comes below, once the runner's signal handlers are in.
    runner = PolicyRunner(bus, model, policy, config=cfg, safety=safety,
                          camera=camera, locator=locator,
                          observer=observer, clock=bus.transport.clock,
                          sleep=bus.transport.sleep)
    tiles: list[Any] = []
    labels: list[str] = []

    def keep_view(result: Any) -> None:  # the located block, for the contact sheet
        if camera is not None and runner.last_frame is not None:
            tiles.append(_draw_detection(runner.last_frame.image, runner.last_detection, ""))
            labels.append(f"ep {result.index}: "
                          f"{'success' if result.success else result.status}, "
                          f"{result.steps} steps")

    # Whatever happens from here (a safe stop, a refusal, even a bug), the arm is stopped
    # safely and run.json gets its summary before this returns or the error propagates. The
    # signal handlers go in before the recording exists and stay until its summary is
    # written: a SIGINT or SIGTERM in between is the runner's stop request, never a
    # KeyboardInterrupt that leaves a run.json without its summary.
    outcome = SessionOutcome()
    port_ok = True
    recorder = None
    with stop_on_signals(runner.stop):
        try:
            recorder = runner.recorder = RunRecorder(out, model.n_joints, meta,
                                                     video=not args.no_video)
            run_lifecycle(runner, args.episodes, target=target, after_episode=keep_view,
                          return_home=not args.no_home,
                          torque_off_at_end=args.torque_off_at_end, outcome=outcome)
        finally:
            if camera is not None:
                camera.stop()
            port_ok = close_port(bus, runner)
            summary = summarize(outcome.results, runner, outcome.refused)
            summary["recording"] = str(out)
            if tiles:
                import cv2

                from hil.recorder import contact_sheet

                sheet = out / "contact_sheet.png"
                cv2.imwrite(str(sheet), contact_sheet(tiles, labels, columns=4))
                summary["picture"] = str(sheet)
            if recorder is not None:
                recorder.finish(summary)
    if outcome.refusal is not None and args.out is None:
        _drop_unused_folder(out, recorder)
    if isinstance(outcome.refusal, SafetyError):
        raise CliError(f"not enabling torque: {outcome.refusal}")
    if outcome.refusal is not None:
        raise CliError(f"target refused: {outcome.refusal}")
    if args.json:
        print(json.dumps(_json_ready(summary), indent=2))
    else:
        print_summary(summary, f"fkdrl run: {model.name}, policy {args.policy}")
    return EXIT_SAFE_STOP if outcome.stop is not None or not port_ok else 0


def _drop_unused_folder(out: Path, recorder: Any) -> None:
    """Remove the default recording folder (``runs/run-TIME``, not one the user named) of a
    run refused before its first episode: it would hold only a ``run.json`` with no
    episode, one more empty folder per refused try."""
    from policies.episodes import RUN_FILE

    if recorder.meta.get("episodes") or sorted(p.name for p in out.iterdir()) != [RUN_FILE]:
        return
    (out / RUN_FILE).unlink()
    out.rmdir()


def close_port(bus: Any, runner: Any) -> bool:
    """:func:`hil.app.session.close_bus`: the port closed at the end of a run, a failure
    recorded as a safe stop; whether it closed."""
    from hil.app.session import close_bus

    return bool(close_bus(bus, runner))


def _open_camera(spec: str, bus: Any, max_age: float) -> Any:
    """The ``--camera`` source in its thread; ``mock`` renders the world of an in-process
    ``simservo://`` mock robot with the mock world's default camera."""
    from hil.camera import CallableSource, CameraError, ThreadedCamera, open_source

    if spec == "mock":
        robot = getattr(getattr(bus.transport, "port", None), "robot", None)
        if robot is None or not hasattr(robot, "world"):
            raise CliError("--camera mock needs the mock robot in this process: a "
                           "simservo:// port (or use fkdrl demo)")
        from hil.sim.camera import default_virtual_camera

        vcam = default_virtual_camera(robot.world, lock=robot.world_lock, mirror=True)
        return ThreadedCamera(CallableSource(vcam.render, vcam.close), max_age=max(max_age, 2.0),
                              triggered=True, name="virtual camera").start()
    try:
        return ThreadedCamera(open_source(spec), fps=15.0, max_age=max_age).start()
    except CameraError as err:
        raise CliError(str(err)) from err


def _json_ready(obj: Any) -> Any:
    from hil.recorder import _clean

    return _clean(obj)


def _load_calibration(path: Path, model: Any) -> Any:
    from calibration.store import load_calibration

    try:
        return load_calibration(path, model)
    except (ValueError, OSError) as err:
        raise CliError(f"calibration refused: {err}") from err


def _make_observer(calib: Any, judge: str, camera: bool) -> Any:
    """The tool-marker observer of the calibration (``None`` when it has no marker or there is
    no camera); ``--judge camera`` without one of them is a :class:`CliError`."""
    marker = getattr(calib, "marker", None)
    if judge == "camera":
        if not camera:
            raise CliError("--judge camera needs --camera (and --calibration with the tool "
                           "marker) to see the tool")
        if marker is None:
            raise CliError("--judge camera needs a calibration with the tool marker: run "
                           "`fkdrl calibrate wizard --redo marker` (its marker step)")
    if marker is None or not camera:
        return None
    from calibration.marker import ToolObserver

    cam, T_base_cam = calib.require_camera()
    return ToolObserver(marker, cam, T_base_cam)


def _make_locator(calib: Any, model: Any) -> Any:
    from calibration.localize import locate_block

    def locate(image: Any) -> Any:
        return locate_block(image, calib, model)

    return locate
