"""Policy-runner loop figures on the mock robot at 1 Mbaud with modelled byte timing.

Run from the repository root::

    python bench/bench_loop.py [--rates 50,100,200] [--repeats 3] [--episodes 3] [--camera]

For each requested loop rate, ``--repeats`` runs of ``--episodes`` reach episodes (random
block placements over the workspace, target poses by the robot's rule, episodes from home,
recorded to a temporary directory as ``fkdrl run`` does) on the in-process mock robot in real
time, through the same :class:`hil.runner.PolicyRunner` as ``fkdrl run`` and ``fkdrl demo``.
Reported per rate, as medians over the repeats: achieved rate (Hz), tick-start jitter against
the deadlines (p50 and p99, ms), overruns, and the median duration of each loop phase (ms).
Then ONNX inference alone: p50 and p99 over single-observation calls.

With ``--camera``, each rate is also run with the camera as a sensor at camera rate: a
free-running 30 fps camera (``--fps``) in its own thread, whose frames are 640x480 renders of
the mock world (the arm at reach poses over random blocks, the tool marker on it, lens
distortion; rendered once before the runs, so that the CPU renderer is not what is measured),
and the runner's :class:`hil.tracker.ToolTracker` locating the block
(:class:`calibration.localize.BlockLocator`) and the tool marker
(:class:`calibration.marker.ToolObserver`, searching near the pose the frame was rendered at)
in every frame beside the loop, with the shipped calibration, the runner reading the newest
result at the end of every step as ``fkdrl run --camera`` does; once for each
``--observe-in`` (``thread``: a thread of this process; ``process``: a child process, whose
Python never holds the loop's interpreter lock) and each ``--locate`` (``tracked``: the
locator follows the block from frame to frame; ``whole``: every frame looked at whole, as
:func:`calibration.localize.locate_block` does). The camera shows each scene for ``--hold``
frames (a block sitting still while the arm works), each frame with its own sensor noise
(Gaussian, ``--noise`` grey levels; a real camera's two frames are never the same), so that
what a tracker saves is what it would save on a real camera. Reported besides: frames
located per second, frames the tracker skipped (a newer one had come by the time it was
done), the cost of locating both in one frame, median and p90 (CPU of the locating thread,
and wall time from the frame to the result), how long a frame waited for the tracker (p90),
how the block was located (whole image, window, same region as the last frame: thread only),
and the machine's load average when each row's runs began.

The policy is the shipped one (``policies/shipped/<robot>.onnx``). Nothing is asserted; the
numbers depend on the machine and its load (the mock's physics thread shares the CPU).
"""

from __future__ import annotations

import argparse
import hashlib
import logging
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from hil.bus import BusConfig, open_bus
from hil.mock import MockRobot
from hil.recorder import RunRecorder
from hil.runner import PolicyRunner, RunnerConfig
from policies.onnx_policy import OnnxPolicy, shipped_policy_path
from policies.robot import load_robot
from policies.targets import sample_blocks, target_pose_for_block

BAUD = 1_000_000
PHASES = ("read", "fk", "inference", "filter", "write", "health")


def render_frames(model: Any, count: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``count`` frames ``(image (480, 640, 3) BGR, q (n,) rad)`` of the mock world's camera:
    the arm at the reach pose of a random block (moved 2 cm so that the tool does not hide
    it), the tool marker on the arm."""
    from hil.sim.camera import default_virtual_camera, mock_tool_marker, tool_marker_in
    from policies.ik import solve_ik
    from policies.world import SimWorld

    rng = np.random.default_rng(seed)
    world = SimWorld(model)
    cam = default_virtual_camera(world, marker=None)
    cam.attached.append(tool_marker_in(world, mock_tool_marker(model)))
    out = []
    try:
        xy, yaw = sample_blocks(model, rng, count)
        qs = solve_ik(model, target_pose_for_block(model, xy, yaw),
                      np.broadcast_to(model.home_q, (count, model.n_joints)))
        for k in range(count):
            world.place_block(float(xy[k, 0]) + 0.02, float(xy[k, 1]), float(yaw[k]))
            world.reset_joints(qs[k])
            out.append((cam.render(), qs[k].copy()))
    finally:
        cam.close()
        world.close()
    return out


def _fingerprint(image: np.ndarray) -> bytes:
    return hashlib.blake2b(np.ascontiguousarray(image[::16, ::16]).tobytes(),
                           digest_size=16).digest()


class _FramePoseObserver:
    """The tool marker searched near the pose the frame was rendered at (the runner would
    search near its newest reading, which these cycled frames do not show); picklable, for
    ``--observe-in process``."""

    def __init__(self, marker: Any, poses: dict[bytes, np.ndarray]) -> None:
        self.marker, self.poses = marker, poses

    def __call__(self, image: np.ndarray, expected: Any) -> Any:
        return self.marker(image, self.poses[_fingerprint(image)])


def noisy_copies(image: np.ndarray, copies: int, sigma: float,
                 rng: np.random.Generator) -> list[np.ndarray]:
    """``copies`` versions of ``image`` with Gaussian sensor noise of ``sigma`` grey levels."""
    if sigma <= 0:
        return [image]
    return [np.clip(image + rng.normal(0.0, sigma, image.shape), 0, 255).astype(np.uint8)
            for _ in range(copies)]


class _Sensor:
    """The camera as a sensor: a free-running camera over ``frames``, each shown for ``hold``
    frames in noisy copies, and what locates the block and the marker in them (the marker
    searched near the pose the frame shows)."""

    def __init__(self, model: Any, frames: list[tuple[np.ndarray, np.ndarray]], fps: float,
                 cal: Any, hold: int = 30, noise: float = 2.0) -> None:
        from calibration.marker import ToolObserver
        from policies.kinematics import fk

        rng = np.random.default_rng(5)
        self.scenes = [noisy_copies(image, 4, noise, rng) for image, _ in frames]
        self.hold = max(1, hold)
        self._k = 0
        poses = {_fingerprint(im): fk(model, q) for (_, q), scene in
                 zip(frames, self.scenes, strict=True) for im in scene}
        marker = ToolObserver(cal.require_marker(), cal.camera, cal.T_base_cam)
        self.fps = fps
        self.cal, self.model = cal, model
        self.observer = _FramePoseObserver(marker, poses)

    def locator(self, track: bool) -> Any:
        """A new locator (a tracker's state is its own run's)."""
        from calibration.localize import BlockLocator

        return BlockLocator(self.cal, self.model, track=track)

    def camera(self) -> Any:
        """A new camera (a stopped one does not start again)."""
        from hil.camera import CallableSource, ThreadedCamera

        return ThreadedCamera(CallableSource(self._read), fps=self.fps, max_age=1.0,
                              name="bench camera")

    def _read(self) -> np.ndarray:
        scene = self.scenes[(self._k // self.hold) % len(self.scenes)]
        image = scene[self._k % len(scene)]
        self._k += 1
        return image


def run_rate(policy: OnnxPolicy, rate: float, episodes: int, seed: int,
             sensor: _Sensor | None = None, observe_in: str = "thread",
             track: bool = True) -> dict[str, float]:
    model = policy.model
    mock = MockRobot(model, "feetech", realtime=True, timing=True, baud=BAUD, seed=seed)
    bus = open_bus(mock.url, "feetech", model, config=BusConfig(baudrate=BAUD))
    rng = np.random.default_rng(seed)
    camera = sensor.camera().start() if sensor is not None else None
    locator = sensor.locator(track) if sensor is not None else None
    runner = None
    try:
        with tempfile.TemporaryDirectory(prefix="bench-loop-") as tmp:
            rec = RunRecorder(Path(tmp) / "run", model.n_joints, {"bench": True}, video=False)
            runner = PolicyRunner(
                bus, model, policy,
                config=RunnerConfig(rate_hz=rate, observe_in=observe_in),  # type: ignore[arg-type]
                recorder=rec,
                camera=camera, locator=locator,
                observer=None if sensor is None else sensor.observer)
            runner.connect()
            runner.enable()
            if runner.tracker is not None:
                runner.tracker.start()
            successes = 0
            t0 = time.monotonic()
            frames0 = runner.tracker.frames if runner.tracker is not None else 0
            for i in range(episodes):
                xy, yaw = sample_blocks(model, rng)
                res = runner.run_episode(i, target_pose_for_block(model, xy, yaw))
                successes += int(res.success)
                runner.go_home()
            elapsed = time.monotonic() - t0
            stats = runner.loop_stats()
            tracker = runner.tracker
            located = {} if tracker is None else {
                "located_fps": (tracker.frames - frames0) / elapsed,
                "skipped": float(tracker.skipped),
                "located": float(tracker.frames),
                "locate_cpu_ms": tracker.median_ms(), "locate_wall_ms": tracker.median_ms(True),
                "locate_cpu_p90_ms": tracker.percentile_ms(90),
                "locate_wall_p90_ms": tracker.percentile_ms(90, "wall"),
                "pickup_p90_ms": tracker.percentile_ms(90, "pickup")}
            if tracker is not None and observe_in == "thread" and locator is not None:
                located.update({f"block_{k}": float(v) for k, v in locator.stats.items()})
    finally:
        if runner is not None:
            runner.close()
        if camera is not None:
            camera.stop()
        bus.close()
        mock.close()
    out = {"achieved_hz": stats["achieved_hz"], "jitter_p50_ms": stats["jitter_p50_s"] * 1e3,
           "jitter_p99_ms": stats["jitter_p99_s"] * 1e3, "overruns": float(stats["overruns"]),
           "ticks": float(stats["ticks"]), "success": successes / episodes, **located}
    for p in PHASES:
        ph = stats["phases_s"].get(p)
        out[f"{p}_ms"] = ph["median"] * 1e3 if ph else float("nan")
    return out


def inference_times(policy: OnnxPolicy, calls: int = 3000) -> tuple[float, float]:
    model = policy.model
    rng = np.random.default_rng(0)
    q = rng.uniform(model.lower, model.upper, size=(calls, model.n_joints))
    obs = np.concatenate([q, rng.normal(size=(calls, 12))], axis=1)
    for o in obs[:100]:
        policy.act(o)
    times = []
    for o in obs:
        t = time.perf_counter()
        policy.act(o)
        times.append(time.perf_counter() - t)
    return float(np.percentile(times, 50)), float(np.percentile(times, 99))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="arm4")
    ap.add_argument("--rates", default="50,100,200")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--camera", action="store_true",
                    help="each rate also with the camera observing every frame (see above)")
    ap.add_argument("--fps", type=float, default=30.0, help="the camera's rate with --camera")
    ap.add_argument("--observe-in", default="thread,process",
                    help="with --camera, where the frames are located (runner.observe_in), "
                         "comma-separated: thread, process")
    ap.add_argument("--frames", type=int, default=12,
                    help="distinct rendered scenes the camera cycles through with --camera")
    ap.add_argument("--hold", type=int, default=30,
                    help="frames the camera shows each scene for (noisy copies)")
    ap.add_argument("--noise", type=float, default=2.0,
                    help="sensor noise of the camera's frames, grey levels (0: none)")
    ap.add_argument("--locate", default="tracked",
                    help="with --camera, how the block is located, comma-separated: tracked "
                         "(followed from frame to frame), whole (every frame whole)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    cv2.setNumThreads(1)  # one core for the localization, as on a small robot computer
    model = load_robot(args.robot)
    path = shipped_policy_path(model.name)
    policy = OnnxPolicy.load(path, model)
    sensor = None
    if args.camera:
        from calibration.store import load_calibration
        from policies.assets import shipped_calibration_for

        cal_path = shipped_calibration_for(model.name)
        if cal_path is None:
            raise SystemExit(f"--camera: no shipped calibration for {model.name}")
        sensor = _Sensor(model, render_frames(model, args.frames, seed=3), args.fps,
                         load_calibration(cal_path, model), args.hold, args.noise)
    print(f"policy runner loop: {model.name}, {path.name}, mock robot in real time, feetech "
          f"at {BAUD} baud with modelled byte timing; medians of {args.repeats} runs of "
          f"{args.episodes} episodes")
    header = (f"{'requested':>9s} {'camera':>15s} {'achieved':>9s} {'jitter p50':>10s} "
              f"{'p99':>7s} {'overruns':>8s} {'ticks':>6s} "
              + " ".join(f"{p:>9s}" for p in PHASES) + f" {'load':>5s}")
    print(header)
    print(f"{'Hz':>9s} {'':>15s} {'Hz':>9s} {'ms':>10s} {'ms':>7s} {'':>8s} {'':>6s} "
          + " ".join(f"{'ms':>9s}" for _ in PHASES))
    located = []
    for rate in (float(r) for r in args.rates.split(",")):
        modes: list[tuple[str, _Sensor | None, str]] = [("none", None, "")]
        if sensor is not None:
            modes += [(where, sensor, how) for how in args.locate.split(",")
                      for where in args.observe_in.split(",")]
        for where, cam, how in modes:
            load = os.getloadavg()[0]
            runs = [run_rate(policy, rate, args.episodes, seed, cam, where if cam else "thread",
                             how != "whole")
                    for seed in range(args.repeats)]
            med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
            label = f"{where} {how}" if cam is not None else "none"
            print(f"{rate:9.0f} {label:>15s} "
                  f"{med['achieved_hz']:9.1f} {med['jitter_p50_ms']:10.3f} "
                  f"{med['jitter_p99_ms']:7.3f} {med['overruns']:8.0f} {med['ticks']:6.0f} "
                  + " ".join(f"{med[f'{p}_ms']:9.3f}" for p in PHASES) + f" {load:5.1f}")
            if cam is not None:
                located.append((rate, where, how, med, load))
    for rate, where, how, med, load in located:
        how_block = "" if "block_full" not in med else (
            f"; block: {med['block_full']:.0f} whole, {med['block_window']:.0f} window, "
            f"{med['block_same']:.0f} same")
        print(f"camera {args.fps:g} fps, loop at {rate:.0f} Hz, located in a {where}, block "
              f"{how}: {med['located_fps']:.1f} frames/s, {med['skipped']:.0f} skipped of "
              f"{med['located'] + med['skipped']:.0f}; block and marker per 640x480 frame "
              f"(one OpenCV thread), CPU median {med['locate_cpu_ms']:.2f} ms, p90 "
              f"{med['locate_cpu_p90_ms']:.2f} ms; wall median {med['locate_wall_ms']:.2f} ms, "
              f"p90 {med['locate_wall_p90_ms']:.2f} ms; frame waited p90 "
              f"{med['pickup_p90_ms']:.2f} ms{how_block} (load {load:.1f})")
    p50, p99 = inference_times(policy)
    print(f"ONNX inference (onnxruntime CPU, 1 thread, one observation): p50 {p50 * 1e3:.3f} ms, "
          f"p99 {p99 * 1e3:.3f} ms")


if __name__ == "__main__":
    main()
