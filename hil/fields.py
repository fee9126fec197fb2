"""Field rules for the frozen configs: one statement per field of what it accepts, used both by
the config's own validation and by the YAML loader (:mod:`hil.run_config`), so a bad value
reads the same wherever it came from::

    SafetyConfig.max_speed_rad_s: expected a number > 0, got 'fast'

A config class lists its rules in ``FIELD_RULES`` and calls :func:`check_fields` in
``__post_init__``; a config without rules (:class:`hil.bus.BusConfig`) gets type-only rules
from its annotations (:func:`rules_for`).
"""

from __future__ import annotations

import dataclasses
import math
import re
import reprlib
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal, Protocol, Union, get_args, get_origin

_FLOAT_TEXT = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")

SHOWN_CHARS = 80
"""Most characters of a refused value an error message shows (:func:`shown`)."""

_SHOWN = reprlib.Repr()
_SHOWN.maxlevel = 3
_SHOWN.maxlist = _SHOWN.maxtuple = _SHOWN.maxdict = _SHOWN.maxset = 6
_SHOWN.maxstring = _SHOWN.maxother = _SHOWN.maxlong = SHOWN_CHARS


def shown(value: Any) -> str:
    """``repr(value)`` as an error message shows a value that came from outside: at most
    :data:`SHOWN_CHARS` characters, a few levels and items of a container (``[1, 2, ...]``).

    A message never formats a whole foreign value: a YAML alias bomb is a few hundred bytes
    whose full repr is gigabytes, and a megabyte string makes a message nobody reads."""
    try:
        text = _SHOWN.repr(value)
    except ValueError:  # an integer of more digits than Python converts to text
        text = f"<an {type(value).__name__} too long to show>"
    if len(text) > SHOWN_CHARS:
        text = text[:SHOWN_CHARS - 3] + "..."
    return text


class ConfigFieldError(ValueError):
    """Field ``field`` of ``owner`` (a class or a file section) got ``value``; it accepts
    ``expected``. The message shows the value shortened (:func:`shown`)."""

    def __init__(self, owner: str, field: str, expected: str, value: Any) -> None:
        super().__init__(f"{owner}.{field}: expected {expected}, got {shown(value)}")
        self.owner = owner
        self.field = field
        self.expected = expected
        self.value = value


class Rule(Protocol):
    def describe(self) -> str:
        """What the field accepts, as words (``"a number > 0"``)."""
        ...

    def convert(self, value: Any) -> Any:
        """The value as the field holds it; raises ``ValueError`` (any message) if refused."""
        ...


def _number(value: Any) -> float:
    if isinstance(value, bool):
        raise ValueError("a boolean is not a number")
    if isinstance(value, int | float):
        return float(value)
    # PyYAML reads 1e-3 (no dot) as a string, following YAML 1.1: take it as the number meant.
    if isinstance(value, str) and _FLOAT_TEXT.fullmatch(value.strip()):
        return float(value)
    raise ValueError("not a number")


def _bound(x: float) -> str:
    """A range's end as a person writes it: ``12000000``, not ``1.2e+07``; ``0.001``."""
    return str(int(x)) if x == int(x) and abs(x) < 1e15 else f"{x:g}"


@dataclass(frozen=True)
class Number:
    """A finite number, optionally bounded (``gt``/``ge`` below, ``le`` above), an integer when
    ``integer``; ``None`` allowed when ``optional``."""

    gt: float | None = None
    ge: float | None = None
    le: float | None = None
    integer: bool = False
    optional: bool = False

    def describe(self) -> str:
        words = ["an integer" if self.integer else "a number"]
        if self.gt is not None:
            words.append(f"> {_bound(self.gt)}")
        if self.ge is not None:
            words.append(f">= {_bound(self.ge)}")
        if self.le is not None:
            words.append(("and " if len(words) > 1 else "") + f"<= {_bound(self.le)}")
        text = " ".join(words)
        return f"{text}, or null" if self.optional else text

    def convert(self, value: Any) -> Any:
        if value is None and self.optional:
            return None
        x = _number(value)
        if not math.isfinite(x):
            raise ValueError("not finite")
        if self.integer:
            if x != int(x) or isinstance(value, float):
                raise ValueError("not an integer")
            out: float = int(x)
        else:
            out = x
        if (self.gt is not None and not x > self.gt) or (self.ge is not None and not x >= self.ge) \
                or (self.le is not None and not x <= self.le):
            raise ValueError("out of range")
        return out


@dataclass(frozen=True)
class Choice:
    """One of ``options`` (strings)."""

    options: tuple[str, ...]

    def describe(self) -> str:
        return "one of " + ", ".join(repr(o) for o in self.options)

    def convert(self, value: Any) -> Any:
        if value not in self.options:
            raise ValueError("not an option")
        return value


@dataclass(frozen=True)
class Flag:
    """``true`` or ``false``."""

    def describe(self) -> str:
        return "true or false"

    def convert(self, value: Any) -> Any:
        if not isinstance(value, bool):
            raise ValueError("not a boolean")
        return value


@dataclass(frozen=True)
class Numbers:
    """A list of finite numbers (kept as a tuple of floats); ``None`` when ``optional``."""

    optional: bool = False

    def describe(self) -> str:
        return "a list of numbers" + (", or null" if self.optional else "")

    def convert(self, value: Any) -> Any:
        if value is None and self.optional:
            return None
        if isinstance(value, str | bytes) or not isinstance(value, list | tuple):
            raise ValueError("not a list")
        out = tuple(_number(v) for v in value)
        if not all(math.isfinite(v) for v in out):
            raise ValueError("not finite")
        return out


def check_fields(obj: Any, rules: Mapping[str, Rule]) -> None:
    """Check (and normalise: ``int`` to ``float``, lists to tuples) every field of the frozen
    dataclass ``obj`` that has a rule; raises :class:`ConfigFieldError` for the first bad one."""
    owner = type(obj).__name__
    for name, rule in rules.items():
        value = getattr(obj, name)
        try:
            converted = rule.convert(value)
        except (ValueError, TypeError) as err:
            raise ConfigFieldError(owner, name, rule.describe(), value) from err
        if converted is not value:
            object.__setattr__(obj, name, converted)


def rules_for(cls: type) -> dict[str, Rule]:
    """``cls.FIELD_RULES``, or type-only rules from the annotations of the dataclass ``cls``
    (``int``, ``float``, ``bool``, ``Literal[...]``, optionally ``| None``)."""
    declared = getattr(cls, "FIELD_RULES", None)
    if declared is not None:
        return dict(declared)
    hints = typing.get_type_hints(cls)
    out: dict[str, Rule] = {}
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        optional = False
        if get_origin(hint) in (Union, types.UnionType) and type(None) in get_args(hint):
            optional = True
            rest = [a for a in get_args(hint) if a is not type(None)]
            hint = rest[0] if len(rest) == 1 else Any
        if hint is bool:
            out[f.name] = Flag()
        elif hint is int:
            out[f.name] = Number(integer=True, optional=optional)
        elif hint is float:
            out[f.name] = Number(optional=optional)
        elif get_origin(hint) is Literal:
            out[f.name] = Choice(tuple(str(a) for a in get_args(hint)))
    return out
