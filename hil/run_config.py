"""One YAML file for a run's settings: the runner, the safety filter and the bus.

::

    version: 1            # optional; the only version so far
    runner:               # hil.runner.RunnerConfig
      rate_hz: 100
      tracking_error_rad: 0.1
    safety:               # hil.safety.SafetyConfig
      max_speed_rad_s: 1.5
      limit_margin: 0.05
    bus:                  # hil.bus.BusConfig
      retries: 6

Every section and key is optional; an unknown section or key is refused by name, and a bad
value is refused naming its field (``safety.max_speed_rad_s: expected a number > 0, got
'fast'``). :func:`load_run_config` returns the three configs and which keys the file set, so
that command-line flags can override exactly those they name.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from hil.bus.config import BusConfig
from hil.fields import ConfigFieldError, rules_for
from hil.runner import RunnerConfig
from hil.safety import SafetyConfig

SECTIONS: dict[str, type] = {"runner": RunnerConfig, "safety": SafetyConfig, "bus": BusConfig}
VERSION = 1


class RunConfigError(ValueError):
    """A run config file that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class RunConfigFile:
    """The configs of one file (defaults where it says nothing) and the keys it set, by
    section (``given["safety"]``: ``{"max_speed_rad_s", ...}``)."""

    runner: RunnerConfig = field(default_factory=RunnerConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    bus: BusConfig = field(default_factory=BusConfig)
    given: dict[str, frozenset[str]] = field(default_factory=dict)
    path: Path | None = None


def section_from_dict(section: str, data: Any, where: str = "") -> Any:
    """The config of ``section`` (``"runner"``, ``"safety"``, ``"bus"``) from a mapping;
    errors name ``section.field`` (prefixed by ``where``)."""
    cls = SECTIONS[section]
    prefix = f"{where}: " if where else ""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise RunConfigError(f"{prefix}{section}: expected a mapping of settings, got {data!r}")
    known = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(str(k) for k in data if k not in known)
    if unknown:
        raise RunConfigError(f"{prefix}{section}: unknown setting(s) {', '.join(unknown)}; "
                             f"known: {', '.join(known)}")
    rules = rules_for(cls)
    values: dict[str, Any] = {}
    for key, value in data.items():
        rule = rules.get(key)
        if rule is None:
            values[key] = value
            continue
        try:
            values[key] = rule.convert(value)
        except (ValueError, TypeError) as err:
            raise RunConfigError(f"{prefix}{section}.{key}: expected {rule.describe()}, got "
                                 f"{value!r}") from err
    try:
        return cls(**values)
    except ConfigFieldError as err:
        raise RunConfigError(f"{prefix}{section}.{err.field}: expected {err.expected}, got "
                             f"{err.value!r}") from err
    except ValueError as err:  # a check across fields, or a config's own wording
        raise RunConfigError(f"{prefix}{section}: {err}") from err


def load_run_config(path: str | Path) -> RunConfigFile:
    """Read a run config file (see the module docstring); :class:`RunConfigError` names the
    file and the bad field."""
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except OSError as err:
        raise RunConfigError(f"{p}: cannot read: {err}") from err
    except yaml.YAMLError as err:
        raise RunConfigError(f"{p}: not valid YAML: {err}") from err
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise RunConfigError(f"{p}: expected sections {', '.join(SECTIONS)}, got {data!r}")
    version = data.pop("version", VERSION)
    if version != VERSION:
        raise RunConfigError(f"{p}: version: expected {VERSION}, got {version!r}")
    unknown = sorted(str(k) for k in data if k not in SECTIONS)
    if unknown:
        raise RunConfigError(f"{p}: unknown section(s) {', '.join(unknown)}; known: "
                             f"{', '.join(SECTIONS)} (and version)")
    configs = {name: section_from_dict(name, data.get(name), str(p)) for name in SECTIONS}
    given = {name: frozenset(data.get(name) or {}) for name in SECTIONS}
    return RunConfigFile(runner=configs["runner"], safety=configs["safety"], bus=configs["bus"],
                         given=given, path=p)
