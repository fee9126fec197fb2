"""Shipped files by name: ``--policy shipped:arm4`` (or plain ``arm4``) instead of a path into
site-packages.

The package ships policies in ``policies/shipped`` (``arm4.onnx`` with its evaluation figures
in ``arm4.eval.json``) and calibrations in ``calibration/shipped`` (``arm4-mock.json``). Each
shipped file is a :class:`Shipped`: its name (the file name without suffix), the robot it is
for, and the fields of its sidecar. :func:`resolve` turns what a user typed into a path, the
same way for every verb that takes ``--policy`` or ``--calibration``:

* ``shipped:NAME``: the shipped file called NAME, or the one shipped file for robot NAME
  (``shipped:arm4`` is ``arm4-mock.json`` among the calibrations); refused otherwise, naming
  what is shipped;
* a path that exists: that file (a local ``arm4`` file wins over the shipped one);
* a bare name (no folder, no suffix) that is not a file: as ``shipped:NAME``;
* anything else: the path, for the loader to refuse with its own message.

This module reads files only (JSON, folder listings): it imports no other package of ours,
so ``calibration`` (a layer above) lists its folder through it too.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

PREFIX = "shipped:"
"""What marks a name as a shipped file: ``--policy shipped:arm4``."""


class AssetError(ValueError):
    """A ``shipped:`` name that names nothing shipped; the message lists what is."""


@dataclass(frozen=True)
class Shipped:
    """One shipped file."""

    kind: str
    """``policy`` or ``calibration``: what the file is, for messages."""
    name: str
    """The file name without its suffix (``arm4``, ``arm4-mock``)."""
    path: Path
    robot: str | None
    """The robot the file is for, as the file (or its sidecar) says."""
    info: dict[str, Any] = field(default_factory=dict, compare=False)
    """The sidecar's fields (a policy's ``NAME.eval.json``), empty when there is none."""


def _json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def _package_folder(package: str, folder: str) -> Path:
    return Path(str(resources.files(package) / folder))


def shipped_in(folder: Path, suffix: str, kind: str,
               describe: Callable[[Path], tuple[str | None, dict[str, Any]]]) -> list[Shipped]:
    """The files ``*suffix`` in ``folder``, sorted by name; ``describe(path)`` gives each
    one's robot and info."""
    if not folder.is_dir():
        return []
    out = []
    for path in sorted(folder.glob(f"*{suffix}")):
        name = path.name[: -len(suffix)]
        if not name or "." in name:  # arm4.eval.json is a sidecar, not a calibration
            continue
        robot, info = describe(path)
        out.append(Shipped(kind, name, path, robot, info))
    return out


def _describe_policy(path: Path) -> tuple[str | None, dict[str, Any]]:
    info = _json(path.with_suffix(".eval.json"))
    robots = {e.get("result", {}).get("robot") for e in info.get("evals", [])
              if isinstance(e, dict) and isinstance(e.get("result"), dict)}
    robots.discard(None)
    # The shipped policies are named after their robot; a sidecar that says so wins.
    robot = robots.pop() if len(robots) == 1 else path.stem
    return str(robot), info


def _describe_calibration(path: Path) -> tuple[str | None, dict[str, Any]]:
    data = _json(path)
    robot = data.get("robot")
    name = robot.get("name") if isinstance(robot, dict) else None
    return (name if isinstance(name, str) else None,
            {k: data[k] for k in ("created", "steps") if k in data})


def shipped_policies() -> list[Shipped]:
    """The policies in ``policies/shipped``, with their ``.eval.json`` figures."""
    return shipped_in(_package_folder("policies", "shipped"), ".onnx", "policy",
                      _describe_policy)


def shipped_calibrations() -> list[Shipped]:
    """The calibrations in ``calibration/shipped``, with the robot each names."""
    # By folder, not by import (calibration is a layer above this package): the two packages
    # are installed side by side, from one wheel or one source tree.
    folder = Path(__file__).resolve().parent.parent / "calibration" / "shipped"
    return shipped_in(folder, ".json", "calibration", _describe_calibration)


def find_shipped(name: str, assets: Sequence[Shipped], kind: str) -> Shipped:
    """The shipped file called ``name``, else the only one for robot ``name``."""
    for a in assets:
        if a.name == name:
            return a
    for_robot = [a for a in assets if a.robot == name]
    if len(for_robot) == 1:
        return for_robot[0]
    names = ", ".join(f"{a.name} (robot {a.robot})" for a in assets) or "none"
    if for_robot:
        raise AssetError(f"several shipped {kind} files are for robot {name!r}: "
                         f"{', '.join(a.name for a in for_robot)}; name one")
    raise AssetError(f"no shipped {kind} {name!r} (shipped: {names})")


def resolve(text: str, assets: Sequence[Shipped], kind: str) -> Path:
    """The path ``text`` stands for (module docstring): a ``shipped:`` name, a file, or a bare
    shipped name."""
    if text.startswith(PREFIX):
        return find_shipped(text[len(PREFIX):].strip(), assets, kind).path
    path = Path(text)
    if path.exists():
        return path
    bare = text and "/" not in text and "\\" not in text and not path.suffix
    if bare:
        try:
            return find_shipped(text, assets, kind).path
        except AssetError as err:
            raise AssetError(f"no file {text!r}, and {err}") from None
    return path


def resolve_policy(text: str) -> Path:
    """:func:`resolve` among :func:`shipped_policies`."""
    return resolve(text, shipped_policies(), "policy")


def resolve_calibration(text: str) -> Path:
    """:func:`resolve` among :func:`shipped_calibrations`."""
    return resolve(text, shipped_calibrations(), "calibration")


def shipped_policy_for(robot: str) -> Path | None:
    """The shipped policy for ``robot``, or ``None``."""
    try:
        return find_shipped(robot, shipped_policies(), "policy").path
    except AssetError:
        return None


def shipped_calibration_for(robot: str) -> Path | None:
    """The shipped calibration for ``robot``, or ``None``."""
    try:
        return find_shipped(robot, shipped_calibrations(), "calibration").path
    except AssetError:
        return None


__all__ = ["PREFIX", "AssetError", "Shipped", "find_shipped", "resolve", "resolve_calibration",
           "resolve_policy", "shipped_calibration_for", "shipped_calibrations",
           "shipped_in", "shipped_policies", "shipped_policy_for"]
