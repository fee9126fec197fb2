"""``fkdrl robots list|check`` and ``fkdrl fk``: robot models and forward kinematics."""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np

from hil.cli import (
    CliError,
    ProgressBar,
    float_list,
    floats,
    integer,
    progress_wanted,
    robot_arg,
)
from policies.kinematics import fk, in_limits, pose_from_transform
from policies.robot import RobotModel, Workspace, builtin_robots, load_robot


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    robots = sub.add_parser("robots", help="list robot models, check workspace reachability",
                            description="Robot models shipped with fkdrl (or your own YAML).")
    rsub = robots.add_subparsers(dest="robots_command", metavar="ACTION", required=True)
    ls = rsub.add_parser("list", help="list the built-in robots")
    ls.add_argument("--json", action="store_true", help="print JSON instead of a table")
    ls.set_defaults(func=cmd_list)
    chk = rsub.add_parser(
        "check", help="print the arm's table, tool point, ranges and collision geometry, and "
                      "which part of a workspace it reaches",
        description="Print the table plane, the tool point, the joint ranges and the collision "
                    "capsules (and where the robot file says each comes from), then solve IK for "
                    "the target pose of a block at each point of a grid over the workspace "
                    "(within joint limits, no link below the table) and print a map.")
    chk.add_argument("robot", type=robot_arg, help="built-in robot name or path to a robot YAML")
    chk.add_argument("--workspace", type=floats(4), metavar="X0,Y0,X1,Y1",
                     help="rectangle to check instead of the robot's own (metres, base frame)")
    chk.add_argument("--grid", type=integer(2, 101), default=11,
                     help="grid points per side, 2..101")
    chk.add_argument("--json", action="store_true", help="print JSON")
    chk.set_defaults(func=cmd_check)

    fkp = sub.add_parser("fk", help="forward kinematics of a joint configuration",
                         description="Print T_base_ee and the pose vector "
                                     "(x, y, z [m], heading, pitch, roll [rad]).")
    fkp.add_argument("--robot", type=robot_arg, required=True,
                     help="built-in robot name or path to a robot YAML")
    fkp.add_argument("--q", type=float_list, required=True, metavar="Q1,Q2,...",
                     help="joint angles in radians, joint order of the robot file")
    fkp.add_argument("--degrees", action="store_true", help="--q is in degrees")
    fkp.add_argument("--json", action="store_true", help="print JSON")
    fkp.set_defaults(func=cmd_fk)


def cmd_list(args: argparse.Namespace) -> int:
    rows: list[dict[str, Any]] = []
    for name in builtin_robots():
        m = load_robot(name)
        rows.append({"name": name, "joints": m.n_joints, "description": m.description,
                     "workspace": {"x": m.workspace.x, "y": m.workspace.y},
                     "servos": f"{m.servos[0].family}/{m.servos[0].model}"})
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'name':<8} {'joints':>6}  {'servos':<20} workspace x, y (m)       description")
    for r in rows:
        ws = r["workspace"]
        print(f"{r['name']:<8} {r['joints']:>6}  {r['servos']:<20} "
              f"[{ws['x'][0]:.2f},{ws['x'][1]:.2f}] x [{ws['y'][0]:.2f},{ws['y'][1]:.2f}]  "
              f"{r['description']}")
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    from policies.ik import check_workspace

    model: RobotModel = args.robot
    ws = model.workspace
    if args.workspace is not None:
        x0, y0, x1, y1 = args.workspace
        ws = Workspace((min(x0, x1), max(x0, x1)), (min(y0, y1), max(y0, y1)))
    geo = geometry_report(model)
    if not args.json:
        print_geometry(geo)
    with ProgressBar(f"solving IK on {args.grid}x{args.grid} points", total=1.0,
                     enabled=progress_wanted(args)) as bar:
        rep = check_workspace(model, ws, grid=args.grid,
                              progress=lambda done, total: bar.update(done / total,
                                                                      f"start {done}/{total}"))
    if args.json:
        print(json.dumps({
            "robot": model.name, **geo, "workspace": {"x": ws.x, "y": ws.y},
            "fraction_reachable": rep.fraction, "xs": rep.xs.tolist(), "ys": rep.ys.tolist(),
            "reachable": rep.reachable.tolist(),
            "position_error_m": rep.position_error.tolist(),
        }, indent=2))
        return 0
    print(f"{model.name}: workspace x [{ws.x[0]:.3f}, {ws.x[1]:.3f}] m, "
          f"y [{ws.y[0]:.3f}, {ws.y[1]:.3f}] m, target rule '{model.target.rule}'")
    print(f"reachable: {rep.fraction * 100:.1f}% of {rep.reachable.size} grid points "
          "(# reachable, . not); rows are y, columns are x")
    for j in range(len(rep.ys) - 1, -1, -1):
        line = "".join("#" if rep.reachable[i, j] else "." for i in range(len(rep.xs)))
        print(f"  y={rep.ys[j]:+.3f}  {line}")
    print(f"           x={rep.xs[0]:.3f} .. {rep.xs[-1]:.3f}")
    if not rep.reachable.all():
        worst = float(np.max(rep.position_error[~rep.reachable]))
        print(f"unreachable points miss by up to {worst * 1000:.1f} mm")
    return 0


def geometry_report(model: RobotModel) -> dict[str, Any]:
    """What the safety filter and the task take from the robot file: the table plane, the
    tool point, the joint ranges and the collision capsules, each with its source."""
    from policies.collision import CollisionModel

    stated = dict(model.sources)

    def source(*sections: str, default: str) -> str:
        return next((stated[s] for s in sections if s in stated), default)

    col = CollisionModel(model)
    capsules = [{"name": c.name, "link": "base" if c.frame == 0 else model.joint_names[c.frame - 1],
                 "length_m": float(np.linalg.norm(np.subtract(c.b, c.a))), "radius_m": c.radius}
                for c in col.capsules]
    return {
        "table_height_m": model.table_height,
        "table_source": source("table_height", default="stated in the robot file (no source given)"),
        "tool_point": {"name": model.tool_point.name, "offset_m": list(model.tool_point.offset),
                       "tip_height_m": model.target.tip_height,
                       "source": source("tool_point", "tool", default="the robot file's tool frame")},
        "joints": [{"name": j.name, "lower_rad": j.lower, "upper_rad": j.upper}
                   for j in model.joints],
        "joints_source": source("joints", default="stated in the robot file (no source given)"),
        "collision": {"capsules": capsules, "checked_pairs": len(col.pairs),
                      "always_touching_pairs": [f"{col.capsule_label(a)} / {col.capsule_label(b)}"
                                                for a, b in col.excluded],
                      "source": source("collision", default=(
                          "the robot file's collision: list" if model.collision else
                          "derived from geometry (link radius and finger, policies/collision.py)"))},
        "sources": dict(model.sources),
    }


def print_geometry(geo: dict[str, Any]) -> None:
    print(f"table plane: z = {geo['table_height_m'] * 1000:.1f} mm in the base frame "
          f"({geo['table_source']})")
    tp = geo["tool_point"]
    off = ", ".join(f"{v * 1000:.1f}" for v in tp["offset_m"])
    print(f"tool point: {tp['name']} (offset [{off}] mm in the tool frame; "
          f"{tp['tip_height_m'] * 1000:.1f} mm above the table at a target) ({tp['source']})")
    print(f"joint ranges ({geo['joints_source']}):")
    for j in geo["joints"]:
        print(f"  {j['name']:16s} [{np.degrees(j['lower_rad']):+7.1f}, "
              f"{np.degrees(j['upper_rad']):+7.1f}] deg")
    c = geo["collision"]
    print(f"collision geometry: {len(c['capsules'])} capsules ({c['source']}); "
          f"{c['checked_pairs']} pairs checked against each other, every moving one against "
          "the table")
    for cap in c["capsules"]:
        print(f"  {cap['name']!r:36s} on {cap['link']:14s} length {cap['length_m'] * 1000:5.1f} mm, "
              f"radius {cap['radius_m'] * 1000:4.1f} mm")
    if c["always_touching_pairs"]:
        print(f"  not checked (touching in every pose: parts on one servo): "
              f"{len(c['always_touching_pairs'])} pairs")
    shown = {"table_height", "tool_point", "tool", "joints", "collision"}
    for section, text in geo["sources"].items():
        if section not in shown:
            print(f"source of {section}: {text}")


def cmd_fk(args: argparse.Namespace) -> int:
    model: RobotModel = args.robot
    q = np.array(args.q, dtype=np.float64)
    if args.degrees:
        q = np.radians(q)
    if q.shape != (model.n_joints,):
        raise CliError(f"--q has {q.size} values; robot {model.name!r} has {model.n_joints} joints "
                       f"({', '.join(model.joint_names)})")
    T = fk(model, q)
    pose = pose_from_transform(T)
    within = bool(in_limits(model, q))
    if args.json:
        print(json.dumps({"robot": model.name, "q_rad": q.tolist(), "within_limits": within,
                          "T_base_ee": T.round(12).tolist(),
                          "pose": dict(zip(("x", "y", "z", "heading", "pitch", "roll"),
                                           pose.round(12).tolist(), strict=True))}, indent=2))
        return 0
    np.set_printoptions(precision=6, suppress=True)
    print(f"robot {model.name}, q = {q} rad{'' if within else '  (OUTSIDE joint limits)'}")
    print("T_base_ee =")
    print(T)
    print("pose: x={:.4f} y={:.4f} z={:.4f} m  heading={:.4f} pitch={:.4f} roll={:.4f} rad".format(*pose))
    return 0
