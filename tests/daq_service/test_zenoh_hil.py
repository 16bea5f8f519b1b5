"""A zenoh session in this process receives every sample the service publishes from another."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from ..conftest import free_port, wait_until, zenoh_session_to

pytestmark = pytest.mark.hil


def test_every_sample_of_5_s_at_1khz_arrives_in_order(procs):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    svc = procs.start(
        "run",
        "--schedule",
        "bench_ii",
        "--rate",
        "1000",
        "--duration",
        "30",
        "--zenoh-listen",
        ep,
        "--no-api",
        "--quiet",
        "--device-id",
        "bench7",
    )
    cf, cp = [], []
    lock = threading.Lock()

    def on_cf(s):
        with lock:
            cf.append((json.loads(s.payload.to_bytes()), str(s.encoding)))

    def on_cp(s):
        with lock:
            cp.append(json.loads(s.payload.to_bytes()))

    session = zenoh_session_to(ep, svc)
    try:
        session.declare_subscriber("miri/bench7/measured_cf", on_cf)
        session.declare_subscriber("miri/*/measured_cp", on_cp)
        wait_until(lambda: len(cf) > 0, timeout=20)
        # 5 s of the device's clock: 5000 samples, however busy this machine is, after the first 100
        # (while a new subscription spreads through zenoh's routing, its first sample may come ahead
        # of a few it never gets: seen once in a fresh clone's run).
        wait_until(lambda: len(cf) >= 5100 and len(cp) >= 5100, timeout=30)
        with lock:
            got_cf, got_cp = cf[100:5100], cp[100:5100]
    finally:
        session.close()
    seqs = np.array([m["seq"] for m, _ in got_cf])
    assert np.all(np.diff(seqs) == 1), f"gaps at {np.flatnonzero(np.diff(seqs) != 1)[:5]}"
    first, encoding = got_cf[0]
    assert encoding.startswith("application/json")
    assert set(first) == {"t", "seq", "force", "torque", "frame", "valid"} and first["frame"] == "B"
    assert len(first["force"]) == 3 and len(first["torque"]) == 3 and isinstance(first["valid"], bool)
    # The first samples may be the validity windows' start (invalid until they fill), and a load step
    # of bench_ii's a few more: most of 5 s are valid all the same.
    assert sum(m["valid"] for m, _ in got_cf) >= 0.9 * len(got_cf)
    assert abs(first["t"] - time.time()) < 30
    cp_seqs = np.array([m["seq"] for m in got_cp])
    assert np.all(np.diff(cp_seqs) == 1)
    assert set(got_cp[0]) == {"t", "seq", "position", "orientation", "valid"}
    assert np.linalg.norm(got_cp[0]["orientation"]) == pytest.approx(1.0)
