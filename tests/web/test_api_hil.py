"""The REST endpoints on a running service (a real uvicorn in another process)."""

from __future__ import annotations

import httpx
import numpy as np
import pytest

from ..conftest import free_port, wait_until

pytestmark = pytest.mark.hil


def get(url):
    try:
        r = httpx.get(url, timeout=2)
        return r if r.status_code == 200 else None
    except httpx.TransportError:
        return None


def test_health_latest_and_docs(procs):
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    svc = procs.start(
        "run",
        "--schedule",
        "bench_ii",
        "--sim",
        "--rate",
        "500",
        "--duration",
        "30",
        "--api-port",
        str(port),
        "--no-zenoh",
        "--schedule",
        "none",
        "--quiet",
    )
    wait_until(lambda: get(f"{base}/api/v1/readings/latest"), timeout=30)
    h1 = httpx.get(f"{base}/api/v1/health").json()
    # A count, not a rate: the rate is the benchmarks' business on a shared machine.
    h = wait_until(
        lambda: (
            (x := httpx.get(f"{base}/api/v1/health").json())["counters"]["samples"] > h1["counters"]["samples"] + 500
            and x
        ),
        timeout=60,
    )
    assert h["operating_state"] == "ENABLED" and h["mechanism"] == "mm2_bench_ii" and h["device_id"] == "bench"
    # What is invalid on a clean bench is the validity tests' false alarms (about 0.2 %).
    assert h["counters"]["bad_frames"] == 0 and h["counters"]["invalid_estimates"] <= 0.01 * h["counters"]["samples"]
    assert h["validity"]["redundancy"] == 2 and "named" in h["validity"]["note"]
    assert h["counters"]["loop_errors"] == 0 and h["counters"]["restarts"] == 0
    r = wait_until(lambda: (x := httpx.get(f"{base}/api/v1/readings/latest").json())["valid"] and x, timeout=10)
    assert r["chi2"] is not None
    assert r["t_device_host"] is None or abs(r["t_device_host"] - r["t"]) < 5.0  # the device's clock on the host's
    assert r["valid"] and r["frame"] == "B" and len(r["tensions"]) == 8 and len(r["cables"]) == 8
    assert np.linalg.norm(r["force"]) < 0.05  # unloaded: zero within the sensors' noise
    assert len(r["sigma_force"]) == 3 and all(0 < s < 0.05 for s in r["sigma_force"])
    assert np.linalg.norm(r["displacement"]) < 1e-4
    assert all(t > 5 for t in r["tensions"])  # the 6 N preload, less A's weight on the upper ring
    spec = httpx.get(f"{base}/openapi.json").json()
    assert {"/api/v1/health", "/api/v1/readings/latest"} <= set(spec["paths"])
    assert httpx.get(f"{base}/docs").status_code == 200
    svc.terminate()  # SIGTERM, as a process manager stops it: a clean shutdown, then exit
    svc.wait(10)
    assert "stopped:" in svc.stderr.read()


def test_service_over_the_serial_link_of_a_simulator_process(procs):
    dev = procs.start("sim", "--serial-link", "--schedule", "bench_ii", "--corrupt-rate", "0.01")
    path = dev.stdout.readline().split(": ", 1)[1].strip()
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    procs.start("run", "--serial", path, "--api-port", str(port), "--no-zenoh", "--quiet", "--duration", "30")
    wait_until(lambda: get(f"{base}/api/v1/readings/latest"), timeout=30)
    wait_until(lambda: httpx.get(f"{base}/api/v1/health").json()["counters"]["bad_frames"] > 0, timeout=10)
    # The schedule's first load (3.25 N) arrives 2 s after the device started.
    reading = wait_until(
        lambda: (
            (r := httpx.get(f"{base}/api/v1/readings/latest").json())["valid"]
            and np.linalg.norm(r["force"]) > 3.0
            and r
        ),
        timeout=15,
    )
    assert np.linalg.norm(reading["force"]) == pytest.approx(3.25, rel=0.01)
    h = httpx.get(f"{base}/api/v1/health").json()
    assert h["operating_state"] == "ENABLED" and h["counters"]["gaps"] > 0
