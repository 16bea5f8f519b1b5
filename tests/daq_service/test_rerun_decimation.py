"""Rerun's decimation runs on the device's clock: the same geometry points a second at 500 Hz as
at 1 kHz, every sample in the series. A real recording, read back with rerun's reader."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
import rerun as rr
import rerun.chunk as rc

from daq_service.reading import Reading
from daq_service.sinks.rerun_sink import GEOMETRY_HZ, RerunSink
from drivers.base import Sample, Status
from estimators import Estimator, load_mechanism

SECONDS = 2.0


def record(tmp_path, rate_hz: float, t0: float = 0.0) -> tuple[Counter, int]:
    mech = load_mechanism("mm2_bench_ii")
    estimate = Estimator(mech).update(np.zeros(mech.n_cables))
    path = tmp_path / f"at_{rate_hz:.0f}.rrd"
    rec = rr.RecordingStream("decimation-test")
    rec.save(str(path), write_footer=False)
    sink = RerunSink(rec, mech)
    n = int(SECONDS * rate_hz)
    for i in range(n):
        s = Sample(i, float(i), 0.0, t0 + i / rate_hz, np.zeros(mech.n_cables), Status(0))
        sink.handle(Reading(s, estimate, True, ""))
    sink.close()
    rows = Counter()
    for chunk in rc.RrdReader(path).stream():
        rows[chunk.entity_path] += chunk.num_rows
    return rows, n


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_the_same_geometry_points_a_second_at_500_hz_as_at_1_khz(tmp_path):
    slow, n_slow = record(tmp_path, 500.0)
    fast, n_fast = record(tmp_path, 1000.0)
    expected = SECONDS * GEOMETRY_HZ  # 60 points in 2 s of device time
    for path in ("/bench/A", "/bench/cables", "/bench/force"):
        assert abs(slow[path] - expected) <= 1 and abs(fast[path] - expected) <= 1, (path, slow[path], fast[path])
        assert abs(slow[path] - fast[path]) <= 1, path  # counting every 33rd sample gives 30 at 500 Hz
    assert slow["/force/x"] == n_slow and fast["/force/x"] == n_fast  # every sample of each series
    assert slow["/tension/upper_000"] == n_slow and fast["/tip/z"] == n_fast


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_a_device_clock_that_starts_late_or_runs_at_5_khz_changes_nothing(tmp_path):
    late, _ = record(tmp_path, 1000.0, t0=1234.5)
    fast, n = record(tmp_path, 5000.0)
    assert abs(late["/bench/A"] - SECONDS * GEOMETRY_HZ) <= 1
    assert abs(fast["/bench/A"] - SECONDS * GEOMETRY_HZ) <= 1 and fast["/force/z"] == n
