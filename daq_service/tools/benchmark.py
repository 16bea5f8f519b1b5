"""``daq-service bench``: estimator rates and zenoh latencies, each beside its baseline, in one run.

1. Estimator, 8 cables (bench II), forward kinematics plus the exact wrench:
   one sample at a time warm-started, in batch, and a naive baseline (SciPy's least_squares with a
   finite-difference Jacobian per sample, then the wrench).
2. Latency from a frame received by the serial driver (the simulator in its own process, over a
   pseudo-terminal) to its delivery in a second zenoh process, at 1 kHz; beside it, raw zenoh
   publish-to-subscribe latency of a small payload on the same machine.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from typing import TYPE_CHECKING

import numpy as np
import zenoh
from scipy.optimize import least_squares

from daq_service.sinks.zenoh_sink import unpack_cf, zenoh_config
from estimators import Estimator, load_mechanism
from simulated_hw import BenchPhysics
from simulated_hw.schedule import bench_ii_schedule

if TYPE_CHECKING:
    from daq_service.pipeline import Pipeline


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bench_inputs(n_rows: int, seed: int = 0) -> tuple[np.ndarray, Estimator]:
    """A recorded-looking run: bench II's schedule at 1 kHz with 1 um of sensor noise."""
    mech = load_mechanism("mm2_bench_ii")
    physics = BenchPhysics(mech)
    sched = bench_ii_schedule(planar=False)
    stretch = {
        i: physics.balance(step.force).spring_stretch - physics.unloaded.spring_stretch
        for i, step in enumerate(sched.steps)
    }
    idx = [sched.index_at(t) for t in np.arange(n_rows) / 1000.0]
    rows = np.array([stretch[i] for i in idx])
    rows += np.random.default_rng(seed).normal(0.0, 1e-6, rows.shape)
    return rows, Estimator(mech)


def naive_estimate(est: Estimator, row: np.ndarray) -> np.ndarray:
    """The baseline: least_squares from the tare pose, finite differences, then the exact wrench."""
    m = est.m
    dT = est.mech.k_spring * row
    target = est.l0 + dT / m.k_eq

    def residual(x: np.ndarray) -> np.ndarray:
        p, S = m.pose(x)
        return m.cables(p, S)[1] - target

    x = least_squares(residual, np.zeros(len(m.dofs)), method="lm", xtol=1e-12).x
    p, S = m.pose(x)
    Q, _ = m.cables(p, S)
    return -(Q @ (est.T0 + dT)) - m.gravity_wrench(S)


def estimator_rates(n_batch: int = 300_000, n_stream: int = 50_000, n_naive: int = 300) -> dict:
    rows, est = bench_inputs(n_batch)
    est.estimate_batch(rows[:1000])  # start-up (compilation, threads) outside the timing
    runs = []
    for _ in range(3):  # the median of three: this machine is shared
        t = time.perf_counter()
        b = est.estimate_batch(rows)
        runs.append(n_batch / (time.perf_counter() - t))
    batch = float(np.median(runs))
    est.reset()
    t = time.perf_counter()
    for r in rows[:n_stream]:
        est.update(r)
    stream = n_stream / (time.perf_counter() - t)
    t = time.perf_counter()
    naive_forces = [naive_estimate(est, r)[:3] for r in rows[:n_naive]]
    naive = n_naive / (time.perf_counter() - t)
    agree = float(np.max(np.abs(np.array(naive_forces) - b.force[:n_naive])))
    return {
        "batch_per_s": batch,
        "stream_per_s": stream,
        "naive_per_s": naive,
        "max_force_difference_vs_naive_n": agree,
        "valid_fraction": float(b.valid.mean()),
    }


def _probe(endpoint: str, key: str, count: int, timeout: float) -> None:
    """In the second process: print the latencies (now - message t) of ``count`` messages."""
    session = zenoh.open(zenoh_config([], [endpoint]))
    lat: list[float] = []

    def on(s: zenoh.Sample) -> None:
        raw = s.payload.to_bytes()
        binary = str(s.encoding).startswith("application/octet-stream")
        t = unpack_cf(raw)["t"] if binary else json.loads(raw)["t"]
        lat.append(time.time() - t)

    session.declare_subscriber(key, on)
    print("ready", flush=True)
    deadline = time.monotonic() + timeout
    while len(lat) < count and time.monotonic() < deadline:
        time.sleep(0.05)
    session.close()
    print(json.dumps(lat[:count]), flush=True)


def _start_probe(endpoint: str, key: str, count: int) -> subprocess.Popen:
    p = subprocess.Popen(
        [sys.executable, "-m", "daq_service.tools.benchmark", endpoint, key, str(count)],
        stdout=subprocess.PIPE,
        text=True,
    )
    # Not an assert: the handshake's readline must run under python -O too.
    if p.stdout is None or p.stdout.readline().strip() != "ready":
        raise RuntimeError("the latency probe did not start")
    time.sleep(0.5)  # let the subscription reach the publisher
    return p


def _percentiles(lat: list[float]) -> dict:
    a = np.array(lat) * 1e3
    return {
        "n": len(a),
        "p50_ms": float(np.percentile(a, 50)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
    }


def latencies(seconds: float, rate_hz: float = 1000.0, encoding: str = "json") -> dict:
    from daq_service.pipeline import Pipeline
    from daq_service.sinks.base import SinkRunner
    from daq_service.sinks.zenoh_sink import ZenohSink
    from drivers.serial.driver import SerialDriver

    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    count = int(seconds * rate_hz)
    session = zenoh.open(zenoh_config([ep], []))
    try:
        probe = _start_probe(ep, "bench/raw", count)
        pub = session.declare_publisher("bench/raw", express=True, congestion_control=zenoh.CongestionControl.BLOCK)
        t0 = time.monotonic()
        for i in range(count + int(rate_hz)):
            time.sleep(max(0.0, t0 + i / rate_hz - time.monotonic()))
            pub.put(json.dumps({"t": time.time(), "seq": i}))
            if probe.poll() is not None:
                break
        raw = json.loads(probe.communicate(timeout=30)[0].splitlines()[-1])

        mech = load_mechanism("mm2_bench_ii")
        device = subprocess.Popen(
            [sys.executable, "-m", "daq_service.cli", "sim", "--serial-link", "--rate", str(rate_hz)],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        try:
            if device.stdout is None:  # never: stdout is a pipe
                raise RuntimeError("the simulated device's stdout is not a pipe")
            path = device.stdout.readline().split(": ", 1)[1].strip()
            probe = _start_probe(ep, "miri/bench/measured_cf", count)
            sink = ZenohSink(session, "bench", mech.cable_names, encoding)
            pipe = Pipeline(SerialDriver(path, mech.cable_names), Estimator(mech), [SinkRunner(sink)])
            pipe.start()
            out = probe.communicate(timeout=seconds * 3 + 30)[0]
            pipe.stop()
            service = json.loads(out.splitlines()[-1])
        finally:
            device.terminate()
            device.wait(5)
    finally:
        session.close()
    return {
        "rate_hz": rate_hz,
        "encoding": encoding,
        "raw_zenoh": _percentiles(raw),
        "frame_to_console": _percentiles(service),
        "samples_processed": pipe.counters.samples,
        "dropped_by_sink": sink_dropped(pipe),
    }


def sink_dropped(pipe: Pipeline) -> int:
    return sum(r.dropped for r in pipe.sinks)


def can_frame_bits(dlc: int) -> tuple[int, int]:
    """Bits a classic CAN frame with an 11-bit identifier takes on the wire: (no stuffing, worst case),
    interframe space included. 47 bits of overhead, 8 per data byte; stuffing adds up to one bit in
    four over the 34 + 8 dlc bits it applies to."""
    nominal = 47 + 8 * dlc
    return nominal, nominal + (34 + 8 * dlc - 1) // 4


def can_rates(channels: int = 8, bitrate: float = 1e6) -> dict:
    out = {}
    for kind, dlc in (("spring", 6), ("encoder", 8)):
        data, sync = can_frame_bits(dlc), can_frame_bits(8)
        out[kind] = {
            "frames_per_sample": channels + 1,
            "max_sample_rate_hz": [bitrate / (channels * data[i] + sync[i]) for i in (0, 1)],
        }
    return out


def can_driver_throughput(cycles: int = 20_000) -> dict:
    """A saturated bus, and more: every frame of ``cycles`` cycles queued at once on the virtual
    bus, then read by the driver as fast as it can; frames per second and cycles lost."""
    import can

    from drivers.can.channels import default_channels
    from drivers.can.driver import CanDriver
    from simulated_hw.bench import SimulatedBench
    from simulated_hw.can_device import CanFrameSource
    from simulated_hw.schedule import make_schedule

    mech = load_mechanism("mm2_bench_ii")
    source = CanFrameSource(
        SimulatedBench(mech, make_schedule("none", False), 1000.0), default_channels(mech.cable_names)
    )
    messages = [m for _ in range(cycles) for m in source.cycle()]
    driver = CanDriver({"interface": "virtual", "channel": "bench-saturated"}, mech.cable_names, stuck_after=0)
    driver.open()
    sender = can.Bus(interface="virtual", channel="bench-saturated")
    for m in messages:
        sender.send(m)
    t = time.perf_counter()
    samples = 0
    while samples < cycles and driver.read(0.5) is not None:
        samples += 1
    seconds = time.perf_counter() - t
    driver.close()
    sender.shutdown()
    return {
        "frames_per_s": len(messages) / seconds,
        "samples": samples,
        "cycles": cycles,
        "lost": cycles - samples,
        "missing_frames": driver.counters.missing_frames,
    }


def run_bench(seconds: float) -> dict:
    print("estimator, bench II (8 cables), forward kinematics + exact wrench ...", flush=True)
    r = estimator_rates()
    print(f"  batch (300,000 rows, parallel)     {r['batch_per_s']:12,.0f} samples/s (median of 3)")
    print(f"  streaming (one at a time, warm)    {r['stream_per_s']:12,.0f} samples/s")
    print(f"  naive baseline (scipy, FD Jacobian){r['naive_per_s']:12,.0f} samples/s")
    print(f"  largest force difference from the baseline: {r['max_force_difference_vs_naive_n']:.2e} N")
    print("CAN, 8 channels, classic CAN at 1 Mbit/s ...", flush=True)
    rates = can_rates()
    for kind, v in rates.items():
        lo, hi = v["max_sample_rate_hz"][1], v["max_sample_rate_hz"][0]
        print(
            f"  {kind} frames: {v['frames_per_sample']} frames a sample, at most {lo:,.0f}-{hi:,.0f} samples/s "
            "(worst-case stuffing - none)"
        )
    c = can_driver_throughput()
    print(
        f"  driver on a queue of {c['cycles']:,} cycles: {c['frames_per_s']:,.0f} frames/s decoded "
        f"(a saturated 1 Mbit/s bus carries about 8,000), {c['lost']} cycles lost, {c['missing_frames']} frames missing"
    )
    runs = []
    for rate, encoding in ((1000.0, "json"), (5000.0, "json"), (5000.0, "binary")):
        print(f"latency at {rate / 1000:g} kHz, {encoding}, {seconds:.0f} s each ...", flush=True)
        lat = latencies(seconds, rate, encoding)
        for name, label in (
            ("raw_zenoh", "raw zenoh publish -> subscribe"),
            ("frame_to_console", "frame received -> console"),
        ):
            v = lat[name]
            print(
                f"  {label:34s} p50 {v['p50_ms']:7.3f} ms  p99 {v['p99_ms']:7.3f} ms  max {v['max_ms']:7.3f} ms"
                f"  (n={v['n']})"
            )
        print(f"  dropped by the zenoh sink's queue: {lat['dropped_by_sink']}")
        runs.append(lat)
    return {"estimator": r, "can": {"rates": rates, "driver": c}, "latency": runs}


if __name__ == "__main__":
    _probe(sys.argv[1], sys.argv[2], int(sys.argv[3]), timeout=120.0)
