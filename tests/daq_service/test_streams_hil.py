"""Every key from a service in another process: subscriptions, get, liveliness, binary, events."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
import zenoh

from daq_service.sinks.zenoh_sink import CF, CP, JS_HEAD, unpack_cf

from ..conftest import free_port, wait_until, zenoh_session_to

pytestmark = pytest.mark.hil


session_to = zenoh_session_to


def test_every_key_get_liveliness_filter_and_limit_events(procs):
    ep = f"tcp/127.0.0.1:{free_port()}"
    svc = procs.start(
        "run",
        "--schedule",
        "bench_ii",
        "--rate",
        "500",
        "--duration",
        "40",
        "--zenoh-listen",
        ep,
        "--no-api",
        "--quiet",
        "--device-id",
        "arm1",
        "--lowpass",
        "5",
        "--force-limit",
        "4",
        "4",
        "4",
    )
    s = session_to(ep, svc)
    got, alive = {}, []
    lock = threading.Lock()

    def on(sample):
        with lock:
            got.setdefault(str(sample.key_expr), []).append((sample.payload.to_bytes(), str(sample.encoding)))

    try:
        s.declare_subscriber("miri/arm1/**", on)
        s.liveliness().declare_subscriber("miri/*", lambda x: alive.append((str(x.key_expr), x.kind)), history=True)
        # bench II's schedule: 3.25 N from 2 s, 4.26 N from 4 s (over the 4 N limit on z)
        wait_until(lambda: len(got.get("miri/arm1/events", [])) >= 1, timeout=30)
        for topic in ("measured_cf", "measured_cp", "measured_js", "measured_cf_filtered", "operating_state"):
            replies = [r.ok for r in s.get(f"miri/arm1/{topic}", timeout=5) if r.ok]
            assert len(replies) == 1, topic
            assert json.loads(replies[0].payload.to_bytes())["t"] > 0
        with lock:
            snapshot = {k: list(v) for k, v in got.items()}
    finally:
        s.close()
    js = json.loads(snapshot["miri/arm1/measured_js"][-1][0])
    assert len(js["name"]) == len(js["length"]) == len(js["elongation"]) == len(js["tension"]) == 8
    assert min(js["length"]) > 0.005 and all(t > 3 for t in js["tension"])
    state = json.loads(snapshot["miri/arm1/operating_state"][-1][0])
    assert state["state"] == "ENABLED"
    event = json.loads(snapshot["miri/arm1/events"][0][0])
    assert event["type"] == "limit" and event["axes"] and abs(event["sample"]["force"][2]) > 4.0
    assert event["sample"]["limits_exceeded"]
    raw = [json.loads(p) for p, _ in snapshot["miri/arm1/measured_cf"]]
    filt = [json.loads(p) for p, _ in snapshot["miri/arm1/measured_cf_filtered"]]
    assert filt[-1]["cutoff_hz"] == 5 and filt[-1]["delay_s"] == pytest.approx(1 / (2 * np.pi * 5))
    raw_noise = np.std([m["force"][0] for m in raw[-100:]])
    filt_noise = np.std([m["force"][0] for m in filt[-100:]])
    assert filt_noise < raw_noise  # filtered beside the raw one, not instead
    assert ("miri/arm1", zenoh.SampleKind.PUT) in alive
    svc.terminate()
    svc.wait(10)


def test_binary_encoding_and_devices_coming_and_going(procs):
    ep = f"tcp/127.0.0.1:{free_port()}"
    a = procs.start(
        "run",
        "--schedule",
        "bench_ii",
        "--rate",
        "500",
        "--duration",
        "40",
        "--zenoh-listen",
        ep,
        "--no-api",
        "--quiet",
        "--device-id",
        "left",
        "--zenoh-encoding",
        "binary",
    )
    s = session_to(ep, a)
    got, alive = [], []
    try:
        s.declare_subscriber(
            "miri/*/measured_cf", lambda x: got.append((str(x.key_expr), x.payload.to_bytes(), str(x.encoding)))
        )
        s.liveliness().declare_subscriber("miri/*", lambda x: alive.append((str(x.key_expr), x.kind)), history=True)
        b = procs.start(
            "run",
            "--schedule",
            "bench_ii",
            "--rate",
            "200",
            "--duration",
            "40",
            "--zenoh-connect",
            ep,
            "--no-api",
            "--quiet",
            "--device-id",
            "right",
            "--zenoh-listen",
            f"tcp/127.0.0.1:{free_port()}",
        )
        wait_until(lambda: any(k == "miri/right/measured_cf" for k, _, _ in got), timeout=30)
        b.terminate()
        b.wait(10)
        wait_until(lambda: ("miri/right", zenoh.SampleKind.DELETE) in alive, timeout=10)
        js = next(r.ok for r in s.get("miri/left/measured_js", timeout=5) if r.ok)
        cp = next(r.ok for r in s.get("miri/left/measured_cp", timeout=5) if r.ok)
    finally:
        s.close()
    left = [(p, e) for k, p, e in got if k == "miri/left/measured_cf"]
    payload, encoding = left[-1]
    assert encoding == "application/octet-stream;miri/measured_cf/v1" and len(payload) == CF.size == 65
    msg = unpack_cf(payload)
    assert msg["valid"] and len(msg["force"]) == 3 and abs(msg["t"] - time.time()) < 60
    seqs = [unpack_cf(p)["seq"] for p, _ in left]
    assert np.all(np.diff(seqs) == 1)
    right = [json.loads(p) for k, p, e in got if k == "miri/right/measured_cf"]
    assert right and right[0]["frame"] == "B"  # JSON from the other device, one wildcard for both
    assert ("miri/left", zenoh.SampleKind.PUT) in alive and ("miri/right", zenoh.SampleKind.PUT) in alive
    _, _, n = JS_HEAD.unpack_from(js.payload.to_bytes())
    body = np.frombuffer(js.payload.to_bytes(), "<f8", count=3 * n, offset=JS_HEAD.size).reshape(n, 3)
    assert n == 8 and np.all(body[:, 2] > 3)
    assert len(cp.payload.to_bytes()) == CP.size and str(cp.encoding).endswith("miri/measured_cp/v1")


def test_a_slow_consumer_loses_its_own_samples_never_the_service(procs):
    """A consumer that reads 100 samples a second from a ring channel, beside one that keeps up."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    api = free_port()
    svc = procs.start(
        "run",
        "--schedule",
        "bench_ii",
        "--rate",
        "1000",
        "--duration",
        "40",
        "--zenoh-listen",
        ep,
        "--api-port",
        str(api),
        "--quiet",
    )
    fast, slow = session_to(ep, svc), session_to(ep, svc)
    got_fast, got_slow = [], []
    try:
        fast.declare_subscriber(
            "miri/bench/measured_cf", lambda x: got_fast.append(json.loads(x.payload.to_bytes())["seq"])
        )
        ring = slow.declare_subscriber("miri/bench/measured_cf", zenoh.handlers.RingChannel(10))
        end = time.monotonic() + 5
        while time.monotonic() < end:
            if (sample := ring.try_recv()) is not None:
                got_slow.append(json.loads(sample.payload.to_bytes())["seq"])
            time.sleep(0.01)
    finally:
        fast.close()
        slow.close()
    import httpx

    h = httpx.get(f"http://127.0.0.1:{api}/api/v1/health", timeout=5).json()
    assert h["sample_rate_hz"] > 950 and h["counters"]["dropped_by_sinks"]["zenoh"] == 0
    assert len(got_fast) > 4500 and np.all(np.diff(got_fast) == 1)  # the other consumer loses nothing
    slow_gaps = np.diff(got_slow) - 1
    assert len(got_slow) < 600 and slow_gaps.sum() > 3000  # the slow one loses its own, and sees it


def test_the_console_shows_each_device(procs):
    import subprocess

    from ..conftest import daq_command

    ep = f"tcp/127.0.0.1:{free_port()}"
    svc = procs.start(
        "run",
        "--schedule",
        "bench_ii",
        "--rate",
        "500",
        "--duration",
        "40",
        "--zenoh-listen",
        ep,
        "--no-api",
        "--quiet",
        "--device-id",
        "arm9",
        "--zenoh-encoding",
        "binary",
    )
    session_to(ep, svc).close()
    p = subprocess.run(
        daq_command("console", "--connect", ep, "--duration", "4"),
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert p.returncode == 0, p.stderr
    last = [ln for ln in p.stdout.splitlines() if ln.startswith("arm9")][-1]
    assert "alive" in last and "ENABLED" in last and "valid" in last and "gaps 0" in last
    rate = float(last.split(" Hz")[0].split()[-1])
    assert 400 < rate < 600


def test_zenoh_config_from_the_environment(procs, tmp_path):
    port = free_port()
    cfg = tmp_path / "zenoh.json5"
    cfg.write_text(f'{{ listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }} }}')
    svc = procs.start(
        "run",
        "--schedule",
        "bench_ii",
        "--rate",
        "200",
        "--duration",
        "30",
        "--no-api",
        "--quiet",
        env={"ZENOH_CONFIG": str(cfg)},
    )
    s = session_to(f"tcp/127.0.0.1:{port}", svc)
    try:
        got = wait_until(lambda: [r.ok for r in s.get("miri/bench/measured_cf", timeout=2) if r.ok], timeout=20)
    finally:
        s.close()
    assert json.loads(got[0].payload.to_bytes())["frame"] == "B"
