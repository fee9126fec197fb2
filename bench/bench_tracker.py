"""The camera as a sensor at camera rate: what locating the block and the tool marker costs
per frame, and what a tracker observing every frame of a 30 fps camera costs the control loop.

    python bench/bench_tracker.py [--robot arm4] [--frames 12] [--seconds 20]

1. Frames: the mock arm at reach poses over random block placements, the tool marker on its
   tool, rendered by the mock world's virtual camera (640x480, lens distortion).
2. Per frame, on one core (OpenCV and BLAS limited to one thread): the block located
   (:func:`calibration.localize.locate_block`, with the shipped calibration's camera) and the
   tool marker (:class:`calibration.marker.ToolObserver`, searching near the frame's own
   forward-kinematics pose, as the runner's tracker does near the newest reading); medians
   and p90 over every frame, repeated ``--repeats`` times. The machine's load average is
   printed beside them.
3. The loop: the policy runner at 100 Hz on the mock robot in real time (shipped policy,
   reach episodes one after the other), ``--seconds`` long, alone and then with a
   :class:`hil.tracker.ToolTracker` on a free-running 30 fps camera that cycles through the
   rendered frames (each observed with its own pose, so every frame is a full detection), in
   this process as on the robot computer. Jitter p50/p99, overruns, frames tracked per second.

Nothing is asserted: the figures depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import logging
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np


def render_frames(model: Any, count: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    from hil.sim.camera import default_virtual_camera, mock_tool_marker, tool_marker_in
    from policies.ik import solve_ik
    from policies.targets import sample_blocks, target_pose_for_block
    from policies.world import SimWorld

    rng = np.random.default_rng(seed)
    world = SimWorld(model)
    cam = default_virtual_camera(world)
    cam.attached.append(tool_marker_in(world, mock_tool_marker(model)))
    out = []
    try:
        xy, yaw = sample_blocks(model, rng, count)
        goals = target_pose_for_block(model, xy, yaw)
        qs = solve_ik(model, goals, np.broadcast_to(model.home_q, (count, model.n_joints)))
        for k in range(count):
            world.place_block(float(xy[k, 0]) + 0.02, float(xy[k, 1]), float(yaw[k]))
            world.reset_joints(qs[k])
            out.append((cam.render(), qs[k].copy()))
    finally:
        world.close()
    return out


def locate_costs(model: Any, frames: list[tuple[np.ndarray, np.ndarray]], cal: Any,
                 repeats: int) -> dict[str, list[float]]:
    from calibration.localize import locate_block
    from calibration.marker import ToolObserver
    from policies.kinematics import fk

    observer = ToolObserver(cal.require_marker(), cal.camera, cal.T_base_cam)
    costs: dict[str, list[float]] = {"block": [], "marker": [], "both": []}
    seen = found = 0
    for _ in range(repeats):
        for image, q in frames:
            t0 = time.perf_counter()
            det = locate_block(image, cal, model)
            t1 = time.perf_counter()
            obs, _ = observer(image, fk(model, q))
            t2 = time.perf_counter()
            costs["block"].append(t1 - t0)
            costs["marker"].append(t2 - t1)
            costs["both"].append(t2 - t0)
            found += int(det.found)
            seen += int(obs is not None)
    costs["found"] = [found / (repeats * len(frames))]
    costs["seen"] = [seen / (repeats * len(frames))]
    return costs


def loop_run(model: Any, policy: Any, seconds: float, frames: list[tuple[np.ndarray, np.ndarray]]
             | None, cal: Any) -> dict[str, float]:
    from calibration.marker import ToolObserver
    from hil.bus import BusConfig, open_bus
    from hil.camera import CallableSource, ThreadedCamera
    from hil.mock import MockRobot
    from hil.recorder import RunRecorder
    from hil.runner import PolicyRunner, RunnerConfig
    from hil.tracker import ToolTracker
    from policies.kinematics import fk
    from policies.targets import sample_blocks, target_pose_for_block

    baud = 1_000_000
    mock = MockRobot(model, "feetech", realtime=True, timing=True, baud=baud, seed=1)
    bus = open_bus(mock.url, "feetech", model, config=BusConfig(baudrate=baud))
    camera = tracker = None
    if frames is not None:
        index = {"k": 0}
        current: dict[str, np.ndarray] = {}

        def read() -> np.ndarray:
            image, q = frames[index["k"] % len(frames)]
            index["k"] += 1
            current["q"] = q
            return image

        camera = ThreadedCamera(CallableSource(read), fps=30.0, name="bench camera").start()
        observer = ToolObserver(cal.require_marker(), cal.camera, cal.T_base_cam)
        tracker = ToolTracker(camera, observer, lambda: fk(model, current["q"])).start()
    rng = np.random.default_rng(2)
    try:
        with tempfile.TemporaryDirectory(prefix="bench-tracker-") as tmp:
            rec = RunRecorder(Path(tmp) / "run", model.n_joints, {"bench": True})
            runner = PolicyRunner(bus, model, policy, config=RunnerConfig(rate_hz=100.0),
                                  recorder=rec)
            runner.connect()
            runner.enable()
            t0 = time.monotonic()
            frames0 = tracker.frames if tracker else 0
            i = 0
            while time.monotonic() - t0 < seconds:
                xy, yaw = sample_blocks(model, rng)
                runner.run_episode(i, target_pose_for_block(model, xy, yaw))
                runner.go_home()
                i += 1
            elapsed = time.monotonic() - t0
            stats = runner.loop_stats()
            tracked = ((tracker.frames - frames0) / elapsed) if tracker else 0.0
            locate = tracker.median_ms() if tracker else float("nan")
    finally:
        if tracker is not None:
            tracker.stop()
        if camera is not None:
            camera.stop()
        bus.close()
        mock.close()
    return {"achieved_hz": stats["achieved_hz"], "p50_ms": stats["jitter_p50_s"] * 1e3,
            "p99_ms": stats["jitter_p99_s"] * 1e3, "overruns": float(stats["overruns"]),
            "ticks": float(stats["ticks"]), "tracked_fps": tracked, "locate_ms": locate}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="arm4")
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    cv2.setNumThreads(1)
    from calibration.store import load_calibration
    from policies.assets import shipped_calibration_for
    from policies.onnx_policy import OnnxPolicy, shipped_policy_path
    from policies.robot import load_robot

    model = load_robot(args.robot)
    cal_path = shipped_calibration_for(model.name)
    if cal_path is None:
        raise SystemExit(f"no shipped calibration for {model.name}")
    cal = load_calibration(cal_path, model)
    frames = render_frames(model, args.frames, seed=3)
    h, w = frames[0][0].shape[:2]
    load = os.getloadavg()[0]
    costs = locate_costs(model, frames, cal, args.repeats)
    print(f"{model.name}: {len(frames)} frames {w}x{h}, {args.repeats} passes, one OpenCV "
          f"thread, load average {load:.1f} (block found {costs['found'][0]:.0%}, marker seen "
          f"{costs['seen'][0]:.0%})")
    for k in ("block", "marker", "both"):
        v = np.array(costs[k]) * 1e3
        print(f"  locate {k:6s} median {np.median(v):6.2f} ms  p90 {np.percentile(v, 90):6.2f} ms"
              f"  max {v.max():6.2f} ms")
    policy = OnnxPolicy.load(shipped_policy_path(model.name), model)
    print(f"loop at 100 Hz for {args.seconds:g} s (load average {os.getloadavg()[0]:.1f}):")
    for label, fr in (("no camera", None), ("tracker on every 30 fps frame", frames)):
        r = loop_run(model, policy, args.seconds, fr, cal)
        extra = (f", {r['tracked_fps']:.1f} frames/s tracked, locate median "
                 f"{r['locate_ms']:.2f} ms" if fr is not None else "")
        print(f"  {label:30s} achieved {r['achieved_hz']:6.1f} Hz, jitter p50 {r['p50_ms']:.3f} "
              f"ms p99 {r['p99_ms']:.3f} ms, overruns {r['overruns']:.0f} of {r['ticks']:.0f}"
              + extra)


if __name__ == "__main__":
    main()
