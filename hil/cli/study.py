"""``fkdrl study`` and ``fkdrl report``: the paper's comparison as many seeded training runs,
and its figures and table.

The library is :mod:`policies.study` and :mod:`policies.report`; torch and matplotlib are
imported inside the handlers only.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from hil.cli import SEED, CliError, integer, number, out_dir
from hil.cli.train import MAX_MINUTES

if TYPE_CHECKING:
    from policies.study import StudySpec

PAPER_ALGOS = "ddpg,fk-ddpg,td3,fk-td3,sac,fk-sac"


def _csv(text: str) -> list[str]:
    out = [p.strip() for p in text.split(",") if p.strip()]
    if not out:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {text!r}")
    return out


MAX_SEEDS = 10_000
"""Most seeds a study (or a report's selection) names: a count, a range or a list alike (a
range of a hundred million seeds was a list of a hundred million runs, built before
anything could refuse it)."""


def _seeds(text: str) -> list[int]:
    """``5`` -> seeds 0..4; ``0,3,7`` -> those; ``2-6`` -> 2..6; at most :data:`MAX_SEEDS`."""
    text = text.strip()
    what = repr(text) if len(text) <= 40 else f"{text[:30]!r}... ({len(text)} characters)"
    try:
        if "," in text:
            parts = [p for p in text.split(",") if p.strip()]
            if len(parts) > MAX_SEEDS:
                raise argparse.ArgumentTypeError(f"{len(parts)} seeds, more than {MAX_SEEDS}")
            seeds = [SEED(p) for p in parts]
            if not seeds:
                raise argparse.ArgumentTypeError(f"no seed in {what}")
        elif "-" in text:
            lo, hi = (SEED(p) for p in text.split("-", 1))
            if lo > hi:
                raise argparse.ArgumentTypeError(f"seed range {what} runs backwards")
            if hi - lo + 1 > MAX_SEEDS:
                raise argparse.ArgumentTypeError(f"seed range {what} holds {hi - lo + 1} seeds, "
                                                 f"more than {MAX_SEEDS}")
            seeds = list(range(lo, hi + 1))
        elif text == "0":
            raise argparse.ArgumentTypeError("a count of 0 seeds is no study; seed 0 alone is "
                                             "0-0 (or 0,)")
        else:
            n = integer(1, MAX_SEEDS)(text)
            seeds = list(range(n))
    except argparse.ArgumentTypeError as err:
        raise argparse.ArgumentTypeError(
            f"expected a count (5: seeds 0-4), a range (2-6) or a list (0,3,7): {err}") from None
    if len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"seed {what} lists a seed twice")
    return seeds


def register(sub: argparse._SubParsersAction) -> None:
    st = sub.add_parser(
        "study", help="train every (robot, algorithm, seed) of a comparison; resumable",
        description="Train one independent `fkdrl train` run per robot, algorithm and seed, "
                    "each tested on the fixed seeded test set of `fkdrl eval` (100 "
                    "episodes, seed 12345). Finished runs are kept in OUT/runs/ and skipped "
                    "when the command is run again; a run that was interrupted resumes from "
                    "its last checkpoint (every checkpoint_minutes of training, 2 by "
                    "default) and ends as it would have uninterrupted. OUT/study.json "
                    "records the command, budget, machine and versions. Give a budget per "
                    "run with --steps, --episodes or --minutes (several: whichever ends "
                    "first); it is the whole run's, over every invocation it takes.",
        epilog="docs/results.md shows a whole study: its command, figures and tables.")
    st.add_argument("--robots", type=_csv, default=["arm4", "arm7"],
                    help="comma-separated built-in robots or robot YAML files")
    st.add_argument("--algos", type=_csv, default=_csv(PAPER_ALGOS),
                    help="comma-separated algorithms of `fkdrl train --algo`, or a plain one "
                         "with -um for its update-matched baseline (td3-um)")
    st.add_argument("--update-matched", action="store_true",
                    help="add the update-matched baseline of every plain algorithm in --algos "
                         "(as many updates per env step as its FK variant, no planning)")
    st.add_argument("--seeds", type=_seeds, default=list(range(5)),
                    help="a count (5: seeds 0-4), a range (2-6) or a list (0,3,7)")
    st.add_argument("--steps", type=integer(1, 10**10),
                    help="budget per run: environment steps (all envs counted)")
    st.add_argument("--episodes", type=integer(1, 10**9), help="budget per run: episodes")
    st.add_argument("--minutes", type=number(0, MAX_MINUTES, "min", lo_open=True),
                    help="budget per run: minutes of training over every invocation the run "
                         "takes (depends on the machine's load)")
    st.add_argument("--until-success", type=number(0, 1, lo_open=True), metavar="FRACTION",
                    help="a run also stops at its first evaluation with at least this success "
                         "rate (e.g. 0.95); the budget is then the cap (as in fkdrl train)")
    st.add_argument("--env", choices=("fk", "pybullet"), default="fk",
                    help="training environment of every run")
    st.add_argument("--preset", choices=("paper", "fast"), default="fast",
                    help="hyperparameters of every run, as in fkdrl train")
    st.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a preset field in every run, as in fkdrl train (repeatable)")
    st.add_argument("--test-episodes", type=integer(1, 100_000), default=100,
                    help="test episodes per run after training (the paper's: 100)")
    st.add_argument("--out", type=out_dir, required=True,
                    help="study directory (e.g. studies/NAME); rerun with the same settings "
                         "to continue it")
    st.add_argument("--results-into", type=out_dir, metavar="DIR",
                    help="also keep the finished runs' result.json, metrics.csv and "
                         "config.json, and the manifest, in DIR (e.g. a folder committed to "
                         "the repository), updated as each run finishes; fkdrl report reads "
                         "DIR as it reads the study")
    st.add_argument("--workers", type=integer(1, 512), default=1,
                    help="runs trained at once: local processes, one torch thread each, or "
                         "Ray tasks in flight with --ray")
    st.add_argument("--ray", metavar="ADDRESS",
                    help="run on Ray instead of local processes: 'local' starts a Ray "
                         "instance here with --workers CPUs, otherwise the address of a "
                         "running cluster (needs pip install 'fkdrl-hil[cluster]')")
    st.set_defaults(func=cmd_study)

    rp = sub.add_parser(
        "report", help="figures and a Markdown table of a study, beside the paper's numbers",
        description="Read a study directory's finished runs and write PNG figures in the "
                    "paper's style (success and reward curves, mean +- one standard deviation "
                    "over seeds, against environment steps and wall-clock; bars for time to "
                    "the convergence criterion, test success and test reward) and report.md, "
                    "a table beside the paper's numbers.")
    rp.add_argument("study", type=Path, help="study directory written by fkdrl study")
    rp.add_argument("--out", type=out_dir,
                    help="where the figures and report.md go (when not given: STUDY/report)")
    rp.add_argument("--criterion", type=number(0, 1, lo_open=True), default=0.95,
                    help="convergence criterion: the first evaluation with deterministic "
                         "eval success at or above this fraction")
    rp.add_argument("--seeds", type=_seeds,
                    help="only these seeds' runs, e.g. the ones every algorithm finished "
                         "(a count, a range or a list, as in fkdrl study; all when not given)")
    rp.set_defaults(func=cmd_report)


def canonical_command(args: argparse.Namespace, study: StudySpec) -> list[str]:
    """The command that reproduces this study, every setting spelled out (defaults too)."""
    cmd = ["fkdrl", "study", "--robots", ",".join(study.robots), "--algos",
           ",".join(study.labels), "--seeds", ",".join(map(str, study.seeds))]
    for flag in ("steps", "episodes", "minutes"):
        value = getattr(args, flag)
        if value is not None:
            cmd += [f"--{flag}", f"{value:g}" if isinstance(value, float) else str(value)]
    if study.budget.until_success is not None:
        cmd += ["--until-success", f"{study.budget.until_success:g}"]
    cmd += ["--env", study.env, "--preset", study.preset]
    for item in study.overrides:
        cmd += ["--set", item]
    cmd += ["--test-episodes", str(study.test_episodes), "--out", os.fspath(args.out),
            "--workers", str(args.workers)]
    if args.ray is not None:
        cmd += ["--ray", args.ray]
    if args.results_into is not None:
        cmd += ["--results-into", os.fspath(args.results_into)]
    return cmd


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def cmd_study(args: argparse.Namespace) -> int:
    if args.steps is None and args.episodes is None and args.minutes is None:
        raise CliError("give a budget per run: --steps N, --episodes N or --minutes M")
    if args.ray is not None and not args.ray.strip():
        raise CliError("--ray: expected 'local' or a cluster address, got ''")
    # SIGTERM (kill, a batch system's stop) ends the study like Ctrl-C: workers stopped,
    # study.json told, finished runs kept.
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        return _study(args)
    finally:
        signal.signal(signal.SIGTERM, previous)


def _study(args: argparse.Namespace) -> int:
    from policies.study import Budget, StudyError, StudySpec, run_study, with_update_matched

    labels = with_update_matched(args.algos) if args.update_matched else tuple(args.algos)
    try:
        study = StudySpec(robots=tuple(args.robots), labels=labels, seeds=tuple(args.seeds),
                          budget=Budget(args.steps, args.episodes, args.minutes,
                                        args.until_success), env=args.env,
                          preset=args.preset, overrides=tuple(args.set),
                          test_episodes=args.test_episodes)
        counts = run_study(args.out, study, workers=args.workers, ray_address=args.ray,
                           command=canonical_command(args, study), stream=sys.stderr,
                           results_into=args.results_into)
    except StudyError as err:
        raise CliError(str(err)) from err
    finished = counts["skipped"] + counts["done"]
    failed = f", {counts['failed']} failed" if counts["failed"] else ""
    print(f"{args.out}: {finished} of {counts['total']} runs finished ({counts['done']} now, "
          f"{counts['skipped']} before){failed}; report with: fkdrl report {args.out}")
    return 1 if counts["failed"] else 0


def cmd_report(args: argparse.Namespace) -> int:
    from policies.locks import enclosing_output
    from policies.report import ReportError, build_report
    from policies.study import StudyError

    out = args.out if args.out is not None else args.study / "report"
    inside = enclosing_output(out, ("run", "recording"), itself=True)
    if inside is not None:
        raise CliError(f"--out: {out} is inside {inside}; the report's figures would be taken "
                       "for its files: give the report a folder of its own")
    try:
        written = build_report(args.study, out, criterion=args.criterion, seeds=args.seeds,
                               note=lambda line: print(f"fkdrl report: {line}",
                                                       file=sys.stderr))
    except (ReportError, StudyError) as err:
        raise CliError(str(err)) from err
    for path in written:
        print(os.fspath(path))
    return 0
