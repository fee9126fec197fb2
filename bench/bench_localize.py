"""Block localization on the mock world's camera: accuracy against the simulator's truth and the
cost per 640x480 frame on one core.

    python bench/bench_localize.py [--robot arm4] [--placements 60] [--seed 7] [--follow 5]

``--placements`` random blocks over the workspace (:func:`policies.targets.sample_blocks`),
rendered by the mock world's virtual camera (640x480, lens distortion): the first half with
the arm turned away from the table, the second with the arm at home, where it may hide part
of a block (a detection then refuses rather than guesses). Each frame is located with the
shipped calibration (:func:`calibration.localize.locate_block`, one OpenCV thread). Printed:
blocks found, position error (mm) and yaw error (deg, modulo a quarter turn) of those found,
and the cost per frame, CPU time of the locating thread and wall time, with the load average.

With ``--follow N`` (default 5), each placement is then seen in ``N`` more frames, each with
its own sensor noise (Gaussian, ``--noise`` grey levels), as a camera watching a block that
sits still: every frame located whole (:func:`calibration.localize.locate_block`) and by a
:class:`calibration.localize.BlockLocator` following the block, in one pass, so that both
costs are measured under the same load. Printed for each: blocks found and their errors as
above, the cost per frame, and for the follower how its frames were located and how far its
answers are from the whole image's. Nothing is asserted; the cost depends on the machine and
its load.
"""

from __future__ import annotations

import argparse
import os
import time

import cv2
import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="arm4")
    ap.add_argument("--placements", type=int, default=60)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--follow", type=int, default=5,
                    help="noisy frames per placement, located whole and followed (0: none)")
    ap.add_argument("--noise", type=float, default=2.0, help="their noise, grey levels")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    from calibration.localize import BlockLocator, locate_block
    from calibration.store import load_calibration
    from hil.sim.camera import default_virtual_camera
    from policies.assets import shipped_calibration_for
    from policies.robot import load_robot
    from policies.targets import fold_quarter_turn, sample_blocks
    from policies.world import SimWorld

    model = load_robot(args.robot)
    cal_path = shipped_calibration_for(model.name)
    if cal_path is None:
        raise SystemExit(f"no shipped calibration for {model.name}")
    cal = load_calibration(cal_path, model)
    xy, yaw = sample_blocks(model, np.random.default_rng(args.seed), args.placements)
    away = np.array([2.5, 0.5] + [0.0] * (model.n_joints - 2))
    frames = []
    with SimWorld(model) as world:
        cam = default_virtual_camera(world)
        for k in range(args.placements):
            world.place_block(float(xy[k, 0]), float(xy[k, 1]), float(yaw[k]))
            world.reset_joints(away if k < args.placements // 2 else model.home_q)
            frames.append(cam.render())
        cam.close()
    pos, rot, cpu, wall = [], [], [], []
    for k, image in enumerate(frames):
        t, c = time.perf_counter(), time.thread_time()
        det = locate_block(image, cal, model)
        cpu.append(time.thread_time() - c)
        wall.append(time.perf_counter() - t)
        if det.found:
            pos.append(float(np.linalg.norm(det.xy - xy[k])))
            rot.append(abs(float(fold_quarter_turn(det.yaw - yaw[k]))))
    print(summary(model.name, len(frames), pos, rot))
    print(f"cost per {frames[0].shape[1]}x{frames[0].shape[0]} frame, one OpenCV thread: CPU "
          f"median {np.median(cpu) * 1e3:.2f} ms, p90 {np.percentile(cpu, 90) * 1e3:.2f} ms; "
          f"wall median {np.median(wall) * 1e3:.2f} ms (load average {os.getloadavg()[0]:.1f})")
    if args.follow <= 0:
        return
    rng = np.random.default_rng(args.seed + 1)
    follower = BlockLocator(cal, model)
    kinds: dict[str, dict[str, list[float]]] = {
        k: {"pos": [], "rot": [], "cpu": []} for k in ("whole", "followed")}
    dev = []
    load0 = os.getloadavg()[0]
    for k, image in enumerate(frames):
        for _ in range(args.follow):
            frame = np.clip(image + rng.normal(0.0, args.noise, image.shape), 0, 255
                            ).astype(np.uint8)
            dets = {}
            for kind, locate in (("whole", lambda f: locate_block(f, cal, model)),
                                 ("followed", follower)):
                c = time.thread_time()
                det = dets[kind] = locate(frame)
                kinds[kind]["cpu"].append(time.thread_time() - c)
                if det.found:
                    kinds[kind]["pos"].append(float(np.linalg.norm(det.xy - xy[k])))
                    kinds[kind]["rot"].append(abs(float(fold_quarter_turn(det.yaw - yaw[k]))))
            if dets["whole"].found and dets["followed"].found:
                dev.append(float(np.linalg.norm(dets["whole"].xy - dets["followed"].xy)))
    n = len(frames) * args.follow
    print(f"{args.follow} noisy frames per placement ({args.noise:g} grey levels), each "
          f"located whole and followed (load average {load0:.1f} -> {os.getloadavg()[0]:.1f}):")
    for kind, got in kinds.items():
        cpu_ms = np.array(got["cpu"]) * 1e3
        print(f"  {kind:8s} {summary(model.name, n, got['pos'], got['rot'])}; CPU median "
              f"{np.median(cpu_ms):.2f} ms, p90 {np.percentile(cpu_ms, 90):.2f} ms")
    d = np.array(dev) * 1e3
    print(f"  followed: {follower.stats}; its position minus the whole image's, where both "
          f"found: median {np.median(d):.3f} mm, max {d.max():.3f} mm")


def summary(name: str, frames: int, pos: list[float], rot: list[float]) -> str:
    p, r = np.array(pos) * 1e3, np.degrees(rot)
    return (f"{name}: {len(pos)} of {frames} blocks found; position error mean "
            f"{p.mean():.2f} mm, max {p.max():.2f} mm; yaw error median {np.median(r):.2f} deg, "
            f"max {r.max():.2f} deg")


if __name__ == "__main__":
    main()
