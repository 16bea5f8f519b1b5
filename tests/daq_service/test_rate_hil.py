"""7 kHz, the rate of the best commercial force sensors: a short soak in CI, so that a regression
fails the build, and a console that stops reading, which must hold up neither the service nor the
other consoles. Counts and sequences are asserted; the rates and latencies are printed (figures of
this machine at this moment: `daq-service bench` and `daq-service soak` measure them)."""

from __future__ import annotations

import os
import signal
import time

import httpx
import pytest

from daq_service.soak import soak
from daq_service.tools import probe

from ..conftest import free_port, wait_until, zenoh_session_to

pytestmark = pytest.mark.hil


def test_20_s_at_7_khz_lose_nothing():
    r = soak(duration_s=20, rate_hz=7000)
    print(
        f"7 kHz soak: acquisition {r['rate_mean_hz']:.0f} Hz mean, {r['rate_min_hz']:.0f} Hz lowest second; "
        f"console p50 {r['latency_p50_ms']:.3f} ms, p99 {r['latency_p99_ms']:.3f} ms; "
        f"slow puts {r['slow_puts']}; memory {r['rss_growth_pct']:+.2f} %"
    )
    # Every sample the outside console saw came in order, with none missing between: 0 lost.
    assert r["samples_received"] >= 100_000 and r["lost_samples"] == 0, r
    assert r["samples_received"] >= 0.98 * r["samples_produced"], r  # the console's window is the soak's
    assert r["rss_growth_pct"] < 5.0, r


def test_a_console_that_stops_reading_holds_up_no_one(procs):
    """One console is stopped (SIGSTOP: its socket fills, then zenoh's queue to it) for as many
    samples as loopback's buffers hold several times over; the other must get every one of them."""
    ep, api = f"tcp/127.0.0.1:{free_port()}", free_port()
    # 2.5 kHz, not 5: the claim is about a stalled link, and at 5 kHz on a loaded 2-core CI host
    # the console that keeps up once lost 7 samples of 63,000 to its own host's load (gaps_after
    # in the summary says where).
    procs.start("run", "--schedule", "none", "--rate", "2500", "--zenoh-listen", ep, "--api-port", str(api), "--quiet")
    health = f"http://127.0.0.1:{api}/api/v1/health"

    def samples() -> int:
        try:
            return httpx.get(health, timeout=5).json()["counters"]["samples"]
        except httpx.TransportError:  # not serving yet
            return 0

    wait_until(lambda: samples() > 1000, timeout=60, interval=0.2)
    stalled = probe.start(ep, "miri/bench/measured_js", 600)  # the largest messages: the first to fill a link
    keeping_up = probe.start(ep, "miri/bench/measured_js", 600)
    try:
        os.kill(stalled.pid, signal.SIGSTOP)
        start = samples()
        # 60,000 samples of measured_js at about 300 bytes are 18 MB: several times what the kernel
        # buffers for a loopback socket and zenoh's queue to the link hold together.
        wait_until(
            lambda: samples() > start + 60_000,
            timeout=300,
            interval=0.5,
        )
    finally:
        os.kill(stalled.pid, signal.SIGCONT)
    for p in (stalled, keeping_up):
        p.send_signal(signal.SIGTERM)  # each prints its summary as it ends
    lagging, kept = probe.result(stalled, timeout=60), probe.result(keeping_up, timeout=60)
    h = httpx.get(health, timeout=5).json()
    print(f"kept up: {kept}; stalled: {lagging}; slow puts {h['counters']['zenoh_slow_puts']}")
    assert kept["n"] >= 60_000 and kept["gaps"] == 0 and kept["out_of_order"] == 0  # it lost nothing
    assert h["operating_state"] == "ENABLED"
    # The stalled one lost samples of its own (a gap), or its session was closed at the lease's end.
    assert lagging["gaps"] > 0 or lagging["n"] < kept["n"] - 10_000, lagging


def test_limit_events_for_a_stalled_console_hold_up_no_sample(procs):
    """Events block (never to be lost) where the measured streams drop: a console on every key,
    stopped until its link is congested, must hold up the events' own thread, never the loop. The
    service is polled through a run of limit crossings: it is never stale (no sample for 0.5 s),
    and a console that keeps up hears every crossing."""
    ep, api = f"tcp/127.0.0.1:{free_port()}", free_port()
    svc = procs.start(
        "run", "--schedule", "none", "--rate", "5000", "--force-limit", "1", "1", "1", "--token", "T",
        "--zenoh-listen", ep, "--api-port", str(api), "--quiet",
    )  # fmt: skip
    base = f"http://127.0.0.1:{api}/api/v1"

    def health() -> dict | None:
        try:
            return httpx.get(f"{base}/health", timeout=5).json()
        except httpx.TransportError:  # not serving yet
            return None

    wait_until(lambda: (h := health()) is not None and h["counters"]["samples"] > 1000, timeout=60, interval=0.2)
    heard: list[bytes] = []
    console = zenoh_session_to(ep, svc)
    console.declare_subscriber("miri/bench/events", lambda s: heard.append(s.payload.to_bytes()))
    stalled = probe.start(ep, "miri/bench/**", 600)
    try:
        os.kill(stalled.pid, signal.SIGSTOP)
        start = health()["counters"]["samples"]
        wait_until(lambda: health()["counters"]["samples"] > start + 60_000, timeout=300, interval=0.5)  # congested
        stale_seen, crossings = [], 0
        for force in ([2.0, 0.0, 0.0], [0.0, 0.0, 0.0]) * 3:  # three crossings, each a limit event
            r = httpx.post(f"{base}/sim/load", json={"force": force}, headers={"Authorization": "Bearer T"}, timeout=10)
            assert r.status_code == 200, r.text
            crossings += force[0] > 1.0
            for _ in range(10):
                stale_seen.append(health()["stale"])
                time.sleep(0.1)
        assert not any(stale_seen), stale_seen  # the loop went on through every event
    finally:
        os.kill(stalled.pid, signal.SIGCONT)
        stalled.kill()
    wait_until(lambda: len(heard) >= crossings, timeout=60)  # each in time, once zenoh let go of the link
    console.close()
