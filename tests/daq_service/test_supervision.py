"""The supervised loop: an exception at any stage of a sample's path is FAULT with its stage, logged
once, and the loop goes on; the latest value goes stale with it; a port of garbage still FAULTs."""

from __future__ import annotations

import logging
import os
import pty
import threading
import time

import numpy as np
import pytest

from daq_service.pipeline import OperatingState, Pipeline, wait_for_samples
from daq_service.sinks.base import SinkRunner
from daq_service.sinks.filters import Limits
from drivers.serial.driver import SerialDriver
from drivers.sim import SimDriver
from estimators import Estimator, load_mechanism

from ..conftest import wait_until

MECH = load_mechanism("mm2_bench_ii")


class Faulty:
    """Raises on the readings whose number is in ``when`` (a set it shares with the test)."""

    def __init__(self, when: set[int], counter: list[int]):
        self.when, self.counter = when, counter

    def hit(self):
        self.counter[0] += 1
        if self.counter[0] in self.when:
            raise RuntimeError(f"injected failure {self.counter[0]}")


class FaultyDriver(SimDriver):
    def __init__(self, hit):
        super().__init__(MECH, 1000.0, "none")
        self.hit = hit

    def _read_once(self, timeout):
        self.hit()
        return super()._read_once(timeout)


class FaultyEstimator:
    def __init__(self, inner, hit):
        self._inner, self.hit = inner, hit

    def update(self, elongation, usable=True):
        self.hit()
        return self._inner.update(elongation, usable)

    def __getattr__(self, name):
        return getattr(self._inner, name)


class FaultyCorrection:
    def __init__(self, hit):
        self.hit = hit

    def correct(self, force, torque, displacement, sigma_force, sigma_torque):
        self.hit()
        return force, torque, displacement, sigma_force, sigma_torque


class FaultyLimits(Limits):
    def __init__(self, hit):
        super().__init__()
        object.__setattr__(self, "hit", hit)

    def exceeded(self, force, torque):
        self.hit()
        return ()


class FaultyRunner(SinkRunner):
    def __init__(self, hit):
        class Null:
            name = "null"

            def handle(self, r):
                pass

            def close(self):
                pass

        super().__init__(Null())
        self.hit = hit

    def offer(self, reading):
        self.hit()
        super().offer(reading)


def build(stage: str, hit):
    est = Estimator(MECH)
    if stage == "driver":
        return Pipeline(FaultyDriver(hit), est)
    pipe = Pipeline(SimDriver(MECH, 1000.0, "none"), FaultyEstimator(est, hit) if stage == "estimator" else est)
    if stage == "calibration":
        pipe.correction = FaultyCorrection(hit)
    elif stage == "limits":
        pipe.limits = FaultyLimits(hit)
    elif stage == "sinks":
        pipe.sinks.append(FaultyRunner(hit))
    return pipe


@pytest.mark.parametrize("stage", ["driver", "estimator", "calibration", "limits", "sinks"])
def test_an_exception_at_each_stage_is_a_fault_logged_once_and_the_loop_goes_on(stage, caplog):
    counter = [0]
    when = set(range(300, 310))  # ten failures in a row, then none
    pipe = build(stage, Faulty(when, counter).hit)
    caplog.set_level(logging.WARNING, logger="daq_service.pipeline")
    pipe.start()
    try:
        assert wait_for_samples(pipe, 800, 60), pipe.fault
        wait_until(lambda: pipe.state is OperatingState.ENABLED, timeout=20)  # back once samples go through
    finally:
        pipe.stop()
    assert pipe.counters.loop_errors == 10
    # Every transition into FAULT is logged with its reason; the loop's own count agrees.
    faults = [r.getMessage() for r in caplog.records if r.getMessage().startswith("FAULT: ")]
    assert faults and len(faults) == pipe.counters.faults
    assert all(f.startswith(f"FAULT: {stage} failed: RuntimeError: injected failure") for f in faults)
    assert any(r.getMessage() == "samples again: ENABLED" for r in caplog.records)
    tracebacks = [r for r in caplog.records if r.exc_info and "stage failed" in r.getMessage()]
    assert len(tracebacks) == 1 and stage in tracebacks[0].getMessage()


def test_a_tare_of_the_wrong_shape_is_a_fault_not_a_dead_thread():
    pipe = Pipeline(SimDriver(MECH, 1000.0, "none"), Estimator(MECH))
    pipe.start()
    try:
        assert wait_for_samples(pipe, 50, 30)
        good = pipe.offsets
        pipe.offsets = good[:-1]  # 7 offsets for 8 cables, as a hand-edited tare.json
        wait_until(lambda: pipe.state is OperatingState.FAULT, timeout=10)
        assert "tare failed" in pipe.fault and "(7,)" in pipe.fault
        snap = pipe.snapshot()
        wait_until(lambda: pipe.snapshot().stale, timeout=10)
        assert not pipe.snapshot().valid and "stale: FAULT" in pipe.snapshot().reason
        assert pipe._thread.is_alive()
        n = pipe.counters.samples
        pipe.offsets = good
        wait_until(lambda: pipe.counters.samples > n + 100 and pipe.state is OperatingState.ENABLED, timeout=20)
        assert pipe.snapshot().valid and not pipe.snapshot().stale
        assert snap.reading is not None
    finally:
        pipe.stop()


def test_a_port_of_garbage_returns_from_read_and_faults_with_the_bad_frame_count():
    """Bytes keep coming and none is a frame (the wrong baud rate, another device): the deadline is
    the driver base's, so read returns, and the loop says why it has no sample."""
    master, slave = pty.openpty()
    stop = threading.Event()
    rng = np.random.default_rng(5)

    def babble():
        while not stop.is_set():
            try:
                os.write(master, rng.integers(0, 256, 512, dtype=np.uint8).tobytes())
            except OSError:
                return
            time.sleep(0.001)

    writer = threading.Thread(target=babble, daemon=True)
    writer.start()
    driver = SerialDriver(os.ttyname(slave), MECH.cable_names)
    pipe = Pipeline(driver, Estimator(MECH))
    try:
        driver.open()
        returned = []
        reader = threading.Thread(target=lambda: returned.append(driver.read(0.2)), daemon=True)
        reader.start()
        reader.join(30)  # generous: only "it returns at all" is asserted
        assert not reader.is_alive() and returned == [None]
        assert driver.counters.bad_frames > 0
        driver.close()
        pipe.start()
        wait_until(lambda: pipe.state is OperatingState.FAULT, timeout=30)
        assert "bad frames" in pipe.fault and "no sample" in pipe.fault
        assert pipe.snapshot().stale and not pipe.snapshot().valid
    finally:
        stop.set()
        pipe.stop()
        writer.join(2)
        os.close(master)
        os.close(slave)


def test_a_tare_file_with_the_wrong_number_of_offsets_is_refused_at_start(tmp_path):
    import json

    from daq_service.bench.controller import BenchController

    (tmp_path / "bench" / MECH.name).mkdir(parents=True)
    doc = {
        "offsets_m": [0.001] * 7,
        "cables": list(MECH.cable_names),
        "taken_at": "2026-01-01T00:00:00+00:00",
        "samples": 100,
        "spread_m": [0.0] * 7,
        "source": "measured",
    }
    (tmp_path / "bench" / MECH.name / "tare.json").write_text(json.dumps(doc))
    pipe = Pipeline(SimDriver(MECH, 1000.0, "none"), Estimator(MECH))
    bench = BenchController(tmp_path, "bench", pipe)
    assert any("offsets_m must be 8 finite numbers" in w for w in bench.warnings)
    assert pipe.offsets.shape == (8,) and bench.tare.source == "model"


def test_a_driver_whose_reopening_raises_anything_is_retried_not_a_dead_thread():
    """Read 300 raises a DriverError; the first reopening then raises OSError (not a DriverError):
    the loop counts it, stays alive, retries, and is ENABLED again."""
    from drivers.base import DriverError

    class Flaky(SimDriver):
        def __init__(self):
            super().__init__(MECH, 1000.0, "none")
            self.reads = self.opens = 0

        def open(self):
            self.opens += 1
            if self.opens == 2:
                raise OSError(5, "Input/output error")
            super().open()

        def _read_once(self, timeout):
            self.reads += 1
            if self.reads == 300:
                raise DriverError("the device went away")
            return super()._read_once(timeout)

    driver = Flaky()
    pipe = Pipeline(driver, Estimator(MECH))
    pipe.start()
    try:
        assert wait_for_samples(pipe, 800, 60), pipe.fault
        assert pipe._thread.is_alive() and driver.opens >= 3
        assert pipe.counters.loop_errors == 1 and driver.counters.reconnects == 1
        wait_until(lambda: pipe.state is OperatingState.ENABLED, timeout=20)
    finally:
        pipe.stop()


def test_limits_judge_valid_readings_only():
    """A limit far below the load: valid readings cross it; with 200 um of noise nothing is valid and
    no reading may carry a crossing."""
    seen = {}
    for noise in (1e-6, 200e-6):
        pipe = Pipeline(SimDriver(MECH, 1000.0, "bench_ii", noise_m=noise), Estimator(MECH))
        pipe.limits = Limits(force_n=(1e-3, 1e-3, 1e-3))
        readings = []
        pipe.latest.handle = readings.append
        pipe.start()
        try:
            assert wait_for_samples(pipe, 400, 30)
        finally:
            pipe.stop()
        seen[noise] = readings
    crossing = [r for r in seen[1e-6] if r.valid and np.max(np.abs(r.force)) > 2e-3]
    assert crossing and all(r.exceeded for r in crossing)
    assert not any(r.valid for r in seen[200e-6]) and not any(r.exceeded for r in seen[200e-6])


def test_a_reading_goes_stale_by_age_alone():
    """ENABLED, but the latest sample older than the stall time: stale, whatever the state says."""
    pipe = Pipeline(SimDriver(MECH, 1000.0, "none"), Estimator(MECH))
    pipe.start()
    try:
        assert wait_for_samples(pipe, 50, 30)
        wait_until(lambda: pipe.snapshot().valid, timeout=10)
    finally:
        pipe.stop()
    pipe.state = OperatingState.ENABLED  # as if the loop had not yet noticed the silence
    t = pipe.latest.reading.sample.t_mono
    assert not pipe.snapshot(now=t + 0.4).stale
    late = pipe.snapshot(now=t + 0.6)
    assert late.stale and not late.valid and late.reason == "stale: ENABLED, no sample for 0.60 s"


def test_a_gap_resets_the_warm_start():
    from drivers.base import Sample, Status

    est = Estimator(MECH)
    pipe = Pipeline(SimDriver(MECH, 1000.0, "none"), est)
    resets = []
    real_reset = est.reset
    est.reset = lambda: (resets.append(1), real_reset())
    values = pipe.offsets.copy()
    pipe.process(Sample(0, 0.0, 0.0, 0.0, values, Status(0)))
    pipe.process(Sample(1, 0.0, 0.0, 1e-3, values, Status(0)))
    assert resets == []
    pipe.process(Sample(5, 0.0, 0.0, 5e-3, values, Status.GAP_BEFORE))
    assert resets == [1]


def test_a_tare_file_with_a_key_missing_is_refused_at_start_not_a_crash(tmp_path):
    import json

    from daq_service.bench.controller import BenchController

    (tmp_path / "bench" / MECH.name).mkdir(parents=True)
    doc = {"offsets_m": [0.001] * 8, "cables": list(MECH.cable_names), "samples": 100}  # no taken_at, spread_m
    (tmp_path / "bench" / MECH.name / "tare.json").write_text(json.dumps(doc))
    bench = BenchController(tmp_path, "bench", Pipeline(SimDriver(MECH, 1000.0, "none"), Estimator(MECH)))
    assert any("tare.json" in w and "taken_at" in w for w in bench.warnings)
    assert bench.tare.source == "model"
