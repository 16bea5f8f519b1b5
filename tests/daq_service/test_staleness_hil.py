"""Every consumer of "the latest" tells a fresh reading from a stale one. A service reads the
simulated bench over a serial link (a `daq-service sim --serial-link` process); the device is
killed, and REST, the dashboard's event stream, zenoh `get` and the console all say FAULT and
stale instead of passing the last reading off as valid."""

from __future__ import annotations

import json
import threading

import httpx
import pytest

from daq_service.sinks.zenoh_sink import CF, FLAG_STALE, FLAG_VALID, unpack_cf

from ..conftest import free_port, wait_until, zenoh_session_to

pytestmark = pytest.mark.hil
TOPICS = ("measured_cf", "measured_cp", "measured_js", "measured_cf_filtered")


def start_bench(procs, *flags):
    """A serial device process and a service reading it; the device's process, the API's base
    URL and the zenoh endpoint."""
    dev = procs.start("sim", "--serial-link", "--schedule", "none", "--rate", "500")
    line = dev.stdout.readline()
    assert line.startswith("serial device: "), line + dev.stderr.read()
    port, ep = free_port(), f"tcp/127.0.0.1:{free_port()}"
    svc = procs.start(
        "run",
        "--serial",
        line.split(": ", 1)[1].strip(),
        "--api-port",
        str(port),
        "--zenoh-listen",
        ep,
        "--quiet",
        "--duration",
        "90",
        "--lowpass",
        "5",
        *flags,
    )
    base = f"http://127.0.0.1:{port}/api/v1"
    wait_until(
        lambda: _json(f"{base}/readings/latest") is not None and _json(f"{base}/readings/latest").get("valid"),
        timeout=40,
    )
    return dev, svc, base, ep


def _json(url):
    try:
        r = httpx.get(url, timeout=2)
        return r.json() if r.status_code == 200 else None
    except httpx.TransportError:
        return None


def kill_device(dev, base):
    dev.kill()
    dev.wait(10)
    wait_until(lambda: _json(f"{base}/health")["operating_state"] == "FAULT", timeout=15)


class EventStream:
    """The dashboard's Server-Sent Events, read on a thread of their own."""

    def __init__(self, url):
        self.events, self._stop = [], threading.Event()
        self._thread = threading.Thread(target=self._run, args=(url,), daemon=True)
        self._thread.start()

    def _run(self, url):
        with httpx.stream("GET", url, timeout=10) as r:
            for line in r.iter_lines():
                if self._stop.is_set():
                    return
                if line.startswith("data: "):
                    self.events.append(json.loads(line[6:]))

    def close(self):
        self._stop.set()
        self._thread.join(5)


def _get(session, key):
    replies = [r.ok for r in session.get(key, timeout=5) if r.ok]
    assert len(replies) == 1, key
    return replies[0].payload.to_bytes()


def test_a_dead_device_is_fault_and_stale_everywhere(procs):
    from daq_service.console import Console

    dev, svc, base, ep = start_bench(procs)
    session = zenoh_session_to(ep, svc)
    console = Console(session, "bench")
    sse = EventStream(f"{base}/stream?hz=20")
    try:
        # Fresh first: valid, not stale, ENABLED, on every path.
        wait_until(lambda: json.loads(_get(session, "miri/bench/measured_cf_filtered"))["valid"], timeout=15)
        before = {t: json.loads(_get(session, f"miri/bench/{t}")) for t in TOPICS}
        wait_until(lambda: any("ENABLED" in ln and " valid " in ln for ln in console.lines()), timeout=15)
        wait_until(lambda: len(sse.events) >= 5, timeout=15)
        fresh_latest = _json(f"{base}/readings/latest")

        kill_device(dev, base)
        latest = _json(f"{base}/readings/latest")
        wait_until(lambda: _json(f"{base}/readings/latest")["age_s"] > latest["age_s"], timeout=10)
        later = _json(f"{base}/readings/latest")
        health = _json(f"{base}/health")
        after = {t: json.loads(_get(session, f"miri/bench/{t}")) for t in TOPICS}
        n_fault = sum(e["health"]["operating_state"] == "FAULT" for e in sse.events)
        wait_until(
            lambda: sum(e["health"]["operating_state"] == "FAULT" for e in sse.events) >= n_fault + 10, timeout=15
        )  # events go on while nothing arrives
        line = wait_until(
            lambda: next((ln for ln in console.lines() if "FAULT" in ln and "STALE" in ln), None), timeout=15
        )
        events = list(sse.events)
    finally:
        sse.close()
        console.close()
        session.close()

    # REST
    assert fresh_latest["valid"] is True and fresh_latest["stale"] is False
    assert fresh_latest["operating_state"] == "ENABLED"
    for r in (latest, later):
        assert r["valid"] is False and r["stale"] is True and r["operating_state"] == "FAULT"
        assert r["reason"].startswith("stale: FAULT")
    assert later["seq"] == latest["seq"] and later["age_s"] > latest["age_s"]  # the same old reading, aging
    assert health["stale"] is True and health["last_sample_age_s"] > 0
    # zenoh get, every measured key
    for t in TOPICS:
        assert before[t]["valid"] is True and before[t]["stale"] is False, t
        assert before[t]["operating_state"] == "ENABLED", t
        assert after[t]["valid"] is False and after[t]["stale"] is True, t
        assert after[t]["operating_state"] == "FAULT" and after[t]["reason"].startswith("stale: FAULT"), t
        assert after[t]["age_s"] > 0, t
    # the dashboard's stream: fresh events, then FAULT events that keep coming with the same reading, stale
    states = [e["health"]["operating_state"] for e in events]
    first_fault = states.index("FAULT")
    assert all(e["freshness"]["stale"] is False and e["reading"]["valid"] for e in events[:3])
    faults = [e for e in events[first_fault:] if e["health"]["operating_state"] == "FAULT"]
    assert len(faults) >= 10
    assert all(e["reading"]["stale"] and not e["reading"]["valid"] and e["freshness"]["stale"] for e in faults)
    assert len({e["reading"]["seq"] for e in faults}) == 1
    # the console
    assert "STALE (" in line and "fault:" in line


def test_a_binary_get_after_the_device_died_is_flagged_stale(procs):
    dev, svc, base, ep = start_bench(procs, "--zenoh-encoding", "binary")
    session = zenoh_session_to(ep, svc)
    try:
        wait_until(lambda: _get(session, "miri/bench/measured_cf_filtered")[-1] & FLAG_VALID, timeout=15)
        before = {t: _get(session, f"miri/bench/{t}") for t in TOPICS}
        kill_device(dev, base)
        after = {t: _get(session, f"miri/bench/{t}") for t in TOPICS}
    finally:
        session.close()
    for t in TOPICS:
        assert before[t][-1] & FLAG_VALID and not before[t][-1] & FLAG_STALE, t
        assert after[t][-1] & FLAG_STALE and not after[t][-1] & FLAG_VALID, t
        assert len(after[t]) == len(before[t]), t  # the layout is unchanged
    msg = unpack_cf(after["measured_cf"])
    assert len(after["measured_cf"]) == CF.size and msg["stale"] and not msg["valid"]
