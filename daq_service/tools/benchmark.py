"""``daq-service bench``: every figure of the README's Measured table, each beside its baseline,
in one run.

1. Estimator, 8 cables (bench II), forward kinematics plus the exact wrench: one sample at a time
   warm-started, in batch, and a naive baseline (SciPy's least_squares with a finite-difference
   Jacobian per sample, then the wrench).
2. The simulator unpaced: device frames a second, and samples a second through its driver.
3. CAN: classic CAN's wire bound and the driver's decoding rate; CAN FD's wire bound and the rate
   the driver sustains on python-can's virtual bus (``tools.can_bench``).
4. zenoh at 1, 5 and 7 kHz, JSON and binary: ``daq-service run`` on the in-process simulator under
   an outside console (``tools.probe``, a process of its own): the acquisition rate in every
   second, drops, gaps and latency from the frame's arrival to the console's; beside each, raw zenoh
   between two plain processes at the same rate, payload size and QoS. Then 7 kHz over a serial
   link (the simulator a device in its own process, on a pseudo-terminal).
5. ``daq-service estimate`` on 300,000 rows, CSV and Parquet.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import zenoh
from scipy.optimize import least_squares

from daq_service.sinks.zenoh_sink import zenoh_config
from daq_service.tools import probe
from estimators import Estimator, load_mechanism
from simulated_hw import BenchPhysics
from simulated_hw.schedule import bench_ii_schedule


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


def raw_zenoh(seconds: float, rate_hz: float, encoding: str = "json") -> dict:
    """The baseline: a plain publisher here, paced at ``rate_hz``, to an outside console (``probe``,
    a process of its own); one message a sample, of measured_cf's size and QoS."""
    import orjson

    from daq_service.sinks.zenoh_sink import CF, WAIT_BEFORE_DROP_US, binary_encoding

    ep = f"tcp/127.0.0.1:{_free_port()}"
    session = zenoh.open(zenoh_config([ep], []))
    try:
        console = probe.start(ep, "bench/raw", seconds)
        pub = session.declare_publisher(
            "bench/raw",
            encoding=binary_encoding("measured_cf") if encoding == "binary" else zenoh.Encoding.APPLICATION_JSON,
            priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.DROP,
            reliability=zenoh.Reliability.RELIABLE,
        )
        force, torque = np.array([0.1, -0.2, -3.0]), np.array([1e-3, 2e-3, 0.0])
        t0, i, slow = time.monotonic(), 0, 0
        while console.poll() is None:
            time.sleep(max(0.0, t0 + i / rate_hz - time.monotonic()))
            t = time.time()
            if encoding == "binary":
                payload = CF.pack(i, t, *force, *torque, 1)
            else:
                msg = {"t": t, "seq": i, "force": force, "torque": torque, "frame": "B", "valid": True}
                payload = orjson.dumps(msg, option=orjson.OPT_SERIALIZE_NUMPY)
            a = time.perf_counter()
            pub.put(payload)
            slow += time.perf_counter() - a > WAIT_BEFORE_DROP_US * 1e-6
            i += 1
        got = probe.result(console, timeout=30)
    finally:
        session.close()
    return {"rate_hz": rate_hz, "encoding": encoding, "published": i, "slow_puts": slow, "console": got}


def simulator_rates(ticks: int = 100_000) -> dict:
    """The simulated bench unpaced: device frames a second (the balance of each load step solved
    once), and samples a second through the in-process driver (counts to SI, the device clock)."""
    from drivers.sim import SimDriver

    mech = load_mechanism("mm2_bench_ii")
    driver = SimDriver(mech, rate_hz=1e12, schedule="bench_ii")
    driver.open()
    bench = driver.bench
    t = time.perf_counter()
    for _ in range(ticks):
        bench.tick()
    frames = ticks / (time.perf_counter() - t)
    t = time.perf_counter()
    for _ in range(ticks):
        driver.read(0.1)
    samples = ticks / (time.perf_counter() - t)
    return {"frames_per_s": frames, "driver_samples_per_s": samples}


def streams(seconds: float, rate_hz: float, encoding: str, serial_link: bool = False) -> dict:
    """``daq-service run`` as a user starts it, at ``rate_hz``, under an outside console: the soak's
    figures for ``seconds`` after its warm-up."""
    from daq_service.soak import soak

    return soak(seconds, rate_hz, encoding=encoding, serial_link=serial_link)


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


RATES_HZ = (1000.0, 5000.0, 7000.0)


def _console_line(label: str, c: dict) -> str:
    return (
        f"    {label:22s} p50 {c['p50_ms']:7.3f} ms  p99 {c['p99_ms']:7.3f} ms  max {c['max_ms']:8.3f} ms"
        f"  received {c['n']:,}, gaps {c['gaps']}"
    )


def run_bench(seconds: float) -> dict:
    print("estimator, bench II (8 cables), forward kinematics + exact wrench ...", flush=True)
    r = estimator_rates()
    print(f"  batch (300,000 rows, parallel)     {r['batch_per_s']:12,.0f} samples/s (median of 3)")
    print(f"  streaming (one at a time, warm)    {r['stream_per_s']:12,.0f} samples/s")
    print(f"  naive baseline (scipy, FD Jacobian){r['naive_per_s']:12,.0f} samples/s")
    print(f"  largest force difference from the baseline: {r['max_force_difference_vs_naive_n']:.2e} N")
    print("simulator, bench II, unpaced ...", flush=True)
    sim = simulator_rates()
    print(
        f"  {sim['frames_per_s']:,.0f} device frames/s; {sim['driver_samples_per_s']:,.0f} samples/s through the "
        f"in-process driver ({sim['driver_samples_per_s'] / 10_000:.1f} x 10 kHz)"
    )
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
    fd = can_fd()
    streaming = []
    print(f"zenoh streams, {seconds:g} s each, an outside console on measured_cf ...", flush=True)
    for rate in RATES_HZ:
        for encoding in ("json", "binary"):
            raw = raw_zenoh(seconds, rate, encoding)
            svc = streams(seconds, rate, encoding)
            print(
                f"  {rate / 1000:g} kHz, {encoding}: acquisition {svc['rate_mean_hz']:,.0f} Hz mean, lowest second "
                f"{svc['rate_min_hz']:,.0f} Hz; dropped by sinks {sum(svc['dropped_by_sinks'].values())}, "
                f"zenoh puts of 5 ms or more {svc['slow_puts']}"
            )
            print(_console_line("raw zenoh", raw["console"]))
            print(
                _console_line(
                    "frame -> console",
                    {
                        "p50_ms": svc["latency_p50_ms"],
                        "p99_ms": svc["latency_p99_ms"],
                        "max_ms": svc["latency_max_ms"],
                        "n": svc["samples_received"],
                        "gaps": svc["lost_samples"],
                    },
                )
            )
            streaming.append({"raw": raw, "service": svc})
    serial = []
    for encoding in ("json", "binary"):
        svc = streams(seconds, 7000.0, encoding, serial_link=True)
        print(
            f"  7 kHz over a serial link (pseudo-terminal), {encoding}: acquisition "
            f"{svc['rate_mean_hz']:,.0f} Hz mean, lowest second {svc['rate_min_hz']:,.0f} Hz; "
            f"received {svc['samples_received']:,}, gaps {svc['lost_samples']}; "
            f"p50 {svc['latency_p50_ms']:.3f} ms, p99 {svc['latency_p99_ms']:.3f} ms"
        )
        serial.append(svc)
    offline = estimate_files()
    print("gravity from an arm's pose, bench II ...", flush=True)
    g = gravity_cost()
    print(
        f"  Pipeline.process per sample: fixed gravity {g['fixed_us']:.1f} us; paired with an arm at 1 kHz "
        f"(7 kHz samples, interpolated) {g['arm_us']:.1f} us; each pose handled in {g['pose_handler_us']:.1f} us"
    )
    return {
        "gravity": g,
        "estimator": r,
        "simulator": sim,
        "can": {"rates": rates, "driver": c, "fd": fd},
        "streams": streaming,
        "serial": serial,
        "offline": offline,
    }


def gravity_cost(n: int = 20_000) -> dict:
    """What gravity from an arm costs the loop: ``Pipeline.process`` per sample with the fixed gravity
    (the baseline) and with an arm's pose at 1 kHz turning 50 deg/s, the samples at 7 kHz paired by
    interpolation; and the pose handler's time per pose (zenoh's thread: it holds the interpreter's
    lock that long). The handler is called as zenoh calls it, with a message of the same shape."""
    import json

    from scipy.spatial.transform import Rotation

    from daq_service.gravity.sources import ArmPose
    from daq_service.pipeline import Pipeline
    from drivers.base import Sample, Status

    class _Payload:
        def __init__(self, data: bytes) -> None:
            self.data = data

        def to_bytes(self) -> bytes:
            return self.data

    class _Message:
        def __init__(self, data: bytes) -> None:
            self.payload = _Payload(data)

    class _Session:
        handler: Any = None

        def declare_subscriber(self, key: str, handler: Any) -> _Session:
            self.handler = handler
            return self

        def undeclare(self) -> None:
            pass

    class _NoDriver:
        counters = None

    est = Estimator(load_mechanism("mm2_bench_ii"))
    pipe = Pipeline(_NoDriver(), est)  # type: ignore[arg-type]  # process() needs no driver
    values = est.T0 / est.mech.k_spring
    samples = [Sample(i, 0.0, 1000.0 + i / 7000, i / 7000, values, Status(0)) for i in range(n)]
    poses = [
        _Message(json.dumps({"orientation": Rotation.from_euler("x", 0.05 * k, degrees=True).as_quat().tolist(),
                             "t": 1000.0 + k * 1e-3}).encode())
        for k in range(int(n / 7) + 10)
    ]  # fmt: skip

    def run(session: _Session | None) -> tuple[float, float]:
        spent, handling, k = 0.0, 0.0, 0
        for s in samples:
            while session is not None and 1000.0 + k * 1e-3 <= s.t_wall + 5e-4:
                t = time.perf_counter()
                session.handler(poses[k])
                handling += time.perf_counter() - t
                k += 1
            t = time.perf_counter()
            pipe.process(s)
            spent += time.perf_counter() - t
        return spent / n * 1e6, handling / max(k, 1) * 1e6

    fixed = min(run(None)[0] for _ in range(3))
    timed = []
    for _ in range(3):  # each run an arm of its own: its poses' stamps start again
        session = _Session()
        pipe.gravity = ArmPose(session, "arm", 0.1, clock="stamp")
        timed.append(run(session))
    arm, per_pose = min(timed)
    from daq_service.gravity.sources import angle_deg

    turned = angle_deg(est.gravity, np.asarray(est.mech.gravity, float))  # the arm did turn the estimates
    return {"fixed_us": fixed, "arm_us": arm, "pose_handler_us": per_pose, "turned_deg": turned}


def can_fd() -> dict:
    from daq_service.tools.can_bench import can_fd_rates

    print("CAN FD, 8 channels in one frame ...", flush=True)
    fd = can_fd_rates()
    for kind, w in fd["wire"].items():
        bounds = ", ".join(f"{rate} {lo:,.0f}-{hi:,.0f}" for rate, (hi, lo) in w["max_sample_rate_hz"].items())
        print(f"  {kind}s ({w['data_bytes']} bytes a frame), 1 Mbit/s arbitration, data phase at {bounds} samples/s")
    m = fd["measured"]
    top = m["first_not_sustained"]
    print(
        f"  driver + paced simulator on the virtual bus: {m['highest_sustained_hz']:,.0f} samples/s sustained "
        f"({m['achieved_hz']:,.0f} delivered a second), 0 incomplete cycles"
        + (
            f"; {top['rate_hz']:,.0f} not ({top['achieved_hz']:,.0f} delivered, "
            f"the simulator at {top['simulator_hz']:,.0f})"
            if top
            else ""
        )
    )
    return fd


def estimate_files() -> dict:
    from daq_service.tools.offline_bench import estimate_throughput

    print("daq-service estimate, 300,000 rows of bench II ...", flush=True)
    e = estimate_throughput()
    for fmt, name in (("csv", "CSV -> CSV"), ("parquet", "Parquet -> Parquet")):
        t = e[f"{fmt}_seconds"]
        print(
            f"  {name:18s} {e[f'{fmt}_per_s']:9,.0f} rows/s over reading, estimating and writing "
            f"({t['read']:.2f} + {t['estimate']:.2f} + {t['write']:.2f} s, best of 3); the whole command "
            f"{e[f'{fmt}_command_s']:.1f} s ({e[f'{fmt}_command_per_s']:,.0f} rows/s)"
        )
    print(
        f"  the command's start-up (a one-row file) {e['startup_s']:.1f} s; one row at a time in Python "
        f"(the csv module and Estimator.update) {e['per_row_python_per_s']:,.0f} rows/s; "
        f"CSV and Parquet agree: {e['csv_matches_parquet']}"
    )
    return e
