"""The building blocks of the scenario schema: a typed, documented field and the config error."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable


class ConfigError(Exception):
    """A bad scenario value: `field` names the dotted key (or file) at fault."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


@dataclass(frozen=True)
class Field:
    kind: str  # "float", "int", "bool", "str", "floats" (list), "any"
    default: Any
    doc: str
    choices: tuple[str, ...] | None = None
    length: int | None = None  # for "floats"
    check: Callable[[Any], str | None] | None = None  # returns an error sentence or None


def positive(v):
    return None if v > 0 else "must be > 0"


def non_negative(v):
    return None if v >= 0 else "must be >= 0"


def all_positive(v):
    return None if all(x > 0 for x in v) else "every entry must be > 0"


def all_non_negative(v):
    return None if all(x >= 0 for x in v) else "every entry must be >= 0"


def check_value(where: str, kind: str, v: Any, choices=None, check=None, length=None) -> Any:
    """The value `v` of a field of `kind`, type- and range-checked (ints read as floats where a
    float is due); a ConfigError naming `where` otherwise. The one check behind every scenario
    key and every profile parameter."""
    if kind == "float":
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(where, f"expected a number, got {v!r}")
        v = float(v)
        if not math.isfinite(v):
            raise ConfigError(where, f"must be finite, got {v!r}")
    elif kind == "int":
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(where, f"expected an integer, got {v!r}")
    elif kind == "bool":
        if not isinstance(v, bool):
            raise ConfigError(where, f"expected true or false, got {v!r}")
    elif kind == "str":
        if not isinstance(v, str):
            raise ConfigError(where, f"expected a string, got {v!r}")
        if choices and v not in choices:
            raise ConfigError(where, f"must be one of {', '.join(choices)}; got {v!r}")
    elif kind == "floats":
        if not isinstance(v, list) or any(
            isinstance(x, bool) or not isinstance(x, (int, float)) for x in v
        ):
            raise ConfigError(where, f"expected a list of numbers, got {v!r}")
        v = [float(x) for x in v]
        if length is not None and len(v) != length:
            raise ConfigError(where, f"expected {length} numbers, got {len(v)}")
        if not all(math.isfinite(x) for x in v):
            raise ConfigError(where, "every entry must be finite")
    if check is not None:
        msg = check(v)
        if msg:
            raise ConfigError(where, msg)
    return v
