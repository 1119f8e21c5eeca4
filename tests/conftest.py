"""Shared test helpers: the scenario loader and a runner for the `teleop` command."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def teleop(*args: str, timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    """Run `python -m shared.cli ARGS` as a real subprocess, bounded in time."""
    return subprocess.run([sys.executable, "-m", "shared.cli", *args], cwd=kw.pop("cwd", ROOT),
                          capture_output=True, text=True, timeout=timeout, **kw)


@pytest.fixture
def run_teleop():
    return teleop
