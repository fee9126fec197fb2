"""Pairs of measured joints and camera-observed tool poses, read from recordings.

The runner records, on each tick, the joints it read (``q``) and, on the ticks where the camera
saw the tool marker, the tool pose the marker gives in the base frame (``p_obs``, with its
reprojection error ``obs_err_px``; :class:`policies.episodes.Tick`). Those pairs are what
:func:`calibration.kinematics_id.identify_kinematics` fits a corrected robot model to.
:func:`poses_from_recordings` gathers them from one or more run directories:

* a tick is a sample when its joint read succeeded and the marker was seen (``q`` and
  ``p_obs`` not null, the position finite); its orientation is used where ``p_obs`` holds one
  (all NaN otherwise: the marker gave a position only);
* one camera frame is one observation: ticks that repeat a frame (the same ``frame_seq`` in an
  episode) give one sample, the first tick that carries it;
* ticks whose marker reprojection error exceeds ``max_reprojection_px`` are dropped (a blurred
  or grazing view), and counted;
* a recording of another robot (``run.json``'s robot name) or with another joint count is
  refused, naming the directory; damaged episodes give the rows they still hold.

The recordings are only read, never written.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from policies.episodes import RecordingError, episode_tables
from policies.kinematics import matrix_from_euler
from policies.robot import RobotModel

FloatArray = npt.NDArray[np.float64]

MAX_REPROJECTION_PX = 2.0
"""Default limit of a marker's reprojection error (RMS px) for its pose to be a sample: a
sharp marker seen face-on reprojects within a few tenths of a pixel; beyond 2 px it was
blurred, grazing or partly hidden, and its pose is off by more than the errors being fitted."""


class RecordedPosesError(ValueError):
    """The recordings cannot give identification samples (the message names the directory)."""


@dataclass(frozen=True)
class RecordedPoses:
    """Identification samples gathered from recordings.

    ``q``: ``(N, n)`` measured joints (rad); ``positions``: ``(N, 3)`` observed tool positions
    (m, base frame as the camera extrinsics give it); ``rotations``: ``(N, 3, 3)`` observed tool
    orientations, all NaN for a sample without one. ``per_directory``: ``(directory, episodes
    read, samples)``; ``dropped``: reason -> ticks left out.
    """

    q: FloatArray
    positions: FloatArray
    rotations: FloatArray
    per_directory: tuple[tuple[str, int, int], ...]
    dropped: dict[str, int] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.q.shape[0])

    @property
    def rotation_count(self) -> int:
        return int(np.sum(~np.isnan(self.rotations[:, 0, 0])))

    def description(self) -> str:
        """One line naming the data, for a corrected robot file's ``derived_from``."""
        parts = [f"{d} ({e} episodes, {s} samples)" for d, e, s in self.per_directory]
        return "recordings " + ", ".join(parts)


def poses_from_recordings(model: RobotModel, directories: Sequence[str | Path], *,
                          max_reprojection_px: float = MAX_REPROJECTION_PX) -> RecordedPoses:
    """Gather identification samples from the run directories ``directories`` (see the
    module docstring). Raises :class:`RecordedPosesError` naming the directory for a
    recording that is not one, is of another robot or joint count, and when no sample at all
    is found (with what was found instead)."""
    if not directories:
        raise RecordedPosesError("no recordings given")
    if not (max_reprojection_px > 0 and math.isfinite(max_reprojection_px)):
        raise RecordedPosesError(f"max_reprojection_px must be a positive number of pixels, "
                                 f"got {max_reprojection_px!r}")
    n = model.n_joints
    qs: list[list[float]] = []
    ps: list[list[float]] = []
    per_dir: list[tuple[str, int, int]] = []
    dropped = {"no joint reading": 0, "marker not seen": 0,
               f"reprojection error above {max_reprojection_px:g} px": 0,
               "frame already used": 0}
    too_blurred = f"reprojection error above {max_reprojection_px:g} px"
    for directory in directories:
        d = Path(directory)
        episodes = samples = 0
        try:
            tables = list(episode_tables(d, robot=model.name))
        except RecordingError as err:
            raise RecordedPosesError(str(err)) from err
        for e, table in tables:
            q_type = table.schema.field("q").type
            if getattr(q_type, "list_size", n) != n:
                raise RecordedPosesError(
                    f"{str(e.path)!r} records {q_type.list_size} joints; robot "
                    f"{model.name!r} has {n}")
            episodes += 1
            cols = table.select(["q", "p_obs", "obs_err_px", "frame_seq"]).to_pydict()
            seen: set[int] = set()
            for q, p, px, seq in zip(cols["q"], cols["p_obs"], cols["obs_err_px"],
                                     cols["frame_seq"], strict=True):
                if p is None or not all(math.isfinite(v) for v in p[:3]):
                    dropped["marker not seen"] += 1
                    continue
                if q is None:
                    dropped["no joint reading"] += 1
                    continue
                if px is not None and math.isfinite(px) and px > max_reprojection_px:
                    dropped[too_blurred] += 1
                    continue
                if seq is not None and seq >= 0:
                    if seq in seen:
                        dropped["frame already used"] += 1
                        continue
                    seen.add(seq)
                qs.append(list(q))
                ps.append(list(p))
                samples += 1
        per_dir.append((str(d), episodes, samples))
    if not qs:
        found = ", ".join(f"{k}: {v} ticks" for k, v in dropped.items() if v) or "no ticks"
        raise RecordedPosesError(
            f"no tick of {', '.join(repr(str(d)) for d in directories)} pairs a joint reading "
            f"with an observed tool pose ({found}): record with the tool marker in the "
            "calibration file and the camera in view")
    pose = np.array(ps, dtype=np.float64)
    rotations = np.full((len(ps), 3, 3), np.nan)
    oriented = np.all(np.isfinite(pose[:, 3:6]), axis=1)
    rotations[oriented] = matrix_from_euler(pose[oriented, 3:6])
    return RecordedPoses(q=np.array(qs, dtype=np.float64), positions=pose[:, :3],
                         rotations=rotations, per_directory=tuple(per_dir),
                         dropped={k: v for k, v in dropped.items() if v})
