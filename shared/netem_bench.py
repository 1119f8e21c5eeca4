"""Loopback harness for the netem process: a real `python -m netem` between two Zenoh sessions.

A test publisher per station sends timestamped packets (the real codec, bytes 24..32 = the
sender's wall clock) at `rate_hz` on `<role>/tx/state`; a test subscriber per station timestamps
what netem delivers on `<role>/rx/state`. Used by `teleop bench-netem` (prints figures) and by
the tests (which assert only what the issue claims). Loopback only: 127.0.0.1, random free ports.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import bus, wire
from .channel import Channel

ROLE_OF = {"m2s": ("master", "slave"), "s2m": ("slave", "master")}


@dataclass
class NetemProcess:
    """A netem subprocess on loopback; always `stop()` it (it is killed by pid if it hangs)."""

    scenario: str
    sets: list[str]
    session: str
    port: int
    transport: str = "udp"
    mode: str = "peer"
    extra: list[str] = field(default_factory=list)
    stats_path: Path | None = None
    proc: subprocess.Popen | None = None
    lines: list[str] = field(default_factory=list)

    def start(self, timeout_s: float = 20.0) -> None:
        cmd = [sys.executable, "-m", "netem", self.scenario, "--session", self.session,
               "--mode", self.mode,
               "--listen", bus.endpoint(self.transport, "127.0.0.1", self.port),
               "--stats-out", str(self.stats_path), *self.extra]
        for s in self.sets:
            cmd += ["--set", s]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, bufsize=1)
        ready = threading.Event()

        def reader():
            for line in self.proc.stdout:
                self.lines.append(line.rstrip("\n"))
                if "ready:" in line:
                    ready.set()
            ready.set()

        threading.Thread(target=reader, daemon=True).start()
        if not ready.wait(timeout_s) or self.proc.poll() is not None:
            out = "\n".join(self.lines)
            self.kill()
            raise RuntimeError(f"netem did not start within {timeout_s} s:\n{out}")

    def rss_kb(self) -> int:
        """Resident memory of the process (Linux /proc), kB."""
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        return 0

    def cpu_s(self) -> float:
        """User + system CPU time so far (Linux /proc), s."""
        parts = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 10.0) -> dict[str, Any] | None:
        """SIGINT, wait, read the final stats file; kill by pid if it does not exit."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.kill()
        if self.stats_path and self.stats_path.is_file():
            return json.loads(self.stats_path.read_text())
        return None

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)


class HarnessStation:
    """One side of the harness: a Zenoh session publishing `role/tx`, recording `role/rx`."""

    def __init__(self, zenoh_mod, role: str, session: str, endpoint: str, mode: str, n_max: int):
        import argparse

        args = argparse.Namespace(mode=mode, listen=[], connect=[endpoint], zenoh_config=None,
                                  transport="udp")
        self.role = role
        self.zs = zenoh_mod.open(bus.zenoh_config(args))
        self.pub = bus.declare_state_publisher(self.zs, bus.state_key(session, role, "tx"))
        self.recv_wall = np.full(n_max, -1, dtype=np.int64)  # first arrival per seq, wall ns
        self.sent_wall = np.zeros(n_max, dtype=np.int64)
        self.count = np.zeros(n_max, dtype=np.int32)
        self.order: list[int] = []
        self.short = 0
        self.n_max = n_max
        self._sub = self.zs.declare_subscriber(bus.state_key(session, role, "rx"), self._on)

    def _on(self, sample) -> None:
        now = time.time_ns()
        b = sample.payload.to_bytes()
        if len(b) < 32:
            self.short += 1
            return
        seq = int.from_bytes(b[8:16], "little")
        if seq >= self.n_max:
            return
        if self.count[seq] == 0:
            self.recv_wall[seq] = now
            self.sent_wall[seq] = int.from_bytes(b[24:32], "little")
        self.count[seq] += 1
        self.order.append(seq)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        finally:
            self.zs.close()


def _stats(x: np.ndarray) -> dict[str, float | None]:
    if x.size == 0:
        return {"p50": None, "p99": None, "p999": None, "max": None, "mean": None}
    q = np.quantile(x, [0.5, 0.99, 0.999])
    return {"p50": float(q[0]), "p99": float(q[1]), "p999": float(q[2]), "max": float(x.max()),
            "mean": float(x.mean())}


def run_loopback(scenario: str = "paper-damping", sets: list[str] | None = None,
                 duration_s: float = 3.0, rate_hz: float = 1000.0, transport: str = "udp",
                 mode: str = "peer", netem_args: list[str] | None = None,
                 tail_s: float | None = None, session: str | None = None,
                 flood: dict | None = None) -> dict[str, Any]:
    """Run netem between two harness stations for `duration_s`; return measurements per
    direction: sent, received (unique), lost, duplicates, reordered, delay and error (delay -
    target, target from the same channel model at the packet's send time) in ms, and netem's
    final stats. `flood={"direction": "m2s", "packets": N}` sends N extra packets as fast as
    possible first (memory and drops are measured)."""
    import zenoh

    sets = list(sets or [])
    session = session or f"bench{os.getpid()}x{int(time.time() * 1e3) % 100000}"
    port = bus.free_port(transport)
    tmp = Path(tempfile.mkdtemp(prefix="netem-bench-"))
    from . import scenario as scen
    from .profiles import direction_spec

    sc = scen.load(scenario, sets)
    targets = {d: Channel(direction_spec(sc.values, d)) for d in ROLE_OF}
    max_delay = max(targets[d].target_delay(t) for d in ROLE_OF
                    for t in np.linspace(0, duration_s, 50))
    tail_s = max_delay + 0.5 if tail_s is None else tail_s
    n = int(duration_s * rate_hz) + 1
    nm = NetemProcess(scenario, sets, session, port, transport,
                      mode="peer", extra=list(netem_args or []),
                      stats_path=tmp / "netem-stats.json")
    result: dict[str, Any] = {"scenario": sc.name, "duration_s": duration_s, "rate_hz": rate_hz,
                              "transport": transport, "mode": mode}
    stations: dict[str, HarnessStation] = {}
    try:
        nm.start()
        ep = bus.endpoint(transport, "127.0.0.1", port)
        for role in ("master", "slave"):
            stations[role] = HarnessStation(zenoh, role, session, ep, mode, n + 10)
        stats_msgs: list[dict] = []
        stats_sub = stations["master"].zs.declare_subscriber(
            bus.stats_key(session), lambda s: stats_msgs.append(json.loads(s.payload.to_bytes())))
        result["stats_messages"] = stats_msgs
        time.sleep(0.5)  # routes settle; warm-up puts (empty payloads) are relayed and ignored
        if flood:
            role = ROLE_OF[flood["direction"]][0]
            rss0 = nm.rss_kb()
            pub = stations[role].pub
            junk = bytes(200)
            t0 = time.perf_counter()
            for _ in range(int(flood["packets"])):
                pub.put(junk)
            result["flood"] = {"packets": int(flood["packets"]),
                               "seconds": time.perf_counter() - t0, "rss_kb_before": rss0}
            time.sleep(float(flood.get("settle_s", 1.0)))
            result["flood"]["rss_kb_after"] = nm.rss_kb()
            result["flood"]["alive"] = nm.alive()
        zero = np.zeros(2)
        period_ns = int(1e9 / rate_hz)
        cpu0 = nm.cpu_s()
        t_start = time.perf_counter_ns()
        late = np.zeros(n)
        for k in range(n):
            due = t_start + k * period_ns
            now = time.perf_counter_ns()
            if due > now:  # sleep only: a spin here would starve this process's receivers
                time.sleep((due - now) / 1e9)  # (delays are measured from the stamp anyway)
                now = time.perf_counter_ns()
            late[k] = (now - due) / 1e3
            t = k / rate_hz
            for role, st in stations.items():
                r = wire.ROLES[role]
                st.pub.put(wire.encode(r, 0, k, t, time.time_ns(), zero, zero, zero, zero))
        time.sleep(tail_s)
        cpu1 = nm.cpu_s()
        result["netem_cpu_fraction"] = (cpu1 - cpu0) / ((time.perf_counter_ns() - t_start) / 1e9)
        result["sender_lateness_us"] = _stats(late)
        stats_sub.undeclare()
    finally:
        for st in stations.values():
            try:
                st.close()
            except Exception:  # noqa: BLE001
                pass
        final = nm.stop()
        nm.kill()
    result["netem"] = final
    result["netem_output"] = nm.lines
    for d, (src, dst) in ROLE_OF.items():
        st = stations[dst]
        got = st.count[:n] > 0
        idx = np.nonzero(got)[0]
        delay_ms = (st.recv_wall[idx] - st.sent_wall[idx]) / 1e6
        t_send = idx / rate_hz
        target_ms = np.array([targets[d].target_delay(t) for t in t_send]) * 1e3
        order = np.array(st.order, dtype=np.int64)
        order = order[order < n]
        runmax = np.maximum.accumulate(order) if order.size else order
        reordered = int(np.sum(order[1:] < runmax[:-1])) if order.size > 1 else 0
        result[d] = {
            "sent": n, "received": int(got.sum()), "lost": int(n - got.sum()),
            "duplicates": int(np.sum(np.maximum(st.count[:n] - 1, 0))),
            "reordered": reordered, "short_payloads": st.short,
            "delay_ms": _stats(delay_ms), "error_ms": _stats(delay_ms - target_ms),
            "t_send_s": t_send, "delay_ms_all": delay_ms, "target_ms_all": target_ms,
        }
    return result


def format_result(r: dict[str, Any]) -> str:
    """The benchmark's printout."""

    def ms(q, k):
        return "-" if q[k] is None else f"{q[k]:.3f}"

    lines = [f"netem on loopback ({r['transport']}, stations in {r['mode']} mode), scenario "
             f"{r['scenario']}, {r['rate_hz']:g} Hz both directions for {r['duration_s']:g} s"]
    for d in ROLE_OF:
        x = r[d]
        e = x["error_ms"]
        lines.append(f"  {d}: target {np.median(x['target_ms_all']) if x['received'] else 0:.3f} ms"
                     f"  error (measured - target) ms: p50 {ms(e, 'p50')} p99 {ms(e, 'p99')}"
                     f" p99.9 {ms(e, 'p999')} max {ms(e, 'max')}")
        lines.append(f"        sent {x['sent']} received {x['received']} lost {x['lost']} "
                     f"({100 * x['lost'] / max(x['sent'], 1):.2f} %) reordered {x['reordered']} "
                     f"duplicates {x['duplicates']}")
        nst = (r.get("netem") or {}).get(d)
        if nst:
            re, hop = nst["release_error_us"], nst["inbound_hop_us"]
            lines.append(f"        netem: release error us p50 {re['p50']} p99 {re['p99']} "
                         f"p99.9 {re['p999']} max {re['max']}; inbound hop us p50 {hop['p50']} "
                         f"p99 {hop['p99']}; outbound estimate {nst['outbound_estimate_us']} us")
    n = r.get("netem") or {}
    lines.append(f"  netem CPU: {100 * r['netem_cpu_fraction']:.1f} % of one core while relaying "
                 f"({n.get('scheduler', '?')}, hop compensation {n.get('hop_compensation', '?')})")
    sl = r["sender_lateness_us"]
    lines.append(f"  test sender lateness us: p50 {sl['p50']:.0f} p99 {sl['p99']:.0f} "
                 f"max {sl['max']:.0f}")
    return "\n".join(lines)


# ------------------------------------------------------------------------------- commands
def add_netem_commands(sub) -> None:
    """Add `teleop profile list|show` and `teleop bench-netem` to the `teleop` subparsers."""
    from .cli import add_scenario_args

    p = sub.add_parser("profile", help="network profiles: list the presets, show a resolved "
                       "timeline")
    psub = p.add_subparsers(dest="profile_cmd", required=True)
    q = psub.add_parser("list", help="the named presets with their one-way figures")
    q.set_defaults(func=cmd_profile_list)
    q = psub.add_parser("show", help="a profile's resolved per-direction timeline")
    q.add_argument("profile", help="preset name, profile TOML file, CSV trace, or a scenario "
                   "(name or file)")
    q.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="scenario override, as for `teleop sim`")
    q.add_argument("--duration", type=float, default=None,
                   help="timeline span, s (default: the scenario's run.duration_s)")
    q.add_argument("--png", default=None, metavar="PATH",
                   help="also draw the delays to PATH (needs matplotlib)")
    q.add_argument("--json", action="store_true", help="print the resolved channel specs as JSON")
    q.set_defaults(func=cmd_profile_show)

    p = sub.add_parser("bench-netem", help="benchmark: netem on loopback at 1 kHz both ways; "
                       "delivered-delay error p50/p99/p99.9/max, loss, reordering, netem CPU")
    add_scenario_args(p, optional=True)
    p.set_defaults(scenario=None)
    p.add_argument("--duration", type=float, default=10.0, help="seconds (default 10)")
    p.add_argument("--rate", type=float, default=1000.0, help="packets/s per direction")
    p.add_argument("--transport", choices=("udp", "tcp"), default="udp")
    p.add_argument("--mode", choices=("peer", "client"), default="peer",
                   help="test stations' Zenoh mode (netem runs in peer mode either way)")
    p.add_argument("--hop-compensation", choices=("auto", "off", "inbound", "both"),
                   default="auto", help="passed to netem")
    p.add_argument("--realtime", choices=("main", "all", "off"), default="main",
                   help="passed to netem")
    p.add_argument("--netem-arg", dest="netem_args", action="append", default=[],
                   metavar="ARG", help="extra argument for netem (repeatable), e.g. "
                   "--netem-arg=--spin-us=200")
    p.add_argument("--hogs", type=int, default=0, metavar="N",
                   help="run N busy-loop processes meanwhile (CPU load), killed at the end")
    p.add_argument("--json", default=None, metavar="PATH", help="also write the figures as JSON")
    p.set_defaults(func=cmd_bench_netem)


def _resolve_for_show(ref: str, sets: list[str]):
    from . import profiles, scenario

    if ref.endswith(".csv"):  # a trace: shown as both directions' delay
        path = json.dumps(str(Path(ref).resolve()))
        return scenario.load("paper-damping", [f"network.m2s.trace={path}",
                                               f"network.s2m.trace={path}", *sets])
    is_profile = ref in profiles.preset_names()
    if not is_profile and ref.endswith(".toml") and Path(ref).is_file():
        import tomllib

        try:
            top = set(tomllib.loads(Path(ref).read_text()))
        except tomllib.TOMLDecodeError:
            top = set()
        is_profile = bool(top) and top <= {"description", "base", "both", "m2s", "s2m"}
    if is_profile:
        return scenario.load("paper-damping", [f"network.profile={json.dumps(ref)}", *sets])
    return scenario.load(ref, sets)


def cmd_profile_list(args) -> int:
    from .profiles import preset_table

    print(f"{'preset':18} {'m2s delay':>10} {'s2m delay':>10} {'jitter':>16}  {'loss':>7}  "
          f"description")
    for r in preset_table():
        m, s = r["m2s"], r["s2m"]
        jit = f"{m['jitter_s'] * 1e3:g} ms {m['jitter_dist']}" if m["jitter_s"] else "-"
        loss = f"GE p={m['ge_p']:g}" if m["ge_p"] else (f"{m['loss'] * 100:g} %" if m["loss"]
                                                        else "-")
        var = "*" if m["varies"] or s["varies"] else " "
        print(f"{r['name']:18} {m['delay_s'] * 1e3:8.4g}ms {s['delay_s'] * 1e3:8.4g}ms{var}"
              f"{jit:>16}  {loss:>7}  {r['description']}")
    print("(* varies in time: `teleop profile show NAME` prints the timeline)")
    return 0


def cmd_profile_show(args) -> int:
    from .profiles import DIRECTIONS, direction_spec, timeline_rows

    sc = _resolve_for_show(args.profile, args.sets)
    v = sc.values
    dur = args.duration if args.duration is not None else v["run.duration_s"]
    if args.json:
        print(json.dumps({d: direction_spec(v, d) for d in DIRECTIONS}, indent=2))
        return 0
    print(f"profile {v['network.profile'] or '(scenario keys)'} in scenario {sc.name}, "
          f"0 .. {dur:g} s")
    keys = ("delay_s", "jitter_s", "loss", "duplicate", "rate_bytes_s", "lost")
    for d in DIRECTIONS:
        spec = direction_spec(v, d)
        tl = spec.get("timeline")
        const = ", ".join(f"{k} {spec[k]}" for k in ("jitter_dist", "jitter_corr_s", "order",
                                                      "min_delay_s", "ge_p", "ge_r",
                                                      "retx_step_s", "retx_p")
                          if spec[k] not in (0, 0.0, "uniform", "fifo", 1.0) or k == "order")
        loop = f", looped every {tl['loop_s']:g} s" if tl and tl.get("loop_s") else ""
        print(f"\n[{d}] {const}{loop}")
        rows = timeline_rows(spec, dur, max_rows=200)
        print(f"  {'t_s':>10}  " + "  ".join(f"{k:>12}" for k in keys))
        for t, row in rows:
            print(f"  {t:10.4f}  " + "  ".join(f"{row.get(k, 0.0):12.6g}" for k in keys))
        if len(rows) == 200:
            print("  ... (first 200 change points)")
    if args.png:
        try:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
        except ImportError:
            print("teleop profile show: --png needs matplotlib, which is not installed",
                  file=sys.stderr)
            return 1
        fig, ax = plt.subplots(figsize=(9, 3.5))
        ts = np.linspace(0.0, dur, 2000)
        for d in DIRECTIONS:
            ch = Channel(direction_spec(v, d))
            ax.step(ts, [ch.target_delay(t) * 1e3 for t in ts], where="post", label=d)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("delay (ms)")
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.png)
        print(f"wrote {args.png}")
    return 0


def cmd_bench_netem(args) -> int:
    from .schema import ConfigError

    ref = args.scenario or "paper-damping"
    sets = list(args.sets)
    if args.scenario is None and not any(s.startswith("network.") for s in sets):
        sets = ["network.m2s.delay_s=0.05", "network.s2m.delay_s=0.08", *sets]
    if args.duration <= 0 or args.rate <= 0:
        raise ConfigError("--duration/--rate", "must be > 0")
    hogs = []
    try:
        for _ in range(max(args.hogs, 0)):
            hogs.append(subprocess.Popen([sys.executable, "-c", "while True: pass"]))
        r = run_loopback(ref, sets, duration_s=args.duration, rate_hz=args.rate,
                         transport=args.transport, mode=args.mode,
                         netem_args=["--hop-compensation", args.hop_compensation,
                                     "--realtime", args.realtime, *args.netem_args])
    finally:
        for h in hogs:
            h.kill()
            h.wait(5)
    print(format_result(r) + (f"\n  with {args.hogs} CPU hog process(es)" if args.hogs else ""))
    if args.json:
        from .results import write_json

        slim = {k: v for k, v in r.items() if k not in ("stats_messages", "netem_output")}
        for d in ROLE_OF:
            slim[d] = {k: v for k, v in r[d].items() if not k.endswith("_all")
                       and k != "t_send_s"}
        write_json(Path(args.json), slim)
    return 0
