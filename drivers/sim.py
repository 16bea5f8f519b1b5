"""The simulated bench in-process, paced in real time like a device streaming at its rate."""

from __future__ import annotations

import time

import numpy as np

from drivers.base import DriverBase, DriverError, Sample, Status
from estimators.mechanism import Mechanism
from simulated_hw.bench import SimulatedBench
from simulated_hw.schedule import (
    ORIENTATIONS,
    OrientationSchedule,
    make_orientations,
    make_schedule,
    parse_orientations,
)

USB_FRAME_S = 0.5e-3  # samples come at most this often, in bursts, as a USB device sends them


class SimDriver(DriverBase):
    def __init__(
        self,
        mechanism: Mechanism,
        rate_hz: float = 1000.0,
        schedule: str = "bench_ii",
        noise_m: float = 1e-6,
        seed: int | None = 0,
        damping_n_s_per_m: float | None = None,
        ramp_s: float = 0.0,
        stiffness_scale: float = 1.0,
        mass_scale: float = 1.0,
        com_offset_m: np.ndarray | None = None,
        orientations: str | None = None,
        orientation_hold_s: float = 3.0,
    ) -> None:
        super().__init__(mechanism.cable_names)
        self.bench = SimulatedBench(
            mechanism,
            make_schedule(schedule, mechanism.planar, ramp_s),
            rate_hz,
            noise_m,
            seed=seed,
            damping_n_s_per_m=damping_n_s_per_m,
            stiffness_scale=stiffness_scale,
            mass_scale=mass_scale,
            com_offset_m=com_offset_m,
            orientations=orientation_schedule(orientations, orientation_hold_s),
        )
        self._t0: float | None = None
        self._t0_wall = 0.0

    def open(self) -> None:
        # Reopened, the device goes on from where its clock is now, not from a burst of catch-up.
        self._t0 = time.monotonic() - self.bench.seq / self.bench.rate_hz
        self._t0_wall = self._t0 + (time.time() - time.monotonic())  # its clock is the host's: tick 0 on the unix clock
        self.bench.clock_origin = self._t0  # its motors follow their paths in the host's time

    def close(self) -> None:
        self._t0 = None

    def _read_once(self, timeout: float) -> Sample | None:
        if self._t0 is None:
            raise DriverError("the simulated bench is not open")
        due = self._t0 + self.bench.seq / self.bench.rate_hz
        wait = due - time.monotonic()
        if wait > timeout:
            time.sleep(timeout)
            return None
        if wait > 0:  # not yet due: a sleep of at least a USB frame, then what is due comes at once
            time.sleep(max(wait, USB_FRAME_S))
        frame = self.bench.tick()
        self.counters.frames += 1
        scale = self.bench.scale
        values = frame.counts * scale.scale + scale.offset
        return Sample(
            frame.seq,
            time.monotonic(),
            time.time(),
            frame.t_device_us * 1e-6,
            values,
            Status.of(frame.status),
            self._t0_wall + frame.seq / self.bench.rate_hz,  # the tick's time, which its physics stands for
            gravity=self.bench.gravity_at(frame.seq / self.bench.rate_hz),  # the truth: the bench's pose at the tick
        )


def orientation_schedule(spec: str | None, hold_s: float) -> OrientationSchedule | None:
    """The simulated bench's poses: a preset's name ("tilt", "none") or a list ("0,x:90,y:-45")."""
    if spec is None or spec == "none":
        return None
    if spec in ORIENTATIONS:
        return make_orientations(spec, hold_s)
    return OrientationSchedule.held(parse_orientations(spec), hold_s)
