"""``fkdrl train``, ``fkdrl eval`` and ``fkdrl export``: train reach policies, evaluate, export.

torch, gymnasium and pybullet are imported inside the handlers only.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from hil.cli import (
    SEED,
    CliError,
    ProgressBar,
    Terminated,
    add_realism_options,
    integer,
    number,
    out_dir,
    out_file,
    policy_file,
    progress_wanted,
    robot_arg,
)
from policies.algos.names import ALGOS

MAX_MINUTES = 7 * 24 * 60.0

# The recommended start (docs/policies.md, "time to success"): FK-gradient TD3 on the fast
# preset reaches about 99.5 % eval success on arm4 within 30 s; fk-td3 on the paper preset,
# the paper's own setting, is still 0 % then.
DEFAULT_ALGO = "fkg-td3"
DEFAULT_PRESET = "fast"


class _Given(argparse._StoreAction):
    """A stored option that also notes it was given (``args.given``): ``--resume`` takes the
    run's own algorithm, env, preset and seed for those that were not."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: Any, option_string: str | None = None) -> None:
        super().__call__(parser, namespace, values, option_string)
        namespace.given = {*getattr(namespace, "given", ()), self.dest}


RESUMED_FIELDS = ("algo", "env", "preset", "seed")
"""The choices ``fkdrl train --resume`` takes from the run's config.json unless given."""


def register(sub: argparse._SubParsersAction) -> None:
    tr = sub.add_parser(
        "train", help="train a reach policy (DDPG/TD3/SAC, FK-planning and FK-gradient variants)",
        description="Train a policy on the reach task. The run directory receives config.json, "
                    "metrics.csv, checkpoint.pt and buffer.npz (resumable) and actor.pt. Give "
                    "a budget with --steps, --episodes or --minutes (several: whichever ends "
                    "first). Ctrl-C (or SIGTERM) stops after the episode in progress with a "
                    "checkpoint (a second one at once, back to the last checkpoint, at most "
                    "checkpoint_minutes old).")
    tr.add_argument("--robot", type=robot_arg, required=True, help="built-in robot or robot YAML")
    tr.add_argument("--algo", choices=ALGOS, default=DEFAULT_ALGO, action=_Given,
                    help="fk-*: FK planning; fkg-*: FK-gradient actor loss (docs/policies.md); "
                         f"{DEFAULT_ALGO} with --preset {DEFAULT_PRESET} is the recommended "
                         "start: about 99.5%% eval success on arm4 within 30 s")
    tr.add_argument("--env", choices=("fk", "pybullet"), default="fk", action=_Given,
                    help="FK model environment (vectorised) or the PyBullet simulation")
    tr.add_argument("--preset", choices=("paper", "fast"), default=DEFAULT_PRESET, action=_Given,
                    help="paper: the paper's Table 3 hyperparameters (one env, batch 32); "
                         "fast: 32 vectorised envs, batch 256 (see docs/policies.md)")
    tr.add_argument("--seed", type=SEED, default=0, action=_Given,
                    help="seed of the networks, noise and envs")
    tr.add_argument("--steps", type=integer(1, 10**10),
                    help="budget: environment steps (all envs counted)")
    tr.add_argument("--episodes", type=integer(1, 10**9), help="budget: environment episodes")
    tr.add_argument("--minutes", type=number(0, MAX_MINUTES, "min", lo_open=True),
                    help="budget: wall-clock minutes of this invocation (at most a week)")
    tr.add_argument("--until-success", type=number(0, 1, lo_open=True), metavar="FRACTION",
                    help="stop at the first evaluation with at least this success rate (e.g. "
                         "0.95); the budget is then the cap. summary.json records the "
                         "episodes, steps, updates and time at which it was reached (null if "
                         "never)")
    tr.add_argument("--out", type=out_dir, required=True, help="run directory (e.g. runs/NAME)")
    tr.add_argument("--resume", action="store_true",
                    help="continue the run in --out from its last checkpoint (same "
                         "configuration; --algo, --env, --preset and --seed not given are the "
                         "run's); with --whole-run it is the run that was not interrupted: the "
                         "same weights and evaluation figures")
    tr.add_argument("--whole-run", action="store_true",
                    help="the budget is the whole run's, not this invocation's (--steps and "
                         "--episodes from the run's start, --minutes of training over all "
                         "invocations): the interrupted command with --resume --whole-run "
                         "added finishes the same run")
    tr.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a preset field, e.g. --set batch_size=256 --set fk_weight=5; "
                         "task fields as task.eps=0.01 (repeatable)")
    tr.add_argument("--planning", dest="planning", action="store_true", default=None,
                    help="force FK planning on (default: on for fk-*, off otherwise)")
    tr.add_argument("--no-planning", dest="planning", action="store_false")
    tr.add_argument("--update-matched", action="store_true",
                    help="baseline: give a plain algorithm as many updates per env step as its "
                         "FK variant performs (no planning)")
    tr.add_argument("--no-progress", action="store_true", help="no progress bar (log lines only)")
    tr.set_defaults(func=cmd_train, extra="train")

    ev = sub.add_parser(
        "eval", help="evaluate a trained run or an exported ONNX policy",
        description="Success rate, average episode reward (the paper's definitions), position "
                    "and orientation error percentiles and steps to success.")
    src = ev.add_mutually_exclusive_group(required=True)
    src.add_argument("--run", type=Path, help="run directory written by fkdrl train")
    src.add_argument("--policy", type=policy_file,
                     help="exported .onnx policy, or a shipped one: shipped:arm4 (needs --robot)")
    ev.add_argument("--robot", type=robot_arg, help="robot for --policy")
    ev.add_argument("--episodes", type=integer(1, 100_000), default=100,
                    help="evaluation episodes (one seeded target each)")
    ev.add_argument("--env", choices=("fk", "pybullet"), default="fk",
                    help="FK model or the PyBullet simulation")
    ev.add_argument("--seed", type=SEED, default=12345, help="seed of the evaluation targets")
    ev.add_argument("--block-collision", action=argparse.BooleanOptionalAction, default=True,
                    help="pybullet: the block is solid, as a real one is (--no-block-collision: "
                         "a marker the arm passes through; the table and the arm's own links "
                         "are always solid)")
    ev.add_argument("--arrival-noise", type=float, default=0.0, metavar="RAD",
                    help="fk env: each episode's joints settle short of every command by "
                         "offsets drawn per joint with this standard deviation (rad), as a "
                         "worn arm's do; shows whether the policy corrects from what it "
                         "measures (default 0: they arrive exactly)")
    ev.add_argument("--json", action="store_true", help="print JSON")
    add_realism_options(ev)
    ev.set_defaults(func=cmd_eval, extra="train")

    ex = sub.add_parser("export", help="export a run's deterministic policy to ONNX",
                        description="Write the whole policy (normalisation, actor, action "
                                    "scaling) as one ONNX graph with fkdrl metadata, and check "
                                    "parity with the torch actor on 10,000 observations.")
    ex.add_argument("--run", type=Path, required=True, help="run directory written by fkdrl train")
    ex.add_argument("--out", type=out_file, required=True,
                    help="ONNX file to write (.onnx); an existing file is replaced only if it "
                         "is an earlier fkdrl export")
    ex.add_argument("--parity-samples", type=integer(1, 1_000_000), default=10_000,
                    help="observations on which the ONNX graph must match the torch actor")
    ex.set_defaults(func=cmd_export, extra="train")


def train_config(args: argparse.Namespace) -> tuple[Any, str | None]:
    """``fkdrl train``'s up-front checks, before anything is written or trained: the output
    folder, the budget, the ``--set`` overrides and the task bounds. Returns the training
    configuration and the budget's note (or ``None``); a refusal is a :class:`CliError`."""
    from policies.algos.config import ConfigError, build_config, check_budget
    from policies.algos.run_dir import RunDirError
    from policies.onnx_policy import PolicyLoadError, check_trainable

    if args.resume:
        if not (args.out / "config.json").is_file():
            raise CliError(f"--resume: {args.out} has no config.json")
    elif (args.out / "checkpoint.pt").exists():
        raise CliError(f"{args.out} already holds a run; pass --resume or choose another --out")
    if args.steps is None and args.episodes is None and args.minutes is None:
        raise CliError("give a budget: --steps N, --episodes N or --minutes M")
    choice = {name: getattr(args, name) for name in RESUMED_FIELDS}
    if args.resume:
        from policies.algos.run_dir import read_config

        try:
            saved = read_config(args.out)
        except RunDirError as err:
            raise CliError(str(err)) from err
        given: set[str] = getattr(args, "given", set())
        choice.update({name: getattr(saved, name) for name in RESUMED_FIELDS
                       if name not in given})
    try:
        cfg = build_config(robot=args.robot, overrides=args.set, planning=args.planning,
                           update_matched=args.update_matched, **choice)
    except ConfigError as err:
        raise CliError(str(err)) from err
    try:
        # The bounds the policy loader applies to a file's task and step: a run whose policy
        # no robot would load (eps = 1e9 makes every episode a success; a step of -inf s)
        # is refused before it trains.
        check_trainable(cfg.task, cfg.step)
    except PolicyLoadError as err:
        raise CliError(f"--set {err}") from err
    try:
        note = check_budget(cfg, steps=args.steps, episodes=args.episodes)
    except ConfigError as err:
        raise CliError(str(err)) from err
    return cfg, note


def cmd_train(args: argparse.Namespace) -> int:
    from policies.algos.run_dir import RunDirError
    from policies.algos.trainer import TrainError, train

    cfg, note = train_config(args)
    bar = ProgressBar("training", total=1.0, enabled=progress_wanted(args))
    progress: Any = not args.no_progress

    def report(info: dict[str, Any]) -> None:
        ev, best = info["eval_success"], info["best_eval_success"]
        bar.update(info["fraction"] or 0.0,
                   f"eval {'pending' if ev is None else f'{ev * 100:.1f}%'}"
                   + (f" (best {best * 100:.1f}%)" if ev is not None and best >= 0 else "")
                   + f" | {info['env_steps']:,} steps | reward {info['episode_reward']:.2f}")

    if bar.enabled:  # a person at a terminal: a bar with the time left, else log lines
        progress = report
    try:
        with bar, _stop_after_round() as stop:
            summary = train(cfg, args.out, steps=args.steps, episodes=args.episodes,
                            minutes=args.minutes, resume=args.resume, progress=progress,
                            until_success=args.until_success, whole_run=args.whole_run,
                            stop=stop)
    except (TrainError, RunDirError) as err:
        raise CliError(str(err)) from err
    if summary["stopped"] == "interrupted":
        signum = stop.signum or signal.SIGINT
        print(f"fkdrl: interrupted ({signal.Signals(signum).name}): checkpoint saved at "
              f"{summary['episodes']:,} episodes, {summary['env_steps']:,} steps; the same "
              "command with --resume --whole-run finishes the run", file=sys.stderr)
        return 128 + signum
    if note is not None:  # said once the run is trained, with what it trained
        print(f"fkdrl: note: {note}; this invocation trained to {summary['env_steps']:,} "
              "steps in all", file=sys.stderr)
    curves = _write_curves(args.out)
    if curves is not None:
        summary["curves"] = str(curves)
    print(json.dumps(summary, indent=2))
    return 0


class _StopRequest:
    """``stop()`` for :func:`policies.algos.trainer.train`: whether a signal asked to stop."""

    def __init__(self) -> None:
        self.signum: int | None = None

    def __call__(self) -> bool:
        return self.signum is not None


@contextlib.contextmanager
def _stop_after_round() -> Iterator[_StopRequest]:
    """While the block runs (main thread), the first SIGINT or SIGTERM asks the training to
    stop after its round (the episode in progress, then a checkpoint); a second one
    interrupts at once (:class:`KeyboardInterrupt`, or :class:`hil.cli.Terminated`), leaving
    the last periodic checkpoint. The handlers before are put back; a signal that was
    ignored stays ignored."""
    request = _StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield request
        return

    def handle(signum: int, frame: object) -> None:
        del frame
        if request.signum is not None:
            raise KeyboardInterrupt if signum == signal.SIGINT else Terminated(signum)
        request.signum = signum

    # A signal ignored when the process started (SIGINT of a background job) stays ignored.
    previous = {s: signal.signal(s, handle) for s in (signal.SIGINT, signal.SIGTERM)
                if signal.getsignal(s) is not signal.SIG_IGN}
    try:
        yield request
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def _write_curves(run_dir: Path) -> Path | None:
    """``curves.png`` of the run, or ``None`` with a note (no plot extra, no metrics): the
    picture is a by-product, the trained run is never refused over it."""
    from hil.cli import missing_extra
    from hil.cli.plot import write_curves

    try:
        return write_curves(run_dir)
    except ModuleNotFoundError as err:
        message = missing_extra(err, "curves.png", "plot")
        if message is None:
            raise
        print(f"fkdrl: note: {message}", file=sys.stderr)
    except CliError as err:
        print(f"fkdrl: note: no curves.png: {err}", file=sys.stderr)
    return None


def cmd_eval(args: argparse.Namespace) -> int:
    from policies.algos.run_dir import RunDirError
    from policies.evaluate import EvalError, evaluate_onnx, evaluate_run, format_report

    try:
        if args.run is not None:
            report = evaluate_run(args.run, episodes=args.episodes, env=args.env, seed=args.seed,
                                  block_collision=args.block_collision, realism=args.realism,
                                  realism_seed=args.realism_seed,
                                  arrival_noise=args.arrival_noise)
        else:
            if args.robot is None:
                raise CliError("--policy needs --robot")
            report = evaluate_onnx(args.policy, args.robot, episodes=args.episodes,
                                   env=args.env, seed=args.seed,
                                   block_collision=args.block_collision, realism=args.realism,
                                   realism_seed=args.realism_seed,
                                   arrival_noise=args.arrival_noise)
    except (EvalError, RunDirError) as err:
        raise CliError(str(err)) from err
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from policies.algos.run_dir import RunDirError
    from policies.export import EXPORT_STAGES, ExportError, export_run

    steps = {"load": "loading the run", "graph": "tracing the ONNX graph",
             "parity": f"checking parity on {args.parity_samples:,} observations"}

    with ProgressBar("exporting", total=len(EXPORT_STAGES),
                     enabled=progress_wanted(args)) as bar:
        def stage(name: str) -> None:
            bar.update(EXPORT_STAGES.index(name), steps.get(name, name))

        try:
            info = export_run(args.run, args.out, parity_samples=args.parity_samples,
                              stage=stage)
        except (ExportError, RunDirError) as err:
            raise CliError(str(err)) from err
        bar.update(len(EXPORT_STAGES), "done")
    print(f"wrote {args.out} ({info['bytes']} bytes); parity max |diff| = "
          f"{info['parity_max_abs_diff']:.2e} rad over {info['parity_samples']} observations"
          + (f" ({info['parity_head_ties']} where two heads reach the goal alike to 1 um chose "
             "the other one)" if info["parity_head_ties"] else ""))
    return 0
