"""Seeing the tool: how well the camera locates the tool through the tool marker on the mock.

Run from the repository root::

    python bench/bench_marker.py [--poses 60] [--seeds 2]

For each built-in arm (arm4, arm7) and each arm as built (``ideal``, and ``worn`` for
``--seeds`` realism seeds: links a millimetre off, joint zeros up to a degree off, so the tool
is where the camera sees it and not where the forward kinematics puts it), the mock world's
camera renders the arm with its marker (:func:`hil.sim.camera.mock_tool_marker`) at

* *reach* poses: the joint solutions of reach targets drawn uniformly over the robot's
  workspace (where episodes end), and
* *turned* poses: each reach pose with every joint turned by up to 45 degrees either way,
  tool above the table (the arm around the workspace with its tool turned every way: the
  marker's back, and the arm's own links, get in the way);

and :class:`calibration.marker.ToolObserver` looks for the tool, given the forward kinematics
of the readings (joints plus the worn arm's zero offsets, as its encoders report them) as the
expected pose. Printed per arm, profile and pose set:

* *seen*: detection rate over all poses; *visible*: the poses where the marker's printed face
  turns towards the camera (normal within 75 degrees of the line of sight) with its corners in
  the image and no link of the arm on the line from the camera to any of its corners (a ray
  test), and the rate among those (misses there: a marker too small, too oblique or too
  ambiguous to trust, each reason counted); *behind links*: facing the camera, in the image,
  but a link in the way of at least one corner, and how many of those were still seen (only
  a marker whose outline stays whole, the ray passing a link's edge, can be);
* observed-vs-true tool position error p50 / p90 / max (mm) and orientation error p50 (deg)
  over the poses seen (against the simulator's true tool pose), and *wrong*: observations
  more than 10 mm off (a pose that should have been no observation);
* the detection's cost (the runner's camera phase), median ms, with the search window.

The camera and the marker's mount are the truth (``--calibrated`` adds arm4 with the shipped
mock calibration: the camera as the wizard calibrated it, the mount as its marker step
measured it). Nothing is asserted.
"""

from __future__ import annotations

import argparse
import math
import time
from typing import Any

import numpy as np

from calibration.marker import ToolMarker, ToolObserver
from calibration.store import load_shipped_calibration
from hil.sim.camera import default_virtual_camera, mock_tool_marker
from policies.ik import solve_ik
from policies.kinematics import fk, rotation_angle_between
from policies.realism import Realism
from policies.robot import RobotModel, load_robot
from policies.targets import sample_blocks, target_pose_for_block
from policies.world import SimWorld

WRONG_MM = 10.0


def reach_poses(model: RobotModel, n: int, rng: np.random.Generator) -> np.ndarray:
    xy, yaw = sample_blocks(model, rng, n)
    targets = target_pose_for_block(model, xy, yaw)
    starts = np.broadcast_to(model.home_q, (n, model.n_joints))
    return solve_ik(model, targets, starts)


def turned_poses(model: RobotModel, reach: np.ndarray, rng: np.random.Generator,
                 turn_deg: float = 45.0) -> np.ndarray:
    """Each reach pose with every joint turned by up to ``turn_deg`` either way (within its
    limits), the tool kept 3 cm above the table: the arm anywhere around the workspace, its
    tool turned every way, its links between the camera and the marker where they may be."""
    out = []
    for q0 in reach:
        while True:
            q = np.clip(q0 + rng.uniform(-1.0, 1.0, q0.shape) * math.radians(turn_deg),
                        model.lower, model.upper)
            if fk(model, q)[2, 3] > model.table_height + 0.03:
                out.append(q)
                break
    return np.array(out)


def visible(marker: ToolMarker, cam: Any, T_base_cam: np.ndarray, T_bt: np.ndarray) -> bool:
    from calibration.camera import project_points

    T = T_bt @ marker.T_tool_marker
    to_cam = T_base_cam[:3, 3] - T[:3, 3]
    if T[:3, 2] @ to_cam / np.linalg.norm(to_cam) < math.cos(math.radians(75.0)):
        return False
    uv = project_points(cam, T_base_cam, marker.corner_points() @ T[:3, :3].T + T[:3, 3])
    return bool(np.isfinite(uv).all() and (uv >= 0).all() and (uv[:, 0] < cam.width).all()
                and (uv[:, 1] < cam.height).all())


def hidden_by_links(world: SimWorld, marker: ToolMarker, T_base_cam: np.ndarray,
                    T_bt: np.ndarray) -> bool:
    """Whether a ray from the camera to any marker corner hits the arm first (the marker
    itself has no collision shape; the arm's links do)."""
    import pybullet as pb

    T = T_bt @ marker.T_tool_marker
    corners = marker.corner_points() @ T[:3, :3].T + T[:3, 3]
    eye = T_base_cam[:3, 3]
    # Stop just short of the corner: the marker sits 1.5 mm off the link's surface.
    ends = [eye + (c - eye) * (1.0 - 0.004 / np.linalg.norm(c - eye)) for c in corners]
    hits = pb.rayTestBatch([eye.tolist()] * 4, [e.tolist() for e in ends],
                           physicsClientId=world.client)
    return any(h[0] == world.robot for h in hits)


def measure(model: RobotModel, realism: Realism | None, qs: np.ndarray,
            observer: ToolObserver) -> dict[str, Any]:
    world = SimWorld(model, realism=realism)
    try:
        cam = default_virtual_camera(world, marker=mock_tool_marker(model))
        world.place_block(3.0, 3.0, 0.0)  # off the table: the block is not what is measured
        zero = np.zeros(model.n_joints) if realism is None else \
            np.asarray(realism.servos.zero_offset, np.float64)
        seen = vis = vis_seen = hid = hid_seen = 0
        pos, rot, cost = [], [], []
        missed: dict[str, int] = {}
        for q in qs:
            world.reset_joints(q)
            img = cam.render()
            T_true = world.tool_transform()
            reading = q + zero  # what the encoders report for the true angles q
            t0 = time.perf_counter()
            obs, why = observer(img, fk(model, reading))
            cost.append(time.perf_counter() - t0)
            v = visible(cam.attached[0].marker, cam.intrinsics, cam.T_base_cam, T_true)
            h = v and hidden_by_links(world, cam.attached[0].marker, cam.T_base_cam, T_true)
            v = v and not h
            vis += v
            hid += h
            if obs is None:
                if v:  # in view and facing the camera, yet no observation: why
                    key = why.split("(")[0].split(":")[0].strip()
                    missed[key] = missed.get(key, 0) + 1
                continue
            seen += 1
            vis_seen += v
            hid_seen += h
            pos.append(float(np.linalg.norm(obs.position - T_true[:3, 3])) * 1e3)
            if obs.orientation_known:
                rot.append(float(np.degrees(rotation_angle_between(obs.T_base_tool[:3, :3],
                                                                   T_true[:3, :3]))))
    finally:
        world.close()
    p = np.array(pos) if pos else np.full(1, np.nan)
    return {"poses": len(qs), "seen": seen, "visible": vis, "visible_seen": vis_seen,
            "hidden": hid, "hidden_seen": hid_seen,
            "p50": float(np.median(p)), "p90": float(np.percentile(p, 90)),
            "max": float(p.max()), "rot_p50": float(np.median(rot)) if rot else math.nan,
            "position_only": seen - len(rot),
            "wrong": int((p > WRONG_MM).sum()) if pos else 0,
            "cost_ms": float(np.median(cost)) * 1e3, "missed": missed}


def line(label: str, r: dict[str, Any]) -> str:
    n, s, v, vs = r["poses"], r["seen"], r["visible"], r["visible_seen"]
    return (f"{label:<24} seen {s:>3}/{n:<3} {100 * s / n:5.1f} %   visible {v:>3}, seen "
            f"{100 * vs / max(v, 1):5.1f} %   behind links {r['hidden']:>2} (seen "
            f"{r['hidden_seen']})   pos p50 {r['p50']:5.2f} p90 {r['p90']:5.2f} max "
            f"{r['max']:6.2f} mm   rot p50 {r['rot_p50']:4.2f} deg   position-only "
            f"{r['position_only']:>2}   wrong {r['wrong']}   detect {r['cost_ms']:4.1f} ms"
            + ("".join(f"\n{'':<26}visible, not seen: {k} x{n}" for k, n in r["missed"].items())))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--poses", type=int, default=60, help="poses per set (default 60)")
    ap.add_argument("--seeds", type=int, default=2, help="worn arms per robot (default 2)")
    ap.add_argument("--robots", default="arm4,arm7")
    ap.add_argument("--calibrated", action="store_true",
                    help="also arm4 through the shipped mock calibration")
    args = ap.parse_args()
    t_start = time.monotonic()
    for name in args.robots.split(","):
        model = load_robot(name)
        rng = np.random.default_rng(12345)
        reach = reach_poses(model, args.poses, rng)
        sets = {"reach": reach, "turned": turned_poses(model, reach, rng)}
        world = SimWorld(model)
        cam = default_virtual_camera(world, marker=None)
        truth = ToolObserver(mock_tool_marker(model), cam.intrinsics, cam.T_base_cam)
        world.close()
        observers = [("true camera", truth)]
        if args.calibrated and name == "arm4":
            cal = load_shipped_calibration("arm4-mock", model)
            c, T = cal.require_camera()
            observers.append(("shipped calibration", ToolObserver(cal.require_marker(), c, T)))
        print(f"== {name}: marker {truth.marker.dictionary} id {truth.marker.id}, "
              f"{truth.marker.size * 1e3:.0f} mm, {args.poses} poses per set")
        arms: list[tuple[str, Realism | None]] = [("ideal", None)]
        arms += [(f"worn {s}", Realism.draw(model, "worn", s)) for s in range(args.seeds)]
        for who, observer in observers:
            for arm, realism in arms:
                if who != "true camera" and arm != "ideal":
                    continue
                for set_name, qs in sets.items():
                    r = measure(model, realism, qs, observer)
                    label = f"{arm} {set_name}" + ("" if who == "true camera" else f" ({who})")
                    print(line(label, r), flush=True)
    print(f"({time.monotonic() - t_start:.0f} s)")


if __name__ == "__main__":
    main()
