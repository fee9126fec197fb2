"""Pictures: training curves (``fkdrl train`` writes ``curves.png``; ``fkdrl plot runs/A
runs/B`` overlays runs) and recorded episodes (``fkdrl episodes plot DIR``, drawn by
:mod:`hil.app.plots`, which the Recordings page shares).

matplotlib comes with the ``plot`` extra (``pip install 'fkdrl-hil[plot]'``) and is imported
inside the functions, never at import time. Figures are built without pyplot (no global state,
no display): each function returns a :class:`matplotlib.figure.Figure` whose lines carry the
data drawn, so that what a picture shows can be checked against its source.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

from hil.app.plots import (
    FrameChoice,
    PlotError,
    episode_camera_frame,
    episode_figure,
    frame_choice,
)
from hil.cli import CliError, out_file

__all__ = ["curves_figure", "episode_figure", "read_metrics", "write_curves",
           "write_episode_plots"]

CURVES_FILE = "curves.png"
"""What ``fkdrl train`` writes into the run directory."""


# -- training curves --------------------------------------------------------------------------


def read_metrics(run_dir: Path) -> dict[str, list[float]]:
    """The columns of a run's ``metrics.csv`` (one row per evaluation) as floats, ``nan``
    where a cell is empty; :class:`CliError` when the run has none."""
    path = Path(run_dir) / "metrics.csv"
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except FileNotFoundError:
        raise CliError(f"{run_dir} has no metrics.csv (not a run of fkdrl train, or it has "
                       "not evaluated yet)") from None
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise CliError(f"{path}: cannot be read ({err})") from err
    if not rows:
        raise CliError(f"{path} holds no evaluation yet")

    def num(text: str | None) -> float:
        try:
            return float(text) if text not in (None, "") else math.nan
        except ValueError:
            return math.nan

    return {key: [num(r.get(key)) for r in rows] for key in rows[0]}


def _run_label(run_dir: Path) -> str:
    try:
        cfg = json.loads((Path(run_dir) / "config.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return Path(run_dir).name
    bits = [str(cfg.get(k)) for k in ("algo", "preset") if cfg.get(k)]
    return f"{Path(run_dir).name} ({', '.join(bits)})" if bits else Path(run_dir).name


# The panels of a curves figure: (metrics column, axis label, series); a series is (column,
# scale, what it is). One meaning per line style: solid is the deterministic eval, dashed the
# training episodes (with exploration noise); in the error panel, both eval, the marker tells
# position (dots) from rotation (crosses).
_CURVE_PANELS: tuple[tuple[str, str, tuple[tuple[str, float, str], ...]], ...] = (
    ("success", "success (%)", (("eval_success", 100.0, "eval"),
                                ("train_success", 100.0, "train"))),
    ("reward", "episode reward", (("eval_reward", 1.0, "eval"), ("train_reward", 1.0, "train"))),
    ("error", "eval median error (mm, deg)", (("eval_pos_p50_mm", 1.0, "position (mm)"),
                                              ("eval_rot_p50_deg", 1.0, "rotation (deg)"))),
)
_LineStyle = Literal["-", "--"]
_SERIES_STYLE: dict[str, tuple[_LineStyle, str]] = {
    "eval": ("-", "."), "train": ("--", ""), "position (mm)": ("-", "."),
    "rotation (deg)": ("-", "x"),
}
"""(line style, marker) of each kind of series: dashed only for training."""
_STYLE_LEGEND: dict[str, tuple[tuple[_LineStyle, str, str], ...]] = {
    "success": (("-", ".", "eval (deterministic)"), ("--", "", "training (exploring)")),
    "reward": (("-", ".", "eval (deterministic)"), ("--", "", "training (exploring)")),
    "error": (("-", ".", "eval position (mm)"), ("-", "x", "eval rotation (deg)")),
}
"""What each panel's line styles mean, drawn in black as a legend of their own."""


def curves_figure(runs: Sequence[Path]) -> Any:
    """Training curves of ``runs`` overlaid: eval success, reward and median errors against
    environment steps (top row) and wall-clock minutes (bottom row). A colour is a run; a
    solid line the deterministic eval, a dashed one the training episodes (with exploration
    noise); in the error panel dots are the position error and crosses the rotation error.
    Each panel of the top row has a legend of the runs and one of the line styles."""
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    fig = Figure(figsize=(15, 8.5), layout="constrained")
    axes = fig.subplots(2, 3)
    colors = [f"C{i}" for i in range(10)]
    for k, run in enumerate(runs):
        m = read_metrics(run)
        label = _run_label(run)
        x_rows = (("env_steps", 1.0, "environment steps"), ("time_s", 1 / 60, "minutes"))
        for row, (xkey, xscale, xlabel) in enumerate(x_rows):
            xs = [v * xscale for v in m.get(xkey, [])]
            for col, (_, ylabel, series) in enumerate(_CURVE_PANELS):
                ax = axes[row][col]
                for key, scale, what in series:
                    if key not in m:
                        continue
                    linestyle, marker = _SERIES_STYLE[what]
                    ax.plot(xs, [v * scale for v in m[key]], color=colors[k % 10],
                            linestyle=linestyle, marker=marker,
                            label=f"{label}: {what}", gid=f"{run}:{key}:{xkey}")
                ax.set_xlabel(xlabel)
                ax.set_ylabel(ylabel)
                ax.grid(True, alpha=0.3)
    axes[0][0].set_ylim(-2, 102)
    axes[1][0].set_ylim(-2, 102)
    for ax, (panel, _, _) in zip(axes[0], _CURVE_PANELS, strict=True):
        if len(runs) > 1:  # the runs by colour; one run's colour needs no key
            ax.add_artist(ax.legend(handles=[
                Line2D([], [], color=colors[k % 10], label=_run_label(run))
                for k, run in enumerate(runs)], fontsize=8, loc="upper left"))
        ax.legend(handles=[Line2D([], [], color="k", linestyle=ls, marker=mk, label=text)
                           for ls, mk, text in _STYLE_LEGEND[panel]],
                  fontsize=8, loc="lower right" if panel == "success" else "best")
    title = "training curves" if len(runs) > 1 else f"training curves of {_run_label(runs[0])}"
    fig.suptitle(f"{title} (solid: deterministic eval; dashed: training episodes, exploring; "
                 "errors: dots position, crosses rotation)")
    return fig


def write_curves(run_dir: Path) -> Path:
    """Draw ``run_dir``'s curves into ``run_dir/curves.png``; returns the path."""
    out = Path(run_dir) / CURVES_FILE
    curves_figure([Path(run_dir)]).savefig(out, dpi=100)
    return out


# -- recorded episodes ------------------------------------------------------------------------


def write_episode_plots(recording: Path, out: Path, episodes: Sequence[int] | None = None,
                        frame: FrameChoice | None = None) -> list[Path]:
    """``episode_NNN.png`` in ``out`` for each readable episode of ``recording`` (or only
    ``episodes``); damaged files are named on stderr and skipped. ``frame``: the camera frame
    of that tick (``first``, ``last`` or a tick number) beside each episode's plots; an episode
    without that frame is refused (:class:`CliError` naming the value), not skipped."""
    import sys

    from policies.episodes import RecordingError, load_run

    try:
        rec = load_run(recording)
    except RecordingError as err:
        raise CliError(str(err)) from err
    chosen = [e for e in rec.episodes if episodes is None or e.index in episodes]
    if episodes is not None and len(chosen) != len(set(episodes)):
        have = [e.index for e in rec.episodes]
        raise CliError(f"no episode {sorted(set(episodes) - set(have))} in {recording} "
                       f"(have {have})")
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for ep in chosen:
        try:
            table = ep.table()
        except RecordingError as err:
            print(f"fkdrl: warning: episode {ep.index} not plotted: {err}", file=sys.stderr)
            continue
        camera = None
        if frame is not None:
            try:
                camera = episode_camera_frame(ep, frame, table)
            except PlotError as err:
                raise CliError(f"--frame {frame}: {err}") from err
        try:
            fig = episode_figure(ep, rec.meta, camera)
        except (RecordingError, PlotError) as err:
            print(f"fkdrl: warning: episode {ep.index} not plotted: {err}", file=sys.stderr)
            continue
        path = out / f"episode_{ep.index:03d}.png"
        fig.savefig(path, dpi=90)
        written.append(path)
    if not written:
        raise CliError(f"no episode of {recording} could be plotted")
    return written


# -- the verbs --------------------------------------------------------------------------------


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("plot", help="training curves of one or more runs, overlaid (PNG)",
                       description="Eval success, reward and median errors of fkdrl train "
                                   "runs against environment steps and wall-clock time, "
                                   "from each run's metrics.csv, in one picture.")
    p.add_argument("runs", type=Path, nargs="+", metavar="RUN", help="run directories")
    p.add_argument("--out", type=out_file, default=Path("curves.png"),
                   help="PNG file to write")
    p.set_defaults(func=cmd_plot, extra="plot")


def add_episodes_plot(esub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``fkdrl episodes plot DIR [--out FOLDER] [--episode N]`` (registered by
    :mod:`hil.cli.episodes`)."""
    p = esub.add_parser(
        "plot", help="pictures of recorded episodes (joints, errors, loop timing, phases)",
        description="One PNG per episode: commanded against measured joints, the tool's "
                    "error to the target over time, the loop period and the time of each "
                    "tick phase, with the MDP steps and faults marked.")
    p.add_argument("dir", type=Path, help="a recording (folder with run.json)")
    p.add_argument("--out", type=Path, default=None, metavar="FOLDER",
                   help="folder for the pictures (default: DIR/plots)")
    p.add_argument("--episode", type=int, action="append", default=None, metavar="N",
                   help="only episode N (repeatable; default: every episode)")
    p.add_argument("--frame", type=_frame_arg, default=None, metavar="first|last|TICK",
                   help="draw the camera frame this tick noted (from the episode's recorded "
                        "video) beside the plots: first, last, or a tick number")
    p.set_defaults(func=cmd_episodes_plot, extra="plot")


def _frame_arg(text: str) -> FrameChoice:
    try:
        return frame_choice(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _need_matplotlib() -> None:
    """Import matplotlib before any work: without the plot extra, :func:`hil.cli.main` names
    it (``pip install 'fkdrl-hil[plot]'``)."""
    import matplotlib

    del matplotlib


def cmd_plot(args: argparse.Namespace) -> int:
    _need_matplotlib()
    fig = curves_figure(args.runs)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=100)
    print(f"wrote {args.out} ({len(args.runs)} run{'s' if len(args.runs) > 1 else ''})")
    return 0


def cmd_episodes_plot(args: argparse.Namespace) -> int:
    _need_matplotlib()
    out = args.out or (args.dir / "plots")
    written = write_episode_plots(args.dir, out, args.episode, args.frame)
    for path in written:
        print(f"wrote {path}" + ("" if args.frame is None else f" (camera frame {args.frame})"))
    return 0
