"""``daq-service soak``: the whole pipeline for a while, with its API, an outside zenoh console, and
as much load as asked (SSE clients, REST requests a second); reports lost samples, memory at start
and end, latency percentiles and the acquisition rate in every second under that load. The
service, the console and (with a serial link) the simulated device each run in a process of their
own, so that the load generators here do not share their interpreters."""

from __future__ import annotations

import re
import signal
import socket
import subprocess
import sys
import threading
import time
from typing import Any

import httpx
import numpy as np

from daq_service.tools import probe

WARMUP_S = 5.0


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as fh:
        found = re.search(r"VmRSS:\s+(\d+)", fh.read())
    if found is None:  # a process that has exited (a zombie) has no resident set
        raise RuntimeError(f"process {pid} has no VmRSS: did the service exit?")
    return int(found.group(1)) / 1024


def soak(
    duration_s: float,
    rate_hz: float,
    sse_clients: int = 0,
    rest_rps: float = 0.0,
    encoding: str = "json",
    serial_link: bool = False,
    ros2: bool = False,
) -> dict[str, Any]:
    """The service at ``rate_hz`` for ``duration_s`` after WARMUP_S, under an outside zenoh console
    (``tools.probe``, a process of its own on ``measured_cf``) and the load asked. With
    ``serial_link`` the simulator is a device in its own process, over a pseudo-terminal. With
    ``ros2`` the service is also a ROS 2 node, and the console listens to its WrenchStamped on
    rmw_zenoh's key instead of the JSON stream."""
    api, zp = _port(), _port()
    base, ep = f"http://127.0.0.1:{api}/api/v1", f"tcp/127.0.0.1:{zp}"
    device: subprocess.Popen[str] | None = None
    source = ["--sim", "--schedule", "bench_ii"]
    if serial_link:
        device = subprocess.Popen(
            [sys.executable, "-m", "daq_service.cli", "sim", "--serial-link", "--rate", str(rate_hz)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        assert device.stdout is not None  # stdout=PIPE
        source = ["--serial", device.stdout.readline().split(": ", 1)[1].strip()]
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "daq_service.cli",
            "run",
            *source,
            "--rate",
            str(rate_hz),
            "--duration",
            str(duration_s + WARMUP_S + 60),
            "--api-port",
            str(api),
            "--zenoh-listen",
            ep,
            "--zenoh-encoding",
            encoding,
            "--quiet",
            *(["--ros2"] if ros2 else []),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    stop = threading.Event()
    sse_events = [0] * sse_clients
    rest = {"ok": 0, "failed": 0}
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(f"{base}/readings/latest", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                assert proc.stderr is not None  # stderr=PIPE
                raise RuntimeError(f"the service did not start: {proc.stderr.read()[-500:]}")
            time.sleep(0.2)

        def sse(i: int) -> None:
            with httpx.stream("GET", f"{base}/stream?hz=30", timeout=None) as r:
                for line in r.iter_lines():
                    if line.startswith("data:"):
                        sse_events[i] += 1
                    if stop.is_set():
                        return

        def rest_load() -> None:
            client = httpx.Client(timeout=5)
            period = 1.0 / rest_rps
            t_next = time.monotonic()
            while not stop.is_set():
                try:
                    ok = client.get(f"{base}/readings/latest").status_code == 200
                    rest["ok" if ok else "failed"] += 1
                except httpx.TransportError:
                    rest["failed"] += 1
                t_next += period
                time.sleep(max(0.0, t_next - time.monotonic()))

        threads = [threading.Thread(target=sse, args=(i,), daemon=True) for i in range(sse_clients)]
        if rest_rps:
            threads += [threading.Thread(target=rest_load, daemon=True) for _ in range(2)]
            rest_rps /= 2  # two threads share the rate
        for t in threads:
            t.start()
        time.sleep(WARMUP_S)
        # The console listens from before the first count to after the last: it may receive more
        # than the window produced, never fewer unless some were lost.
        key = "0/miri/bench/measured_cf/**" if ros2 else "miri/bench/measured_cf"
        console = probe.start(ep, key, duration_s + 600)
        h0 = httpx.get(f"{base}/health", timeout=5).json()
        rss0, t0 = _rss_mib(proc.pid), time.monotonic()
        rates = []
        while time.monotonic() - t0 < duration_s:
            time.sleep(1.0)
            rates.append(httpx.get(f"{base}/health", timeout=5).json()["sample_rate_hz"])
        rss1, h1 = _rss_mib(proc.pid), httpx.get(f"{base}/health", timeout=5).json()
        time.sleep(0.2)  # what was produced by the last count reaches the console
        console.send_signal(signal.SIGTERM)
        received = probe.result(console, timeout=60)
        stop.set()
    finally:
        stop.set()
        proc.terminate()
        proc.wait(20)
        if device is not None:
            device.terminate()
            device.wait(10)
    c0, c1 = h0["counters"], h1["counters"]
    return {
        "duration_s": duration_s,
        "rate_hz": rate_hz,
        "encoding": "ROS 2 (CDR on rmw_zenoh)" if ros2 else encoding,
        "source": "serial link (pseudo-terminal)" if serial_link else "simulator in-process",
        "sse_clients": sse_clients,
        "rest_rps": rest_rps * (2 if rest_rps else 1),
        "samples_produced": c1["samples"] - c0["samples"],
        "samples_received": received["n"],
        "lost_samples": received["gaps"],
        "dropped_by_sinks": c1["dropped_by_sinks"],
        "dropped_by_sinks_in_window": {
            k: v - c0["dropped_by_sinks"].get(k, 0) for k, v in c1["dropped_by_sinks"].items()
        },
        "slow_puts": c1.get("zenoh_slow_puts", 0),
        "gaps": c1["gaps"] - c0["gaps"],
        "rate_min_hz": float(min(rates)),
        "rate_mean_hz": float(np.mean(rates)),
        "rss_start_mib": rss0,
        "rss_end_mib": rss1,
        "rss_growth_pct": (rss1 - rss0) / rss0 * 100,
        "latency_p50_ms": received["p50_ms"],
        "latency_p99_ms": received["p99_ms"],
        "latency_max_ms": received["max_ms"],
        "sse_events_per_client": sse_events,
        "rest_requests": rest,
    }


def print_report(r: dict[str, Any]) -> None:
    print(
        f"soak: {r['duration_s']:.0f} s at {r['rate_hz']:.0f} Hz, {r['encoding']}, {r['source']}, "
        f"{r['sse_clients']} SSE clients, {r['rest_rps']:.0f} REST requests/s"
    )
    print(
        f"  samples produced {r['samples_produced']}, received by the outside console {r['samples_received']}, "
        f"lost {r['lost_samples']} (gaps in its seq)"
    )
    print(
        f"  dropped by sinks {r['dropped_by_sinks']} (since the start), zenoh puts of 5 ms or more "
        f"{r['slow_puts']}; samples missing at the driver {r['gaps']}"
    )
    print(f"  acquisition rate: mean {r['rate_mean_hz']:.1f} Hz, lowest second {r['rate_min_hz']:.1f} Hz")
    print(f"  memory: {r['rss_start_mib']:.1f} MiB -> {r['rss_end_mib']:.1f} MiB ({r['rss_growth_pct']:+.2f} %)")
    print(f"  latency frame -> console: p50 {r['latency_p50_ms']:.3f} ms, p99 {r['latency_p99_ms']:.3f} ms")
    if r["sse_clients"]:
        print(f"  SSE events per client: {min(r['sse_events_per_client'])}-{max(r['sse_events_per_client'])}")
    if r["rest_rps"]:
        print(f"  REST: {r['rest_requests']['ok']} answered, {r['rest_requests']['failed']} failed")
