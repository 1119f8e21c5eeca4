"""Two machines emulated by two network namespaces joined by a veth pair (created and removed here).

Host A runs the master (and netem, when it exists), host B the slave; they talk only across the
veth link, with the exact commands the README gives for two machines.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import uuid

import pytest

from livetools import processes, summary

ADDR_A, ADDR_B = "10.199.77.1", "10.199.77.2"
PORT = 7447


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)


@pytest.fixture
def two_hosts():
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("network namespaces need root and iproute2 (`ip`); not available here")
    tag = uuid.uuid4().hex[:6]
    a, b = f"tpA{tag}", f"tpB{tag}"
    va, vb = f"va{tag}", f"vb{tag}"
    made = []
    try:
        for ns in (a, b):
            r = _ip("netns", "add", ns)
            if r.returncode != 0:
                pytest.skip(f"cannot create a network namespace here: {r.stderr.strip()}")
            made.append(ns)
        steps = [
            ("link", "add", va, "type", "veth", "peer", "name", vb),
            ("link", "set", va, "netns", a),
            ("link", "set", vb, "netns", b),
            ("-n", a, "addr", "add", f"{ADDR_A}/30", "dev", va),
            ("-n", b, "addr", "add", f"{ADDR_B}/30", "dev", vb),
            ("-n", a, "link", "set", va, "up"),
            ("-n", b, "link", "set", vb, "up"),
            ("-n", a, "link", "set", "lo", "up"),
            ("-n", b, "link", "set", "lo", "up"),
        ]
        for st in steps:
            r = _ip(*st)
            assert r.returncode == 0, f"ip {' '.join(st)}: {r.stderr}"
        yield a, b
    finally:
        for ns in made:
            _ip("netns", "del", ns)  # removes the veth pair with it


def test_master_and_slave_on_two_hosts_through_netem(tmp_path, two_hosts):
    a, b = two_hosts
    session = "twohosts"
    common = ["paper-damping", "--session", session, "--set", "run.duration_s=3",
              "--set", "network.m2s.delay_s=0.05", "--set", "network.s2m.delay_s=0.07"]
    with processes(tmp_path / "logs") as ps:
        # host A: netem listens on its veth address and loopback; the master connects locally
        ps.start("netem", "netem", *common, "--mode", "peer", "--listen",
                 f"udp/0.0.0.0:{PORT}", "--stats-out", str(tmp_path / "netem.json"),
                 prefix=["ip", "netns", "exec", a])
        ps.start("master", "master_station", *common, "--mode", "client", "--connect",
                 f"udp/127.0.0.1:{PORT}", "--out", str(tmp_path / "master"),
                 prefix=["ip", "netns", "exec", a])
        # host B: the slave connects to host A's address, across the veth link
        ps.start("slave", "slave_station", *common, "--mode", "client", "--connect",
                 f"udp/{ADDR_A}:{PORT}", "--out", str(tmp_path / "slave"),
                 prefix=["ip", "netns", "exec", b])
        for role in ("master", "slave"):
            assert ps.wait(role, 90) == 0, ps.log(role) + ps.log("netem")
    for role in ("master", "slave"):
        s = summary(tmp_path / role)
        assert s[role]["ticks"] == 3000
        assert s["live"]["packets"]["received"] > 2500
        assert not s["live"]["safe_stops"]
        # the data the station used was as old as the emulated delay (+ a tick and the hop)
    import numpy as np

    for role, delay in (("master", 0.07), ("slave", 0.05)):
        d = np.load(tmp_path / role / "trace.npz")
        cols = list(d["columns"])
        tr = d[role]
        t, peer_t = tr[:, cols.index("t")], tr[:, cols.index("peer_t")]
        ok = np.isfinite(peer_t)
        age = np.median(t[ok] - peer_t[ok])
        assert delay <= age <= delay + 0.004, (role, age)
