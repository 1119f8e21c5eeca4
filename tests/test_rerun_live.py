"""A live `teleop demo --save X.rrd`: one readable recording of master, slave and netem.

Three real processes over real Zenoh sessions on loopback, each with its Rerun sender process;
the demo merges their files into X.rrd. Read back with rerun.chunk: one recording (app `teleop`,
recording id = the session), every station entity of both sides, netem's delay and counters per
direction, sim_time monotone per entity, and the stations still meet the rate figure of the
stations issue with telemetry on (overruns < 1 % of ticks).
"""

from __future__ import annotations

import json
from collections import defaultdict

import numpy as np
from conftest import teleop
from rerun.chunk import RrdReader

SIDES = ("master", "slave")


def test_demo_save_gives_one_recording_of_all_three_processes(tmp_path):
    out = tmp_path / "demo"
    rrd = tmp_path / "run.rrd"
    r = teleop(
        "demo",
        "paper-damping",
        "--duration",
        "3",
        "--out",
        str(out),
        "--save",
        str(rrd),
        "--session",
        "rr-live-test",
        timeout=120,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    rd = RrdReader(rrd)
    assert [(s.application_id, s.recording_id) for s in rd.recordings()] == [
        ("teleop", "rr-live-test")
    ]
    rows: dict[str, int] = defaultdict(int)
    times: dict[tuple[str, str], list] = defaultdict(list)
    for ch in rd.stream():
        if ch.is_static:
            continue
        rb = ch.to_record_batch()
        rows[ch.entity_path] += ch.num_rows
        t = rb.column("sim_time").cast("int64").to_pylist()
        for name in rb.schema.names:
            if name not in ("sim_time",) and not name.startswith("rerun.controls"):
                times[(ch.entity_path, name)].append(t)
    for side in SIDES:
        summ = json.loads((out / side / "summary.json").read_text())
        n = summ["master" if side == "master" else "slave"]["ticks"]
        for p in ("q", "tau", "theta", "W_norm", "error/j1", "error/j2"):
            assert rows[f"/{side}/{p}"] == n, (side, p, rows[f"/{side}/{p}"], n)
        assert rows[f"/world/{side}"] > 0
        assert summ["live"]["telemetry"]["dropped"] == 0
        assert summ["live"]["overrun_fraction"] < 0.01, summ["live"]  # telemetry on
    netem = json.loads((out / "netem" / "stats.json").read_text())
    for d in ("m2s", "s2m"):
        assert rows[f"/net/{d}/delay_ms"] == netem[d]["delivered"] > 0
        assert rows[f"/net/{d}/counters"] >= 10  # ~10 Hz for > 1 s
    assert netem["telemetry"]["dropped"] == 0
    # each entity is logged by one process: its sim_time never goes back (in file order)
    for (path, comp), chunks in times.items():
        if path == "/events":  # three processes write here
            continue
        t = np.concatenate([np.asarray(c) for c in chunks])
        assert np.all(np.diff(t) >= 0), (path, comp)
