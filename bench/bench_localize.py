"""Block localization on the mock world's camera: accuracy against the simulator's truth and the
cost per 640x480 frame on one core.

    python bench/bench_localize.py [--robot arm4] [--placements 60] [--seed 7]

``--placements`` random blocks over the workspace (:func:`policies.targets.sample_blocks`),
rendered by the mock world's virtual camera (640x480, lens distortion): the first half with
the arm turned away from the table, the second with the arm at home, where it may hide part
of a block (a detection then refuses rather than guesses). Each frame is located with the
shipped calibration (:func:`calibration.localize.locate_block`, one OpenCV thread). Printed:
blocks found, position error (mm) and yaw error (deg, modulo a quarter turn) of those found,
and the cost per frame, CPU time of the locating thread and wall time, with the load average.
Nothing is asserted; the cost depends on the machine and its load.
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
    args = ap.parse_args()
    cv2.setNumThreads(1)
    from calibration.localize import locate_block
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
    p, r = np.array(pos) * 1e3, np.degrees(rot)
    print(f"{model.name}: {len(pos)} of {len(frames)} blocks found; position error mean "
          f"{p.mean():.2f} mm, max {p.max():.2f} mm; yaw error median {np.median(r):.2f} deg, "
          f"max {r.max():.2f} deg")
    print(f"cost per {frames[0].shape[1]}x{frames[0].shape[0]} frame, one OpenCV thread: CPU "
          f"median {np.median(cpu) * 1e3:.2f} ms, p90 {np.percentile(cpu, 90) * 1e3:.2f} ms; "
          f"wall median {np.median(wall) * 1e3:.2f} ms (load average {os.getloadavg()[0]:.1f})")


if __name__ == "__main__":
    main()
