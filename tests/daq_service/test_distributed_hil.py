"""The service and a console in two network namespaces joined by a veth pair, with a zenoh router
(a Python session in router mode) between them: the link is cut and restored. The addresses are
this test's own hosts, inside namespaces it makes and removes itself."""

from __future__ import annotations

import json
import subprocess
import sys
import time
import uuid

import pytest

from ..conftest import ROOT, daq_command

pytestmark = pytest.mark.hil
SESSION = """
import os, sys, time, json, zenoh
c = zenoh.Config()
c.insert_json5("mode", json.dumps(sys.argv[1]))
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5(sys.argv[2] + "/endpoints", json.dumps([sys.argv[3]]))
s = zenoh.open(c)
"""
ROUTER = (
    SESSION
    + """
print("router up", flush=True)
time.sleep(float(sys.argv[4]))
"""
)
WATCHER = (
    SESSION
    + """
def on(x):
    print(json.dumps([time.monotonic(), json.loads(x.payload.to_bytes())["seq"]]), flush=True)
s.declare_subscriber("miri/*/measured_cf", on)
time.sleep(float(sys.argv[4]))
sys.stdout.flush()
os._exit(0)  # no orderly zenoh shutdown to wait for: the test has what it needs
"""
)


def sh(*args, check=True):
    return subprocess.run(args, capture_output=True, text=True, check=check)


@pytest.fixture
def two_hosts():
    tag = uuid.uuid4().hex[:6]
    a, b, va, vb = f"miri-a-{tag}", f"miri-b-{tag}", f"va{tag}", f"vb{tag}"
    made = sh("ip", "netns", "add", a, check=False)
    if made.returncode != 0:
        pytest.skip(f"network namespaces cannot be made here: {made.stderr.strip()}")
    try:
        sh("ip", "netns", "add", b)
        sh("ip", "link", "add", va, "type", "veth", "peer", "name", vb)
        sh("ip", "link", "set", va, "netns", a)
        sh("ip", "link", "set", vb, "netns", b)
        for ns, dev, addr in ((a, va, "10.213.7.1/24"), (b, vb, "10.213.7.2/24")):
            sh("ip", "netns", "exec", ns, "ip", "addr", "add", addr, "dev", dev)
            sh("ip", "netns", "exec", ns, "ip", "link", "set", dev, "up")
            sh("ip", "netns", "exec", ns, "ip", "link", "set", "lo", "up")
        yield a, b, vb
    finally:
        sh("ip", "netns", "del", a, check=False)
        sh("ip", "netns", "del", b, check=False)


def test_cut_and_restored_link(two_hosts, procs):
    a, b, vb = two_hosts
    ep = "tcp/10.213.7.1:7550"

    def inside(ns, *cmd):
        return ["ip", "netns", "exec", ns, *cmd]

    router = subprocess.Popen(
        inside(a, sys.executable, "-c", ROUTER, "router", "listen", ep, "60"), stdout=subprocess.PIPE, text=True
    )
    procs.procs.append(router)
    assert router.stdout.readline().strip() == "router up"
    service = subprocess.Popen(
        inside(
            a,
            *daq_command(
                "run",
                "--schedule",
                "bench_ii",
                "--rate",
                "500",
                "--duration",
                "30",
                "--no-api",
                "--quiet",
                "--zenoh-mode",
                "client",
                "--zenoh-connect",
                ep,
            ),
        ),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    procs.procs.append(service)
    watcher = subprocess.Popen(
        inside(b, "timeout", "45", sys.executable, "-c", WATCHER, "client", "connect", ep, "25"),
        stdout=subprocess.PIPE,
        text=True,
    )
    procs.procs.append(watcher)
    lines = [watcher.stdout.readline() for _ in range(500)]
    assert all(lines), "the console heard nothing before the cut"
    sh("ip", "netns", "exec", b, "ip", "link", "set", vb, "down")
    t_cut = time.monotonic()
    time.sleep(3.0)
    sh("ip", "netns", "exec", b, "ip", "link", "set", vb, "up")
    t_up = time.monotonic()
    out, _ = watcher.communicate(timeout=40)
    events = [json.loads(x) for x in lines + out.splitlines() if x.strip()]
    after = [(t, s) for t, s in events if t > t_up]
    assert after, "the console never heard from the device again"
    resumed_after = after[0][0] - t_up
    print(f"console resumed {resumed_after:.3f} s after the link came back")
    assert resumed_after < 2.0, f"the console resumed {resumed_after:.2f} s after the link came back"
    before = [s for t, s in events if t < t_cut]
    # Acquisition went on during the cut: the sequence moved on by about the outage at 500 Hz.
    assert after[-1][1] - before[-1] > 0.8 * 500 * (after[-1][0] - t_cut)
    service.wait(40)
    stopped = [ln for ln in service.stderr.read().splitlines() if ln.startswith("stopped:")]
    assert stopped and int(stopped[0].split()[1]) > 0.95 * 500 * 30
