"""``fkdrl policies list``: the policies and calibrations shipped with fkdrl, with the
evaluation figures of each policy (its ``NAME.eval.json``), and the names to pass:
``--policy shipped:arm4``, ``--calibration shipped:arm4``."""

from __future__ import annotations

import argparse
import json
from typing import Any

from policies.assets import Shipped, shipped_calibrations, shipped_policies


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    pol = sub.add_parser("policies", help="list the shipped policies and calibrations",
                         description="What is shipped with fkdrl, by the name every --policy "
                                     "and --calibration takes (shipped:NAME), with each "
                                     "policy's evaluation figures.")
    psub = pol.add_subparsers(dest="policies_command", metavar="ACTION", required=True)
    ls = psub.add_parser("list", help="shipped policies (with their eval figures) and "
                                      "calibrations")
    ls.add_argument("--json", action="store_true", help="print JSON instead of a table")
    ls.set_defaults(func=cmd_list)


def _evals(p: Shipped) -> list[dict[str, Any]]:
    """One row per evaluation in the sidecar: env, episodes, success, median errors."""
    rows = []
    for e in p.info.get("evals", []):
        r = e.get("result") if isinstance(e, dict) else None
        if not isinstance(r, dict):
            continue
        env = str(r.get("env", "?"))
        if env == "pybullet":
            env += " (block solid)" if r.get("block_collision") else " (block a marker)"
        rows.append({"env": env, "episodes": r.get("episodes"),
                     "success_rate": r.get("success_rate"),
                     "pos_error_mm_p50": (r.get("pos_error_mm") or {}).get("p50"),
                     "rot_error_deg_p50": (r.get("rot_error_deg") or {}).get("p50"),
                     "algorithm": r.get("algorithm"), "command": e.get("command")})
    return rows


def _num(v: Any, fmt: str) -> str:
    return format(v, fmt) if isinstance(v, int | float) else "-"


def cmd_list(args: argparse.Namespace) -> int:
    policies: list[dict[str, Any]] = [{"name": p.name, "robot": p.robot, "path": str(p.path),
                 "train": p.info.get("train"), "evals": _evals(p)} for p in shipped_policies()]
    calibrations: list[dict[str, Any]] = [{"name": c.name, "robot": c.robot, "path": str(c.path),
                     "created": c.info.get("created"), "steps": c.info.get("steps")}
                    for c in shipped_calibrations()]
    if args.json:
        print(json.dumps({"policies": policies, "calibrations": calibrations}, indent=2))
        return 0
    print("shipped policies (--policy shipped:NAME):")
    print(f"  {'name':<10} {'robot':<6} {'algorithm':<9} {'eval env':<26} {'episodes':>8} "
          f"{'success':>7} {'pos p50':>9} {'rot p50':>8}")
    for p in policies:
        rows = p["evals"] or [{}]
        algo = next((r["algorithm"] for r in rows if r.get("algorithm")), "-")
        for i, r in enumerate(rows):
            head = (f"{p['name']:<10} {p['robot'] or '-':<6} {algo:<9}" if i == 0
                    else " " * 27)
            success = r.get("success_rate")
            print(f"  {head} {r.get('env', 'no eval figures'):<26} "
                  f"{_num(r.get('episodes'), 'd'):>8} "
                  f"{_num(None if success is None else success * 100, '.1f'):>6}% "
                  f"{_num(r.get('pos_error_mm_p50'), '.2f'):>6} mm "
                  f"{_num(r.get('rot_error_deg_p50'), '.2f'):>5} deg")
        if p["train"]:
            print(f"  {'':<10} trained by: {p['train']}")
    print("shipped calibrations (--calibration shipped:NAME or shipped:ROBOT):")
    for c in calibrations:
        steps = ", ".join(f"{k} {v}" for k, v in (c["steps"] or {}).items())
        print(f"  {c['name']:<10} {c['robot'] or '-':<6} made {c['created'] or '-'}; {steps}")
    if not policies and not calibrations:
        print("  (nothing is shipped with this installation)")
    return 0
