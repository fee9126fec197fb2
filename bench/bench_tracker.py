"""The camera as a sensor at camera rate: what locating the block and the tool marker costs
per frame, stage by stage, and what a tracker observing every frame of a 30 fps camera costs
the control loop.

    python bench/bench_tracker.py [--robot arm4] [--frames 12] [--hold 10] [--seconds 20]

1. Frames: the mock arm at reach poses over random block placements, the tool marker on its
   tool, rendered by the mock world's virtual camera (640x480, lens distortion); each scene
   held for ``--hold`` frames, every frame with its own sensor noise (``--noise`` grey levels),
   as a camera watching a block that sits still while the arm works.
2. Per frame, on one core (OpenCV limited to one thread), in one pass over the same frames so
   that the machine's load is the same for both: the block located in the whole image
   (:func:`calibration.localize.locate_block`, every frame on its own) and followed from frame
   to frame (:class:`calibration.localize.BlockLocator`), and the tool marker
   (:class:`calibration.marker.ToolObserver`, searching near the frame's own
   forward-kinematics pose, as the runner's tracker does near the newest reading). CPU time
   of this thread, median and p90 over every frame, repeated ``--repeats`` times; how far the
   followed block is from the whole image's (mm, deg); then where the time goes: CPU per
   frame in each stage of each (mean over the frames, the stages timed where the code calls
   them; indented stages are inside the one above). The machine's load average is printed
   beside them.
3. The loop (``--seconds`` above 0): the policy runner at 100 Hz on the mock robot in real
   time (shipped policy, reach episodes one after the other), alone and then with a
   :class:`hil.tracker.ToolTracker` locating block and marker on a free-running 30 fps camera
   that plays the held frames, in this process as on the robot computer. Jitter p50/p99,
   overruns, frames located per second and skipped.

Nothing is asserted: the figures depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import logging
import math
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


def held_frames(frames: list[tuple[np.ndarray, np.ndarray]], hold: int, noise: float,
                seed: int = 5) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each frame ``hold`` times, each time with its own Gaussian noise of ``noise`` grey
    levels."""
    rng = np.random.default_rng(seed)
    out = []
    for image, q in frames:
        for _ in range(max(1, hold)):
            noisy = image if noise <= 0 else \
                np.clip(image + rng.normal(0.0, noise, image.shape), 0, 255).astype(np.uint8)
            out.append((noisy, q))
    return out


BLOCK_STAGES = (
    ("colour mask (HSV, threshold, open/close)", "calibration.localize", "_colour_mask", 0),
    ("colour outside the window (every 4th px)", "calibration.localize",
     "BlockLocator._colour_outside", 0),
    ("regions (connected components)", "calibration.localize", "_regions", 0),
    ("block-sized regions", "calibration.localize", "_block_sized", 0),
    ("region patch, top face split", "calibration.localize", "_Fitter.__init__", 0),
    ("pose fit", "calibration.localize", "_fit_pose", 0),
    ("yaw over a quarter turn (3 deg grid)", "calibration.localize", "_Fitter.best_yaw:coarse",
     1),
    ("yaw +-2 deg (0.5 deg grid), all passes", "calibration.localize", "_Fitter.best_yaw:0.5",
     1),
    ("centroid shift, all passes", "calibration.localize", "_Fitter.centroid", 1),
    ("yaw +-0.6 deg (0.1 deg grid)", "calibration.localize", "_Fitter.best_yaw:0.1", 1),
    ("yaw from the top face's edges", "calibration.localize", "_Fitter.yaw_from_top_edges", 1),
)
MARKER_STAGES = (
    ("predicted corners (window)", "calibration.marker", "predicted_corners", 0),
    ("detect in the window (grey, ArUco)", "calibration.marker", "MarkerDetector.detect", 0),
    ("corners from the edges", "calibration.marker", "refine_corners", 1),
    ("pose (IPPE, LM), plausibility", "calibration.marker", "ToolObserver.from_corners", 0),
)


class StageClock:
    """CPU seconds (this thread) spent in named functions while it is open: each is replaced
    by a timing wrapper (``best_yaw:<grid>`` splits ``_Fitter.best_yaw`` by its grid: the
    quarter turn, or the step in degrees), put back by :meth:`close`."""

    def __init__(self, stages: tuple[tuple[str, str, str, int], ...]) -> None:
        import importlib

        self.totals: dict[str, float] = {}
        self._undo: list[tuple[Any, str, Any]] = []
        for _, module, path, _ in stages:
            owner: Any = importlib.import_module(module)
            *classes, attr = path.split(":")[0].split(".")
            for c in classes:
                owner = getattr(owner, c)
            if any(o is owner and a == attr for o, a, _ in self._undo):
                continue
            original = getattr(owner, attr)
            self._undo.append((owner, attr, original))
            setattr(owner, attr, self._wrap(path.split(":")[0], original))

    def _wrap(self, path: str, fn: Any) -> Any:
        totals = self.totals

        def timed(*args: Any, **kw: Any) -> Any:
            key = path
            if path.endswith("best_yaw"):
                key += ":" + ("coarse" if args[2] is None else f"{kw.get('step_deg')}")
            c0 = time.thread_time()
            try:
                return fn(*args, **kw)
            finally:
                totals[key] = totals.get(key, 0.0) + time.thread_time() - c0
        return timed

    def close(self) -> None:
        for owner, attr, original in reversed(self._undo):
            setattr(owner, attr, original)


def locate_costs(model: Any, frames: list[tuple[np.ndarray, np.ndarray]], cal: Any,
                 repeats: int) -> dict[str, Any]:
    """CPU seconds per frame of the block (whole image, followed) and of the marker, in one
    pass over ``frames`` ``repeats`` times; the followed block's deviation from the whole
    image's; and the stages' CPU per frame (a second pass, timed stage by stage)."""
    from calibration.localize import BlockLocator, locate_block
    from calibration.marker import ToolObserver
    from policies.kinematics import fk
    from policies.targets import fold_quarter_turn

    observer = ToolObserver(cal.require_marker(), cal.camera, cal.T_base_cam)
    costs: dict[str, Any] = {"whole": [], "followed": [], "marker": []}
    agree = found = seen = 0
    dev_mm, dev_deg = [], []
    stats: dict[str, int] = {}
    clock = time.thread_time
    for _ in range(repeats):
        follow = BlockLocator(cal, model)
        for image, q in frames:
            c0 = clock()
            det = locate_block(image, cal, model)
            c1 = clock()
            fol = follow(image)
            c2 = clock()
            obs, _ = observer(image, fk(model, q))
            c3 = clock()
            costs["whole"].append(c1 - c0)
            costs["followed"].append(c2 - c1)
            costs["marker"].append(c3 - c2)
            found += int(det.found)
            agree += int(det.found == fol.found)
            seen += int(obs is not None)
            if det.found and fol.found:
                dev_mm.append(float(np.linalg.norm(det.xy - fol.xy)) * 1e3)
                dev_deg.append(abs(math.degrees(fold_quarter_turn(det.yaw - fol.yaw))))
        for k, v in follow.stats.items():
            stats[k] = stats.get(k, 0) + v
    n = repeats * len(frames)
    costs.update(found=found / n, agree=agree / n, seen=seen / n, how=stats,
                 dev_mm=dev_mm, dev_deg=dev_deg)
    stages: dict[str, dict[str, float]] = {}
    for label, run in (("whole", lambda im, q, f: locate_block(im, cal, model)),
                       ("followed", lambda im, q, f: f(im)),
                       ("marker", lambda im, q, f: observer(im, fk(model, q)))):
        timer = StageClock(MARKER_STAGES if label == "marker" else BLOCK_STAGES)
        try:
            follow = BlockLocator(cal, model)
            for image, q in frames:
                run(image, q, follow)
        finally:
            timer.close()
        stages[label] = {k: v / len(frames) for k, v in timer.totals.items()}
    costs["stages"] = stages
    return costs


def loop_run(model: Any, policy: Any, seconds: float, frames: list[tuple[np.ndarray, np.ndarray]]
             | None, cal: Any) -> dict[str, float]:
    from calibration.localize import BlockLocator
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
        tracker = ToolTracker(camera, observer, lambda: fk(model, current["q"]),
                              locator=BlockLocator(cal, model)).start()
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
            skipped = tracker.skipped if tracker else 0
    finally:
        if tracker is not None:
            tracker.stop()
        if camera is not None:
            camera.stop()
        bus.close()
        mock.close()
    return {"achieved_hz": stats["achieved_hz"], "p50_ms": stats["jitter_p50_s"] * 1e3,
            "p99_ms": stats["jitter_p99_s"] * 1e3, "overruns": float(stats["overruns"]),
            "ticks": float(stats["ticks"]), "tracked_fps": tracked, "locate_ms": locate,
            "skipped": float(skipped)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="arm4")
    ap.add_argument("--frames", type=int, default=12, help="scenes (block placements)")
    ap.add_argument("--hold", type=int, default=10, help="frames each scene is held for")
    ap.add_argument("--noise", type=float, default=2.0, help="sensor noise, grey levels")
    ap.add_argument("--repeats", type=int, default=3)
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
    frames = held_frames(render_frames(model, args.frames, seed=3), args.hold, args.noise)
    h, w = frames[0][0].shape[:2]
    load = os.getloadavg()[0]
    costs = locate_costs(model, frames, cal, args.repeats)
    print(f"{model.name}: {args.frames} scenes held {args.hold} frames each ({len(frames)} "
          f"frames {w}x{h}, noise {args.noise:g} grey levels), {args.repeats} passes, one "
          f"OpenCV thread, load average {load:.1f} -> {os.getloadavg()[0]:.1f}")
    print(f"  block found in {costs['found']:.0%} of the frames; followed: the same found or "
          f"not in {costs['agree']:.0%}, located {costs['how']}; where both found, "
          f"{max(costs['dev_mm'], default=float('nan')):.3f} mm and "
          f"{max(costs['dev_deg'], default=float('nan')):.2f} deg from the whole image's at "
          f"most (median {np.median(costs['dev_mm']):.3f} mm, "
          f"{np.median(costs['dev_deg']):.2f} deg); marker seen in {costs['seen']:.0%}")
    both = {"whole image + marker": np.add(costs["whole"], costs["marker"]),
            "followed + marker": np.add(costs["followed"], costs["marker"])}
    print("  CPU per frame:")
    for k, v in [(f"block, {k}", costs[k]) for k in ("whole", "followed")] + \
            [("marker", costs["marker"])] + list(both.items()):
        ms = np.asarray(v) * 1e3
        print(f"    {k:24s} median {np.median(ms):6.2f} ms  p90 {np.percentile(ms, 90):6.2f} ms"
              f"  max {ms.max():6.2f} ms")
    print("  where it goes, CPU ms per frame (mean; indented: inside the stage above):")
    for label, table in (("block, whole image", BLOCK_STAGES), ("block, followed", BLOCK_STAGES),
                         ("marker", MARKER_STAGES)):
        spent = costs["stages"][label.split(", ")[-1].replace("whole image", "whole")]
        print(f"    {label}:")
        for name, _, path, depth in table:
            if path in spent:
                print(f"      {'  ' * depth}{name:44s} {spent[path] * 1e3:6.3f}")
    if args.seconds <= 0:
        return
    policy = OnnxPolicy.load(shipped_policy_path(model.name), model)
    print(f"loop at 100 Hz for {args.seconds:g} s (load average {os.getloadavg()[0]:.1f}):")
    for label, fr in (("no camera", None), ("tracker on every 30 fps frame", frames)):
        r = loop_run(model, policy, args.seconds, fr, cal)
        extra = (f", {r['tracked_fps']:.1f} frames/s located ({r['skipped']:.0f} skipped), "
                 f"locate median {r['locate_ms']:.2f} ms CPU" if fr is not None else "")
        print(f"  {label:30s} achieved {r['achieved_hz']:6.1f} Hz, jitter p50 {r['p50_ms']:.3f} "
              f"ms p99 {r['p99_ms']:.3f} ms, overruns {r['overruns']:.0f} of {r['ticks']:.0f}"
              + extra)


if __name__ == "__main__":
    main()
