"""``fkdrl episodes diagnose``: what recordings say about the arm (:mod:`policies.diagnose`).

Registered under ``fkdrl episodes`` by :func:`register`. A damaged recording is diagnosed as
far as its files go: each damaged file is named on one ``fkdrl: warning:`` line on stderr and
in the report (an episode holding a non-finite reading is left out, naming the row, and has no
outcome); a directory that is not a recording, or recordings of which no episode can be
diagnosed, are refused with one ``fkdrl: error:`` line naming them (exit status 2).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from hil.cli import CliError, integer, number, out_dir

DESCRIPTION = """\
Diagnoses one or more recordings of one robot together, at the end of every MDP step (where
the runner saw the arm settle): per joint the steady-state error between command and
measurement (median and p95 of |e|, mean signed e = measured - commanded), the deadband seen
(the largest commanded change between steps that left the joint still, the smallest that moved
it), the backlash seen (the signed error approaching from above minus from below), the
camera-versus-FK tool error where the camera saw the tool marker ("not observed" where it
never did), the loop timing and each episode's outcome. Angles in degrees, and in encoder
ticks when the recorded ticks give the encoder's resolution. --out FOLDER also draws
joints.png and tool_errors.png (needs matplotlib: pip install 'fkdrl-hil[plot]').
See docs/diagnose.md."""


def register(episodes_subparsers: argparse._SubParsersAction[argparse.ArgumentParser]
             ) -> None:
    """Add ``diagnose`` to the verbs of ``fkdrl episodes``."""
    p = episodes_subparsers.add_parser(
        "diagnose", help="steady-state error, deadband, backlash and tool error from recordings",
        description=DESCRIPTION)
    p.add_argument("dirs", type=Path, nargs="+", metavar="DIR",
                   help="recording directories (each holds a run.json), diagnosed together")
    p.add_argument("--out", type=out_dir, metavar="FOLDER",
                   help="write joints.png and tool_errors.png into FOLDER (created)")
    p.add_argument("--json", action="store_true", help="print the diagnosis as JSON")
    p.add_argument("--motion-floor", type=number(0.0, 10.0, "deg"), metavar="DEG",
                   help="measured change (deg) at or below which a joint counts as still "
                        "(default: 1.5 encoder ticks, or 0.057 deg when the resolution is "
                        "unknown)")
    p.add_argument("--max-episodes", type=integer(1, 100), default=8, metavar="N",
                   help="episodes overlaid in joints.png (the first N)")
    p.set_defaults(func=cmd_episodes_diagnose)


def _not_a_recording(d: Path) -> str | None:
    """Why ``d`` cannot be a recording, naming the recordings it holds if it holds some."""
    from policies.episodes import PARQUET_SUFFIX, PARTIAL_SUFFIX, RUN_FILE

    if not d.exists():
        return f"{str(d)!r} does not exist"
    if not d.is_dir():
        return f"{str(d)!r} is not a directory (a recording is a directory with a {RUN_FILE})"
    if (d / RUN_FILE).is_file() or any(d.glob(f"episode_*{PARQUET_SUFFIX}")) or \
            any(d.glob(f"episode_*{PARTIAL_SUFFIX}")):
        return None
    inside = sorted(p.name for p in d.iterdir() if p.is_dir() and (p / RUN_FILE).is_file())
    if inside:
        shown = ", ".join(inside[:5]) + (f" and {len(inside) - 5} more" if len(inside) > 5
                                         else "")
        return (f"{str(d)!r} is not a recording (no {RUN_FILE} in it); it holds recordings: "
                f"{shown}: name those")
    return f"{str(d)!r} is not a recording: no {RUN_FILE} and no episode files in it"


def cmd_episodes_diagnose(args: argparse.Namespace) -> int:
    from policies.diagnose import (
        DiagnosisError,
        diagnose_recordings,
        format_diagnosis,
        require_matplotlib,
        write_figures,
    )
    from policies.episodes import RecordingError, load_run

    if args.out is not None:
        try:  # refused before any work, naming what to install
            require_matplotlib()
        except DiagnosisError as err:
            raise CliError(str(err)) from err
    recordings = []
    seen: set[Path] = set()
    for d in args.dirs:
        if d.resolve() in seen:
            print(f"fkdrl: warning: {str(d)!r} named twice: diagnosed once", file=sys.stderr)
            continue
        seen.add(d.resolve())
        why = _not_a_recording(d)
        if why is not None:
            raise CliError(why)
        try:
            recordings.append(load_run(d))
        except RecordingError as err:
            raise CliError(str(err)) from err
    floor = None if args.motion_floor is None else math.radians(args.motion_floor)
    try:
        diag = diagnose_recordings(recordings, motion_floor=floor)
    except (DiagnosisError, RecordingError) as err:
        raise CliError(str(err)) from err
    for x in [*diag.damage, *(x for e in diag.episodes for x in e.damage)]:
        print(f"fkdrl: warning: {x}", file=sys.stderr)
    figures: list[Path] = []
    if args.out is not None:
        try:
            figures = write_figures(diag, args.out, max_episodes=args.max_episodes)
        except DiagnosisError as err:
            raise CliError(str(err)) from err
    if args.json:
        out: dict[str, Any] = diag.to_dict()
        out["figures"] = [str(f) for f in figures]
        print(json.dumps(out, indent=2))
        return 0
    print(format_diagnosis(diag))
    if figures:
        print("\nfigures " + ", ".join(str(f) for f in figures))
    return 0
