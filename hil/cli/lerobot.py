"""LeRobot interop verbs: ``fkdrl calibrate import-lerobot`` and ``export-lerobot``.

The file formats and the mapping between LeRobot's joint zero and the robot file's are
:mod:`calibration.lerobot`'s; this module is the command line around them.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

from hil.cli import CliError, integer, out_file, robot_arg


def register_calibrate(cs: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    """Add ``import-lerobot`` and ``export-lerobot`` to the ``calibrate`` verbs."""
    p = cs.add_parser(
        "import-lerobot", help="servo map from a LeRobot calibration file",
        description="Read a LeRobot calibration file (lerobot-calibrate's JSON: per motor id, "
                    "drive_mode, homing_offset, range_min, range_max) and write the servo map of "
                    "an fkdrl calibration: joint zero at LeRobot's zero (the middle of the "
                    "recorded range), direction +1 (LeRobot's bus reads a joint in degrees "
                    "without its drive_mode, and so does fkdrl), the motor's id. The "
                    "servos keep the Homing_Offset LeRobot wrote; nothing is written to them. "
                    "An existing --out for the same robot keeps its camera steps and gets the "
                    "new servo map. See docs/robots.md.")
    p.add_argument("file", type=Path, metavar="FILE.json", help="the LeRobot calibration file")
    p.add_argument("--robot", type=robot_arg, required=True, help="robot (e.g. so101)")
    p.add_argument("--out", type=out_file, required=True, metavar="CAL.json",
                   help="fkdrl calibration file to write or update")
    p.add_argument("--json", action="store_true", help="print the servo map as JSON")
    p.set_defaults(func=cmd_import_lerobot)

    p = cs.add_parser(
        "export-lerobot", help="LeRobot calibration file from a calibration's servo map",
        description="Write the servo map of an fkdrl calibration as a LeRobot calibration file. "
                    "Every joint reads in LeRobot (the SO-101 follower's degrees) what it reads "
                    "in fkdrl, within half a tick. Motors imported with import-lerobot and "
                    "unchanged since are written as they were read (a range whose middle falls "
                    "on a half tick moves one end by a tick onto fkdrl's zero); others are "
                    "derived: homing_offset 0 (the servo's factory value), the range centred on "
                    "the joint zero and as wide as the joint's limits. A reversed joint servo is "
                    "refused: LeRobot reads degrees without drive_mode. See docs/robots.md.")
    p.add_argument("calibration", type=Path, metavar="CAL.json", help="fkdrl calibration file")
    p.add_argument("--robot", type=robot_arg, required=True, help="robot (e.g. so101)")
    p.add_argument("--out", type=out_file, required=True, metavar="FILE.json",
                   help="LeRobot calibration file to write (e.g. ~/.cache/huggingface/lerobot/"
                        "calibration/robots/so101_follower/my_arm.json)")
    p.add_argument("--force", action="store_true", help="replace an existing --out")
    p.set_defaults(func=cmd_export_lerobot)


def _servo_rows(model: Any, cal: Any, motors: Any) -> list[dict[str, Any]]:
    rows = []
    for spec in cal.servo_map:
        m = motors[spec.joint]
        rows.append({"joint": spec.joint, "id": spec.id, "direction": spec.direction,
                     "zero_ticks": spec.zero_ticks, "lerobot_mid": m.mid,
                     "range_deg": [round(m.degrees(m.range_min), 2),
                                   round(m.degrees(m.range_max), 2)]})
    return rows


def cmd_import_lerobot(args: argparse.Namespace) -> int:
    from calibration.lerobot import (
        LeRobotCalibrationError,
        calibration_from_lerobot,
        read_lerobot_file,
    )
    from calibration.store import CalibrationFileError, load_calibration
    from hil.cli.calibrate import save_calibration_or_fail

    model = args.robot
    try:
        motors = read_lerobot_file(args.file)
        cal = calibration_from_lerobot(motors, model, source=str(args.file))
    except LeRobotCalibrationError as err:
        raise CliError(str(err)) from err
    updated = False
    if args.out.exists():
        try:
            old = load_calibration(args.out, model)
        except CalibrationFileError as err:
            raise CliError(f"--out {args.out} exists and cannot be updated: {err}") from err
        cal = old.with_step("servos", "done", servo_map=cal.servo_map,
                            servo_report=cal.servo_report)
        updated = True
    save_calibration_or_fail(args.out, cal)
    rows = _servo_rows(model, cal, motors)
    if args.json:
        print(json.dumps({"robot": model.name, "out": str(args.out), "updated": updated,
                          "servos": rows}, indent=2))
        return 0
    print(f"{model.name}: servo map from {args.file} ({'updated' if updated else 'written'} "
          f"{args.out})")
    print(f"  {'joint':<14} {'id':>3} {'dir':>4} {'zero':>5}  LeRobot range (deg)")
    for r in rows:
        print(f"  {r['joint']:<14} {r['id']:>3} {r['direction']:>+4d} {r['zero_ticks']:>5}  "
              f"{r['range_deg'][0]:+.1f} .. {r['range_deg'][1]:+.1f}")
    for h in model.held:
        m = motors[h.name]
        print(f"  {h.name:<14} {m.id:>3}  held at {math.degrees(h.angle):.1f} deg "
              "(kept in the report)")
    ignored = cal.servo_report.get("drive_mode_ignored") or []
    if ignored:
        print(f"  drive_mode 1 on {', '.join(ignored)}: LeRobot's bus reads a joint in degrees "
              "without it, so fkdrl reads direction +1 as LeRobot does")
    return 0


def cmd_export_lerobot(args: argparse.Namespace) -> int:
    from calibration.lerobot import LeRobotCalibrationError, lerobot_from_calibration
    from calibration.store import CalibrationFileError, load_calibration

    model = args.robot
    if args.out.exists() and not args.force:
        raise CliError(f"{args.out} exists; pass --force to replace it")
    try:
        cal = load_calibration(args.calibration, model)
        export = lerobot_from_calibration(cal, model)
    except (CalibrationFileError, LeRobotCalibrationError) as err:
        raise CliError(str(err)) from err
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(args.out.name + ".tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(export.motors, f, indent=4)
            f.write("\n")
        os.replace(tmp, args.out)
    except OSError as err:
        raise CliError(f"cannot write {args.out}: {err}") from err
    print(f"{model.name}: LeRobot calibration of {len(export.motors)} motors -> {args.out}")
    if export.derived:
        print(f"  derived (not from an import): {', '.join(export.derived)}; homing_offset 0 "
              "assumes those servos' Homing_Offset registers hold 0, as fkdrl leaves them")
    for name, moved in export.adjusted.items():
        print(f"  {name}: {moved}, so that LeRobot's zero is fkdrl's (LeRobot offers to "
              "write the new limit to the servo when it connects)")
    return 0


# -- fkdrl episodes export-lerobot ------------------------------------------------------------
#
# The LeRobotDataset v3.0 layout (lerobot/datasets/utils.py), written with pyarrow alone:
#
#   meta/info.json                               codebase_version "v3.0", fps, features, totals,
#                                                paths of the data (and video) files
#   meta/stats.json                              per feature: min, max, mean, std, count and
#                                                the quantiles q01 q10 q50 q90 q99
#   meta/tasks.parquet                           one row per task: task_index, and the task
#                                                string as the pandas index named "task"
#   meta/episodes/chunk-000/file-000.parquet     one row per episode: episode_index, tasks,
#                                                length, dataset_from_index/to_index, where its
#                                                data lie (data/chunk_index, data/file_index),
#                                                its own stats (stats/<feature>/<stat>)
#   data/chunk-000/file-000.parquet              one row per frame: the features, timestamp,
#                                                frame_index, episode_index, index, task_index
#   videos/observation.images.camera/            with camera frames: one video frame per
#     chunk-000/file-000.mp4                     dataset frame, the episodes one after the other
#                                                (videos/<key>/from_timestamp, to_timestamp)
#
# Frames on a grid at the dataset's fps (the run's loop rate unless --fps): LeRobot checks each
# timestamp against frame_index / fps (to 1e-4 s), so the frames are at those times and each
# carries the tick measured nearest its time (policies.episodes.frame_grid; the recording keeps
# every tick's measured time, t). An episode whose achieved rate is more than 2 % from the fps
# is exported with a warning that says by how much. observation.state is the measured joints
# (q; a tick whose read failed repeats the last reading), action the commanded joints (after
# the safety filter).

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
TASKS_PATH = "meta/tasks.parquet"
DEFAULT_TASK = "reach the block"
CAMERA_KEY = "observation.images.camera"
"""The dataset's video feature: the runner's one camera."""
POSE_NAMES = ["x", "y", "z", "heading", "pitch", "roll"]
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = ("q01", "q10", "q50", "q90", "q99")
QUANTILE_BINS = 5000
VIDEO_CODEC = "ffv1"
STORED_DTYPES = {"float32": "float32", "int64": "int64", "bool": "bool"}
"""The numpy dtype of each feature dtype as the data file stores it."""
STATS = ("min", "max", "mean", "std", "count", *QUANTILE_KEYS)


def register_episodes(esub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    """Add ``export-lerobot`` to the ``episodes`` verbs."""
    p = esub.add_parser(
        "export-lerobot", help="a recorded run as a LeRobotDataset (v3.0)",
        description="Write a recorded run (fkdrl run or demo) as a LeRobotDataset v3.0 folder "
                    "that LeRobot's visualiser and training scripts read: one frame per servo "
                    "tick at the run's loop rate, observation.state = measured joints, action = "
                    "commanded joints, observation.tool_pose and observation.goal_pose (m, rad), "
                    "next.done and next.success. Partial episodes (stopped, interrupted) are "
                    "left out unless --include-partial. See docs/robots.md.")
    p.add_argument("dir", type=Path, help="the run directory (with run.json)")
    p.add_argument("--out", type=Path, required=True, metavar="DATASET",
                   help="dataset folder to create (must not exist)")
    p.add_argument("--task", default=DEFAULT_TASK,
                   help=f"task text of every episode (default {DEFAULT_TASK!r})")
    p.add_argument("--include-partial", action="store_true",
                   help="also export stopped and interrupted episodes (their rows are intact)")
    p.add_argument("--fps", type=integer(1, 1000), default=None,  # the runner's rate range
                   help="the dataset's frames per second (default: the run's loop rate); each "
                        "frame carries the tick measured nearest its time")
    p.add_argument("--no-video", action="store_true",
                   help=f"leave the camera frames out (default: the recording's camera frames "
                        f"become the video feature {CAMERA_KEY})")
    p.add_argument("--json", action="store_true", help="print the dataset's info.json")
    p.set_defaults(func=cmd_export_dataset)


def _features(joints: list[str]) -> dict[str, dict[str, Any]]:
    n = len(joints)
    vec = {"dtype": "float32", "shape": [n], "names": list(joints)}
    pose = {"dtype": "float32", "shape": [6], "names": POSE_NAMES}
    one: dict[str, dict[str, Any]] = {
        k: {"dtype": t, "shape": [1], "names": None}
        for k, t in (("next.done", "bool"), ("next.success", "bool"), ("timestamp", "float32"),
                     ("frame_index", "int64"), ("episode_index", "int64"), ("index", "int64"),
                     ("task_index", "int64"))}
    return {"observation.state": vec, "action": dict(vec), "observation.tool_pose": pose,
            "observation.goal_pose": dict(pose), **one}


def _arrow_type(ft: dict[str, Any]) -> Any:
    import pyarrow as pa

    base = {"float32": pa.float32(), "int64": pa.int64(), "bool": pa.bool_()}[ft["dtype"]]
    return base if ft["shape"] == [1] else pa.list_(base, ft["shape"][0])


def _hf_features(features: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The features as Hugging Face ``datasets`` writes them into a Parquet file's schema
    metadata (key ``huggingface``): a Value, or a Sequence of fixed length."""
    out: dict[str, Any] = {}
    for key, ft in features.items():
        value = {"dtype": ft["dtype"], "_type": "Value"}
        out[key] = value if ft["shape"] == [1] else {"feature": value, "length": ft["shape"][0],
                                                     "_type": "Sequence"}
    return out


def _filled(rows: list[Any], what: str) -> tuple[Any, int]:
    """``rows`` (lists or None) with each None replaced by the previous value (the first ones
    by the first value): an array ``(T, n)`` and how many were filled."""
    import numpy as np

    first = next((r for r in rows if r is not None), None)
    if first is None:
        raise CliError(f"{what}: no tick of the episode has a reading")
    out, last, filled = [], first, 0
    for r in rows:
        if r is None:
            filled += 1
        else:
            last = r
        out.append(last)
    return np.asarray(out, dtype=np.float64), filled


def _quantile(hist: Any, edges: Any, target: float) -> float:
    """The value below which ``target`` of the counts in ``hist`` lie, interpolated within
    its bin (LeRobot's ``RunningQuantileStats._compute_single_quantile``)."""
    import numpy as np

    cumsum = np.cumsum(hist)
    i = int(np.searchsorted(cumsum, target))
    if i == 0:
        return float(edges[0])
    if i >= len(cumsum):
        return float(edges[-1])
    before = cumsum[i - 1]
    inside = cumsum[i] - before
    if inside == 0:
        return float(edges[i])
    return float(edges[i] + (target - before) / inside * (edges[i + 1] - edges[i]))


def _stats(values: Any) -> dict[str, list[float]]:
    """One episode's stats of a feature as LeRobot 0.6.1 computes them
    (``lerobot/datasets/compute_stats.py``: ``get_feature_stats`` over one
    ``RunningQuantileStats`` batch): ``values`` ``(T, ...)`` as the dataset stores them
    (float32, bool or int64), promoted to at least float32; ``std`` is
    ``sqrt(max(0, mean(x^2) - mean(x)^2))`` in that precision; the quantiles are read off a
    5000-bin histogram between the least and greatest value. Fewer than 2 frames: quantiles
    are the mean and ``std`` numpy's."""
    import numpy as np

    v = np.asarray(values)
    v = v.reshape(len(v), -1)
    v = v.astype(np.result_type(v.dtype, np.float32), copy=False)
    out: dict[str, Any] = {"min": v.min(axis=0), "max": v.max(axis=0), "count": [len(v)]}
    if len(v) < 2:
        out["mean"], out["std"] = v.mean(axis=0), v.std(axis=0)
        out.update({k: out["mean"] for k in QUANTILE_KEYS})
    else:
        mean = np.mean(v, axis=0)
        out["mean"] = mean
        out["std"] = np.sqrt(np.maximum(0, np.mean(v**2, axis=0) - mean**2))
        cols = []
        for i in range(v.shape[1]):
            edges = np.linspace(out["min"][i] - 1e-10, out["max"][i] + 1e-10, QUANTILE_BINS + 1)
            cols.append((np.histogram(v[:, i], bins=edges)[0], edges))
        for key, q in zip(QUANTILE_KEYS, QUANTILES, strict=True):
            out[key] = [_quantile(h, e, q * len(v)) for h, e in cols]
    return {k: np.asarray(x).tolist() for k, x in out.items()}


def _merge_stats(parts: list[dict[str, list[float]]]) -> dict[str, list[float]]:
    """Whole-dataset stats from per-episode ones, as LeRobot's ``aggregate_stats`` makes
    them: counts weigh the means, the variances (parallel algorithm) and the quantiles (a
    count-weighted mean of the episodes' quantiles, not quantiles of the whole)."""
    import numpy as np

    means = np.array([p["mean"] for p in parts])
    # one count per episode, shaped to weigh a vector's or an image's (3, 1, 1) stats
    counts = np.array([p["count"][0] for p in parts], dtype=np.float64).reshape(
        -1, *([1] * (means.ndim - 1)))
    var = np.array([p["std"] for p in parts]) ** 2
    total = counts.sum()
    mean = (means * counts).sum(axis=0) / total
    second = ((var + (means - mean) ** 2) * counts).sum(axis=0) / total
    out = {"min": np.min([p["min"] for p in parts], axis=0).tolist(),
           "max": np.max([p["max"] for p in parts], axis=0).tolist(),
           "mean": mean.tolist(), "std": np.sqrt(second).tolist(), "count": [int(total)]}
    for key in QUANTILE_KEYS:
        q = np.array([p[key] for p in parts])
        out[key] = ((q * counts).sum(axis=0) / total).tolist()
    return out


def _sampled_frames(length: int) -> list[int]:
    """The frames of an episode that LeRobot 0.6.1 samples for its image stats
    (``compute_stats.sample_indices``: ``length ** 0.75`` of them, at least 100 or all, at
    most 10000, spread evenly)."""
    import numpy as np

    least = min(100, length)
    n = max(least, min(int(length ** 0.75), 10_000))
    return sorted(set(np.round(np.linspace(0, length - 1, n)).astype(int).tolist()))


def _image_stats(images: list[Any]) -> dict[str, Any]:
    """One episode's stats of a video feature as LeRobot 0.6.1's ``compute_episode_stats``
    has them: over the sampled frames (RGB uint8), each downsampled to about 150 px
    (``auto_downsample_height_width``) where it is 300 px or more, per channel, divided by
    255, shaped ``(3, 1, 1)``; ``count`` is the number of frames."""
    import numpy as np

    small = []
    for img in images:  # (H, W, 3) RGB
        h, w = img.shape[:2]
        if max(w, h) >= 300:
            step = int(w / 150) if w > h else int(h / 150)
            img = img[::step, ::step]
        small.append(img)
    pixels = np.concatenate([im.reshape(-1, 3) for im in small])
    stats = _stats(pixels)
    out: dict[str, Any] = {k: [[[x / 255.0]] for x in v] for k, v in stats.items()
                           if k != "count"}
    out["count"] = [len(images)]
    return out


def _tasks_table(task: str) -> Any:
    """``meta/tasks.parquet`` as LeRobot 0.6.1 writes it (``LeRobotDatasetMetadata.
    save_episode_tasks``: ``pandas.DataFrame({"task_index": ...}, index=pandas.Index(tasks,
    name="task")).to_parquet``): the task strings are the DataFrame's index named ``task``, so
    the file has the columns ``task_index`` and ``task`` and pandas' metadata naming ``task``
    as the index column."""
    import pyarrow as pa

    table = pa.table({"task_index": pa.array([0], pa.int64()),
                      "task": pa.array([task], pa.string())})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                     "numpy_type": "int64", "metadata": None},
                    {"name": "task", "field_name": "task", "pandas_type": "unicode",
                     "numpy_type": "object", "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})



def export_dataset(run_dir: Path, out: Path, *, task: str = DEFAULT_TASK,
                   include_partial: bool = False, fps: int | None = None,
                   video: bool = True) -> dict[str, Any]:
    """Write the recording in ``run_dir`` as a LeRobotDataset v3.0 in ``out`` (created; it must
    not exist), at ``fps`` frames a second (default: the run's loop rate). Returns a report:
    ``info`` (the info.json written), ``episodes`` (recording index -> dataset index),
    ``skipped`` (index -> why), ``filled`` (ticks whose failed read repeats the last one),
    ``timing`` (index -> ticks, frames, recorded and dataset seconds, achieved rate, frames
    that repeat a tick, ticks left out) and ``warnings`` (episodes whose achieved rate is more
    than :data:`~policies.episodes.RATE_TOLERANCE` from ``fps``). With ``video`` (the default)
    and camera frames in the recording, the dataset gets the video feature
    :data:`CAMERA_KEY` (:func:`_write_video`)."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    from policies.episodes import (
        RATE_TOLERANCE,
        STATUS_COMPLETE,
        DamagedRecordingError,
        RecordingError,
        check_sound,
        frame_grid,
        load_run,
        tick_timing,
        video_file_name,
    )

    if out.exists():
        raise CliError(f"--out {out} exists; a dataset is written into a new folder")
    try:
        rec = load_run(run_dir)
        # A dataset is learnt from: a non-finite reading, a listed episode gone or a damaged
        # run.json refuse the export (one line naming the file), rather than leave it out.
        check_sound(rec)
    except RecordingError as err:
        raise CliError(str(err)) from err
    robot = rec.meta.get("robot") or {}
    joints = robot.get("joints")
    if not isinstance(joints, list) or not joints:
        raise CliError(f"{run_dir}: run.json names no robot joints")
    rate = (rec.meta.get("runner") or {}).get("rate_hz")
    if fps is None:
        if not isinstance(rate, int | float) or rate <= 0:
            raise CliError(f"{run_dir}: run.json has no loop rate (runner.rate_hz); "
                           "pass --fps")
        fps = round(float(rate))
        if abs(fps - float(rate)) > 1e-9:
            raise CliError(f"{run_dir}: loop rate {rate} Hz is not a whole number of frames "
                           "per second, which a LeRobotDataset needs; pass --fps")
    elif fps <= 0:
        raise CliError(f"--fps must be positive, got {fps}")
    features = _features(joints)
    columns: dict[str, list[Any]] = {k: [] for k in features}
    episode_rows: list[dict[str, Any]] = []
    # per dataset episode: the recording's episode, its video, and the video frame of each
    # dataset frame (-1: no frame noted yet)
    video_plan: list[tuple[int, Path, Any, Any]] = []
    report: dict[str, Any] = {"episodes": {}, "skipped": {}, "filled": 0, "timing": {},
                              "warnings": []}
    for e in rec.episodes:
        if e.status != STATUS_COMPLETE and not include_partial:
            report["skipped"][e.index] = f"{e.status} (use --include-partial)"
            continue
        if not e.readable or e.rows == 0:
            report["skipped"][e.index] = "no rows" if e.readable else "unreadable"
            continue
        try:
            table = e.table(check=True)
        except DamagedRecordingError as err:  # rows read now that hold a non-finite reading
            raise CliError(str(err)) from err
        except RecordingError as err:
            report["skipped"][e.index] = str(err)
            continue
        d = table.to_pydict()
        state, filled = _filled(d["q"], f"episode {e.index}")
        report["filled"] += filled
        pose, _ = _filled([None if q is None else p for q, p in zip(d["q"], d["p_e"], strict=True)],
                          f"episode {e.index}")
        # The ticks on the dataset's frame grid: each frame carries the tick measured nearest
        # its time (policies.episodes.frame_grid); a frame's success is that of any tick it
        # stands for, so a tick that falls between two frames does not lose its success.
        timing = tick_timing(d["t"])
        try:
            grid = frame_grid(d["t"], fps)
        except ValueError as err:
            raise CliError(f"episode {e.index}: its tick times cannot be put on a frame grid: "
                           f"{err}") from err
        pick, length = grid.tick, len(grid.tick)
        success = np.asarray(d["success"], dtype=bool)
        ep_index = len(episode_rows)
        start = len(columns["index"])
        done = [False] * length
        done[-1] = True
        frames = {
            "observation.state": state[pick],
            "action": np.asarray(d["command"], dtype=np.float64)[pick],
            "observation.tool_pose": pose[pick],
            "observation.goal_pose": np.asarray(d["p_g"], dtype=np.float64)[pick],
            "next.done": done,
            "next.success": [bool(success[a:b + 1].any())
                             for a, b in zip(grid.first, pick, strict=True)],
            "timestamp": np.arange(length) / fps, "frame_index": list(range(length)),
            "episode_index": [ep_index] * length, "index": list(range(start, start + length)),
            "task_index": [0] * length,
        }
        row: dict[str, Any] = {
            "episode_index": ep_index, "tasks": [task], "length": length,
            "data/chunk_index": 0, "data/file_index": 0,
            "dataset_from_index": start, "dataset_to_index": start + length,
            "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
        }
        for key, values in frames.items():
            arr = np.asarray(values)
            columns[key].extend(arr.tolist())
            # stats of the values as the dataset stores them (float32 rounds fkdrl's float64)
            stored = arr.astype(STORED_DTYPES[features[key]["dtype"]])
            for stat, v in _stats(stored).items():
                row[f"stats/{key}/{stat}"] = v
        episode_rows.append(row)
        video_plan.append((e.index, run_dir / video_file_name(e.index), e.meta.get("video"),
                           np.asarray(d.get("video_frame") or [-1] * len(d["t"]))[pick]))
        report["episodes"][e.index] = ep_index
        report["timing"][e.index] = {
            "ticks": timing.ticks, "frames": length, "recorded_s": timing.duration_s,
            "dataset_s": (length - 1) / fps, "rate_hz": timing.rate_hz,
            "repeated": grid.repeated, "dropped": grid.dropped}
        off = timing.off_by(fps)
        if off is not None and off > RATE_TOLERANCE:
            assert timing.rate_hz is not None and timing.period_p50_s is not None
            assert timing.period_max_s is not None
            report["warnings"].append(
                f"episode {e.index}: the loop ran at {timing.rate_hz:.1f} Hz, {off:.1%} "
                f"{'below' if timing.rate_hz < fps else 'above'} the dataset's {fps} fps "
                f"(tick period median {timing.period_p50_s * 1e3:.1f} ms, max "
                f"{timing.period_max_s * 1e3:.1f} ms): its {timing.ticks} ticks over "
                f"{timing.duration_s:.2f} s are {length} frames, each the tick measured nearest "
                f"its time ({grid.repeated} repeat a tick, {grid.dropped} ticks left out)")
    if not episode_rows:
        raise CliError(f"{run_dir}: no episode to export ({report['skipped']})")
    size = _video_size(video_plan) if video else None
    if size is not None:
        features[CAMERA_KEY] = _video_feature(*size, fps)

    total = len(columns["index"])
    data = pa.table({k: pa.array(v, type=_arrow_type(features[k])) for k, v in columns.items()})
    data = data.replace_schema_metadata({b"huggingface": json.dumps(
        {"info": {"features": _hf_features(
            {k: v for k, v in features.items() if v["dtype"] != "video"})}}).encode()})
    info = {
        "codebase_version": CODEBASE_VERSION, "robot_type": str(robot.get("name", "")),
        "total_episodes": len(episode_rows), "total_frames": total, "total_tasks": 1,
        "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
        "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB, "fps": fps,
        "splits": {"train": f"0:{len(episode_rows)}"}, "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if size is not None else None, "features": features,
    }
    video_tmp = out.with_name(f".{out.name}.video.tmp.mp4")
    if size is not None:
        try:
            _write_video(video_plan, episode_rows, video_tmp, size, fps)
        except BaseException:
            video_tmp.unlink(missing_ok=True)
            raise
    stats = {k: _merge_stats([{s: r[f"stats/{k}/{s}"] for s in STATS} for r in episode_rows])
             for k in features}
    episodes = pa.Table.from_pylist(episode_rows)
    out.mkdir(parents=True)
    try:
        if size is not None:
            path = out / VIDEO_PATH.format(video_key=CAMERA_KEY, chunk_index=0, file_index=0)
            path.parent.mkdir(parents=True, exist_ok=True)
            os.replace(video_tmp, path)
        for rel, table in ((DATA_PATH.format(chunk_index=0, file_index=0), data),
                           (EPISODES_PATH.format(chunk_index=0, file_index=0), episodes),
                           (TASKS_PATH, _tasks_table(task))):
            path = out / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(table, path)
        (out / "meta" / "info.json").write_text(json.dumps(info, indent=4) + "\n",
                                                encoding="utf-8")
        (out / "meta" / "stats.json").write_text(json.dumps(stats, indent=4) + "\n",
                                                 encoding="utf-8")
    except OSError as err:
        raise CliError(f"cannot write the dataset in {out}: {err}") from err
    finally:
        video_tmp.unlink(missing_ok=True)
    report["info"] = info
    return report


def _has_frames(video_meta: Any, path: Path, frames: Any) -> bool:
    """Whether an episode's video is whole (closed with the episode: its metadata names its
    frames and their size) and its rows refer to it."""
    if not isinstance(video_meta, dict) or "error" in video_meta:
        return False
    counts = [video_meta.get(k) for k in ("frames", "width", "height")]
    return (all(isinstance(c, int) and not isinstance(c, bool) and c > 0 for c in counts)
            and path.is_file() and bool((frames >= 0).any()))


def _video_size(plan: list[tuple[int, Path, Any, Any]]) -> tuple[int, int] | None:
    """The (width, height) of the exported episodes' camera frames; None when none has any.
    Refuses a mix of episodes with and without frames, or of sizes."""
    have = [(i, meta) for i, path, meta, frames in plan if _has_frames(meta, path, frames)]
    if not have:
        return None
    lacking = [i for i, path, meta, frames in plan if not _has_frames(meta, path, frames)]
    if lacking:
        raise CliError(f"episode(s) {lacking} have no whole video (recorded without a camera or "
                       "with --no-video, or cut short before the video was closed) and "
                       f"episode(s) {[i for i, _ in have]} have; a "
                       "dataset's episodes all carry the video or none does: pass --no-video, "
                       "or export the episodes apart")
    sizes = sorted({(int(m["width"]), int(m["height"])) for _, m in have})
    if len(sizes) > 1:
        raise CliError(f"the episodes' camera frames differ in size ({sizes}); one video "
                       "feature has one size: pass --no-video")
    return sizes[0]


def _video_feature(width: int, height: int, fps: int) -> dict[str, Any]:
    """The video feature's info.json entry, with the ``video.*`` fields LeRobot's
    ``get_video_info`` writes (the codec and pixel format as the export writes them)."""
    return {"dtype": "video", "shape": [height, width, 3],
            "names": ["height", "width", "channels"],
            "info": {"video.height": height, "video.width": width, "video.codec": VIDEO_CODEC,
                     "video.pix_fmt": "bgra", "video.is_depth_map": False, "video.fps": fps,
                     "video.channels": 3, "has_audio": False}}


def _write_video(plan: list[tuple[int, Path, Any, Any]], rows: list[dict[str, Any]],
                 path: Path, size: tuple[int, int], fps: int) -> None:
    """The dataset's one video file: the episodes one after the other, a video frame for
    every dataset frame, at ``fps`` (frame ``j`` of an episode at ``from_timestamp + j /
    fps``), each the camera frame its tick noted (before the episode's first frame: that
    frame). FFV1, lossless, as the recording. Adds each episode's ``videos/...`` columns and
    image stats to its row."""
    import numpy as np

    from hil.recorder import VideoError, open_video_writer, read_video

    try:
        writer = open_video_writer(path, *size, fps)
    except VideoError as err:
        raise CliError(str(err)) from err
    offset = 0
    try:
        for (index, source, _, frames), row in zip(plan, rows, strict=True):
            valid = np.flatnonzero(frames >= 0)
            want = frames.copy()
            want[: valid[0]] = frames[valid[0]]  # before the first frame: the first frame
            want = np.maximum.accumulate(np.maximum(want, 0))  # a frame lost: hold the last
            sampled = set(_sampled_frames(len(want)))
            picked = []
            reader = read_video(source)
            have, image = -1, None
            try:
                for j, v in enumerate(want):
                    while have < v:
                        image = next(reader, None)
                        if image is None:
                            raise CliError(f"episode {index}: {source} ends after frame "
                                           f"{have}, and tick rows refer to frame {v}")
                        have += 1
                    assert image is not None
                    writer.write(image)
                    if j in sampled:
                        picked.append(image[:, :, ::-1])  # BGR -> RGB, as LeRobot decodes
            except VideoError as err:
                raise CliError(f"episode {index}: {err}") from err
            finally:
                reader.close()
            length = len(want)
            row.update({f"videos/{CAMERA_KEY}/chunk_index": 0,
                        f"videos/{CAMERA_KEY}/file_index": 0,
                        f"videos/{CAMERA_KEY}/from_timestamp": offset / fps,
                        f"videos/{CAMERA_KEY}/to_timestamp": (offset + length) / fps})
            for stat, v in _image_stats(picked).items():
                row[f"stats/{CAMERA_KEY}/{stat}"] = v
            offset += length
    finally:
        writer.release()


def cmd_export_dataset(args: argparse.Namespace) -> int:
    report = export_dataset(args.dir, args.out, task=args.task,
                            include_partial=args.include_partial, fps=args.fps,
                            video=not args.no_video)
    for warning in report["warnings"]:
        print(f"fkdrl: warning: {warning}", file=sys.stderr)
    if args.json:
        print(json.dumps(report["info"], indent=2))
        return 0
    info = report["info"]
    print(f"LeRobotDataset {CODEBASE_VERSION} in {args.out}: {info['total_episodes']} episodes, "
          f"{info['total_frames']} frames at {info['fps']} fps, robot {info['robot_type']}")
    for index, why in report["skipped"].items():
        print(f"  left out episode {index}: {why}")
    if report["filled"]:
        print(f"  {report['filled']} ticks without a reading repeat the last one in "
              "observation.state")
    for index, tm in report["timing"].items():
        rate = "-" if tm["rate_hz"] is None else f"{tm['rate_hz']:.1f} Hz"
        print(f"  episode {index}: {tm['ticks']} ticks over {tm['recorded_s']:.3f} s "
              f"(achieved {rate}) -> {tm['frames']} frames over {tm['dataset_s']:.3f} s")
    return 0
