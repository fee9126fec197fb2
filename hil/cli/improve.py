"""``fkdrl improve``: rounds of run-and-record, identify and/or fine-tune, export, run again.

Round ``r`` runs ``--episodes-per-round`` episodes on fresh block placements with the round's
policy (on the mock: ``fkdrl demo``'s session, with the simulator's truth; on hardware:
``fkdrl run``'s), then learns from every recording so far and exports the next round's
policy; after the last round one more session measures the final policy. Every phase writes
into its own folder and is noted in ``improve.json`` when done, so a crashed or interrupted
``improve`` continues where it stopped (a session cut off is kept aside, renamed, and run
again; a learning phase cut off is redone). Ctrl-C and SIGTERM end it as they end every verb
(``fkdrl: interrupted``, exit 130 or 143), in a session too, where the runner takes them as
its stop request first (the arm stopped, the recording closed). One improve at a time in a folder: a second is
refused, naming the first (its pid, command and start: :mod:`policies.locks`; a lock left
by a process that died is taken over). The policy, its run and the robot are checked
against each other before any session.

Strategies:
  ``identify``  fit the arm (kinematic identification from the camera-observed tool poses
                where the recordings have them, with a prior; the arrival model of where the
                joints settle), then fine-tune in that model only
  ``finetune``  fine-tune with the recorded transitions beside the nominal FK model's
  ``both``      the identified model and the recorded transitions

``--probe-episodes N`` starts round 0 with a probe session (``fkdrl run --probe``): N
episodes of random safe poses around the starting policy's commands, recorded, and used by
every round's identification (the arrival model, the kinematics) beside the reach episodes,
never as transitions. They count among the recorded episodes.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import sys
import time
from pathlib import Path
from typing import Any

from hil.cli import (
    EXIT_SAFE_STOP,
    CliError,
    Terminated,
    add_realism_options,
    calibration_file,
    integer,
    number,
    out_dir,
    policy_file,
    robot_arg,
)
from policies.algos.names import ALGOS

STATE_FILE = "improve.json"
STATE_FORMAT = "fkdrl-improve/1"
STRATEGIES = ("finetune", "identify", "both")
# The settings a resumed improve must share with the one that started the folder.
_SAME = ("robot", "policy", "strategy", "judge", "episodes_per_round", "mock", "port",
         "protocol", "realism", "realism_seed", "seed", "algo", "updates", "probe_episodes",
         "probe_spread", "correction")
# Settings added since the first improve folders were written: what those folders ran with.
_BEFORE_DEFAULTS = {"probe_episodes": 0, "probe_spread": 10.0, "correction": "none"}
PROBE_SEED = 500
"""The probe session's seed: ``seed * 1000 + PROBE_SEED`` (rounds use ``seed * 1000 + r``)."""
MAX_SEED = (2**32 - 1 - PROBE_SEED) // 1000
"""The largest ``--seed`` whose derived seeds (``seed * 1000 + r``, ``+ PROBE_SEED``) are all
within what a session's ``--seed`` takes (``[0, 2**32 - 1]``)."""

EPILOG = """\
example (the mock, a worn arm):
  fkdrl train --robot arm4 --algo fkg-td3 --preset fast --minutes 3 --out runs/arm4
  fkdrl export --run runs/arm4 --out runs/arm4.onnx
  fkdrl improve --robot arm4 --policy runs/arm4.onnx --mock --realism worn \\
      --rounds 2 --episodes-per-round 10 --out runs/improve-arm4

hardware: replace --mock and its realism with --port URL --protocol P --calibration C
--camera CAM; every session is fkdrl run's (safe stop, torque ramp, tracking monitor).
The run directory the policy was exported from (its fkdrl.run_id) is found under
--runs (default runs/) or given with --run.
"""


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = sub.add_parser(
        "improve", help="rounds of run, record, identify/fine-tune, export, run again",
        description="Improve a policy on the arm it runs on: each round records episodes "
                    "with the current policy, learns from all recordings so far and exports "
                    "the next policy; prints each round's success on fresh targets. "
                    "Resumable: run the same command again to continue.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robot", type=robot_arg, required=True,
                   help="the arm's robot file (built-in name or YAML)")
    p.add_argument("--policy", type=policy_file, required=True,
                   help="exported .onnx policy to start from (or shipped:arm4)")
    p.add_argument("--run", type=Path, default=None,
                   help="its training run directory (default: found by the policy's run id)")
    p.add_argument("--runs", type=Path, default=Path("runs"),
                   help="where to look for that run; where it is not found (a shipped "
                        "policy), round 0 starts from a run made from the policy file: its "
                        "actor, with critics warmed up in the planning model")
    p.add_argument("--warmup-updates", type=integer(1, 10**6), default=2000,
                   help="critic updates of that warm-up")
    p.add_argument("--rounds", type=integer(1, 50), default=3,
                   help="learning rounds")
    p.add_argument("--episodes-per-round", type=integer(1, 1000), default=10,
                   help="episodes recorded per round")
    p.add_argument("--out", type=out_dir, required=True, help="folder of the rounds")
    p.add_argument("--strategy", choices=STRATEGIES, default="both",
                   help="what each round learns: identify (fit the arm, then fine-tune in that "
                        "model), finetune (with the recorded transitions) or both")
    p.add_argument("--judge", choices=("fk", "camera"), default="fk",
                   help="how recorded steps are rewarded when fine-tuning")
    p.add_argument("--updates", type=integer(1, 10**7), default=2000,
                   help="fine-tuning updates per round")
    p.add_argument("--algo", choices=ALGOS, default=None,
                   help="fine-tuning algorithm (default: the run's)")
    p.add_argument("--seed", type=integer(0, MAX_SEED), default=0,
                   help=f"seed of the block placements, 0 to {MAX_SEED} (round r uses seed * "
                        f"1000 + r, the probe seed * 1000 + {PROBE_SEED}: each within a "
                        "session's seeds, 0 to 2**32 - 1)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--mock", action="store_true",
                     help="the mock arm in this process, with its virtual camera")
    src.add_argument("--port", help="servo bus port or URL of the real arm")
    p.add_argument("--protocol", default=None,
                   help="servo protocol (default: the robot's family; mock: feetech)")
    p.add_argument("--clock", choices=("wall", "sim"), default="wall",
                   help="with --mock, the mock's clock: wall (real time) or sim "
                        "(lock-step simulated time, as fkdrl demo --clock sim: a busy machine "
                        "cannot make the servos lag the loop)")
    p.add_argument("--calibration", type=calibration_file,
                   help="calibration file or shipped name, shipped:arm4 (hardware: required; "
                        "mock: default the shipped one, or the wizard's on the mock, made "
                        "again for every session)")
    p.add_argument("--camera", help="hardware: camera index or URL")
    p.add_argument("--max-steps", type=integer(1, 10_000), default=None,
                   help="MDP steps per episode (default: the policy's)")
    p.add_argument("--probe-episodes", type=integer(0, 1000), default=0, metavar="N",
                   help="start with a probe session of this many episodes: random safe poses "
                        "around the policy's commands, for identifying the arm (not with "
                        "--strategy finetune); they count among the recorded episodes")
    p.add_argument("--probe-spread", type=number(0.1, 45.0, "deg"), default=10.0,
                   metavar="DEG", help="how far from the policy's command a probe pose may "
                                       "lie, per joint")
    p.add_argument("--correction", choices=("none", "dls"), default="none",
                   help="every session closes the loop as fkdrl run --correction does (dls: "
                        "later steps corrected from the measured tool); none: the "
                        "policy's command every step")
    p.add_argument("--go-on-after-stop", action="store_true",
                   help="when a session ends in a safe stop (a fault, or the safety filter "
                        "refusing the policy's commands), learn from what it recorded and go on "
                        "instead of stopping improve; the stop is noted in the round")
    add_realism_options(p)
    p.set_defaults(func=cmd_improve)


# -- state ------------------------------------------------------------------------------------


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2), encoding="utf-8")
    os.replace(tmp, path)


def _settings(args: argparse.Namespace) -> dict[str, Any]:
    return {"robot": args.robot.source, "policy": str(args.policy.resolve()),
            "strategy": args.strategy, "judge": args.judge,
            "episodes_per_round": args.episodes_per_round, "mock": bool(args.mock),
            "port": args.port, "protocol": args.protocol, "realism": args.realism,
            "realism_seed": args.realism_seed, "seed": args.seed, "algo": args.algo,
            "updates": args.updates, "probe_episodes": args.probe_episodes,
            "probe_spread": args.probe_spread, "correction": args.correction}


def _check_new_out(out: Path) -> None:
    """Refuse an ``--out`` that holds other things than an improve (before its lock file is
    made in it)."""
    from policies.locks import enclosing_output, is_lock_file

    if out.exists() and not out.is_dir():
        raise CliError(f"--out: {out} is not a folder")
    inside = enclosing_output(out)
    if inside is not None:
        raise CliError(f"--out: {out} is inside {inside}; give the improve a folder of its own")
    if (out / STATE_FILE).is_file() or not out.exists():
        return
    if not all(is_lock_file(p) for p in out.iterdir()):
        raise CliError(f"{out} is not empty and holds no {STATE_FILE}: choose a new --out")


def _check_shape(path: Path, state: Any) -> None:
    """Refuse an ``improve.json`` that is not of the shape improve writes, naming the part."""
    def bad(what: str) -> CliError:
        return CliError(f"{path}: not an {STATE_FORMAT} file ({what}); choose a new --out")

    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise bad("format" if isinstance(state, dict) else f"a {type(state).__name__}, "
                  "not an object")
    if not isinstance(state.get("settings", {}), dict):
        raise bad("settings is not an object")
    if state.get("start") is not None and not isinstance(state["start"], dict):
        raise bad("start is not an object")
    rounds = state.get("rounds")
    if not isinstance(rounds, list):
        raise bad("rounds is not a list")
    for r, e in enumerate(rounds):
        if not isinstance(e, dict) or e.get("round") != r:
            raise bad(f"rounds[{r}] is not round {r}")
        for key in ("policy", "robot"):
            if not isinstance(e.get(key), str):
                raise bad(f"rounds[{r}].{key} is not a string")
        for key in ("probe", "session", "tuned", "learned"):
            if e.get(key) is not None and not isinstance(e[key], dict):
                raise bad(f"rounds[{r}].{key} is not an object")
        for key in ("session", "probe"):
            if e.get(key) is not None and not isinstance(e[key].get("recording"), str):
                raise bad(f"rounds[{r}].{key} names no recording")
        for key in ("tuned", "learned"):
            if e.get(key) is not None and not isinstance(e[key].get("run"), str):
                raise bad(f"rounds[{r}].{key} names no run")
        if e.get("learned") is not None and not isinstance(e["learned"].get("policy"), str):
            raise bad(f"rounds[{r}].learned names no policy")


def _load_state(out: Path, settings: dict[str, Any]) -> dict[str, Any]:
    path = out / STATE_FILE
    if not path.is_file():
        _check_new_out(out)
        out.mkdir(parents=True, exist_ok=True)
        fresh: dict[str, Any] = {"format": STATE_FORMAT, "settings": settings, "rounds": []}
        _write_json(path, fresh)
        return fresh
    from policies.jsonfile import read_json

    try:
        state: dict[str, Any] = read_json(path, allow_nan=True)
    except (OSError, ValueError) as err:  # JSONFileError: damaged, nested, too large, ...
        raise CliError(f"{path}: not readable ({err})") from err
    _check_shape(path, state)
    before: dict[str, Any] = state.get("settings") or {}
    before = {**_BEFORE_DEFAULTS, **before}
    changed = [k for k in _SAME if before.get(k) != settings.get(k)]
    if changed:
        raise CliError(f"{out} holds an improve started with other settings ("
                       + ", ".join(f"{k}: {before.get(k)!r} then, {settings.get(k)!r} now"
                                   for k in changed) + "); continue with the same ones or "
                       "choose a new --out")
    return state


def _check_calibration(args: argparse.Namespace) -> None:
    """Refuse a ``--calibration`` that every session would refuse (damaged, another robot's)
    before the first one, as the policy and its run are."""
    if args.calibration is None:
        return
    from calibration.store import CalibrationFileError, load_calibration

    try:
        load_calibration(args.calibration, args.robot)
    except CalibrationFileError as err:
        raise CliError(f"--calibration: {err}") from err


def _find_run(args: argparse.Namespace) -> Path | None:
    """The policy's training run (``--run``, or found under ``--runs`` by the policy's run
    id), checked against the policy and the robot: the policy runs on ``--robot``, the run is
    that arm's and the policy's, and its checkpoint reads. ``None``: not at hand (round 0
    then starts from a run made from the policy). Everything here is refused before any
    session."""
    from policies.algos.run_dir import RunDirError, run_id
    from policies.finetune import FinetuneError, parent_run
    from policies.onnx_policy import OnnxPolicy, PolicyLoadError

    try:
        wanted = OnnxPolicy.load(args.policy, args.robot).metadata.run_id
    except PolicyLoadError as err:
        raise CliError(f"--policy: {err}") from err
    found: Path | None = None
    if args.run is not None:
        if not (args.run / "config.json").is_file():
            raise CliError(f"--run: {args.run} is not a run directory (no config.json)")
        found = Path(args.run)
    for cfg in sorted(args.runs.glob("*/config.json")) if found is None and \
            args.runs.is_dir() else []:
        try:
            if run_id(cfg.parent) == wanted:
                found = cfg.parent
                break
        except RunDirError:
            continue
    if found is None:
        return None
    flag = "--run" if args.run is not None else f"--runs: the policy's run {found}"
    try:
        parent_run(found, args.robot)
        have = run_id(found)
    except (FinetuneError, RunDirError) as err:
        raise CliError(f"{flag}: {str(err).removeprefix('parent run: ')}") from err
    if have != wanted:
        raise CliError(f"--run: {found} is run {have!r}; --policy {args.policy} was exported "
                       f"from run {wanted!r}: give that run, or leave out --run")
    return found


def _start_run(args: argparse.Namespace, found: Path | None, state: dict[str, Any], note: Any,
               save: Any) -> Path:
    """The run round 0 fine-tunes: the policy's own training run where it is at hand
    (``found`` by :func:`_find_run`), else one made from the policy file
    (:mod:`policies.from_policy`), once, in ``start/run``."""
    if found is not None:
        return found
    from policies.from_policy import FromPolicyError, run_from_policy

    run = args.out / "start" / "run"
    if state.get("start") is not None and (run / "checkpoint.pt").is_file():
        return run
    if run.exists():  # made, but not noted in improve.json: made again
        shutil.rmtree(run)
    note(f"start: {args.policy}'s training run is not under {args.runs}/: making one from the "
         f"policy (its actor; critics warmed up in the planning model, "
         f"{args.warmup_updates} updates)")
    t0 = time.monotonic()

    def progress(p: dict[str, Any]) -> None:
        frac, left = p.get("fraction"), p.get("seconds_left")
        note(f"  warming up the critics {0 if frac is None else frac * 100:3.0f}%"
             + ("" if left is None else f", {left / 60:.1f} min left"))

    try:
        summary = run_from_policy(args.policy, args.robot, run,
                                  warmup_updates=args.warmup_updates, progress=progress)
    except FromPolicyError as err:
        raise CliError(f"--policy: {err}; or pass its training run with --run DIR") from err
    note(f"  made {run} in {time.monotonic() - t0:.0f} s (the policy's actor: "
         f"{summary['lineage']['from_policy']['parity_max_abs_diff']:.1e} rad from the file)")
    state["start"] = {"run": str(run.relative_to(args.out)), "policy": str(args.policy),
                      "warmup_updates": args.warmup_updates}
    save()
    return run


# -- one session ------------------------------------------------------------------------------


def _session(args: argparse.Namespace, robot_ref: str, policy: Path, out: Path,
             seed: int, *, probe: bool = False) -> tuple[dict[str, Any], int]:
    """Run and record one round's episodes, or the probe session; ``(summary, exit
    status)``."""
    from hil.cli import build_parser

    n = str(args.probe_episodes if probe else args.episodes_per_round)
    common = ["--robot", robot_ref, "--policy", str(policy), "--episodes", n,
              "--out", str(out)]
    if args.max_steps is not None:
        common += ["--max-steps", str(args.max_steps)]
    if probe:
        common += ["--probe", str(args.probe_spread)]
    if args.correction != "none":  # a probe session's poses are never corrected (hil.probe)
        common += ["--correction", args.correction]
    if args.mock:
        from hil.cli.demo import run_demo

        argv = ["demo", *common, "--seed", str(seed), "--protocol", args.protocol or "feetech",
                "--realism", args.realism, "--realism-seed", str(args.realism_seed),
                "--clock", args.clock]
        if args.calibration is not None:
            argv += ["--calibration", str(args.calibration)]
        ns = build_parser().parse_args(argv)
        return run_demo(ns, arm=args.robot)  # the runner's robot file may be a corrected one
    from hil.cli.run import cmd_run

    argv = ["run", *common, "--port", args.port]
    if probe:
        argv += ["--seed", str(seed)]
    for flag, value in (("--protocol", args.protocol), ("--calibration", args.calibration),
                        ("--camera", args.camera)):
        if value is not None:
            argv += [flag, str(value)]
    ns = build_parser().parse_args(argv)
    code = cmd_run(ns)
    run_file = out / "run.json"
    summary = json.loads(run_file.read_text(encoding="utf-8")).get("summary", {}) \
        if run_file.is_file() else {}
    return summary, code


def _figures(summary: dict[str, Any], recording: Path) -> dict[str, Any]:
    def mm(key: str, stat: str) -> float | None:
        v = (summary.get(key) or {}).get(stat)
        return None if v is None else float(v) * 1e3

    return {"episodes": summary.get("episodes"), "success_rate": summary.get("success_rate"),
            "true_success_rate": summary.get("true_success_rate"),
            "fk_pos_median_mm": mm("final_pos_error_fk_m", "median"),
            "true_pos_median_mm": mm("final_pos_error_true_m", "median"),
            "true_pos_mean_mm": mm("final_pos_error_true_m", "mean"),
            "mean_steps": summary.get("mean_steps"), "recording": str(recording)}


# -- learning ---------------------------------------------------------------------------------


def _identify(args: argparse.Namespace, recordings: list[Path], rd: Path,
              note: Any) -> tuple[Any, dict[str, Any]]:
    """The planning robot of ``identify``/``both``: a corrected file where the recordings
    observed the tool, else the robot file; and what was done."""
    from calibration.kinematics_id import (
        IdentificationError,
        Prior,
        identify_kinematics,
        write_corrected_robot,
    )
    from calibration.recorded_poses import RecordedPosesError, poses_from_recordings

    try:
        poses = poses_from_recordings(args.robot, recordings)
    except RecordedPosesError as err:
        note(f"  kinematics not identified: {err}")
        return args.robot, {"kinematics": None, "why": str(err)}
    try:
        rotations = poses.rotations if poses.rotation_count else None
        result = identify_kinematics(args.robot, poses.q, poses.positions, rotations=rotations,
                                     base="known", prior=Prior())
    except IdentificationError as err:
        note(f"  kinematics not identified: {err}")
        return args.robot, {"kinematics": None, "why": str(err)}
    robot = write_corrected_robot(result, rd / "robot.yaml", derived_from=poses.description())
    note(f"  kinematics identified from {len(poses)} observed tool poses: residual median "
         f"{result.residual_before.median_mm:.2f} -> {result.residual_after.median_mm:.2f} mm")
    return robot, {"kinematics": str(rd / "robot.yaml"), "samples": len(poses),
                   "residual_mm": {"before": result.residual_before.to_dict(),
                                   "after": result.residual_after.to_dict()}}


def _learn(args: argparse.Namespace, state: dict[str, Any], r: int, parent: Path,
           note: Any, save: Any) -> dict[str, Any]:
    """Round ``r``'s learning, in two phases each noted in the round when done (so a failure
    in the second keeps the first): identify and fine-tune (``tuned``), then export."""
    from policies.export import ExportError, export_run
    from policies.finetune import FinetuneSettings, finetune

    out = args.out
    entry = state["rounds"][r]
    rd = out / f"round-{r}"
    run = rd / "run"
    tuned = entry.get("tuned")
    if tuned is None or not (run / "actor.pt").is_file():
        recordings = [out / e["session"]["recording"] for e in state["rounds"][:r + 1]]
        probes = [out / e["probe"]["recording"] for e in state["rounds"][:r + 1]
                  if e.get("probe")]
        identify = args.strategy in ("identify", "both")
        what: dict[str, Any] = {}
        robot = args.robot
        if identify:
            robot, what = _identify(args, recordings + probes, rd, note)
        settings = FinetuneSettings(judge=args.judge, arrival=identify,
                                    real_ratio=0.0 if args.strategy == "identify" else 0.25)
        if run.exists():  # fine-tuned, but not noted in improve.json: fine-tuned again
            shutil.rmtree(run)
        t0 = time.monotonic()

        def progress(p: dict[str, Any]) -> None:
            # A line every log_seconds, also when the output goes to a file.
            frac, left = p.get("fraction"), p.get("seconds_left")
            note(f"  fine-tuning {0 if frac is None else frac * 100:3.0f}%"
                 + ("" if left is None else f", {left / 60:.1f} min left"))

        # Written into round-R/run.partial and renamed to round-R/run when whole (a cut-off
        # fine-tune's work folder is replaced); the run's id and lineage name round-R/run.
        summary = finetune(parent, recordings, run, robot=robot, algo=args.algo,
                           settings=settings, updates=args.updates, progress=progress,
                           probes=probes)
        note(f"  fine-tuned {summary['updates']} updates on {summary['lineage']['transitions']} "
             f"recorded steps in {time.monotonic() - t0:.0f} s -> {run}")
        tuned = {**what, "run": str(run.relative_to(out)),
                 "robot": robot.source.removeprefix("builtin:"),
                 "transitions": summary["lineage"]["transitions"], "updates": summary["updates"]}
        entry["tuned"] = tuned
        save()
    nxt = out / f"round-{r + 1}"
    nxt.mkdir(parents=True, exist_ok=True)
    try:
        export_run(run, nxt / "policy.onnx")
    except ExportError as err:
        raise CliError(f"round {r}: the fine-tuned run {run} did not export: {err}. The "
                       "recordings and that run are kept: run the same command to export it "
                       "again, or export it yourself (fkdrl export --run "
                       f"{run} --out FILE.onnx) and start a new improve from that file"
                       ) from err
    note(f"  exported -> {nxt / 'policy.onnx'}")
    return {**tuned, "policy": str((nxt / "policy.onnx").relative_to(out))}


# -- the verb ---------------------------------------------------------------------------------


def _pct(v: Any) -> str:
    return "   -  " if v is None else f"{v * 100:5.1f}%"


def _mm(v: Any) -> str:
    return "    -  " if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:6.2f}"


def print_rounds(state: dict[str, Any]) -> None:
    print("round  policy                        episodes  success  true success  "
          "FK pos p50 mm  true pos p50 mm")
    for e in state["rounds"]:
        if e.get("probe"):
            print(f"{e['round']:5d}  {'(probe: for identification)':<28}  "
                  f"{e['probe']['episodes'] or 0:8d}")
        s = e.get("session")
        if not s:
            continue
        print(f"{e['round']:5d}  {e['policy']:<28}  {s['episodes'] or 0:8d}  "
              f"{_pct(s['success_rate'])}    {_pct(s['true_success_rate'])}       "
              f"{_mm(s['fk_pos_median_mm'])}          {_mm(s['true_pos_median_mm'])}")


def cmd_improve(args: argparse.Namespace) -> int:
    from policies.locks import FolderBusyError, hold

    if args.port is not None and (args.calibration is None or args.camera is None):
        raise CliError("--port needs --calibration and --camera (the camera locates the block)")
    if args.port is not None and args.realism != "ideal":
        raise CliError("--realism is the mock's: a real arm is as worn as it is")
    if args.port is not None and args.clock != "wall":
        raise CliError("--clock sim is the mock's: a real arm keeps wall-clock time")
    if args.port is not None:
        _check_port(args.port)
    if not args.policy.is_file():
        raise CliError(f"--policy: {args.policy} is not a file")
    if args.probe_episodes and args.strategy == "finetune":
        raise CliError("--probe-episodes identifies the arm; --strategy finetune does not "
                       "identify it: choose identify or both, or leave out the probe")
    # The policy, its run and the robot are checked against each other before anything is
    # written or any session runs.
    found = _find_run(args)
    _check_calibration(args)
    _check_new_out(args.out)
    try:
        with hold(args.out, "fkdrl improve"):
            return _improve(args, found)
    except FolderBusyError as err:
        raise CliError(str(err).replace("choose another folder", "choose another --out")
                       ) from err


def _check_port(port: str) -> None:
    """A device that does not open (missing, busy, not permitted) is refused before the
    critics' warm-up and the first session: opened and closed at once, torque untouched.
    URLs (``simservo://``, ``socket://``) are left to the session."""
    from hil.errors import PortBusyError, PortOpenError
    from hil.transport import open_transport

    if "://" in port:
        return
    try:
        open_transport(port).close()
    except (PortOpenError, PortBusyError) as err:
        raise CliError(f"--port: {err}") from err


SIGNAL_STOPS = {f"{sig.name} received": sig for sig in (signal.SIGINT, signal.SIGTERM)}
"""The runner's stop causes for Ctrl-C and SIGTERM (:func:`hil.runner.stop_on_signals`)."""


def _end_if_signalled(stops: list[Any]) -> None:
    """A session the runner stopped for Ctrl-C or SIGTERM ends the improve as the signal
    ends any verb (``fkdrl: interrupted``, exit 130 or 143), not as a safe stop to learn on
    from: the arm is stopped, the recording closed and kept, and the same command runs the
    session again."""
    sig = next((SIGNAL_STOPS[c] for c in stops if c in SIGNAL_STOPS), None)
    if sig == signal.SIGTERM:
        raise Terminated(sig)
    if sig == signal.SIGINT:
        raise KeyboardInterrupt


def _improve(args: argparse.Namespace, found: Path | None) -> int:
    """:func:`cmd_improve` holding ``--out``'s lock (``found``: the policy's run)."""
    from policies.finetune import FinetuneError

    state = _load_state(args.out, _settings(args))

    def note(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    def save() -> None:
        _write_json(args.out / STATE_FILE, state)

    parent = None if state["rounds"] and state["rounds"][0].get("learned") else \
        _start_run(args, found, state, note, save)

    rounds = state["rounds"]
    for r in range(args.rounds + 1):
        if r == len(rounds):
            prev = rounds[r - 1]["learned"] if r else None
            rounds.append({"round": r,
                           "policy": prev["policy"] if prev else str(args.policy.resolve()),
                           "robot": prev["robot"] if prev else args.robot.source.removeprefix(
                               "builtin:"),
                           "session": None, "learned": None})
            save()
        entry = rounds[r]
        rd = args.out / f"round-{r}"
        rd.mkdir(parents=True, exist_ok=True)
        policy = Path(entry["policy"])
        policy = policy if policy.is_absolute() else args.out / policy
        phases = [("probe", True)] if r == 0 and args.probe_episodes else []
        for key, probe in [*phases, ("session", False)]:
            if entry.get(key) is not None:
                continue
            folder = rd / key
            if folder.exists():  # cut off last time: kept aside, run again
                folder.rename(rd / f"{key}.incomplete-{time.strftime('%Y%m%dT%H%M%S')}")
            count = args.probe_episodes if probe else args.episodes_per_round
            note(f"round {r}: {count} {'probe ' if probe else ''}episodes with {policy}")
            seed = args.seed * 1000 + (PROBE_SEED if probe else r)
            summary, code = _session(args, entry["robot"], policy, folder, seed, probe=probe)
            stops = [st.get("cause") for st in summary.get("safe_stops", [])]
            _end_if_signalled(stops)
            if code != 0 and not (args.go_on_after_stop and code == EXIT_SAFE_STOP):
                print_rounds(state)
                note(f"round {r}: the {key} stopped (exit {code}); run the same command to "
                     "run it again, or add --go-on-after-stop to learn from what it recorded")
                return code if code == EXIT_SAFE_STOP else EXIT_SAFE_STOP
            recording = folder / "recording" if args.mock else folder
            figures = _figures(summary, recording.relative_to(args.out))
            entry[key] = figures
            if code != 0:
                figures["safe_stops"] = stops
                note(f"round {r}: the {key} stopped safely ({'; '.join(map(str, stops))}); "
                     "learning from what it recorded (--go-on-after-stop)")
            save()
        if r == args.rounds:
            break
        if entry["learned"] is None:
            recorded = sum(int(e[k].get("episodes") or 0) for e in rounds[:r + 1]
                           for k in ("probe", "session") if e.get(k))
            note(f"round {r}: learning ({args.strategy}) from {recorded} recorded episodes")
            assert parent is not None  # round 0: the start run; later: the last round's
            try:
                entry["learned"] = _learn(args, state, r, parent, note, save)
            except FinetuneError as err:
                raise CliError(f"round {r}: fine-tuning refused: {err}") from err
            save()
        parent = args.out / entry["learned"]["run"]
    print_rounds(state)
    return 0
