"""The shipped policies on worn mock arms, first session, no identification: with and without
the closed-loop correction (``--correction``, :mod:`policies.closed_loop`).

Each cell is one ``fkdrl demo`` session: a robot, a realism profile (``worn``, ``worn-x2``),
a realism seed (one arm), a correction and a judge, ``--episodes`` episodes on fresh block
placements. Success is the simulator's: the true tool pose within the task's ``eps`` at the
end of the episode. Cells are appended to ``--out`` (JSON lines) as they finish and skipped
when it holds them already, so an interrupted run continues where it stopped.

The mock runs lock-stepped (``--clock sim``, the default here): its frames come 0.5 s of
simulated time after they are asked for, so a cell's figures do not depend on how loaded the
machine is. In wall time (``--clock wall``) on two shared cores at load average 12-16, the
CPU renderer outlasted the 5 s observation timeout at some steps, which then could not be
judged. ``--correction-margin`` sets ``runner.correction_margin`` (0: the episode ends at the
first step the camera judges inside ``eps``, as before the margin).

    python bench/bench_closed_loop.py --out bench/results/closed_loop.jsonl
    python bench/bench_closed_loop.py --robots arm4 --profiles worn --corrections none dls
    python bench/bench_closed_loop.py --robots arm4 --profiles worn-x2 --corrections dls \
        --correction-margin 0 --out bench/results/closed_loop_margin0.jsonl

The table at the end gives, per robot, profile, correction and judge, the true success over
every episode of its cells, the median steps of every episode and of the successful ones,
and the median true position error at the end.

``--fk-model`` runs the comparison with the learnt corrections instead, in the randomised-arm
FK model (:mod:`policies.envs.closed_loop_env`, :mod:`policies.closed_loop_train`), since the
runner does not load a learnt head: it trains the ``learnt`` and ``actor-residual`` heads (or
loads them from ``--heads``), then steps ``none``, ``dls`` and both on the arms drawn at the
realism seeds (factor 1 for ``worn``, 2 for ``worn-x2``; training drew its arms from another
stream), ``--placements`` targets each, judged by the camera, success the true pose's:

    python bench/bench_closed_loop.py --fk-model --robots arm4 --out bench/results/closed_loop_fk.jsonl
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

SEEDS = (2301, 2302, 2303, 2304, 2305)
"""Realism seeds no figure in the repository used before this benchmark: five worn arms."""


def run_cell(robot: str, profile: str, seed: int, correction: str, judge: str,
             episodes: int, block_seed: int, calibrations: Path,
             keep: Path | None = None, clock: str = "sim",
             margin: float | None = None) -> dict[str, Any]:
    """One ``fkdrl demo`` session (module docstring). A robot shipped without a calibration
    (the SO-101) is calibrated by the demo's wizard on the ideal mock (seed 0, nominal servos:
    the same for every realism profile and seed); its first cell keeps the file in
    ``calibrations`` and the later cells of this run are given it, as a second session on the
    same camera would be, instead of repeating five minutes of wizard each. ``keep``: where
    the session's recording is kept (``<robot>-<profile>-<seed>-<correction>-<judge>``);
    ``None``: a temporary directory. ``margin``: ``runner.correction_margin`` (m; ``None``:
    the runner's default), given through a run config file."""
    from hil.cli import build_parser
    from hil.cli.demo import run_demo
    from policies.assets import shipped_calibration_for

    made = calibrations / f"{robot}.json"
    with tempfile.TemporaryDirectory() as tmp:
        out = (Path(tmp) / "demo" if keep is None
               else keep / f"{robot}-{profile}-{seed}-{correction}-{judge}")
        argv = ["demo", "--robot", robot, "--episodes", str(episodes), "--seed", str(block_seed),
                "--realism", profile, "--realism-seed", str(seed), "--correction", correction,
                "--judge", judge, "--clock", clock, "--out", str(out)]
        if margin is not None:
            config = Path(tmp) / "run.yaml"
            config.write_text(f"runner:\n  correction_margin: {margin!r}\n", encoding="utf-8")
            argv += ["--config", str(config)]
        if shipped_calibration_for(robot) is None and made.is_file():
            argv += ["--calibration", str(made)]
        ns = build_parser().parse_args(argv)
        t0 = time.monotonic()
        with contextlib.redirect_stderr(io.StringIO()):
            summary, code = run_demo(ns)
        seconds = time.monotonic() - t0
        wizard = out / "calibration.json"
        if summary.get("calibration_source") == "wizard" and wizard.is_file():
            calibrations.mkdir(parents=True, exist_ok=True)
            made.write_bytes(wizard.read_bytes())
    per = summary.get("per_episode", [])
    return {"robot": robot, "profile": profile, "seed": seed, "correction": correction,
            "judge": judge, "episodes": len(per), "exit": code, "seconds": round(seconds, 1),
            "calibration": summary.get("calibration_source"), "clock": clock,
            "margin": margin,
            "steps": [int(e["steps"]) for e in per],
            "true_success": [bool(e["true_success"]) for e in per],
            "true_pos_mm": [None if e["pos_error_true_m"] is None
                            else round(float(e["pos_error_true_m"]) * 1e3, 2) for e in per]}


def table(cells: list[dict[str, Any]]) -> str:
    groups: dict[tuple[str, str, str, str], list[dict[str, Any]]] = {}
    for c in cells:
        groups.setdefault((c["robot"], c["profile"], c["correction"], c["judge"]), []).append(c)
    lines = [f"{'robot':6} {'profile':8} {'correction':10} {'judge':6} {'arms':>4} {'episodes':>8} "
             f"{'true success':>12} {'median steps':>12} {'(successes)':>11} {'true pos p50':>12}"]
    for (robot, profile, corr, judge), cs in sorted(groups.items()):
        ok = [s for c in cs for s in c["true_success"]]
        steps = [s for c in cs for s in c["steps"]]
        won = [s for c in cs for s, t in zip(c["steps"], c["true_success"], strict=True) if t]
        pos = [p for c in cs for p in c["true_pos_mm"] if p is not None]
        lines.append(f"{robot:6} {profile:8} {corr:10} {judge:6} {len(cs):4d} {len(ok):8d} "
                     f"{100 * np.mean(ok):11.1f}% {np.median(steps):12.1f} "
                     f"{np.median(won) if won else float('nan'):11.1f} "
                     f"{np.median(pos) if pos else float('nan'):9.2f} mm")
    return "\n".join(lines)


def fk_model_cells(robot: str, profile: str, seeds: list[int], modes: list[str],
                   placements: int, block_seed: int, heads: Path, iterations: int,
                   done: set[tuple[str, str, int, str]]) -> list[dict[str, Any]]:
    """The ``--fk-model`` comparison of one robot and profile (module docstring)."""
    from policies.closed_loop_train import (
        TrainConfig,
        load_head,
        rollout,
        save_head,
        shipped_actor,
        train_head,
    )
    from policies.envs.closed_loop_env import draw_arms
    from policies.robot import load_robot
    from policies.task import ReachTask

    model = load_robot(robot)
    task = ReachTask(model)
    actor = shipped_actor(model)
    factor = {"worn": 1.0, "worn-x2": 2.0}[profile]
    out = []
    for mode in modes:
        head = None
        if mode in ("learnt", "actor-residual"):
            path = heads / f"{robot}-{mode}.pt"
            if path.is_file():
                head, _ = load_head(path, model)
            else:
                heads.mkdir(parents=True, exist_ok=True)
                t0 = time.monotonic()
                head, _ = train_head(model, actor, mode, TrainConfig(iterations=iterations,
                                                                     batch=128))
                save_head(path, head, model, mode, TrainConfig(iterations=iterations, batch=128))
                print(f"trained {path} in {time.monotonic() - t0:.0f} s", flush=True)
        for seed in seeds:
            if (robot, profile, seed, mode) in done:
                continue
            arms = draw_arms(model, np.random.default_rng(seed), 1, factor)
            rng = np.random.default_rng(block_seed)
            goal = task.sample_targets(rng, placements)
            q0 = task.sample_start(rng, placements)
            r = rollout(model, task, actor, arms.take(np.zeros(placements, dtype=int)), goal,
                        q0, mode, np.random.default_rng([seed, block_seed]),
                        task.config.max_steps, head)
            out.append({"robot": robot, "profile": profile, "seed": seed, "correction": mode,
                        "judge": "camera", "world": "fk-model", "episodes": placements,
                        "exit": 0, "seconds": 0.0, "steps": r.steps.tolist(),
                        "true_success": r.true_success.tolist(),
                        "true_pos_mm": np.round(r.true_pos * 1e3, 2).tolist()})
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--robots", nargs="+", default=["arm4", "so101", "arm7"])
    p.add_argument("--profiles", nargs="+", default=["worn", "worn-x2"])
    p.add_argument("--seeds", nargs="+", type=int, default=list(SEEDS))
    p.add_argument("--corrections", nargs="+", default=None,
                   help="default: none dls (with --fk-model: none dls learnt actor-residual)")
    p.add_argument("--judges", nargs="+", default=["camera"])
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--block-seed", type=int, default=23)
    p.add_argument("--out", type=Path, default=Path("bench/results/closed_loop.jsonl"))
    p.add_argument("--table-only", action="store_true", help="print the table of --out")
    p.add_argument("--clock", choices=("sim", "wall"), default="sim",
                   help="the mock's clock (fkdrl demo --clock): sim (default), lock-step, the "
                        "same figures however loaded the machine is; wall, real time, where a "
                        "loaded machine's renders outlast the observation timeout")
    p.add_argument("--correction-margin", type=float, default=None, metavar="M",
                   help="runner.correction_margin for the dls cells, m (default: the "
                        "runner's; 0: a corrected episode ends at the first step judged "
                        "inside eps)")
    p.add_argument("--calibrations", type=Path, default=None, metavar="DIR",
                   help="where the wizard's calibrations of robots shipped without one are "
                        "kept and taken from (<robot>.json; default: made once per run); the "
                        "wizard on the ideal mock makes the same file each time, to its "
                        "timestamp")
    p.add_argument("--keep", type=Path, default=None, metavar="DIR",
                   help="keep each session's recording under DIR (default: not kept)")
    p.add_argument("--fk-model", action="store_true",
                   help="compare none, dls and the learnt heads in the randomised-arm FK model")
    p.add_argument("--placements", type=int, default=50, help="--fk-model: targets per arm")
    p.add_argument("--heads", type=Path, default=Path("runs/closed_loop"),
                   help="--fk-model: where the trained heads are kept (trained if absent)")
    p.add_argument("--iterations", type=int, default=200, help="--fk-model: training batches")
    args = p.parse_args(argv)
    if args.fk_model:
        return fk_main(args)
    args.corrections = args.corrections or ["none", "dls"]
    cells: list[dict[str, Any]] = []
    if args.out.is_file():
        cells = [json.loads(line) for line in args.out.read_text().splitlines() if line.strip()]
    # Cells from before the bench had --clock ran on the wall clock, with no margin.
    cells = [c for c in cells if c.get("clock", "wall") == args.clock
             and c.get("margin") == args.correction_margin]
    done = {(c["robot"], c["profile"], c["seed"], c["correction"], c["judge"]) for c in cells
            if c["episodes"] == args.episodes}
    if not args.table_only:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix="bench_closed_loop_") as tmp:
            calibrations = args.calibrations or Path(tmp)
            for robot in args.robots:
                for profile in args.profiles:
                    for corr in args.corrections:
                        for judge in args.judges:
                            for seed in args.seeds:
                                if (robot, profile, seed, corr, judge) in done:
                                    continue
                                cell = run_cell(robot, profile, seed, corr, judge,
                                                args.episodes, args.block_seed,
                                                calibrations, args.keep, args.clock,
                                                args.correction_margin)
                                cells.append(cell)
                                with args.out.open("a", encoding="utf-8") as fh:
                                    fh.write(json.dumps(cell) + "\n")
                                print(f"{robot} {profile} seed {seed} {corr} {judge}: true "
                                      f"success {sum(cell['true_success'])}/{cell['episodes']}"
                                      f", steps {cell['steps']} ({cell['seconds']:.0f} s)",
                                      flush=True)
    chosen = [c for c in cells if c["robot"] in args.robots and c["profile"] in args.profiles
              and c["correction"] in args.corrections and c["judge"] in args.judges
              and c["seed"] in args.seeds]
    # A session that ended early (a safe stop, a signal) is listed, not averaged in.
    short = [c for c in chosen if c["episodes"] != args.episodes]
    print(table([c for c in chosen if c["episodes"] == args.episodes]))
    for c in short:
        print(f"  ended early: {c['robot']} {c['profile']} seed {c['seed']} {c['correction']} "
              f"{c['judge']}: {c['episodes']} of {args.episodes} episodes, exit {c['exit']}")
    return 0


def fk_main(args: argparse.Namespace) -> int:
    from policies.closed_loop_train import MODES

    modes = list(args.corrections or MODES)
    cells: list[dict[str, Any]] = []
    if args.out.is_file():
        cells = [json.loads(line) for line in args.out.read_text().splitlines() if line.strip()]
    done = {(c["robot"], c["profile"], c["seed"], c["correction"]) for c in cells
            if c["episodes"] == args.placements}
    if not args.table_only:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        for robot in args.robots:
            for profile in args.profiles:
                new = fk_model_cells(robot, profile, args.seeds, modes, args.placements,
                                     args.block_seed, args.heads, args.iterations, done)
                with args.out.open("a", encoding="utf-8") as fh:
                    for cell in new:
                        fh.write(json.dumps(cell) + "\n")
                cells += new
    chosen = [c for c in cells if c["robot"] in args.robots and c["profile"] in args.profiles
              and c["correction"] in modes and c["seed"] in args.seeds
              and c["episodes"] == args.placements]
    print(table(chosen))
    return 0


if __name__ == "__main__":
    sys.exit(main())
