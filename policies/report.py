"""``fkdrl report``: the figures and the table of a study, beside the paper's numbers.

Reads a study directory written by :mod:`policies.study` (``study.json``, and for every
finished run its ``result.json`` and ``metrics.csv``) and writes, per robot:

* ``curves_ROBOT_steps.png``, ``curves_ROBOT_updates.png``, ``curves_ROBOT_time.png``: the
  deterministic evaluation success, average reward and median final position error during
  training (the run's fixed seeded
  evaluation set, 200 episodes unless overridden), mean and a band of one standard deviation
  over seeds, one panel per algorithm family (DDPG, TD3, SAC: the paper's pairs, with the
  update-matched baseline and the FK-gradient variant beside them), against environment steps,
  gradient updates and training wall-clock (the paper's Figures 6-8 and 12-14);
* ``bars_ROBOT.png``: training time in the paper's sense (to the convergence criterion, or the
  whole budget when it is not reached), test success and test average reward over the test
  episodes (the paper's Figures 9-11 and 15-17), mean and one standard deviation, every seed
  as a dot;
* ``report.md``: the tables, beside the paper's numbers, with the criterion, the budget and
  the machine stated.

A folder of results collected from a study (``fkdrl study --results-into``,
:func:`policies.study.collect_results`: the manifest, and each finished run's ``result.json``,
``metrics.csv`` and ``config.json``) is read the same way.

Only what the study can vouch for is counted: each ``runs/ROBOT/LABEL/seedS`` is checked
against its directory and the manifest (:meth:`policies.study.StudyDir.scan`: robot,
algorithm and seed, the test episodes, rates in [0, 1], its files present) and its
``metrics.csv`` read in full (rates in [0, 1], finite counts and times); a directory that
fails is left out and named, on the ``note`` callback of :func:`build_report` and in
``report.md``.

The *convergence criterion* is the first evaluation whose success rate is at least
``criterion`` (0.95 by default); the paper's own ("the reward curve converged and remained
stable") is not defined precisely enough to re-measure.

matplotlib is imported inside :func:`build_report` (extra ``plot``); figures are drawn on
:class:`matplotlib.figure.Figure` objects with the Agg canvas, so no display is needed.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from policies.study import (
    Rejected,
    StudyError,
    StudySpec,
    open_results,
    parse_label,
    robot_name,
)

FAMILIES = ("ddpg", "td3", "sac")
KINDS = ("plain", "um", "fk", "fkg")
KIND_NAMES = {"plain": "{}", "um": "{} update-matched", "fk": "FK-{}", "fkg": "FK-grad {}"}
KIND_STYLE = {"plain": ("#1f77b4", "-"), "um": ("#7f7f7f", "--"), "fk": ("#d62728", "-"),
              "fkg": ("#2ca02c", "-.")}
ROBOT_DOF = {"arm4": "4-DOF", "arm7": "7-DOF"}

# The paper's figures (simulation, averaged over 10 runs, 120,000 training episodes at most).
# Success gains are percentage points of test success, FK variant minus plain algorithm; time
# changes are the FK variant's training time (to convergence or the episode cap) relative to
# the plain algorithm's. Source: the abstract and the conclusion, sections 3.3-3.4.
PAPER: dict[str, dict[str, dict[str, Any]]] = {
    "arm7": {
        "ddpg": {"success_gain_pts": 21, "time_change_pct": -21,
                 "reward": (4.45, 9.96), "converged": ("110,000 episodes", "80,000 episodes")},
        "td3": {"success_gain_pts": 87, "time_change_pct": -18, "success": (12, 99),
                "converged": ("not within the episodes", "85,000 episodes")},
        "sac": {"success_gain_pts": 64, "time_change_pct": -68,
                "converged": ("only a trend at 120,000 episodes", "90,000 episodes")},
    },
    "arm4": {
        "ddpg": {"success_gain_pts": 6, "time_change_pct": -20},
        "td3": {"success_gain_pts": 48, "time_change_pct": -40},
        "sac": {"success_gain_pts": 20, "time_change_pct": -65},
    },
}
PAPER_EPISODES = 120_000
PAPER_STEPS_PER_EPISODE = 16


class ReportError(ValueError):
    """A report cannot be built (no finished runs, damaged metrics)."""


def family_kind(label: str) -> tuple[str, str]:
    """``fk-td3`` -> ``("td3", "fk")``; ``td3-um`` -> ``("td3", "um")``."""
    algo, um = parse_label(label)
    if um:
        return algo, "um"
    if "-" in algo:
        prefix, fam = algo.split("-", 1)
        return fam, prefix
    return algo, "plain"


def display_name(label: str) -> str:
    fam, kind = family_kind(label)
    return KIND_NAMES[kind].format(fam.upper())


# -- data -----------------------------------------------------------------------------------


@dataclass
class RunData:
    """One finished run: its result and its evaluation curve."""

    robot: str
    label: str
    seed: int
    result: dict[str, Any]
    curve: dict[str, np.ndarray] = field(default_factory=dict)

    def reached(self, criterion: float) -> dict[str, float] | None:
        """Time (s), env steps and updates at the first evaluation at or above ``criterion``."""
        ok = np.flatnonzero(self.curve["eval_success"] >= criterion - 1e-12)
        if ok.size == 0:
            return None
        i = int(ok[0])
        return {k: float(self.curve[k][i]) for k in ("time_s", "env_steps", "updates")}

    def training_time_s(self, criterion: float) -> float:
        """The paper's training time: to convergence, or the whole run when not reached."""
        hit = self.reached(criterion)
        return hit["time_s"] if hit else float(self.result["summary"]["minutes"]) * 60


CURVE_COLUMNS = ("time_s", "env_steps", "updates", "eval_success", "eval_reward",
                 "eval_pos_p50_mm")


def read_curve(path: Path) -> dict[str, np.ndarray]:
    """The evaluation curve of ``metrics.csv``; :class:`ReportError` naming the file and the
    column when it is unreadable, empty, not finite, negative or a rate outside [0, 1]."""
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
        data = {c: np.array([float(r[c]) for r in rows]) for c in CURVE_COLUMNS}
    except (OSError, UnicodeDecodeError, KeyError, ValueError, TypeError, csv.Error) as err:
        # csv.Error: a field past csv's limit (131,072 characters), a NUL, ...
        raise ReportError(f"{path}: unreadable metrics ({str(err)[:200]})") from err
    if not rows:
        raise ReportError(f"{path}: no evaluations")
    for c in CURVE_COLUMNS:
        if not np.all(np.isfinite(data[c])):
            raise ReportError(f"{path}: {c} is not finite in every row")
        if c != "eval_reward" and np.any(data[c] < 0):
            raise ReportError(f"{path}: {c} is negative in a row")
    if np.any(data["eval_success"] > 1):
        raise ReportError(f"{path}: eval_success must be in [0, 1], got "
                          f"{float(data['eval_success'].max())!r}")
    return data


def load_runs(root: Path) -> tuple[dict[str, Any], list[RunData], list[Rejected]]:
    """The manifest, the runs the report counts and the directories it leaves out (each with
    why); :class:`ReportError` when there is no study or no run to count. ``root`` is a study
    directory or a folder of results collected from one (:func:`policies.study.collect_results`)."""
    sd = open_results(root)
    manifest = sd.read_manifest()
    if manifest is None:
        raise ReportError(f"{root} is not a study (no study.json)")
    spec: StudySpec = sd.spec()
    results, rejected = sd.scan(spec)
    runs = []
    for res in results:
        r = res["run"]
        run_dir = sd.root / "runs" / res["key"]
        try:
            curve = read_curve(run_dir / "metrics.csv")
        except ReportError as err:
            rejected.append(Rejected(run_dir, str(err).removeprefix(f"{run_dir}/")))
            continue
        runs.append(RunData(robot_name(r["robot"]), res["label"], int(r["seed"]), res, curve))
    rejected.sort(key=lambda rj: rj.path)
    if not runs:
        why = f"; {len(rejected)} rejected: " + "; ".join(rj.line() for rj in rejected) \
            if rejected else ""
        raise ReportError(f"{root}: no finished runs yet (see {root}/runs/){why}")
    return manifest, runs, rejected


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return math.nan, math.nan
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0


def band(runs: Sequence[RunData], x: str, y: str, points: int = 60
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and std over ``runs`` of ``y`` against ``x``, on a common grid up to the shortest
    run's last ``x`` (so every point averages every seed), each run linearly interpolated."""
    xmax = min(float(r.curve[x][-1]) for r in runs)
    xmin = max(float(r.curve[x][0]) for r in runs)
    grid = np.array([xmax]) if xmax <= xmin else np.linspace(xmin, xmax, points)
    ys = np.stack([np.interp(grid, r.curve[x], r.curve[y]) for r in runs])
    std = ys.std(axis=0, ddof=1) if len(runs) > 1 else np.zeros_like(grid)
    return grid, ys.mean(axis=0), std


# -- figures --------------------------------------------------------------------------------


def _group(runs: Sequence[RunData]) -> dict[str, dict[str, list[RunData]]]:
    """robot -> label -> runs, labels in the study's order."""
    out: dict[str, dict[str, list[RunData]]] = {}
    for r in runs:
        out.setdefault(r.robot, {}).setdefault(r.label, []).append(r)
    return out


def _ordered(labels: Sequence[str]) -> list[str]:
    def key(label: str) -> tuple[int, int]:
        fam, kind = family_kind(label)
        return (FAMILIES.index(fam) if fam in FAMILIES else 9, KINDS.index(kind))

    return sorted(labels, key=key)


X_AXES = {"steps": ("env_steps", "environment steps", 1.0),
          "updates": ("updates", "gradient updates", 1.0),
          "time": ("time_s", "training wall-clock (min)", 1 / 60)}


def curves_figure(robot: str, by_label: dict[str, list[RunData]], axis: str, path: Path,
                  title: str) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    xkey, xname, xscale = X_AXES[axis]
    fams = [f for f in FAMILIES if any(family_kind(lb)[0] == f for lb in by_label)]
    rows = (("eval_success", 100.0), ("eval_reward", 1.0), ("eval_pos_p50_mm", 1.0))
    fig = Figure(figsize=(4.2 * len(fams), 8.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(rows), len(fams), squeeze=False, sharex="col")
    for j, fam in enumerate(fams):
        for label in _ordered([lb for lb in by_label if family_kind(lb)[0] == fam]):
            runs = by_label[label]
            color, ls = KIND_STYLE[family_kind(label)[1]]
            for i, (ykey, yscale) in enumerate(rows):
                grid, mean, std = band(runs, xkey, ykey)
                ax = axes[i][j]
                ax.plot(grid * xscale, mean * yscale, color=color, ls=ls, lw=1.6,
                        label=f"{display_name(label)} (n={len(runs)})")
                ax.fill_between(grid * xscale, (mean - std) * yscale, (mean + std) * yscale,
                                color=color, alpha=0.18, lw=0)
        axes[0][j].set_title(fam.upper())
        axes[0][j].set_ylim(-3, 103)
        axes[0][j].legend(fontsize=7, loc="upper left")
        axes[2][j].set_yscale("log")
        axes[2][j].set_xlabel(xname)
        for i in range(len(rows)):
            axes[i][j].grid(alpha=0.3, which="both")
    axes[0][0].set_ylabel("eval success (%)")
    axes[1][0].set_ylabel("eval average reward")
    axes[2][0].set_ylabel("eval median position error (mm)")
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=110, metadata={"Software": None})


def bars_figure(robot: str, by_label: dict[str, list[RunData]], criterion: float, path: Path,
                title: str) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    labels = _ordered(list(by_label))
    fig = Figure(figsize=(max(7.0, 1.3 * len(labels) + 1.5), 4.4), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 3)
    panels = (
        ("training time (min)", lambda r: r.training_time_s(criterion) / 60),
        ("test success (%)", lambda r: r.result["test"]["success_rate"] * 100),
        ("test average reward", lambda r: r.result["test"]["average_reward"]),
    )
    x = np.arange(len(labels))
    for ax, (name, fn) in zip(axes, panels, strict=True):
        for i, label in enumerate(labels):
            vals = [fn(r) for r in by_label[label]]
            m, s = mean_std(vals)
            color, _ = KIND_STYLE[family_kind(label)[1]]
            ax.bar(i, m, yerr=s, color=color, alpha=0.75, capsize=3)
            ax.scatter(np.full(len(vals), i), vals, s=8, color="black", zorder=3)
            if name.startswith("training"):
                hit = sum(r.reached(criterion) is not None for r in by_label[label])
                ax.annotate(f"{hit}/{len(vals)}", (i, m + s), ha="center", va="bottom",
                            fontsize=7, xytext=(0, 2), textcoords="offset points")
        ax.set_xticks(x, [display_name(lb) for lb in labels], rotation=60, ha="right",
                      fontsize=7)
        ax.set_title(name, fontsize=9)
        ax.grid(axis="y", alpha=0.3)
        if name.startswith("test success"):
            ax.set_ylim(0, 105)
    axes[0].set_title(f"training time (min): to {criterion * 100:g}% eval success,\n"
                      "or the whole budget; k/n seeds reached", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=110, metadata={"Software": None})


# -- tables ---------------------------------------------------------------------------------


def _pm(ms: tuple[float, float], fmt: str = "{:.1f}") -> str:
    m, s = ms
    if math.isnan(m):
        return "-"
    return f"{fmt.format(m)} ± {fmt.format(s)}"


def summary_rows(by_label: dict[str, list[RunData]], criterion: float) -> list[dict[str, Any]]:
    rows = []
    for label in _ordered(list(by_label)):
        runs = sorted(by_label[label], key=lambda r: r.seed)
        succ = [r.result["test"]["success_rate"] * 100 for r in runs]
        rew = [r.result["test"]["average_reward"] for r in runs]
        hits = [r.reached(criterion) for r in runs]
        reached = [h for h in hits if h is not None]
        rows.append({
            "label": label, "name": display_name(label), "n": len(runs),
            "seeds": [r.seed for r in runs],
            "success": mean_std(succ), "success_min": min(succ), "success_max": max(succ),
            "success_by_seed": succ,
            "seeds_at_criterion_test": sum(s >= criterion * 100 - 1e-9 for s in succ),
            "reward": mean_std(rew),
            "best_eval": mean_std([r.result["summary"]["best_eval_success"] * 100
                                   for r in runs]),
            "reached": len(reached),
            "time_to_criterion_min": mean_std([h["time_s"] / 60 for h in reached]),
            "steps_to_criterion": mean_std([h["env_steps"] for h in reached]),
            "updates_to_criterion": mean_std([h["updates"] for h in reached]),
            "training_time_min": mean_std([r.training_time_s(criterion) / 60 for r in runs]),
            "run_minutes": mean_std([r.result["summary"]["minutes"] for r in runs]),
            "env_steps": mean_std([r.result["summary"]["env_steps"] for r in runs]),
            "updates": mean_std([r.result["summary"]["updates"] for r in runs]),
            "pos_p50_mm": mean_std([r.result["test"]["pos_error_mm"]["p50"] for r in runs]),
        })
    return rows


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def robot_tables(robot: str, rows: list[dict[str, Any]], criterion: float) -> list[str]:
    crit = f"{criterion * 100:g}%"
    lines = [f"### {robot} ({ROBOT_DOF.get(robot, robot)})", ""]
    lines += _table(
        ["algorithm", "seeds", "test success % (mean ± std)", "min-max", f"seeds >= {crit}",
         "test reward", "best eval success %", f"reached {crit} eval",
         "time to it (min)", "env steps to it", "updates to it",
         "training time (min, paper's def.)", "updates per run", "pos err p50 (mm)"],
        [[r["name"], str(r["n"]), _pm(r["success"]),
          f"{r['success_min']:.0f}-{r['success_max']:.0f}",
          f"{r['seeds_at_criterion_test']}/{r['n']}", _pm(r["reward"], fmt="{:.2f}"),
          _pm(r["best_eval"]), f"{r['reached']}/{r['n']}",
          _pm(r["time_to_criterion_min"], fmt="{:.2f}"),
          _pm(r["steps_to_criterion"], fmt="{:,.0f}"),
          _pm(r["updates_to_criterion"], fmt="{:,.0f}"),
          _pm(r["training_time_min"], fmt="{:.2f}"), _pm(r["updates"], fmt="{:,.0f}"),
          _pm(r["pos_p50_mm"], fmt="{:.1f}")] for r in rows])
    lines.append("")
    by = {r["label"]: r for r in rows}
    paper = PAPER.get(robot, {})
    pair_rows = []
    for fam in FAMILIES:
        plain, fk = by.get(fam), by.get(f"fk-{fam}")
        if plain is None or fk is None:
            continue
        p = paper.get(fam, {})
        gain = fk["success"][0] - plain["success"][0]
        t_plain, t_fk = plain["training_time_min"][0], fk["training_time_min"][0]
        change = (t_fk / t_plain - 1) * 100 if t_plain > 0 else math.nan
        um = by.get(f"{fam}-um")
        fkg = by.get(f"fkg-{fam}")
        measured_change = f"{change:+.0f}%" if math.isfinite(change) else "-"
        if plain["reached"] == 0 and fk["reached"] == 0 and math.isfinite(change):
            measured_change += f" (neither reached {crit}: the cost of the budget)"
        reward_gain = fk["reward"][0] - plain["reward"][0]
        pair_rows.append([
            f"FK-{fam.upper()} vs {fam.upper()}",
            f"{p['success_gain_pts']:+d}" if "success_gain_pts" in p else "-",
            f"{gain:+.1f}",
            f"{fk['success'][0] - um['success'][0]:+.1f}" if um else "-",
            f"{fkg['success'][0] - plain['success'][0]:+.1f}" if fkg else "-",
            f"{p['reward'][1] - p['reward'][0]:+.2f}" if "reward" in p else "-",
            f"{reward_gain:+.2f}",
            f"{fk['reward'][0] - um['reward'][0]:+.2f}" if um else "-",
            f"{p['time_change_pct']:+d}%" if "time_change_pct" in p else "-",
            measured_change,
        ])
    if pair_rows:
        lines += _table(["pair", "paper: success gain (pts)", "measured: FK minus plain (pts)",
                         "FK minus update-matched (pts)", "FK-grad minus plain (pts)",
                         "paper: reward gain", "measured: reward FK minus plain",
                         "reward FK minus update-matched",
                         "paper: training time change", "measured: training time change"],
                        pair_rows)
        lines.append("")
    return lines


def paper_lines() -> list[str]:
    """The paper's own figures, as it states them (for the reader beside the tables)."""
    out = ["The paper (simulation, CoppeliaSim, 10 training runs per algorithm, at most "
           f"{PAPER_EPISODES:,} episodes):", ""]
    for robot, fams in PAPER.items():
        dof = ROBOT_DOF.get(robot, robot)
        gains = ", ".join(f"FK-{f.upper()} {v['success_gain_pts']:+d} pts" for f, v in
                          fams.items())
        times = ", ".join(f"FK-{f.upper()} {v['time_change_pct']:+d}%" for f, v in
                          fams.items())
        out.append(f"* {dof}: test success over the plain algorithm {gains}; training time "
                   f"{times}.")
        for f, v in fams.items():
            name = f.upper()
            if "success" in v:
                out.append(f"  - {name} {v['success'][0]}% vs FK-{name} {v['success'][1]}% "
                           "test success.")
            if "reward" in v:
                out.append(f"  - {name} {v['reward'][0]} vs FK-{name} {v['reward'][1]} "
                           "average test reward (the paper's reward scale).")
            if "converged" in v:
                out.append(f"  - converged: {name} {v['converged'][0]}, FK-{name} "
                           f"{v['converged'][1]}.")
    return out


def build_report(root: Path, out: Path, *, criterion: float = 0.95,
                 seeds: Sequence[int] | None = None,
                 note: Callable[[str], None] | None = None) -> list[Path]:
    """Write the figures and ``report.md`` of the study in ``root`` into ``out``; returns the
    paths written. ``seeds``: only those seeds' runs (for example the seeds every algorithm
    finished, when a study was stopped part-way). ``note`` is given one line per directory
    under ``runs/`` that is left out (:func:`load_runs`), before anything is written."""
    if not 0 < criterion <= 1:
        raise ReportError(f"criterion must be in (0, 1], got {criterion}")
    try:
        manifest, runs, rejected = load_runs(Path(root))
    except StudyError as err:
        raise ReportError(str(err)) from err
    for rj in rejected:
        if note is not None:
            note(rj.line())
    if seeds is not None:
        runs = [r for r in runs if r.seed in set(seeds)]
        if not runs:
            raise ReportError(f"{root}: no finished runs with seeds {list(seeds)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    study = manifest["study"]
    budget = study["budget"]
    grouped = _group(runs)
    written: list[Path] = []
    n_seeds_total = len(study["seeds"]) if seeds is None else len(set(seeds))
    total = len(study["robots"]) * len(study["algorithms"]) * n_seeds_total
    budget_text = ", ".join(f"{v:,} {k}" if isinstance(v, int) else f"{v:g} {k}"
                            for k, v in budget.items() if v is not None and k != "until_success")
    if budget.get("until_success") is not None:
        budget_text += f" (the cap), or until {budget['until_success'] * 100:g}% eval success"
    for robot, by_label in grouped.items():
        n_seeds = max(len(v) for v in by_label.values())
        head = (f"{robot} ({ROBOT_DOF.get(robot, robot)}), {study['env']} env, preset "
                f"{study['preset']}, budget {budget_text} per run, up to {n_seeds} seeds")
        for axis in X_AXES:
            path = out / f"curves_{robot}_{axis}.png"
            curves_figure(robot, by_label, axis, path, f"eval during training: {head}")
            written.append(path)
        path = out / f"bars_{robot}.png"
        bars_figure(robot, by_label, criterion, path, f"{head}; test: "
                    f"{study['test_episodes']} episodes")
        written.append(path)
    path = out / "report.md"
    lines = report_markdown(manifest, grouped, criterion, len(runs), total, budget_text)
    if rejected:
        lines[3:3] = [  # after "Runs finished"
            f"* Left out: {len(rejected)} director{'y' if len(rejected) == 1 else 'ies'} "
            "under runs/ that the study cannot vouch for:",
            *(f"  - `{rj.path.relative_to(Path(root) / 'runs')}`: {rj.why}" for rj in rejected)]
    if seeds is not None:
        lines.insert(2, f"* Seeds reported: {', '.join(map(str, sorted(set(seeds))))} (of "
                        f"{', '.join(map(str, study['seeds']))} in the study).")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    written.append(path)
    return written


def report_markdown(manifest: dict[str, Any], grouped: dict[str, dict[str, list[RunData]]],
                    criterion: float, finished: int, total: int, budget_text: str) -> list[str]:
    study = manifest["study"]
    inv = manifest["invocations"][-1] if manifest["invocations"] else {}
    mach = inv.get("machine", {})
    ver = inv.get("versions", {})
    budget = study["budget"]
    lines = ["# Study report", ""]
    lines.append(f"* Runs finished: {finished} of {total} ({len(study['robots'])} robots x "
                 f"{len(study['algorithms'])} algorithms x {len(study['seeds'])} seeds).")
    lines.append(f"* Budget per run: {budget_text}; env `{study['env']}`, preset "
                 f"`{study['preset']}`, overrides `{' '.join(study['overrides']) or 'none'}`.")
    if budget.get("steps"):
        eq = budget["steps"] / PAPER_STEPS_PER_EPISODE
        lines.append(f"  The paper trained {PAPER_EPISODES:,} episodes of "
                     f"{PAPER_STEPS_PER_EPISODE} steps ({PAPER_EPISODES * 16:,} env steps) per "
                     f"run; this budget is {eq:,.0f} full-length episodes, "
                     f"{eq / PAPER_EPISODES * 100:.1f}% of it.")
    lines.append(f"* Convergence criterion: the first evaluation (deterministic policy, the "
                 f"run's fixed seeded evaluation set) with success >= {criterion * 100:g}%. "
                 f"Training time in the paper's sense: to that point, or the whole run when "
                 f"it is not reached.")
    lines.append(f"* Test: the best actor (chosen on the evaluation set) on "
                 f"{study['test_episodes']} episodes of the `fkdrl eval` test set (seed 12345).")
    if mach:
        lines.append(f"* Machine: {mach.get('cpu_model')}, {mach.get('cpu_count')} CPUs, "
                     f"{mach.get('memory_gib')} GiB, {mach.get('system')}; workers "
                     f"{inv.get('workers')} ({inv.get('engine')}).")
    if ver:
        lines.append("* Versions: " + ", ".join(f"{k} {v}" for k, v in ver.items()) + ".")
    cmds = [" ".join(i["command"]) for i in manifest["invocations"] if i.get("command")]
    if cmds:
        lines += ["* Command (last invocation):", "", "```", cmds[-1], "```"]
    lines.append("")
    lines.append("Tables: mean ± sample standard deviation over seeds. `pts`: percentage "
                 "points of test success. The paper's numbers: simulation, 10 runs each.")
    lines.append("")
    lines += paper_lines()
    lines.append("")
    for robot in grouped:
        lines += robot_tables(robot, summary_rows(grouped[robot], criterion), criterion)
    return lines


__all__ = ["PAPER", "ReportError", "RunData", "band", "build_report", "family_kind",
           "load_runs", "summary_rows"]
