"""The recordings a person looks back at: listed, summarised, plotted and diagnosed from the
folders under one root (``runs/``), for any face. Names are paths relative to the root; one
that leads outside it is refused (:class:`RecordingNotFound`)."""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from policies.episodes import PARTIAL_SUFFIX, RUN_FILE, RecordingError, episode_line, load_run

if TYPE_CHECKING:
    from hil.app.plots import FrameChoice


class RecordingNotFound(LookupError):
    """No recording of that name under the root."""


def _is_run(d: Path) -> bool:
    return (d / RUN_FILE).is_file() or any(d.glob("episode_*.parquet")) or \
        any(d.glob(f"episode_*{PARTIAL_SUFFIX}"))


def resolve(root: Path, name: str) -> Path:
    """The recording folder ``name`` under ``root``; refused outside it or when it is none."""
    base = root.resolve()
    path = (base / name).resolve()
    if path != base and base not in path.parents:
        raise RecordingNotFound(f"{name!r} is not under {str(root)!r}")
    if not path.is_dir() or not _is_run(path):
        raise RecordingNotFound(f"no recording {name!r} under {str(root)!r}")
    return path


def _run_meta(d: Path) -> dict[str, Any]:
    try:
        meta = json.loads((d / RUN_FILE).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError):
        return {}
    return meta if isinstance(meta, dict) else {}


def _mapping(value: Any) -> dict[str, Any]:
    return value if isinstance(value, dict) else {}


def list_recordings(root: Path) -> list[dict[str, Any]]:
    """The recordings in ``root`` and one level below (a demo's folder holds its recording
    in ``recording/``), newest first: name, verb, robot, episodes, success rate, finished."""
    if not root.is_dir():
        return []
    found: list[Path] = []
    for p in (x for x in root.iterdir() if x.is_dir()):
        if _is_run(p):
            found.append(p)
        else:
            found.extend(q for q in p.iterdir() if q.is_dir() and _is_run(q))
    out = []
    for d in found:
        meta = _run_meta(d)
        summary = _mapping(meta.get("summary"))
        robot = _mapping(meta.get("robot"))
        episodes = meta.get("episodes")
        episodes = episodes if isinstance(episodes, list) else []
        out.append({"name": d.relative_to(root).as_posix(), "verb": meta.get("verb"),
                    "robot": robot.get("name"), "created_unix": meta.get("created_unix"),
                    "finished": meta.get("finished"), "episodes": len(episodes),
                    "success_rate": summary.get("success_rate"),
                    "safe_stops": len(summary.get("safe_stops") or [])})
    out.sort(key=lambda r: (r["created_unix"] or 0, r["name"]), reverse=True)
    return out


def recording_summary(root: Path, name: str) -> dict[str, Any]:
    """A recording's run summary and its episodes (as ``fkdrl episodes show`` lists them)."""
    rec = load_run(resolve(root, name))
    from hil.recorder import _clean

    return _clean({"name": name, "finished": rec.meta.get("finished"),
                   "verb": rec.meta.get("verb"),
                   "robot": (rec.meta.get("robot") or {}).get("name"),
                   "summary": rec.meta.get("summary"),
                   "damage": [str(d) for d in rec.damage],
                   "episodes": [episode_line(e) for e in rec.episodes]})


def episode_plot_png(root: Path, name: str, index: int,
                     frame: FrameChoice | None = None) -> bytes:
    """The plot of ``fkdrl episodes plot`` for episode ``index`` as PNG bytes, with the camera
    frame of tick ``frame`` beside it where given (needs the ``plot`` extra: matplotlib);
    :class:`hil.app.plots.PlotError` names a frame the episode does not have."""
    from hil.app.plots import episode_camera_frame, episode_figure  # one drawing of an episode

    rec = load_run(resolve(root, name))
    ep = next((e for e in rec.episodes if e.index == index), None)
    if ep is None:
        raise RecordingNotFound(f"no episode {index} in {name!r}")
    camera = None if frame is None else episode_camera_frame(ep, frame)
    fig = episode_figure(ep, rec.meta, camera)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=72)
    return buf.getvalue()


def diagnosis(root: Path, name: str) -> dict[str, Any]:
    """``fkdrl episodes diagnose`` of the recording, as JSON."""
    from policies.diagnose import DiagnosisError, diagnose

    try:
        return diagnose([resolve(root, name)]).to_dict()
    except DiagnosisError as err:
        raise RecordingError(str(err)) from err
