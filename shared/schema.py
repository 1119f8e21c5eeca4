"""The building blocks of the scenario schema: a typed, documented field and the config error."""

from __future__ import annotations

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
