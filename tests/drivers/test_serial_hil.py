"""The serial driver against the simulator in another process, over a real pseudo-terminal."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.base import DeviceNotFound, Status
from drivers.serial.driver import SerialDriver
from estimators import load_mechanism
from simulated_hw import BenchPhysics

from ..conftest import open_and_read

pytestmark = pytest.mark.hil


def start_device(procs, *flags):
    p = procs.start("sim", "--mechanism", "mm2_bench_ii", "--serial-link", "--schedule", "none", *flags)
    line = p.stdout.readline()
    assert line.startswith("serial device: "), line + p.stderr.read()
    return line.split(": ", 1)[1].strip()


def test_clean_link_delivers_every_frame_in_si(procs):
    mech = load_mechanism("mm2_bench_ii")
    path = start_device(procs, "--rate", "1000")
    drv = SerialDriver(path, mech.cable_names)
    samples = open_and_read(drv, 1.5, 1001)
    assert len(samples) > 1000
    seqs = np.array([s.seq for s in samples])
    assert np.all(np.diff(seqs) == 1) and drv.counters.gaps == 0 and drv.counters.bad_frames == 0
    # Unloaded schedule: every spring at its tare stretch, within noise and quantisation.
    tare = BenchPhysics(mech).unloaded.spring_stretch
    mean = np.mean([s.values for s in samples], axis=0)
    np.testing.assert_allclose(mean, tare, atol=5e-7)


def test_corrupted_and_dropped_frames_are_counted_and_the_driver_goes_on(procs):
    mech = load_mechanism("mm2_bench_ii")
    path = start_device(procs, "--rate", "1000", "--corrupt-rate", "0.05", "--drop-rate", "0.05")
    drv = SerialDriver(path, mech.cable_names)
    samples = open_and_read(drv, 2.0, 1201)
    c = drv.counters
    assert len(samples) > 1200
    assert 20 < c.bad_frames < 250, c
    assert c.gaps > 50  # every dropped frame and every corrupted one leaves a gap
    gap_flags = sum(bool(s.status & Status.GAP_BEFORE) for s in samples)
    assert 0 < gap_flags <= c.gaps
    seqs = [s.seq for s in samples]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    span = seqs[-1] - seqs[0] + 1
    assert span == len(samples) + c.gaps  # nothing unaccounted for


def test_missing_device_is_a_clear_error():
    drv = SerialDriver("/dev/does-not-exist-42", ("a",))
    with pytest.raises(DeviceNotFound, match="/dev/does-not-exist-42"):
        drv.open()
