"""Real processes for the live tests: spawn bounded in time, always killed by process group."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


class Procs:
    """The processes one test started; `stop_all()` ends every one of them."""

    def __init__(self, logdir: Path):
        self.logdir = logdir
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, module: str, *args: str, prefix: list[str] | None = None):
        log = open(self.logdir / f"{name}.log", "wb")
        cmd = [*(prefix or []), sys.executable, "-m", module, *args]
        self.procs[name] = subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL, start_new_session=True)
        log.close()
        return self.procs[name]

    def wait(self, name: str, timeout: float) -> int:
        return self.procs[name].wait(timeout)

    def kill(self, name: str, sig=signal.SIGKILL) -> None:
        p = self.procs[name]
        if p.poll() is None:
            try:
                os.killpg(p.pid, sig)
            except ProcessLookupError:
                pass

    def log(self, name: str) -> str:
        return (self.logdir / f"{name}.log").read_text(errors="replace")

    def stop_all(self) -> None:
        for name, p in self.procs.items():
            if p.poll() is None:
                self.kill(name, signal.SIGINT)
        end = time.monotonic() + 5
        for name, p in self.procs.items():
            try:
                p.wait(max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                self.kill(name, signal.SIGKILL)
                p.wait(5)


@contextmanager
def processes(logdir: Path):
    logdir.mkdir(parents=True, exist_ok=True)
    ps = Procs(logdir)
    try:
        yield ps
    finally:
        ps.stop_all()


def summary(path: Path) -> dict:
    return json.loads((path / "summary.json").read_text())


def demo(out: Path, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """`teleop demo ...` as a real subprocess (it cleans up its own children)."""
    return subprocess.run([sys.executable, "-m", "shared.cli", "demo", *args, "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def assert_rate(out: Path, role: str) -> None:
    """The stations issue's rate figure: overruns below 1 % of ticks, the station's own.

    This machine (a shared VM) stalls now and then for milliseconds, every process at once: two
    bare pacer loops with no network missed 0.4 % of their 1 ms deadlines over 30 s, in bursts up
    to 50 ms. `teleop demo` runs an idle reference loop at a real-time priority above the
    stations' (so our processes cannot delay it) and counts which overruns fell inside a stall it
    saw too (DIR/machine.json). Asserted: the station's own overruns (the rest) < 1 % of ticks,
    and, so that a badly broken run cannot hide behind stalls, all overruns < 10 %."""
    s = json.loads((out / role / "summary.json").read_text())
    m = json.loads((out / "machine.json").read_text())
    live, mine = s["live"], m[role]
    assert mine["overruns"] == live["overruns"], (mine, live["overruns"])
    assert mine["own_overrun_fraction"] < 0.01, (mine, m, live["tick_lateness_s"])
    assert live["overrun_fraction"] < 0.10, (live, m)
