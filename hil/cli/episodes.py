"""``fkdrl episodes ls|show``: read recorded runs back, summarised or step by step (``plot``:
:mod:`hil.cli.plot`; ``diagnose``: :mod:`hil.cli.diagnose`).

A damaged recording is read as far as it can be (:func:`policies.episodes.load_run`): each
damaged file is named on one ``fkdrl: warning:`` line on stderr and the rest is shown (exit
status 0); when nothing can be read the verb fails with one ``fkdrl: error:`` line (status 2).
Rows that are there but wrong (a non-finite reading, other rows than ``run.json`` lists) are
shown as they are, named on the warning line; ``ls --json`` says ``"sound": false`` for such
an episode, which fine-tuning and ``export-lerobot`` refuse.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from hil.cli import CliError, integer, out_file
from hil.cli.diagnose import register as register_diagnose
from hil.cli.plot import add_episodes_plot
from hil.cli.run import _fmt, _json_ready, print_summary


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    eps = subparsers.add_parser("episodes", help="list, show, plot and diagnose recorded runs")
    esub = eps.add_subparsers(title="episodes commands", metavar="VERB", dest="episodes_command")
    ls = esub.add_parser("ls", help="list the episodes of a run (or the runs in a folder)")
    ls.add_argument("dir", type=Path)
    ls.add_argument("--json", action="store_true")
    ls.set_defaults(func=cmd_episodes_ls)
    show = esub.add_parser("show", help="show a run, or one episode step by step")
    show.add_argument("dir", type=Path)
    show.add_argument("episode", type=int, nargs="?", help="episode index")
    show.add_argument("--json", action="store_true")
    show.set_defaults(func=cmd_episodes_show)
    frames = esub.add_parser(
        "frames", help="what the camera saw in an episode, from its recorded video",
        description="Write the camera frames an episode's ticks noted (the recording's "
                    "episode_NNNN.video.mkv) as a picture: the frame of one tick (--tick), or a "
                    "contact sheet of --count frames spread over the episode, each labelled with "
                    "its tick and time.")
    frames.add_argument("dir", type=Path)
    frames.add_argument("episode", type=int, help="episode index")
    frames.add_argument("--out", type=out_file, required=True, metavar="PNG",
                        help="picture to write")
    frames.add_argument("--tick", type=int, help="the frame this tick noted")
    frames.add_argument("--count", type=integer(1, 100), default=10,
                        help="frames on the contact sheet")
    frames.set_defaults(func=cmd_episodes_frames)
    register_diagnose(esub)
    add_episodes_plot(esub)
    from hil.cli.lerobot import register_episodes  # episodes export-lerobot
    register_episodes(esub)


# -- fkdrl episodes ---------------------------------------------------------------------------


def _load(dir_: Path) -> Any:
    from policies.episodes import RecordingError, load_run

    try:
        return load_run(dir_)
    except RecordingError as err:
        raise CliError(str(err)) from err


def _warn(damage: Iterable[Any]) -> None:
    for d in damage:
        print(f"fkdrl: warning: {d}", file=sys.stderr)


def _is_run(d: Path) -> bool:
    from policies.episodes import PARTIAL_SUFFIX, RUN_FILE

    return (d / RUN_FILE).is_file() or any(d.glob("episode_*.parquet")) or \
        any(d.glob(f"episode_*{PARTIAL_SUFFIX}"))


def _name(meta: dict[str, Any], key: str, field: str) -> str | None:
    value = (meta.get(key) or {}).get(field)
    return value if isinstance(value, str) else None


def _runs_in(d: Path) -> list[Path]:
    """The recordings in ``d`` and one level below (``runs/demo-X/recording``: a demo's
    folder holds its summary and pictures beside the recording)."""
    out = []
    for p in sorted(x for x in d.iterdir() if x.is_dir()):
        if _is_run(p):
            out.append(p)
        else:
            out.extend(sorted(q for q in p.iterdir() if q.is_dir() and _is_run(q)))
    return out


def _ls_runs(d: Path, args: argparse.Namespace) -> int:
    runs = _runs_in(d)
    if not runs:
        raise CliError(f"{str(d)!r} holds no recording (no run.json in it or one or two "
                       "levels below it)")
    rows = []
    for r in runs:
        try:
            rec = _load(r)
        except CliError as err:
            print(f"fkdrl: warning: {err}", file=sys.stderr)
            rows.append({"run": r.relative_to(d).as_posix(), "robot": None, "episodes": 0, "successes": 0,
                         "partial": 0, "damaged": 0, "finished": None, "readable": False})
            continue
        _warn(rec.all_damage())
        rows.append({"run": r.relative_to(d).as_posix(), "robot": _name(rec.meta, "robot", "name"),
                     "episodes": len(rec.episodes),
                     "successes": sum(1 for e in rec.episodes
                                      if (e.meta.get("summary") or {}).get("success") is True),
                     "partial": sum(1 for e in rec.episodes if e.partial),
                     "damaged": sum(1 for e in rec.episodes if e.damaged) + bool(rec.damage),
                     "finished": rec.meta.get("finished"), "readable": True})
    if not any(row["readable"] for row in rows):
        raise CliError(f"no readable recording in {str(d)!r} ({len(rows)} damaged)")
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'run':32s} {'robot':6s} {'episodes':>8s} {'success':>8s} {'partial':>8s} "
          f"{'damaged':>8s}")
    for row in rows:
        if not row["readable"]:
            print(f"{row['run']:32s} unreadable")
            continue
        print(f"{row['run']:32s} {row['robot'] or '-':6s} {row['episodes']:8d} "
              f"{row['successes']:8d} {row['partial']:8d} {row['damaged']:8d}")
    return 0


def cmd_episodes_ls(args: argparse.Namespace) -> int:
    from policies.episodes import episode_line

    d: Path = args.dir
    if d.is_dir() and not _is_run(d):
        return _ls_runs(d, args)
    rec = _load(d)
    _warn(rec.all_damage())
    lines = [episode_line(e) for e in rec.episodes]
    if args.json:
        print(json.dumps(_json_ready({"run": str(d), "episodes": lines,
                                      "damage": [str(x) for x in rec.damage]}), indent=2))
        return 0
    robot = _name(rec.meta, "robot", "name")
    pol = _name(rec.meta, "policy", "path")
    print(f"{d}: robot {robot}, policy {pol}, {len(lines)} episodes"
          f"{'' if rec.meta.get('finished') else ' (run not finished)'}")
    print(f"{'ep':>4s} {'status':14s} {'steps':>5s} {'success':>7s} {'err mm':>7s} "
          f"{'rows':>6s}  cause")
    for ln in lines:
        succ = "-" if ln["success"] is None else ("yes" if ln["success"] else "no")
        status = ln["status"] + (" *" if ln["partial"] else "") + (" !" if ln["damage"] else "")
        rows = str(ln["rows"]) if ln["readable"] else "-"
        print(f"{ln['index']:4d} {status:14s} {ln['steps'] if ln['steps'] is not None else '-':>5} "
              f"{succ:>7s} {_fmt(ln['pos_error_mm'], 1, 1):>7s} {rows:>6s}  "
              f"{ln['cause'] or ''}")
    if any(ln["partial"] for ln in lines):
        print("  * partial: cut short by a safe stop (stopped) or a crash (interrupted)")
    if any(ln["damage"] for ln in lines):
        print("  ! damaged file: what could be read is shown (see the warnings)")
    return 0


def _show_run(rec: Any, args: argparse.Namespace) -> int:
    from policies.episodes import RUN_FILE, Damage, episode_line

    _warn(rec.all_damage())
    out = {k: rec.meta.get(k) for k in ("robot", "policy", "calibration", "versions",
                                        "summary", "finished", "runner", "safety")}
    out["episodes"] = [episode_line(e) for e in rec.episodes]
    out["damage"] = [str(x) for x in rec.damage]
    if args.json:
        print(json.dumps(_json_ready(out), indent=2))
        return 0
    print(f"run {args.dir}")
    print(f"  robot        {_robot_text(out['robot'])}")
    pol = out["policy"] or {}
    print(f"  policy       {pol.get('path')} sha256 {str(pol.get('sha256'))[:16]}...")
    cal = out["calibration"] or {}
    print(f"  calibration  {cal.get('path', '-')}")
    print(f"  versions     {_mapping_text(out['versions'])}")
    if out["summary"]:
        # The summary is free-form JSON: render it aside, so a damaged one shows nothing
        # half-printed and is named in one warning.
        buf = io.StringIO()
        try:
            with contextlib.redirect_stdout(buf):
                print_summary(out["summary"], "  summary:")
        except (KeyError, TypeError, ValueError, AttributeError, IndexError) as err:
            _warn([Damage(rec.directory / RUN_FILE,
                          (f"the run summary cannot be shown ({type(err).__name__}: {err})",))])
        else:
            print(buf.getvalue(), end="")
    else:
        print("  summary      none (the run did not finish)")
    return 0


def _robot_text(robot: Any) -> str:
    """``arm4, 4 joints (base_yaw, shoulder, elbow, wrist), builtin:arm4, sha256 291cb661...``"""
    if not isinstance(robot, dict):
        return "-" if robot is None else str(robot)
    joints = robot.get("joints") or []
    parts = [str(robot.get("name", "?"))]
    if isinstance(joints, list) and joints:
        parts.append(f"{len(joints)} joints ({', '.join(map(str, joints))})")
    if robot.get("source"):
        parts.append(str(robot["source"]))
    if robot.get("sha256"):
        parts.append(f"sha256 {str(robot['sha256'])[:8]}...")
    return ", ".join(parts)


def _mapping_text(d: Any) -> str:
    """``{"numpy": "2.4.6", ...}`` as ``numpy 2.4.6, ...``."""
    if not isinstance(d, dict):
        return "-" if d is None else str(d)
    return ", ".join(f"{k} {v}" for k, v in d.items()) or "-"


def _pose(v: Any) -> str:
    """A target pose ``(x, y, z, heading, pitch, roll)`` (m, rad) as readable text."""
    try:
        x, y, z, *angles = (float(c) for c in v)
    except (TypeError, ValueError):
        return str(v)
    text = f"x {x:.4f} m, y {y:.4f} m, z {z:.4f} m"
    if len(angles) == 3:
        h, p, r = (math.degrees(a) for a in angles)
        text += f", heading {h:.1f} deg, pitch {p:.1f} deg, roll {r:.1f} deg"
    return text


def _detection_text(det: Any) -> str:
    """The block detection of an episode (``calibration.localize``'s dict) as text."""
    if not isinstance(det, dict):
        return str(det)
    if not det.get("found", True) or not det.get("xy"):
        return f"not found ({det.get('reason') or 'no reason recorded'})"
    try:
        x, y = (float(c) for c in det["xy"][:2])
        text = f"found at x {x:.4f} m, y {y:.4f} m"
        if det.get("yaw") is not None:
            text += f", yaw {math.degrees(float(det['yaw'])):.1f} deg"
        extra = []
        if det.get("confidence") is not None:
            extra.append(f"confidence {float(det['confidence']):.2f}")
        if det.get("pixel"):
            u, v = (float(c) for c in det["pixel"][:2])
            extra.append(f"pixel ({u:.0f}, {v:.0f})")
        if isinstance(det.get("count"), int) and det["count"] != 1:
            extra.append(f"{det['count']} candidates")
    except (TypeError, ValueError, IndexError):
        return str(det)
    return text + (f" ({', '.join(extra)})" if extra else "")


def _int(v: Any, width: int) -> str:
    return f"{v:{width}d}" if isinstance(v, int) else f"{'-':>{width}s}"


def _ms(seconds: float | None) -> float | None:
    return None if seconds is None else seconds * 1e3


def _rate_text(timing: Any, loop_rate: float | None) -> str:
    """``63.6 Hz achieved over 2.99 s (loop rate 100 Hz: 36.4% below), tick period median
    11.2 ms, max 66.0 ms``"""
    if timing.rate_hz is None:
        return f"- ({timing.ticks} tick{'s' if timing.ticks != 1 else ''} with a time)"
    text = f"{timing.rate_hz:.1f} Hz achieved over {timing.duration_s:.2f} s"
    if loop_rate is not None:
        off = timing.off_by(loop_rate)
        side = "below" if timing.rate_hz < loop_rate else "above"
        text += f" (loop rate {loop_rate:g} Hz: {off:.1%} {side})"
    return (text + f", tick period median {timing.period_p50_s * 1e3:.1f} ms, "
            f"max {timing.period_max_s * 1e3:.1f} ms")


def cmd_episodes_show(args: argparse.Namespace) -> int:
    import numpy as np

    from policies.episodes import (
        STATUS_INTERRUPTED,
        STATUS_STOPPED,
        RecordingError,
        Tick,
        tick_timing,
    )

    rec = _load(args.dir)
    if args.episode is None:
        return _show_run(rec, args)
    match = [e for e in rec.episodes if e.index == args.episode]
    if not match:
        raise CliError(f"no episode {args.episode} in {str(args.dir)!r} "
                       f"(have {[e.index for e in rec.episodes]})")
    ep = match[0]
    damage = [str(x) for x in rec.damage + ep.damage]
    try:
        table = ep.table()
    except RecordingError as err:
        if not ep.meta:  # neither the file nor run.json says anything about it
            raise CliError(str(err)) from err
        table = None
        if ep.readable:  # the footer was fine, the rows are not
            damage.append(str(err))
    _warn(damage)
    n = 0 if table is None else table.num_rows
    cols = {c: (table.column(c).to_pylist() if table is not None and c in table.column_names
                else [None] * n) for c in Tick.COLUMNS}
    steps = [i for i, s in enumerate(cols["step_end"]) if s]
    step_rows = [{"step": cols["step"][i], "tick": cols["tick"][i], "d": cols["d"][i],
                  "reward": cols["reward"][i], "success": cols["success"][i],
                  "q": cols["q"][i]} for i in steps]
    phases = {}
    for name in Tick.COLUMNS:
        if name.startswith("t_"):
            vals = np.array([v for v in cols[name] if v is not None], dtype=float)
            vals = vals[np.isfinite(vals)]
            if len(vals):
                phases[name[2:]] = {"median_ms": float(np.median(vals) * 1e3),
                                    "p99_ms": float(np.percentile(vals, 99) * 1e3)}
    faults = [(cols["tick"][i], f) for i, f in enumerate(cols["fault"]) if f]
    times = [v for v in cols["t"] if isinstance(v, int | float) and math.isfinite(v)]
    timing = tick_timing(times)
    loop_rate = (rec.meta.get("runner") or {}).get("rate_hz")
    loop_rate = float(loop_rate) if isinstance(loop_rate, int | float) and loop_rate > 0 else None
    out = {"index": ep.index, "status": ep.status, "partial": ep.partial,
           "meta": ep.meta, "rows": n if table is not None else None, "steps": step_rows,
           "phases": phases, "faults": [{"tick": t, "fault": f} for t, f in faults],
           "timing": {"duration_s": timing.duration_s, "achieved_rate_hz": timing.rate_hz,
                      "loop_rate_hz": loop_rate, "period_p50_ms": _ms(timing.period_p50_s),
                      "period_max_ms": _ms(timing.period_max_s)},
           "damage": damage}
    if args.json:
        print(json.dumps(_json_ready(out), indent=2))
        return 0
    ticks = f"{n} ticks" if table is not None else "rows unreadable"
    print(f"episode {ep.index} of {args.dir}: {ep.status}{' (partial)' if ep.partial else ''}, "
          f"{ticks}")
    if ep.meta.get("cause"):
        print(f"  cause   {ep.meta['cause']}")
    target = ep.meta.get("target") or (ep.meta.get("summary") or {}).get("target")
    print(f"  target  {_pose(target) if target is not None else '-'}")
    if ep.meta.get("detection"):
        print(f"  block   {_detection_text(ep.meta['detection'])}")
    if table is None:
        return 0
    if n == 0:
        why = {STATUS_STOPPED: "stopped before its first tick",
               STATUS_INTERRUPTED: "the process ended before a row reached the disk"}
        print(f"  no ticks recorded: {why.get(ep.status, 'empty episode')}")
        return 0
    if not step_rows:
        print("  no step ended")
    else:
        print(f"  {'step':>4s} {'tick':>6s} {'d':>8s} {'reward':>8s} {'success':>7s}  q (deg)")
    for r in step_rows:
        q = "-" if r["q"] is None else str(np.round(np.degrees(r["q"]), 1).tolist())
        print(f"  {_int(r['step'], 4)} {_int(r['tick'], 6)} {_fmt(r['d'], 1, 4):>8s} "
              f"{_fmt(r['reward'], 1, 3):>8s} {'yes' if r['success'] else 'no':>7s}  {q}")
    print(f"  rate    {_rate_text(timing, loop_rate)}")
    video = ep.meta.get("video")
    if isinstance(video, dict):
        print(f"  video   {video.get('frames')} camera frames, {video.get('width')}x"
              f"{video.get('height')}, {video.get('file')}"
              + (f" ({video['error']})" if video.get("error") else ""))
    if phases:
        print("  phases  " + ", ".join(f"{k} {v['median_ms']:.2f}/{v['p99_ms']:.2f} ms"
                                       for k, v in phases.items()) + " (median/p99)")
    print(f"  faults  {len(faults)}" + "".join(f"\n    tick {t}: {f}" for t, f in faults[:20]))
    return 0


def cmd_episodes_frames(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from hil.app.plots import PlotError, episode_camera_frame
    from hil.recorder import VideoError, contact_sheet, read_video
    from policies.episodes import RecordingError, video_file_name

    rec = _load(args.dir)
    match = [e for e in rec.episodes if e.index == args.episode]
    if not match:
        raise CliError(f"no episode {args.episode} in {str(args.dir)!r} "
                       f"(have {[e.index for e in rec.episodes]})")
    ep = match[0]
    try:
        table = ep.table()
    except RecordingError as err:
        raise CliError(str(err)) from err
    video = rec.directory / video_file_name(ep.index)
    ticks = table.column("tick").to_pylist()
    times = table.column("t").to_pylist()
    frame_of = table.column("video_frame").to_pylist()
    if args.tick is not None:  # the frame episodes plot --frame draws
        try:
            frame = episode_camera_frame(ep, args.tick, table)
        except PlotError as err:
            raise CliError(str(err)) from err
        if not cv2.imwrite(str(args.out), frame.image):
            raise CliError(f"cannot write {args.out}")
        print(f"episode {ep.index}: 1 camera frame -> {args.out}")
        return 0
    rows = [i for i, f in enumerate(frame_of) if isinstance(f, int) and f >= 0]
    if not rows or not video.is_file():
        raise CliError(f"episode {ep.index} has no camera frames (recorded without a camera or "
                       f"with --no-video; no {video.name})")
    # distinct frames, each with the first tick that noted it
    first_row: dict[int, int] = {}
    for i in rows:
        first_row.setdefault(frame_of[i], i)
    firsts = list(first_row.values())
    picks = np.unique(np.round(np.linspace(0, len(firsts) - 1,
                                           min(args.count, len(firsts)))))
    chosen = [firsts[int(k)] for k in picks]
    wanted = {frame_of[i] for i in chosen}
    images: dict[int, Any] = {}
    try:
        for k, img in enumerate(read_video(video)):
            if k in wanted:
                images[k] = img
            if len(images) == len(wanted):
                break
    except VideoError as err:
        raise CliError(str(err)) from err
    lost = sorted(wanted - set(images))
    if lost:
        raise CliError(f"{video} ends before frame {lost[0]}, which the rows refer to")
    t0 = times[0]
    picture = contact_sheet([images[frame_of[i]] for i in chosen],
                            [f"tick {ticks[i]}, t {times[i] - t0:.2f} s" for i in chosen])
    if not cv2.imwrite(str(args.out), picture):
        raise CliError(f"cannot write {args.out}")
    print(f"episode {ep.index}: {len(chosen)} camera frame{'s' if len(chosen) != 1 else ''} "
          f"-> {args.out}")
    return 0
