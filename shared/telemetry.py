"""Rerun telemetry off the control thread: the Rerun flags, one recording per session, batching.

The control loop calls `Telemetry.tick(row)` once per tick: it copies the row into a
preallocated numpy ring buffer (well under a microsecond; nothing else). A background thread
drains the ring every `send_period_s` (25 ms) and sends each entity as one `send_columns` batch;
the arm drawing is decimated to `arm_period_s` (25 Hz). The ring is bounded: when the sender
falls behind by a whole ring, new rows are dropped, counted, and the count is logged to
`/events`. Nothing on the tick path ever waits on Rerun.

Every process of a run (master, slave, netem, or the offline twin) opens a recording with
application id `teleop` and recording id = the session name, so the viewer or a recorder that
they all connect to holds one recording. Entity paths and the `sim_time` timeline: ARCHITECTURE §3.

Flags (`add_rerun_args`) follow `rr.script_add_args` except that (a) Rerun's `--connect` is
spelled `--rerun-connect`, because `--connect ENDPOINT` is Zenoh's flag on every process, and
(b) with no Rerun flag telemetry is off (Rerun's scripts spawn a viewer by default; ours must run
headless on a station machine): `--spawn` asks for a native viewer explicitly.
"""

from __future__ import annotations

import argparse
import atexit
import math
import os
import sys
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from .station import COL, COLUMNS

APP_ID = "teleop"
TIMELINE = "sim_time"
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
SEND_PERIOD_S = 0.025
ARM_PERIOD_S = 0.04
RING_ROWS = 8192  # 8 s of ticks at 1 kHz before anything is dropped
ROLES = ("master", "slave", "netem", "twin")
_FLAGS = ("save", "rerun_connect", "url", "serve", "stdout", "spawn")


# ----- flags -------------------------------------------------------------------------------------
def add_rerun_args(parser: argparse.ArgumentParser) -> None:
    """Rerun's own flags (rr.script_add_args style). Telemetry is off unless one is given."""
    g = parser.add_argument_group(
        "Rerun", "live traces; off unless one of --save, --rerun-connect/--url, --serve, "
        "--stdout, --spawn is given (they combine, except --stdout)")
    g.add_argument("--save", metavar="PATH", default=None, help="save the recording to a .rrd file")
    g.add_argument("--rerun-connect", action="store_true",
                   help=f"stream to a Rerun viewer or recorder at --url (default {DEFAULT_URL}); "
                        "Rerun's --connect, renamed: --connect is Zenoh's")
    g.add_argument("--url", metavar="URL", default=None,
                   help="Rerun gRPC URL to stream to, rerun+http://HOST:9876/proxy (implies "
                        "--rerun-connect)")
    g.add_argument("--serve", action="store_true",
                   help="host a Rerun gRPC server in this process and open a web viewer on it "
                        "(no browser with --headless or without a display)")
    g.add_argument("--headless", action="store_true",
                   help="never open a window or a browser")
    g.add_argument("--stdout", action="store_true",
                   help="write the recording to standard output (pipe into `rerun -`)")
    g.add_argument("--spawn", action="store_true",
                   help="start a native Rerun viewer on this machine (needs a display)")


def rerun_enabled(args) -> bool:
    return any(getattr(args, f, None) for f in _FLAGS)


def rerun_argv(args) -> list[str]:
    """The Rerun flags of `args` as a command line, to hand on to a child process."""
    out: list[str] = []
    if getattr(args, "save", None):
        out += ["--save", str(args.save)]
    if getattr(args, "rerun_connect", False) and not getattr(args, "url", None):
        out.append("--rerun-connect")
    if getattr(args, "url", None):
        out += ["--url", args.url]
    for f in ("serve", "headless", "stdout", "spawn"):
        if getattr(args, f, False):
            out.append("--" + f)
    return out


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) or sys.platform in (
        "darwin", "win32")


# ----- the ring ----------------------------------------------------------------------------------
class Ring:
    """Single-producer single-consumer ring of float rows; `push` never blocks, drops when full.

    The producer only writes `w` and the consumer only writes `r` (each a Python int, so an
    assignment is atomic under the GIL); the consumer copies rows [r, w) out before moving r.
    """

    def __init__(self, n_cols: int, rows: int = RING_ROWS):
        cap = 1 << max(4, int(rows - 1).bit_length())
        self.buf = np.full((cap, n_cols), np.nan)
        self.cap = cap
        self.mask = cap - 1
        self.w = 0
        self.r = 0
        self.dropped = 0

    def push(self, row) -> None:
        w = self.w
        if w - self.r >= self.cap:
            self.dropped += 1
            return
        self.buf[w & self.mask] = row
        self.w = w + 1

    def pop(self) -> np.ndarray | None:
        r, w = self.r, self.w
        if w == r:
            return None
        idx = np.arange(r, w) & self.mask
        out = self.buf[idx]  # a copy (fancy indexing)
        self.r = w
        return out


def _noop(*_a, **_k) -> None:
    return None


# ----- sending -----------------------------------------------------------------------------------
def _event_level(text: str) -> str:
    low = text.lower()
    if "diverged" in low:
        return "ERROR"
    if any(w in low for w in ("violat", "safe stop", "overrun", "dropped", "watchdog", "lost", "stop")):
        return "WARN"
    return "INFO"


def time_column(t_s):
    """sim_time column from seconds, rounded to the nanosecond (Rerun would truncate 0.009 s to
    8 999 999 ns); the same tick time gives the same index in every process."""
    import rerun as rr

    ns = np.round(np.asarray(t_s, dtype=np.float64) * 1e9).astype(np.int64)
    return rr.TimeColumn(TIMELINE, duration=ns.astype("timedelta64[ns]"))


def arm_points(q1: np.ndarray, q2: np.ndarray, l1: float, l2: float) -> np.ndarray:
    """(n, 3, 2) base, elbow and tip of each row, y up in the arm's frame drawn as -y (Rerun's
    2-D views have y pointing down)."""
    ex, ey = l1 * np.cos(q1), l1 * np.sin(q1)
    tx, ty = ex + l2 * np.cos(q1 + q2), ey + l2 * np.sin(q1 + q2)
    z = np.zeros_like(q1)
    return np.stack([np.stack([z, z], -1), np.stack([ex, -ey], -1), np.stack([tx, -ty], -1)], 1)


class _ArmDecimator:
    """Keeps the first row of each arm_period_s bin of sim_time, across batches."""

    def __init__(self, period_s: float):
        self.period_s = period_s
        self.last_bin = -math.inf

    def pick(self, t: np.ndarray) -> np.ndarray:
        bins = np.floor(t / self.period_s + 1e-9)
        keep = np.empty(len(t), dtype=bool)
        if len(t):
            keep[0] = bins[0] > self.last_bin
            keep[1:] = bins[1:] > bins[:-1]
            self.last_bin = max(self.last_bin, bins[-1])
        return np.nonzero(keep)[0]


def send_rows(rec, side: str, rows: np.ndarray, l1: float, l2: float, arm: _ArmDecimator) -> None:
    """Send one batch of station rows (columns `shared.station.COLUMNS`) as columns of `side`'s
    entities. Used by the live background thread and, with the whole trace, by the offline twin."""
    import rerun as rr

    if rows.shape[0] == 0:
        return
    t = rows[:, COL["t"]]
    idx = [time_column(t)]

    def scalars(path: str, cols) -> None:
        rec.send_columns(path, indexes=idx, columns=rr.Scalars.columns(scalars=cols))

    rho = rows[:, COL["rho"]]
    for j in (1, 2):
        scalars(f"/{side}/error/j{j}", np.stack([rows[:, COL[f"e{j}"]], rho, -rho], 1))
    scalars(f"/{side}/q", rows[:, [COL["q1"], COL["q2"]]])
    scalars(f"/{side}/tau", rows[:, [COL["tau1"], COL["tau2"]]])
    scalars(f"/{side}/theta", rows[:, COL["theta"]])
    scalars(f"/{side}/W_norm", rows[:, COL["W_norm"]])
    k = arm.pick(t)
    if len(k):
        pts = arm_points(rows[k, COL["q1"]], rows[k, COL["q2"]], l1, l2)
        n = len(k)
        tk = [time_column(t[k])]
        rec.send_columns(f"/world/{side}", indexes=tk,
                         columns=rr.LineStrips2D.columns(strips=pts).partition([1] * n))
        rec.send_columns(f"/world/{side}", indexes=tk,
                         columns=rr.Points2D.columns(positions=pts.reshape(n * 3, 2)).partition([3] * n))


def send_net(rec, direction: str, rows: np.ndarray) -> None:
    """rows: (n, 3) of t_s, target_ms, measured_ms -> /net/<direction>/delay_ms [target, measured]."""
    import rerun as rr

    if rows.shape[0] == 0:
        return
    rec.send_columns(f"/net/{direction}/delay_ms",
                     indexes=[time_column(rows[:, 0])],
                     columns=rr.Scalars.columns(scalars=rows[:, 1:3]))


def send_events(rec, events: list[tuple[float, str, str]]) -> None:
    """(t_s, text, level) -> /events, one batch."""
    import rerun as rr

    if not events:
        return
    events = sorted(events, key=lambda e: e[0])
    rec.send_columns("/events", indexes=[time_column([e[0] for e in events])],
                     columns=rr.TextLog.columns(text=[e[1] for e in events],
                                                level=[e[2] for e in events]))


# ----- the recording ---------------------------------------------------------------------------
class Telemetry:
    """Rerun logging of one process of a run. Off (every method a no-op) without a Rerun flag.

    `start()` before the loop (opens the sinks, sends styling and the blueprint, starts the
    sender thread); `tick(row)` once per control tick (role master/slave); `event(t, text)`;
    `net(t, direction, target_ms, measured_ms)` and `counters(t, direction, stats)` from netem;
    `close()` after the loop (drains, joins, flushes; the file is complete afterwards).
    """

    def __init__(self, args, session: str, role: str, scenario_values: dict, *,
                 send_period_s: float = SEND_PERIOD_S, arm_period_s: float = ARM_PERIOD_S,
                 ring_rows: int = RING_ROWS, window_s: float | None = 10.0):
        if role not in ROLES:
            raise ValueError(f"role must be one of {', '.join(ROLES)}, not {role!r}")
        self.args = args
        self.session = str(session)
        self.role = role
        self.values = scenario_values
        self.l1 = float(scenario_values.get("arm.l1", 0.5))
        self.l2 = float(scenario_values.get("arm.l2", 0.5))
        self.send_period_s = send_period_s
        self.window_s = window_s
        self.enabled = rerun_enabled(args)
        self.rec = None
        self.url: str | None = None  # where a viewer can connect (with --serve)
        self.rows = Ring(len(COLUMNS), ring_rows)
        self.netrows = {d: Ring(3, ring_rows) for d in ("m2s", "s2m")}
        self._events: deque = deque()
        self._events_max = 4096
        self.events_dropped = 0
        self._arm = {s: _ArmDecimator(arm_period_s) for s in ("master", "slave")}
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._reported_drops = 0
        self._last_t = 0.0
        self._closed = False
        self.stats = {"batches": 0, "rows_sent": 0, "max_batch_ms": 0.0, "thread_cpu_s": 0.0,
                      "errors": 0, "last_error": None}
        if not self.enabled:
            self.tick = _noop
            self.net = _noop
            self.event = _noop
            self.counters = _noop
        elif role in ("master", "slave"):
            self.tick = self.rows.push  # the whole per-tick cost: one numpy row copy

    def tick(self, row: tuple) -> None:
        """One control tick's row (columns `shared.station.COLUMNS`); ~1 us, never blocks."""
        self.rows.push(row)

    @property
    def dropped(self) -> int:
        return self.rows.dropped + sum(r.dropped for r in self.netrows.values()) + self.events_dropped

    # ----- before the loop ------------------------------------------------------------------
    def start(self) -> Telemetry:
        if not self.enabled or self.rec is not None:
            return self
        import rerun as rr

        from .blueprint import blueprint, styling

        a = self.args
        bp = blueprint(arm_reach_m=self.l1 + self.l2, window_s=self.window_s)
        rec = rr.RecordingStream(APP_ID, recording_id=self.session)
        if getattr(a, "stdout", False):
            if any(getattr(a, f, None) for f in _FLAGS if f != "stdout"):
                raise ValueError("--stdout cannot be combined with another Rerun flag")
            rec.stdout(default_blueprint=bp)
        else:
            sinks = []
            urls: list[str] = []
            if getattr(a, "spawn", False):
                if has_display() and not getattr(a, "headless", False):
                    rec.spawn(connect=False)
                    urls.append(DEFAULT_URL)
                else:
                    print("teleop: --spawn ignored: no display (use --serve or --save)",
                          file=sys.stderr)
            if getattr(a, "url", None) or getattr(a, "rerun_connect", False):
                url = a.url or DEFAULT_URL
                if url not in urls:
                    urls.append(url)
            sinks += [rr.GrpcSink(u) for u in urls]
            if getattr(a, "serve", False):
                srv = rr.GrpcServerSink()
                sinks.append(srv)
                self.url = srv.uri
            if getattr(a, "save", None):
                Path(a.save).parent.mkdir(parents=True, exist_ok=True)
                sinks.append(rr.FileSink(str(a.save)))
            rec.set_sinks(*sinks, default_blueprint=bp)
            if self.url is not None:
                open_browser = has_display() and not getattr(a, "headless", False)
                rr.serve_web_viewer(connect_to=self.url, open_browser=open_browser)
                print(f"teleop: Rerun gRPC server at {self.url}", file=sys.stderr)
        rec.send_recording_name(self.session)
        for path, arch in styling():
            rec.log(path, arch, static=True)
        self.rec = rec
        self._thread = threading.Thread(target=self._run, name=f"telemetry-{self.role}", daemon=True)
        self._thread.start()
        atexit.register(self.close)
        return self

    # ----- from the loop (cheap) --------------------------------------------------------------
    def event(self, t: float, text: str, level: str | None = None) -> None:
        """A line in /events at sim_time t (violations, safe stops, overruns, watchdog...)."""
        if len(self._events) >= self._events_max:
            self.events_dropped += 1
            return
        self._events.append(("text", float(t), str(text), level or _event_level(text)))

    def net(self, t: float, direction: str, target_ms: float, measured_ms: float) -> None:
        """netem: one packet's target and measured one-way delay, at its session time t."""
        self.netrows[direction].push((t, target_ms, measured_ms))

    def counters(self, t: float, direction: str, stats: dict) -> None:
        """netem: its per-direction counters (received, delivered, lost, ...), ~10 Hz."""
        if len(self._events) >= self._events_max:
            self.events_dropped += 1
            return
        self._events.append(("counters", float(t), direction, dict(stats)))

    # ----- the sender thread ------------------------------------------------------------------
    def _run(self) -> None:
        try:  # threads inherit SCHED_FIFO from a real-time loop thread: this one must not have it
            if os.sched_getscheduler(0) != os.SCHED_OTHER:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except (AttributeError, OSError):
            pass
        while not self._stop.wait(self.send_period_s):
            self._drain()
        self._drain()

    def _drain(self) -> None:
        import rerun as rr

        t0 = time.perf_counter()
        rec = self.rec
        try:
            rows = self.rows.pop()
            if rows is not None:
                side = self.role if self.role in ("master", "slave") else "master"
                send_rows(rec, side, rows, self.l1, self.l2, self._arm[side])
                self._last_t = float(rows[-1, COL["t"]])
                self.stats["rows_sent"] += len(rows)
            for d, ring in self.netrows.items():
                nr = ring.pop()
                if nr is not None:
                    send_net(rec, d, nr)
                    self._last_t = max(self._last_t, float(nr[-1, 0]))
            texts = []
            while self._events:
                kind, t, a, b = self._events.popleft()
                if kind == "text":
                    texts.append((t, a, b))
                else:
                    rec.send_columns(f"/net/{a}/counters",
                                     indexes=[time_column([t])],
                                     columns=rr.Scalars.columns(
                                         scalars=np.array([[float(x) for x in b.values()]])))
            drops = self.dropped
            if drops > self._reported_drops:
                texts.append((self._last_t, f"{self.role}: telemetry dropped "
                              f"{drops - self._reported_drops} rows/events (total {drops}); "
                              "the control loop was not slowed", "WARN"))
                self._reported_drops = drops
            send_events(rec, texts)
        except Exception as exc:  # never take the station down for a plot
            self.stats["errors"] += 1
            if self.stats["last_error"] is None:
                print(f"teleop: telemetry error (continuing): {exc!r}", file=sys.stderr)
            self.stats["last_error"] = repr(exc)
        dt_ms = (time.perf_counter() - t0) * 1e3
        st = self.stats
        st["batches"] += 1
        st["max_batch_ms"] = max(st["max_batch_ms"], dt_ms)
        st["thread_cpu_s"] = time.thread_time()

    # ----- offline (the twin) ----------------------------------------------------------------
    def send_trace(self, side: str, trace: np.ndarray) -> None:
        """A whole recorded trace of `side` at once (the offline twin): the same entities."""
        if self.rec is None:
            return
        send_rows(self.rec, side, trace, self.l1, self.l2, _ArmDecimator(self._arm[side].period_s))

    def send_net_trace(self, direction: str, t: np.ndarray, target_ms: np.ndarray,
                       measured_ms: np.ndarray) -> None:
        if self.rec is None:
            return
        send_net(self.rec, direction, np.stack([t, target_ms, measured_ms], 1))

    # ----- after the loop ---------------------------------------------------------------------
    def close(self) -> None:
        """Drain what is left, stop the thread, flush and close the sinks. Idempotent."""
        if self._closed or self.rec is None:
            self._closed = True
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
        try:
            self.rec.flush(timeout_sec=10.0)
        finally:
            self.rec.disconnect()
        if self.dropped:
            print(f"teleop: telemetry dropped {self.dropped} rows/events", file=sys.stderr)

    def __enter__(self) -> Telemetry:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


# ----- the offline twin ----------------------------------------------------------------------------
def log_twin_run(args, run, session: str) -> Telemetry:
    """Log a finished TwinRun with the entities of a live run, from its trace arrays (exact).

    Delay per direction: target = the channel model's target delay at each send time (from a
    fresh channel with the run's seed, called in the same order as during the run); measured =
    age of the newest peer packet at the receiving tick, t - peer_t (what the receiver saw).
    """
    from .twin import make_channels

    tel = Telemetry(args, session, "twin", run.scenario.values, window_s=None)
    if not tel.enabled:
        return tel
    tel.start()
    traces = {"master": run.master.recorded(), "slave": run.slave.recorded()}
    for side, tr in traces.items():
        tel.send_trace(side, tr)
    fresh = make_channels(run.scenario.values)
    for d, receiver in (("m2s", "slave"), ("s2m", "master")):
        sender = "master" if receiver == "slave" else "slave"
        ts = traces[sender][:, COL["t"]]
        target_ms = np.array([fresh[d].target_delay(float(x)) * 1e3 for x in ts])
        tr = traces[receiver]
        measured_ms = (tr[:, COL["t"]] - tr[:, COL["peer_t"]]) * 1e3
        n = min(len(ts), len(tr))
        tel.send_net_trace(d, tr[:n, COL["t"]], target_ms[:n], measured_ms[:n])
    for t, text in sorted(run.master.events + run.slave.events):
        tel.event(t, text)
    tel.close()
    return tel


def merge_recordings(paths: list[str | Path], out: str | Path) -> Path:
    """Merge per-process .rrd files of one session into one file (`rerun rrd merge`)."""
    import subprocess

    out = Path(out)
    exe = Path(sys.executable).with_name("rerun")
    cmd = [str(exe) if exe.exists() else "rerun", "rrd", "merge", *map(str, paths), "-o", str(out)]
    subprocess.run(cmd, check=True, capture_output=True, timeout=120)
    return out
