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

The file comes from outside, so it is read within stated bounds before any value is looked at:
a regular file of at most :data:`MAX_FILE_BYTES`, UTF-8 text, YAML without aliases (``*name``: a few hundred
bytes of nested aliases expand to gigabytes), at most :data:`MAX_NODES` nodes nested at most
:data:`MAX_DEPTH` deep, and no key twice in one mapping (YAML would silently keep the last).
Each bound is refused with one line naming the file; a refused value is shown shortened
(:func:`hil.fields.shown`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from hil.bus.config import BusConfig
from hil.fields import ConfigFieldError, rules_for, shown
from hil.runner import RunnerConfig
from hil.safety import SafetyConfig

SECTIONS: dict[str, type] = {"runner": RunnerConfig, "safety": SafetyConfig, "bus": BusConfig}
VERSION = 1

MAX_FILE_BYTES = 1 << 20
"""Largest run config file read (1 MiB); the documented example is under 2 KiB."""
MAX_NODES = 10_000
"""Most YAML nodes (scalars, lists, mappings) in a run config; every setting of all three
sections, with an observation pose of a hundred joints, is a few hundred."""
MAX_DEPTH = 16
"""Deepest nesting of lists and mappings; a run config needs three (section, key, list)."""
_SHOWN_KEYS = 8
"""Unknown keys named in a refusal before the rest are counted."""

# libyaml where it is installed (the C parser reads a large refused file in milliseconds).
_BaseLoader: Any = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class _Refused(Exception):
    """A YAML document refused while it is built; the message says where and why."""


class _Loader(_BaseLoader):
    """PyYAML's safe loader, refusing a key given twice in one mapping."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> Any:
        seen: dict[Any, yaml.Node] = {}
        for key_node, _ in node.value:
            if not isinstance(key_node, yaml.ScalarNode):
                continue  # a list or mapping as a key: the constructor refuses it
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                first = seen[key].start_mark.line + 1
                raise _Refused(f"line {key_node.start_mark.line + 1}: key {shown(key)} given "
                               f"twice (first on line {first}); YAML would keep the last")
            seen[key] = key_node
        return super().construct_mapping(node, deep=deep)


def _check_shape(text: str) -> str | None:
    """Why the YAML ``text`` is refused before it is built (an alias, too many nodes, too
    deep), or ``None``. Reads the parser's events only: nothing is expanded or constructed."""
    nodes = depth = 0
    for event in yaml.parse(text, Loader=_BaseLoader):
        if isinstance(event, yaml.AliasEvent):
            mark = event.start_mark
            where = f"line {mark.line + 1}: " if mark is not None else ""
            return (f"{where}YAML aliases (*{shown(event.anchor)[1:-1]}) are not accepted in a "
                    "run config: write each value out")
        if isinstance(event, yaml.NodeEvent):
            nodes += 1
            if nodes > MAX_NODES:
                return f"more than {MAX_NODES} YAML nodes (a run config has a few hundred)"
        if isinstance(event, yaml.CollectionStartEvent):
            depth += 1
            if depth > MAX_DEPTH:
                return f"lists or mappings nested more than {MAX_DEPTH} deep"
        elif isinstance(event, yaml.CollectionEndEvent):
            depth -= 1
    return None


def _names(keys: list[str]) -> str:
    """``keys`` for a message: each shortened, at most :data:`_SHOWN_KEYS` of them."""
    out = ", ".join(shown(k)[1:-1] if isinstance(k, str) else shown(k) for k in keys[:_SHOWN_KEYS])
    return out if len(keys) <= _SHOWN_KEYS else f"{out} and {len(keys) - _SHOWN_KEYS} more"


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
        raise RunConfigError(f"{prefix}{section}: expected a mapping of settings, got "
                             f"{shown(data)}")
    known = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(str(k) for k in data if k not in known)
    if unknown:
        raise RunConfigError(f"{prefix}{section}: unknown setting(s) {_names(unknown)}; "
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
                                 f"{shown(value)}") from err
    try:
        return cls(**values)
    except ConfigFieldError as err:
        raise RunConfigError(f"{prefix}{section}.{err.field}: expected {err.expected}, got "
                             f"{shown(err.value)}") from err
    except ValueError as err:  # a check across fields, or a config's own wording
        raise RunConfigError(f"{prefix}{section}: {err}") from err


def load_run_config(path: str | Path) -> RunConfigFile:
    """Read a run config file (see the module docstring); :class:`RunConfigError` names the
    file and the bad field."""
    p = Path(path)
    data = _read_yaml(p)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise RunConfigError(f"{p}: expected sections {', '.join(SECTIONS)}, got {shown(data)}")
    version = data.pop("version", VERSION)
    if version != VERSION or isinstance(version, bool):
        raise RunConfigError(f"{p}: version: expected {VERSION}, got {shown(version)}")
    unknown = sorted(str(k) for k in data if k not in SECTIONS)
    if unknown:
        raise RunConfigError(f"{p}: unknown section(s) {_names(unknown)}; known: "
                             f"{', '.join(SECTIONS)} (and version)")
    configs = {name: section_from_dict(name, data.get(name), str(p)) for name in SECTIONS}
    given = {name: frozenset(data.get(name) or {}) for name in SECTIONS}
    return RunConfigFile(runner=configs["runner"], safety=configs["safety"], bus=configs["bus"],
                         given=given, path=p)


def _yaml_words(err: yaml.YAMLError) -> str:
    """What PyYAML says is wrong and where, without the name it gives the text it parsed."""
    mark = getattr(err, "problem_mark", None)
    problem = getattr(err, "problem", None)
    if mark is None or problem is None:
        return str(err)
    context = getattr(err, "context", None)
    return f"line {mark.line + 1}, column {mark.column + 1}: " + \
        (f"{context}: {problem}" if context else str(problem))


def _read_yaml(p: Path) -> Any:
    """The YAML document of ``p``, within the bounds of the module docstring."""
    if p.exists() and not p.is_dir() and not p.is_file():
        # A FIFO or a device: reading it could block (a FIFO nobody writes) or never end.
        raise RunConfigError(f"{p}: not a regular file")
    try:
        with p.open("rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)
    except OSError as err:
        raise RunConfigError(f"{p}: cannot read: {err.strerror or err}") from err
    if len(raw) > MAX_FILE_BYTES:
        raise RunConfigError(f"{p}: larger than {MAX_FILE_BYTES / 2**20:g} MiB; a run config is a "
                             "few hundred bytes")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise RunConfigError(f"{p}: not UTF-8 text (byte 0x{raw[err.start]:02x} at offset "
                             f"{err.start})") from err
    try:
        why = _check_shape(text)
        if why is None:
            return yaml.load(text, Loader=_Loader)  # a safe loader (_Loader)
    except _Refused as err:
        raise RunConfigError(f"{p}: {err}") from err
    except yaml.YAMLError as err:
        raise RunConfigError(f"{p}: not valid YAML: {_yaml_words(err)}") from err
    except (ValueError, RecursionError) as err:
        # PyYAML builds an integer of more than 4300 digits with int(), which refuses it.
        raise RunConfigError(f"{p}: a value cannot be read: {shown(str(err))[1:-1]}") from err
    raise RunConfigError(f"{p}: {why}")
