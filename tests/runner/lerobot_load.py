"""Load an exported dataset with LeRobot's own code and write down what it returned, for
tests/runner/test_lerobot_loader.py to compare with the recording.

Run by an interpreter where ``lerobot`` is importable (LeRobot 0.6.1 needs Python >= 3.12,
so often not the project's)::

    python tests/runner/lerobot_load.py DATASET OUT_DIR INDEX [INDEX ...]

Writes ``OUT_DIR/frames.npy`` (the camera frame of each INDEX as ``LeRobotDataset[INDEX]``
returns it, turned from channel-first floats in 0..1 back to ``(H, W, 3)`` RGB uint8) and
``OUT_DIR/loaded.json``: the versions and video backend, the dataset's length, episodes and
fps, each item's timestamp, frame, episode and index, the stats LeRobot read from
``stats.json``, and those its ``recompute_stats`` computes from the data (on a copy).
Imports nothing of fkdrl's.
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

CAMERA = "observation.images.camera"


def _plain(stats: dict[str, Any]) -> dict[str, Any]:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


def main(argv: list[str]) -> None:
    import lerobot
    import torch
    from lerobot.datasets.dataset_tools import recompute_stats
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.import_utils import get_safe_default_video_backend

    root, out, indices = Path(argv[0]), Path(argv[1]), [int(a) for a in argv[2:]]
    ds = LeRobotDataset("local/fkdrl", root=root)
    frames, items = [], []
    for i in indices:
        item = ds[i]
        chw = item[CAMERA].numpy()
        frames.append((chw.transpose(1, 2, 0) * 255.0).round().clip(0, 255).astype(np.uint8))
        items.append({k: float(item[k]) if k == "timestamp" else int(item[k])
                      for k in ("timestamp", "frame_index", "episode_index", "index")}
                     | {"observation.state": item["observation.state"].tolist()})
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "ds"
        shutil.copytree(root, copy)
        recomputed = recompute_stats(LeRobotDataset("local/fkdrl", root=copy)).meta.stats
    out.mkdir(parents=True, exist_ok=True)
    np.save(out / "frames.npy", np.stack(frames))
    (out / "loaded.json").write_text(json.dumps({
        "lerobot": lerobot.__version__, "torch": torch.__version__,
        "python": sys.version.split()[0], "video_backend": get_safe_default_video_backend(),
        "length": len(ds), "episodes": ds.num_episodes, "fps": ds.fps,
        "items": items, "stats_read": _plain(ds.meta.stats),
        "stats_recomputed": _plain(recomputed)}, indent=1))


if __name__ == "__main__":
    main(sys.argv[1:])
