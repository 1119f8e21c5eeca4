"""Network section of a scenario: per-direction channel parameters (constant delay for now)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .schema import Field, non_negative

DIRECTIONS = ("m2s", "s2m")

NETWORK_FIELDS: dict[str, Field] = {
    "network.m2s.delay_s": Field("float", 0.5, "master -> slave delay T_m (constant part), s",
                                 check=non_negative),
    "network.s2m.delay_s": Field("float", 0.7, "slave -> master delay T_s (constant part), s",
                                 check=non_negative),
}


def resolve_network(values: dict[str, Any], folder: Path | None) -> None:
    """Complete and check the network keys of a resolved scenario in place."""


def direction_spec(values: dict[str, Any], direction: str) -> dict[str, Any]:
    """The channel parameters of one direction, as the Channel takes them."""
    return {"delay_s": values[f"network.{direction}.delay_s"]}


def nominal_delay_s(values: dict[str, Any], direction: str) -> float:
    return values[f"network.{direction}.delay_s"]
