"""``fkdrl episodes ls|show``: read recorded runs back, summarised or step by step."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from hil.cli import CliError
from hil.cli.run import _fmt, _json_ready, print_summary


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    eps = subparsers.add_parser("episodes", help="summarize recorded runs")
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


# -- fkdrl episodes ---------------------------------------------------------------------------


def _load(dir_: Path) -> Any:
    from hil.recorder import RecordingError, load_run

    try:
        return load_run(dir_)
    except RecordingError as err:
        raise CliError(str(err)) from err


def _episode_line(e: Any) -> dict[str, Any]:
    s = e.meta.get("summary", {}) or {}
    return {"index": e.index, "status": e.status, "partial": e.partial, "rows": e.rows,
            "steps": s.get("steps"), "success": s.get("success"),
            "pos_error_mm": None if s.get("pos_error") is None else s["pos_error"] * 1e3,
            "cause": e.meta.get("cause"), "file": e.path.name}


def cmd_episodes_ls(args: argparse.Namespace) -> int:
    d: Path = args.dir
    if not (d / "run.json").is_file() and d.is_dir():
        runs = sorted(p for p in d.iterdir() if (p / "run.json").is_file())
        if not runs:
            raise CliError(f"{str(d)!r} holds no recording (no run.json in it or below it)")
        rows = []
        for r in runs:
            rec = _load(r)
            n = len(rec.episodes)
            ok = sum(1 for e in rec.episodes if (e.meta.get("summary") or {}).get("success"))
            partial = sum(1 for e in rec.episodes if e.partial)
            rows.append({"run": r.name, "robot": rec.meta.get("robot", {}).get("name"),
                         "episodes": n, "successes": ok, "partial": partial,
                         "finished": rec.meta.get("finished")})
        if args.json:
            print(json.dumps(rows, indent=2))
        else:
            print(f"{'run':32s} {'robot':6s} {'episodes':>8s} {'success':>8s} {'partial':>8s}")
            for row in rows:
                print(f"{row['run']:32s} {row['robot'] or '-':6s} {row['episodes']:8d} "
                      f"{row['successes']:8d} {row['partial']:8d}")
        return 0
    rec = _load(d)
    lines = [_episode_line(e) for e in rec.episodes]
    if args.json:
        print(json.dumps(_json_ready({"run": str(d), "episodes": lines}), indent=2))
        return 0
    robot = rec.meta.get("robot", {}).get("name")
    pol = (rec.meta.get("policy") or {}).get("path")
    print(f"{d}: robot {robot}, policy {pol}, {len(lines)} episodes"
          f"{'' if rec.meta.get('finished') else ' (run not finished)'}")
    print(f"{'ep':>4s} {'status':12s} {'steps':>5s} {'success':>7s} {'err mm':>7s} {'rows':>6s}  cause")
    for ln in lines:
        succ = "-" if ln["success"] is None else ("yes" if ln["success"] else "no")
        status = ln["status"] + (" *" if ln["partial"] else "")
        print(f"{ln['index']:4d} {status:12s} {ln['steps'] if ln['steps'] is not None else '-':>5} "
              f"{succ:>7s} {_fmt(ln['pos_error_mm'], 1, 1):>7s} {ln['rows']:6d}  "
              f"{ln['cause'] or ''}")
    if any(ln["partial"] for ln in lines):
        print("  * partial: cut short by a safe stop (stopped) or a crash (interrupted)")
    return 0


def cmd_episodes_show(args: argparse.Namespace) -> int:
    import numpy as np

    rec = _load(args.dir)
    if args.episode is None:
        out = {k: rec.meta.get(k) for k in ("robot", "policy", "calibration", "versions",
                                            "summary", "finished", "runner", "safety")}
        out["episodes"] = [_episode_line(e) for e in rec.episodes]
        if args.json:
            print(json.dumps(_json_ready(out), indent=2))
            return 0
        print(f"run {args.dir}")
        print(f"  robot        {out['robot']}")
        pol = out["policy"] or {}
        print(f"  policy       {pol.get('path')} sha256 {str(pol.get('sha256'))[:16]}...")
        cal = out["calibration"] or {}
        print(f"  calibration  {cal.get('path', '-')}")
        print(f"  versions     {out['versions']}")
        if out["summary"]:
            print_summary(out["summary"], "  summary:")
        return 0
    match = [e for e in rec.episodes if e.index == args.episode]
    if not match:
        raise CliError(f"no episode {args.episode} in {str(args.dir)!r} "
                       f"(have {[e.index for e in rec.episodes]})")
    ep = match[0]
    table = ep.table()
    cols = table.to_pydict()
    steps = [i for i, s in enumerate(cols["step_end"]) if s]
    step_rows = [{"step": cols["step"][i], "tick": cols["tick"][i], "d": cols["d"][i],
                  "reward": cols["reward"][i], "success": cols["success"][i],
                  "q": cols["q"][i]} for i in steps]
    phases = {}
    for name in table.column_names:
        if name.startswith("t_"):
            vals = np.array([v for v in cols[name] if v is not None], dtype=float)
            vals = vals[np.isfinite(vals)]
            if len(vals):
                phases[name[2:]] = {"median_ms": float(np.median(vals) * 1e3),
                                    "p99_ms": float(np.percentile(vals, 99) * 1e3)}
    faults = [(cols["tick"][i], f) for i, f in enumerate(cols["fault"]) if f]
    out = {"index": ep.index, "status": ep.status, "partial": ep.partial,
           "meta": ep.meta, "rows": table.num_rows, "steps": step_rows, "phases": phases,
           "faults": [{"tick": t, "fault": f} for t, f in faults]}
    if args.json:
        print(json.dumps(_json_ready(out), indent=2))
        return 0
    print(f"episode {ep.index} of {args.dir}: {ep.status}{' (partial)' if ep.partial else ''}, "
          f"{table.num_rows} ticks")
    if ep.meta.get("cause"):
        print(f"  cause   {ep.meta['cause']}")
    print(f"  target  {np.round(ep.meta.get('target', []), 4).tolist()}")
    if ep.meta.get("detection"):
        print(f"  block   {ep.meta['detection']}")
    print(f"  {'step':>4s} {'tick':>6s} {'d':>8s} {'reward':>8s} {'success':>7s}  q (deg)")
    for r in step_rows:
        q = "-" if r["q"] is None else str(np.round(np.degrees(r["q"]), 1).tolist())
        print(f"  {r['step']:4d} {r['tick']:6d} {_fmt(r['d'], 1, 4):>8s} "
              f"{_fmt(r['reward'], 1, 3):>8s} {'yes' if r['success'] else 'no':>7s}  {q}")
    print("  phases  " + ", ".join(f"{k} {v['median_ms']:.2f}/{v['p99_ms']:.2f} ms"
                                   for k, v in phases.items()) + " (median/p99)")
    print(f"  faults  {len(faults)}" + "".join(f"\n    tick {t}: {f}" for t, f in faults[:20]))
    return 0
