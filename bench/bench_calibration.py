"""Calibration and localization timings in the mock world.

Run from the repository root::

    python bench/bench_calibration.py [--repeats 5]

Figures are medians over ``--repeats`` runs, wall clock, on the mock world's camera
(640 x 480, 2x supersampled): rendering one frame (CPU renderer), finding the block in it
(``locate_block``, what the runner does per frame it uses), detecting a chessboard and a
ChArUco board, and one intrinsics calibration from 12 views. Nothing is asserted; the
numbers depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np

from calibration.boards import default_intrinsics_board, default_table_board
from calibration.intrinsics import calibrate_intrinsics, detect_board
from calibration.localize import locate_block
from calibration.store import load_shipped_calibration
from hil.sim.camera import SimBoard, default_virtual_camera, random_board_poses, table_board_pose
from policies.robot import load_robot
from policies.world import SimWorld


def median_s(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    model = load_robot("arm4")
    cal = load_shipped_calibration("arm4-mock", model)
    with SimWorld(model) as world:
        world.reset_joints([2.5, 0.5, 0.0, 0.0])
        cam = default_virtual_camera(world)
        world.place_block(0.17, 0.02, 0.3)
        img = cam.render()
        rows = [("render 640x480 (tiny renderer, 2x)", median_s(cam.render, args.repeats)),
                ("locate_block", median_s(lambda: locate_block(img, cal, model), args.repeats))]
        chess = default_intrinsics_board()
        sb = SimBoard(world, chess, np.eye(4))
        poses = random_board_poses(cam.intrinsics, cam.T_base_cam, chess, 12,
                                   np.random.default_rng(0))
        images = []
        for T in poses:
            sb.set_pose(T)
            images.append(cam.render())
        sb.hide()
        rows.append(("detect chessboard 9x6", median_s(lambda: detect_board(images[0], chess),
                                                       args.repeats)))
        views = [v for v in (detect_board(im, chess, str(i)) for i, im in enumerate(images)) if v]
        rows.append((f"calibrate intrinsics ({len(views)} views)",
                     median_s(lambda: calibrate_intrinsics(views, chess), args.repeats)))
        charuco = default_table_board()
        SimBoard(world, charuco, table_board_pose(0.065, 0.075))
        table = cam.render()
        rows.append(("detect ChArUco 7x5", median_s(lambda: detect_board(table, charuco),
                                                    args.repeats)))
    width = max(len(n) for n, _ in rows)
    for name, s in rows:
        print(f"{name:<{width}}  {s * 1000:8.1f} ms")


if __name__ == "__main__":
    main()
