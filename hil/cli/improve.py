"""``fkdrl improve``: rounds of run-and-record, identify and/or fine-tune, export, run again.

Round ``r`` runs ``--episodes-per-round`` episodes on fresh block placements with the round's
policy (on the mock: ``fkdrl demo``'s session, with the simulator's truth; on hardware:
``fkdrl run``'s), then learns from every recording so far and exports the next round's
policy; after the last round one more session measures the final policy. Every phase writes
into its own folder and is noted in ``improve.json`` when done, so a crashed or interrupted
``improve`` continues where it stopped (a session cut off is kept aside, renamed, and run
again; a learning phase cut off is redone). Ctrl-C and SIGTERM end it as they end every verb
(``fkdrl: interrupted``, exit 130 or 143), in a session too, where the runner takes them as
its stop request first (the arm stopped, the recording closed). One improve at a time in a
folder: a second is refused, naming the first (its pid, command and start:
:mod:`policies.locks`; a lock left by a process that died is taken over). The policy, its run and the robot are checked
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

The rounds are :class:`hil.app.improve.Improve`'s; this verb parses the arguments into its
plan and prints.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
from pathlib import Path
from typing import Any

from hil.app.improve import MAX_SEED, PROBE_SEED, STRATEGIES
from hil.cli import (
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
                        "model), finetune (the recorded transitions in the batches and a "
                        "residual head on the actor fitted to what the recorded episodes "
                        "missed; no identification) or both")
    p.add_argument("--judge", choices=("fk", "camera"), default="fk",
                   help="how recorded steps are judged when fine-tuning: their reward, and "
                        "the miss the residual head corrects (camera: the observed tool, "
                        "zero offsets and link lengths included; fk: the readings' forward "
                        "kinematics)")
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


# -- the verb ---------------------------------------------------------------------------------


def _plan(args: argparse.Namespace) -> Any:
    """The :class:`~hil.app.improve.ImprovePlan` of the arguments."""
    from hil.app.improve import ImprovePlan

    return ImprovePlan(
        robot=args.robot, policy=args.policy, out=args.out, rounds=args.rounds,
        episodes_per_round=args.episodes_per_round, strategy=args.strategy, judge=args.judge,
        updates=args.updates, algo=args.algo, seed=args.seed, mock=bool(args.mock),
        port=args.port, protocol=args.protocol, clock=args.clock,
        calibration=args.calibration, camera=args.camera, max_steps=args.max_steps,
        probe_episodes=args.probe_episodes, probe_spread=args.probe_spread,
        correction=args.correction, go_on_after_stop=args.go_on_after_stop,
        realism=args.realism, realism_seed=args.realism_seed, run=args.run, runs=args.runs,
        warmup_updates=args.warmup_updates)


def _note(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _session(args: argparse.Namespace, robot_ref: str, policy: Path, out: Path,
             seed: int, *, probe: bool = False) -> tuple[dict[str, Any], int]:
    """Run and record one round's episodes, or the probe session, through the improve's
    sessions (on the mock as fkdrl demo, each episode's line printed; on hardware as fkdrl
    run, its summary printed); ``(summary, exit status)``."""
    if not args.mock:
        from hil.cli.run import _setup_logging

        _setup_logging(False)  # as fkdrl run logs
    summary, code = args.improve.run_session(robot_ref, policy, out, seed, probe)
    if not args.mock:
        from hil.cli.run import print_summary
        from policies.robot import load_robot

        print_summary(summary, f"fkdrl run: {load_robot(robot_ref).name}, policy {policy}")
    return summary, code


def _pct(v: Any) -> str:
    return "   -  " if v is None else f"{v * 100:5.1f}%"


def _mm(v: Any) -> str:
    return "    -  " if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:6.2f}"


def print_rounds(state: dict[str, Any]) -> None:
    print("round  policy                        episodes  success  true success  "
          "FK pos p50 mm  true pos p50 mm")
    for e in state.get("rounds", []):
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
    from hil.app.improve import Improve, ImproveError, ImproveInterrupted
    from hil.cli.demo import _episode_line
    from hil.runner import stop_on_signals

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
    improve = Improve(
        _plan(args), note=_note, guard=stop_on_signals,
        # Looked up at each session (a stand-in for the sessions replaces _session).
        session=lambda robot, policy, out, seed, probe: _session(
            args, robot, policy, out, seed, probe=probe),
        on_episode=(lambda r: _note(_episode_line(r))) if args.mock else None)
    args.improve = improve
    try:
        # The policy, its run and the robot are checked against each other before anything
        # is written or any session runs.
        improve.check()
        code = improve.run()
    except ImproveError as err:
        raise CliError(str(err)) from err
    except ImproveInterrupted as err:
        # A session the runner stopped for Ctrl-C or SIGTERM ends the improve as the signal
        # ends any verb (fkdrl: interrupted, exit 130 or 143), not as a safe stop to learn on
        # from: the arm is stopped, the recording closed and kept.
        if err.signum == signal.SIGTERM:
            raise Terminated(err.signum) from err
        raise KeyboardInterrupt from err
    print_rounds(improve.state)
    if improve.ended is not None:
        _note(improve.ended)
    return code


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
