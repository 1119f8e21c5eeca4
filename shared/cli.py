"""teleop: the networked haptic teleoperation emulator (offline twin, live demo, tools).

Offline: sim, show, sweep, profile. Live: demo (netem + slave + master on this machine; the
processes alone are teleop-master, teleop-slave, teleop-netem). Benchmarks: bench, bench-loop,
bench-netem, bench-plant.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .schema import ConfigError

EXIT_CONFIG = 2


def fail_config(exc: ConfigError) -> int:
    print(f"teleop: config error: {exc}", file=sys.stderr)
    return EXIT_CONFIG


def add_scenario_args(p: argparse.ArgumentParser, optional: bool = False) -> None:
    """SCENARIO and --set, shared by every command and process."""
    if optional:
        p.add_argument("scenario", nargs="?", default="paper-damping",
                       help="built-in name or TOML file (default: paper-damping)")
    else:
        p.add_argument("scenario", help="built-in name (paper-damping, paper-push, ...) or TOML file")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override one scenario key; VALUE is read as TOML (a bare word is a string)")


def cmd_show(args) -> int:
    from . import scenario

    try:
        sc = scenario.load(args.scenario, args.sets)
    except ConfigError as exc:
        return fail_config(exc)
    if args.json:
        print(json.dumps(sc.nested(), indent=2))
    else:
        print(sc.to_toml(), end="")
    return 0


def cmd_sim(args) -> int:
    import numpy as np

    from . import results, scenario, twin

    try:
        sc = scenario.load(args.scenario, args.sets)
    except ConfigError as exc:
        return fail_config(exc)
    out = Path(args.out)
    run = twin.TwinRun(sc)
    summ = run.run()
    results.write_trace(out / "trace.npz", (run.master, run.slave),
                        scenario=np.array(sc.canonical_json()))
    results.write_json(out / "summary.json", summ)
    from .telemetry import log_twin_run, rerun_enabled

    if rerun_enabled(args):  # same entities as a live run, from the trace arrays (exact)
        log_twin_run(args, run, getattr(args, "session", None)
                     or f"sim-{sc.name}-{time.strftime('%Y%m%dT%H%M%S')}")
    print(format_summary(summ))
    print(f"wrote {out / 'summary.json'} and {out / 'trace.npz'} "
          f"({summ['master']['ticks']} ticks in {run.wall_s:.2f} s wall)")
    return 0


def format_summary(s: dict) -> str:
    """A few human lines from a summary dict."""

    def fmt(xs):
        return "[" + ", ".join("-" if x is None else f"{x:.4g}" for x in xs) + "]"

    lines = [f"{s['scenario']}: controller {s['controller']}, delays m2s {s['delays_s']['m2s']} s "
             f"/ s2m {s['delays_s']['s2m']} s, "
             + (f"DIVERGED at {s['diverged_at_s']:.3f} s" if s["diverged"] else "no divergence")]
    for role in ("master", "slave"):
        m = s.get(role)
        if m:
            lines.append(f"  {role:6}  max|e|/rho {fmt(m['max_ratio'])}  outside {fmt(m['violation_fraction'])}"
                         f"  rms tail {fmt(m['rms_tail'])} rad  max|tau| {fmt(m['max_abs_tau'])} N m")
    return "\n".join(lines)


def cmd_demo(args) -> int:
    from .demo import run_demo

    return run_demo(args)


def cmd_sweep(args) -> int:
    from .sweep import run_sweep

    return run_sweep(args)


def cmd_bench_loop(args) -> int:
    from .demo import bench_loop

    return bench_loop(args)


def cmd_bench(args) -> int:
    from . import scenario, twin

    try:
        sc = scenario.load(args.scenario, args.sets)
    except ConfigError as exc:
        return fail_config(exc)
    rates = []
    for i in range(args.repeat):
        run = twin.TwinRun(sc, record=True)
        run.run()
        sim_s = run.master.rows / sc["run.rate_hz"]
        rates.append(sim_s / run.wall_s)
        print(f"run {i + 1}: {sim_s:.1f} simulated s in {run.wall_s:.3f} wall s "
              f"= {sim_s / run.wall_s:.1f}x real time")
    rates.sort()
    print(f"teleop sim {sc.name}: median {rates[len(rates) // 2]:.1f}x real time "
          f"(best {rates[-1]:.1f}x) over {len(rates)} runs, one process, one core")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="teleop", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)

    p = sub.add_parser("sim", help="run a scenario offline (virtual time), write summary + trace")
    add_scenario_args(p)
    p.add_argument("--out", default="out/sim", help="output folder (default: out/sim)")
    from .telemetry import add_rerun_args

    add_rerun_args(p)
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("show", help="print the fully resolved scenario, every default included")
    add_scenario_args(p)
    p.add_argument("--json", action="store_true", help="JSON instead of TOML")
    p.set_defaults(func=cmd_show)

    p = sub.add_parser("demo", help="netem, slave and master as three local processes; one "
                       "summary per station")
    add_scenario_args(p, optional=True)
    p.add_argument("--duration", type=float, default=None, help="run.duration_s, s")
    p.add_argument("--out", default="out/demo", help="output folder (default: out/demo)")
    p.add_argument("--session", default=None, help="session name (default: demo-<pid>)")
    p.add_argument("--transport", choices=("udp", "tcp"), default="udp",
                   help="Zenoh transport between the processes (default: udp)")
    p.add_argument("--direct", action="store_true", help="no netem: stations connect directly")
    add_rerun_args(p)  # --save X.rrd: one recording of all three processes
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("sweep", help="the twin over a grid of overrides; prints a table")
    add_scenario_args(p)
    p.add_argument("--grid", dest="grid", action="append", default=[], metavar="KEY=V1,V2,...",
                   type=lambda s: "grid:" + s,
                   help="values of one key (TOML each); several --grid make a product")
    p.add_argument("--pair", dest="grid", action="append", metavar="KEY=V1,V2,...",
                   type=lambda s: "pair:" + s,
                   help="varies element-wise with the --grid before it")
    p.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("--csv", default=None, help="also write every metric to this CSV file")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("bench-loop", help="benchmark: both stations live at run.rate_hz; tick "
                       "lateness, overruns, CPU per process")
    add_scenario_args(p, optional=True)
    p.set_defaults(scenario="steady")  # bounded for the whole run (the paper's PPC diverges)
    p.add_argument("--duration", type=float, default=60.0, help="seconds (default 60)")
    p.add_argument("--session", default=None)
    p.add_argument("--transport", choices=("udp", "tcp"), default="udp")
    p.add_argument("--direct", action="store_true", help="no netem")
    p.add_argument("--telemetry", action="store_true",
                   help="run twice, Rerun telemetry off then on (--save to a temporary file)")
    p.set_defaults(func=cmd_bench_loop)

    p = sub.add_parser("bench", help="benchmark: simulated seconds per wall second of `sim`")
    add_scenario_args(p, optional=True)
    p.add_argument("--repeat", type=int, default=3)
    p.set_defaults(func=cmd_bench)

    from .netem_bench import add_netem_commands  # teleop profile list|show, teleop bench-netem

    add_netem_commands(sub)
    from .bench_plant import add_bench_plant_command  # teleop bench-plant

    add_bench_plant_command(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    try:
        rc = args.func(args)
    except ConfigError as exc:
        return fail_config(exc)
    del t0
    return rc


if __name__ == "__main__":
    sys.exit(main())
