"""``fkdrl demo``: the mock arm, its virtual camera and the shipped policy, end to end.

The demo hosts the mock robot in this process and so imports pybullet, never torch; it runs
the episodes through the same runner as ``fkdrl run``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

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
    _bus_config,
    _configs,
    _default_out,
    _draw_detection,
    _file_ref,
    _json_ready,
    _load_policy,
    _make_locator,
    _make_observer,
    _probe_policy,
    _run_metadata,
    _setup_logging,
    close_port,
    print_summary,
)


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


TILE_WIDTH = 480
"""Width (px) of a contact-sheet picture; its caption is drawn at this size, readable."""


def _caption(image: Any, lines: list[str]) -> Any:
    """``image`` scaled to :data:`TILE_WIDTH` with ``lines`` of text in a band below it (at
    about 14 px letters, not squeezed over the picture)."""
    import cv2
    import numpy as np

    h = round(image.shape[0] * TILE_WIDTH / image.shape[1])
    tile = cv2.resize(image, (TILE_WIDTH, h), interpolation=cv2.INTER_AREA)
    line_h = 24
    band = np.full((line_h * len(lines) + 8, TILE_WIDTH, 3), 255, dtype=np.uint8)
    for i, text in enumerate(lines):
        cv2.putText(band, text, (8, line_h * (i + 1) - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.55,
                    (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([tile, band])


def _mark_target(image: Any, calib: Any, target_m: Any, tool_m: Any) -> Any:
    """``image`` with the target position (magenta ring and cross) and the simulator's true
    tool position (cyan dot) drawn where the calibrated camera sees them (base frame, m)."""
    import cv2

    from calibration.camera import project_points

    img = image.copy()
    uv = project_points(calib.camera, calib.T_base_cam, [target_m, tool_m])
    (tu, tv), (pu, pv) = uv
    if all(map(math.isfinite, (tu, tv))):
        cv2.circle(img, (round(tu), round(tv)), 12, (255, 0, 255), 2, cv2.LINE_AA)
        cv2.drawMarker(img, (round(tu), round(tv)), (255, 0, 255), cv2.MARKER_CROSS, 30, 1)
    if all(map(math.isfinite, (pu, pv))):
        cv2.circle(img, (round(pu), round(pv)), 4, (255, 255, 0), -1, cv2.LINE_AA)
    return img


def _demo_servo_map(calib: Any, model: Any, note: Any) -> Any:
    """The calibration's servo map, if it fits the demo's mock (servos mounted as the robot
    file says: same directions, zeros within 50 ticks); else the robot file's, with a note. A
    calibration made on a mock with deliberate servo faults (``wizard --mock`` without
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


def run_demo(args: argparse.Namespace, arm: Any = None) -> tuple[dict[str, Any], int]:
    """The demo end to end; returns the summary and the exit status. ``arm``: the robot the
    mock is built from (default ``args.robot``), when the runner is given a corrected robot
    file of the same arm."""
    import numpy as np

    from calibration.store import CalibrationFileError, load_calibration
    from calibration.wizard import WizardOptions, run_wizard
    from hil.bus import default_baud, open_bus
    from hil.camera import CallableSource, ThreadedCamera
    from hil.mock import FaultConfig, MockRobot
    from hil.runner import PolicyRunner, SessionOutcome, run_lifecycle, stop_on_signals
    from hil.sim.camera import default_virtual_camera
    from hil.sim.wizard_mock import MockEnv
    from policies.assets import shipped_calibration_for, shipped_policy_for
    from policies.robot import load_robot
    from policies.targets import sample_blocks
    from policies.task import ReachTask

    model = args.robot or load_robot("arm4")
    policy_path = args.policy or shipped_policy_for(model.name)
    if policy_path is None or not Path(policy_path).is_file():
        raise CliError(f"no policy at {policy_path}: no {model.name} policy is shipped with "
                       "this installation; pass --policy FILE (an fkdrl export)")
    policy = _load_policy(Path(policy_path), model)
    out = args.out or _default_out("demo")
    out.mkdir(parents=True, exist_ok=True)

    def note(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    # Calibration: given, shipped, or made now by the wizard on a mock of this world (servos
    # mounted as the robot file says, the mock world's default camera).
    if args.calibration is not None:
        cal_path, cal_source = Path(args.calibration), "given"
    elif (shipped := shipped_calibration_for(model.name)) is not None:
        cal_path, cal_source = shipped, "shipped"
    else:
        cal_path, cal_source = out / "calibration.json", "wizard"
        note("calibrating (fkdrl calibrate wizard --mock --mock-nominal-servos: servos, "
             "intrinsics, extrinsics, check) ...")
        t0 = time.monotonic()
        env: Any = MockEnv(model, args.protocol, seed=0, print_fn=lambda _t: None,
                      servo_faults=False)
        try:
            run_wizard(model, cal_path, env, WizardOptions(fresh=True))
        finally:
            env.close()
        note(f"  calibrated in {time.monotonic() - t0:.0f} s -> {cal_path}")
    try:
        calib = load_calibration(cal_path, model)
        calib.require_camera()
    except CalibrationFileError as err:
        raise CliError(f"calibration refused: {err}") from err
    servo_map = _demo_servo_map(calib, model, note)

    cfg, safety, config_file = _configs(args, model)
    from hil.app.session import mock_runner_config

    cfg = mock_runner_config(cfg, config_file.given.get("runner", frozenset()), model)
    try:
        faults = FaultConfig.from_options(_parse_faults(args.faults))
    except ValueError as err:
        raise CliError(f"--faults: {err}") from err
    task = ReachTask(model, policy.task_config)
    # The arm itself is its robot file's (with its realism); the runner may be given a
    # corrected file of the same arm (`fkdrl improve` after an identification).
    body = arm or model
    mock = MockRobot(body, args.protocol, faults=faults, seed=args.seed,
                     realtime=args.clock == "wall",
                     realism=args.realism, realism_seed=args.realism_seed)
    vcam = default_virtual_camera(mock.world, lock=mock.world_lock, mirror=True)
    camera = ThreadedCamera(CallableSource(vcam.render, vcam.close), max_age=cfg.max_frame_age,
                            triggered=True, name="virtual camera").start()
    # The mock's servos listen at the family's usual baud rate: the bus section's other
    # settings apply, its baud rate does not.
    bus = open_bus(mock.url, args.protocol, model, servo_map=servo_map,
                   config=_bus_config(config_file, default_baud(args.protocol), args.protocol))
    from hil.recorder import RunRecorder

    policy, probe_meta = _probe_policy(policy, model, cfg, safety, args)
    meta = _run_metadata(
        model, policy, cal_path, cfg, safety,
        {"verb": "demo", "protocol": args.protocol, "seed": args.seed,
         "faults": faults.as_dict(), "calibration_source": cal_source,
         "realism": {"profile": args.realism, "seed": args.realism_seed},
         "bus": bus.config.as_dict(), "config_file": _file_ref(config_file.path),
         **probe_meta}, bus=bus)
    # The recorder comes below, once the runner's signal handlers are in.
    runner = PolicyRunner(bus, model, policy, config=cfg, safety=safety,
                          camera=camera, locator=_make_locator(calib, model), task=task,
                          observer=_make_observer(calib, cfg.judge, True))
    rng = np.random.default_rng(args.seed)
    blocks: dict[int, tuple[float, float, float]] = {}
    tiles: list[Any] = []

    def place(i: int) -> None:
        xy, yaw = sample_blocks(model, rng)
        blocks[i] = (float(xy[0]), float(xy[1]), float(yaw))
        with mock.world_lock:
            mock.world.place_block(*blocks[i])

    def after(result: Any) -> None:
        with mock.world_lock:
            true_pose = mock.world.tool_pose()
        pos, rot = task.errors(true_pose, np.array(result.target))
        true_success = bool(task.success(task.distance(true_pose, np.array(result.target))))
        bx, by, _ = blocks[result.index]
        det = result.detection or {}
        loc_err = (float(np.hypot(det["xy"][0] - bx, det["xy"][1] - by))
                   if det.get("xy") else math.nan)
        result.extra.update(true_pos_error=float(pos), true_rot_error=float(rot),
                            true_success=true_success,
                            true_tool_pose=true_pose.tolist(), block_true=list(blocks[result.index]),
                            localization_error_m=loc_err)
        if result.extra.get("obs_pose") is not None:  # the camera's own error on the tool
            result.extra["camera_tool_error_m"] = float(np.linalg.norm(
                np.asarray(result.extra["obs_pose"][:3]) - true_pose[:3]))
        verdict = f"success in {result.steps} steps" if result.success else \
            f"{result.status} after {result.steps} steps"
        obs = result.extra.get("obs_pos_error", math.nan)
        seen = f"camera {obs * 1e3:.1f} mm, " if math.isfinite(obs) else ""
        note(f"episode {result.index}: {verdict}; final error FK {result.pos_error * 1e3:.1f} mm, "
             f"{seen}simulator {pos * 1e3:.1f} mm; block located {loc_err * 1e3:.1f} mm from truth")
        if runner.last_frame is not None:
            tiles.append(_caption(
                _draw_detection(runner.last_frame.image, runner.last_detection, ""),
                [f"episode {result.index}: the camera's view",
                 f"block found {loc_err * 1e3:.1f} mm from the truth (green cross)"]))
        try:
            final = camera.wait_for_frame(after=time.monotonic(), timeout=10.0)
            image = _mark_target(final.image, calib, np.array(result.target[:3]),
                                 np.array(true_pose[:3]))
            verdict = "success" if result.success else result.status
            tiles.append(_caption(image, [
                f"episode {result.index}: {verdict} in {result.steps} step"
                f"{'s' if result.steps != 1 else ''}",
                f"tool {pos * 1e3:.1f} mm from target (magenta: target, cyan: tool)"]))
        except Exception as err:  # the picture is a by-product; never lose the run over it
            note(f"  (no final frame: {err})")

    # Whatever happens from here, the arm is stopped safely and the summary is written
    # (run.json and summary.json) before this returns or an error propagates. The signal
    # handlers go in before the recording exists and stay until its summary is written: a
    # SIGINT or SIGTERM in between is the runner's stop request, never a KeyboardInterrupt
    # that leaves a run.json without its summary.
    outcome = SessionOutcome()
    port_ok = True
    recorder = None
    with stop_on_signals(runner.stop):
        try:
            recorder = runner.recorder = RunRecorder(out / "recording", model.n_joints, meta,
                                                     video=not args.no_video)
            run_lifecycle(runner, args.episodes, before_episode=place, after_episode=after,
                          return_home=not args.no_home, skip_refused=True, outcome=outcome)
        finally:
            camera.stop()
            port_ok = close_port(bus, runner)
            mock.close()
            summary = _demo_summary(outcome, runner, model, policy_path, cal_path, cal_source,
                                    out, tiles)
            if recorder is not None:
                recorder.finish(summary)
            with open(out / "summary.json", "w", encoding="utf-8") as f:
                json.dump(_json_ready(summary), f, indent=2)
    if outcome.refusal is not None:
        raise CliError(f"not enabling torque: {outcome.refusal}")
    return summary, EXIT_SAFE_STOP if outcome.stop is not None or not port_ok else 0


def _demo_summary(outcome: Any, runner: Any, model: Any, policy_path: Path, cal_path: Path,
                  cal_source: str, out: Path, tiles: list[Any]
                  ) -> dict[str, Any]:
    """The run summary plus the demo's own figures (simulator truth, localization)."""
    import numpy as np

    from hil.recorder import contact_sheet
    from hil.runner import summarize

    summary = summarize(outcome.results, runner, outcome.refused)

    def stats(key: str) -> dict[str, float | None]:
        raw = [r.extra.get(key) for r in outcome.results]
        vals = [float(v) for v in raw if v is not None and math.isfinite(v)]
        return {"mean": float(np.mean(vals)) if vals else None,
                "median": float(np.median(vals)) if vals else None}

    summary.update({
        "robot": model.name, "policy": str(policy_path), "calibration": str(cal_path),
        "calibration_source": cal_source,
        "final_pos_error_true_m": stats("true_pos_error"),
        "final_rot_error_true_rad": stats("true_rot_error"),
        "true_success_rate": (sum(bool(r.extra.get("true_success")) for r in outcome.results)
                              / len(outcome.results)) if outcome.results else None,
        "localization_error_m": stats("localization_error_m"),
        "recording": str(out / "recording"),
        "per_episode": [{"index": r.index, "status": r.status, "steps": r.steps,
                         "pos_error_fk_m": r.pos_error, "rot_error_fk_rad": r.rot_error,
                         "pos_error_true_m": r.extra.get("true_pos_error"),
                         "true_success": r.extra.get("true_success"),
                         "localization_error_m": r.extra.get("localization_error_m")}
                        for r in outcome.results],
    })
    # How far the camera's tool pose (the marker's) lay from the simulator's true one at the
    # episode ends: what the camera's error to the target adds to the true error.
    camera_errors = [r.extra["camera_tool_error_m"] for r in outcome.results
                     if "camera_tool_error_m" in r.extra]
    if camera_errors:
        summary["camera_tool_error_m"] = {**stats("camera_tool_error_m"),
                                          "max": max(camera_errors)}
    if tiles:
        import cv2

        sheet_path = out / "contact_sheet.png"
        # Each tile carries its caption below the picture (_caption); none drawn over it.
        cv2.imwrite(str(sheet_path), contact_sheet(tiles, [], columns=4, width=TILE_WIDTH))
        summary["picture"] = str(sheet_path)
    return summary


def cmd_demo(args: argparse.Namespace) -> int:
    _setup_logging(args.verbose)
    summary, code = run_demo(args)
    if args.json:
        print(json.dumps(_json_ready(summary), indent=2))
    else:
        print_summary(summary, f"fkdrl demo: {summary['robot']} on the mock robot, policy "
                               f"{summary['policy']}, calibration {summary['calibration_source']}")
    return code
