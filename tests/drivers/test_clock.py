"""The device clock: sequence wraps and restarts, device-time wraps, overruns, and the host-time mapping,
against known answers."""

from __future__ import annotations

import numpy as np

from drivers.base import DriverCounters, Sample, Status
from drivers.clock import DeviceClock

WRAP_S = 2**32 * 1e-6  # CAN's DeviceTime: u32 microseconds


def raw(seq: int, t_device: float, t_host: float = 0.0, status: Status | None = None) -> Sample:
    return Sample(seq, t_host, 1.7e9 + t_host, t_device, np.zeros(2), status or Status(0))


def stamp_all(clock: DeviceClock, samples) -> tuple[list[Sample], DriverCounters]:
    counters = DriverCounters()
    out = [s for r in samples if (s := clock.stamp(r, counters)) is not None]
    return out, counters


def test_a_restart_is_one_restart_not_four_billion_gaps():
    frames = [raw(i, i * 1e-3, i * 1e-3) for i in range(100, 200)] + [
        raw(i, i * 1e-3, 0.2 + i * 1e-3) for i in range(50)
    ]
    out, c = stamp_all(DeviceClock(), frames)
    assert c.restarts == 1 and c.gaps == 0
    seqs = [s.seq for s in out]
    assert seqs == list(range(seqs[0], seqs[0] + 150))  # counts on through the restart
    assert out[100].status & Status.DEVICE_RESTART and out[100].status & Status.GAP_BEFORE
    assert not any(s.status & Status.DEVICE_RESTART for s in out[:100] + out[101:])
    t = np.array([s.t_device for s in out])
    assert np.all(np.diff(t) > 0)  # the new epoch is placed after the old one


def test_device_time_wrap_is_unwrapped_and_sequence_wrap_counts_no_gap():
    start = 2**32 - 5
    frames = [raw((start + i) % 2**32, ((start + i) * 1000 % 2**32) * 1e-6, i * 1e-3) for i in range(10)]
    out, c = stamp_all(DeviceClock(2**32, WRAP_S), frames)
    assert c.gaps == 0 and c.restarts == 0
    assert np.allclose(np.diff([s.t_device for s in out]), 1e-3)  # no jump back at 71.6 min
    assert [s.seq for s in out] == list(range(10))


def test_lost_frames_are_gaps_and_a_duplicate_is_dropped():
    frames = [raw(0, 0.0), raw(1, 1e-3), raw(5, 5e-3), raw(5, 5e-3), raw(6, 6e-3)]
    out, c = stamp_all(DeviceClock(), frames)
    assert c.gaps == 3 and c.duplicates == 1 and len(out) == 4
    assert [bool(s.status & Status.GAP_BEFORE) for s in out] == [False, False, True, False]
    assert [s.seq for s in out] == [0, 1, 5, 6]


def test_a_device_overrun_is_a_gap_for_the_estimator():
    frames = [raw(0, 0.0), raw(1, 1e-3, status=Status.DEVICE_OVERRUN), raw(2, 2e-3)]
    out, c = stamp_all(DeviceClock(), frames)
    assert c.overruns == 1 and out[1].status & Status.GAP_BEFORE and not out[2].status & Status.GAP_BEFORE


def test_host_mapping_recovers_offset_and_drift_under_transport_delay():
    rng = np.random.default_rng(3)
    drift, offset = 50e-6, 1.7e9 + 12.5  # the device's clock runs 50 ppm slow
    t_dev = np.arange(0, 30.0, 1e-3)
    delay = 2e-4 + rng.exponential(1e-3, t_dev.size)  # receipt is always late
    t_host = t_dev * (1 + drift) + offset + delay
    clock, c = DeviceClock(), DriverCounters()
    mapped = [
        clock.stamp(Sample(i, 0.0, th, td, np.zeros(1), Status(0)), c).t_device_host
        for i, (td, th) in enumerate(zip(t_dev, t_host, strict=True))
    ]
    assert abs(clock.host.drift - drift) < 5e-6
    truth = t_dev[-5000:] * (1 + drift) + offset + 2e-4  # the least-delayed receipt
    assert np.max(np.abs(np.array(mapped[-5000:]) - truth)) < 5e-4
    assert np.isnan(mapped[0]) and np.all(np.isfinite(mapped[1001:]))  # mapped from the first second's end


def test_a_restart_after_hours_is_told_from_a_wrap_by_the_hosts_clock():
    """CAN's 24-bit Counter past half its range (2.3 h at 1 kHz): going back to 0 looks like a step
    forward, and DeviceTime back to 0 like a wrap; the host's clock says neither can be."""
    start = 3 * 3600 * 1000
    frames = [raw((start + i) % 2**24, ((start + i) * 1000 % 2**32) * 1e-6, (start + i) * 1e-3) for i in range(100)]
    frames += [raw(i, i * 1e-3, (start + 100 + i) * 1e-3 + 0.2) for i in range(100)]
    out, c = stamp_all(DeviceClock(2**24, WRAP_S), frames)
    assert c.restarts == 1 and c.gaps == 0
    steps = np.diff([s.t_device for s in out])
    assert steps.min() > 0 and steps.max() < 0.5  # no jump of 2,085 s


def test_device_time_going_back_is_a_restart_even_with_the_sequence_continuing():
    frames = [raw(i, 100.0 + i * 1e-3, i * 1e-3) for i in range(10)] + [
        raw(10 + i, i * 1e-3, 0.01 + i * 1e-3) for i in range(10)
    ]
    out, c = stamp_all(DeviceClock(), frames)
    assert c.restarts == 1 and out[10].status & Status.DEVICE_RESTART


def test_the_host_mapping_starts_again_when_the_device_clock_pauses():
    """A device clock that stopped for 3 s (a paused simulator): within two seconds the mapping is
    back within a millisecond of receipt, instead of drifting back for a minute."""
    clock, c = DeviceClock(), DriverCounters()
    t_dev = np.arange(0, 40.0, 1e-3)
    t_host = 1.7e9 + t_dev + 2e-4 + np.where(t_dev >= 20.0, 3.0, 0.0)
    mapped = np.array(
        [
            clock.stamp(Sample(i, 0.0, th, td, np.zeros(1), Status(0)), c).t_device_host
            for i, (td, th) in enumerate(zip(t_dev, t_host, strict=True))
        ]
    )
    after = t_dev >= 22.0
    assert np.max(np.abs(mapped[after] - t_host[after])) < 1e-3
