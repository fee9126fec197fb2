"""``fkdrl finetune``: continue a trained run on recorded episodes of the real arm.

torch is imported inside the handler only (:mod:`policies.finetune`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hil.cli import CliError, integer, number, out_dir, robot_arg
from policies.algos.names import ALGOS

EPILOG = """\
what it does: the recorded steps become MDP transitions (observation from the measured
joints, the policy's raw action, reward and done recomputed by the judge); the run's actor,
critics and optimisers continue training with every batch drawn --real-ratio from those
transitions and the rest from the FK model; FK planning (fk-* algorithms) starts from the
real unfinished transitions. The model is the run's robot file, or --robot (a corrected
file from `fkdrl calibrate kinematics`), and with --arrival the arrival model fitted to
the recorded steps (where the arm's joints settle when commanded: sag, backlash), and of
--probes recordings beside them (poses spread around the policy's: a better fit).

judges: fk (forward kinematics of the measured joints, the paper's) or camera (the tool
pose the camera observed through the tool marker; steps without one are left out).

--real-ratio 0 fine-tunes in the planning model only: no batch draws a recorded step; the
recordings then serve the arrival model (--arrival) and the FK planner's start states (fk-*
algorithms), and without either they would serve nothing, so that is refused. The same
recording given twice (or a copy of its episodes) is refused: it would be learnt twice.

The new run records its parent, the recordings (sha256 of every episode file) and the
settings in lineage.json; `fkdrl export --run OUT` carries them into the ONNX file.
Recordings are only read. The run is written into OUT.partial and renamed to OUT when
whole: an interrupted finetune leaves OUT absent, and the same command starts it again.

example:
  fkdrl finetune --run runs/arm4 --episodes runs/arm4-worn/recording --out runs/arm4-ft \\
      --robot arm4-corrected.yaml --arrival --updates 3000
"""


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = sub.add_parser(
        "finetune", help="continue a trained run on recorded episodes (real transitions)",
        description="Fine-tune a run written by fkdrl train on episodes recorded by fkdrl run "
                    "or fkdrl demo, into a new run directory.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", type=Path, required=True, help="the run to start from")
    p.add_argument("--episodes", type=Path, nargs="+", required=True, metavar="DIR",
                   help="recording directories")
    p.add_argument("--out", type=out_dir, required=True, help="the new run directory")
    p.add_argument("--updates", type=integer(1, 10**8), default=None,
                   help="budget: gradient updates")
    p.add_argument("--minutes", type=number(0, 7 * 24 * 60, "min", lo_open=True),
                   default=None, help="budget: wall-clock minutes")
    p.add_argument("--judge", choices=("fk", "camera"), default="fk",
                   help="how recorded steps are rewarded")
    p.add_argument("--robot", type=robot_arg, default=None,
                   help="planning model: a corrected robot file of the run's arm (default: the "
                        "run's robot file)")
    p.add_argument("--arrival", action="store_true",
                   help="fit an arrival model to the recorded steps and plan with it")
    p.add_argument("--probes", type=Path, nargs="+", default=[], metavar="DIR",
                   help="probe recordings (fkdrl run --probe): fitted by the arrival model "
                        "beside the recorded steps, not learnt from as transitions (needs "
                        "--arrival)")
    p.add_argument("--algo", choices=ALGOS, default=None,
                   help="algorithm to continue with (same update rule as the run's; default: "
                        "the run's)")
    p.add_argument("--real-ratio", type=number(0.0, 1.0), default=0.25,
                   help="share of every batch drawn from the recorded transitions (0: the "
                        "planning model only, see below)")
    p.add_argument("--no-progress", action="store_true", help="log lines only")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=cmd_finetune)


def cmd_finetune(args: argparse.Namespace) -> int:
    from policies.finetune import FinetuneError, FinetuneSettings, finetune
    from policies.locks import FolderBusyError

    if args.updates is None and args.minutes is None:
        raise CliError("give a budget: --updates N and/or --minutes M")
    for flag, dirs in (("--episodes", args.episodes), ("--probes", args.probes)):
        for d in dirs:
            if not d.is_dir():
                raise CliError(f"{flag}: {str(d)!r} is not a directory")
    if not (args.run / "config.json").is_file():
        raise CliError(f"--run: {args.run} is not a run directory (no config.json); an "
                       "exported policy names its run in its metadata (fkdrl.run_id): "
                       "fine-tuning needs that run's directory (checkpoint.pt)")
    try:
        summary = finetune(args.run, args.episodes, args.out, robot=args.robot,
                           algo=args.algo,
                           settings=FinetuneSettings(judge=args.judge,
                                                     real_ratio=args.real_ratio,
                                                     arrival=args.arrival),
                           updates=args.updates, minutes=args.minutes,
                           progress=not args.no_progress, probes=args.probes)
    except (FinetuneError, FolderBusyError) as err:
        raise CliError(f"fine-tuning refused: {err}") from err
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    lin = summary["lineage"]
    ev = summary.get("last_eval") or {}
    if args.real_ratio > 0:
        print(f"fine-tuned {lin['parent']['run_id']} on {lin['transitions']} recorded steps of "
              f"{lin['episodes']} episodes (judge {lin['judge']}) -> {args.out}")
    else:
        serve = " and ".join(u for u in lin["recordings_used_for"] if u != "batches")
        print(f"fine-tuned {lin['parent']['run_id']} in the planning model only (--real-ratio "
              f"0): no batch drew the {lin['transitions']} recorded steps of "
              f"{lin['episodes']} episodes; they served the {serve} -> {args.out}")
    print(f"  {summary['updates']} updates in {summary['minutes']} min; evaluation in the "
          f"planning model: success {ev.get('success_rate', float('nan')) * 100:.1f}%")
    print(f"  export: fkdrl export --run {args.out} --out POLICY.onnx")
    return 0
