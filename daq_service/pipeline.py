"""The acquisition loop: driver -> tare offsets -> estimator -> sinks, on one thread of its own.

The loop is supervised: whatever a sample's path raises (a driver, a tare of the wrong shape, the
estimator, a calibration, a sink's queue) becomes ``FAULT`` with the stage and the error as its
reason, is logged once with its traceback (then counted), and the loop goes on with the next
sample; a driver error reopens the driver. It returns to ``ENABLED`` when a sample goes through.
The latest reading is never served alone: ``snapshot`` pairs it with the state and its age, and
is stale (so not valid) when the state is not ``ENABLED`` or no sample came for ``STALL_S``.
"""

from __future__ import annotations

import enum
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from daq_service.gravity.sources import FixedGravity, GravitySource
from daq_service.reading import Reading
from daq_service.sinks.base import InlineRunner, LatestValue, Runner
from drivers.base import GAP_BEFORE, Driver, DriverBase, DriverError, EndOfStream, Sample
from estimators.estimator import Estimator, Reference

if TYPE_CHECKING:
    from daq_service.actuation.controller import Actuator
    from daq_service.bench.calibration import Fit
    from daq_service.sinks.filters import Limits

log = logging.getLogger(__name__)

STALL_S = 0.5  # no sample for this long: FAULT
RECONNECT_BACKOFF_S = (0.1, 0.2, 0.5, 1.0, 2.0)


class OperatingState(enum.StrEnum):
    """CRTK operating states."""

    DISABLED = "DISABLED"
    ENABLED = "ENABLED"
    PAUSED = "PAUSED"
    FAULT = "FAULT"


@dataclass
class Counters:
    samples: int = 0
    invalid_estimates: int = 0
    unusable_samples: int = 0  # saturated or faulty channels reported by the device
    unknown_gravity: int = 0  # readings invalid because the base's orientation was unknown (a stale arm pose)
    loop_errors: int = 0  # exceptions in a sample's path, each a FAULT (the loop goes on)
    faults: int = 0  # times the state entered FAULT


@dataclass(frozen=True, slots=True)
class Snapshot:
    """The latest reading as every consumer must see it: with the state and how old it is."""

    reading: Reading | None
    state: OperatingState
    fault: str
    age_s: float  # since the latest reading was received (host monotonic clock)
    stale: bool

    @property
    def valid(self) -> bool:
        return self.reading is not None and self.reading.valid and not self.stale

    @property
    def reason(self) -> str:
        if self.reading is None:
            return "no reading yet"
        if self.stale:
            why = self.fault or f"no sample for {self.age_s:.2f} s"
            return f"stale: {self.state.value}, {why}"
        return self.reading.reason

    def freshness(self) -> dict[str, Any]:
        """What every "latest" answer carries beside the reading's own fields."""
        return {
            "valid": self.valid,
            "reason": self.reason,
            "stale": self.stale,
            "age_s": self.age_s,
            "operating_state": self.state.value,
        }


@dataclass
class RateMeter:
    """Samples that arrived in the last ``window_s``, per second: a burst (a serial buffer drained
    at once) counts for what it holds, not for how close together it came, and samples that stop
    take the rate down to 0 within the window."""

    window_s: float = 1.0
    _times: deque[float] = field(default_factory=deque)
    _first: float | None = None

    def tick(self, t: float) -> None:
        if self._first is None:
            self._first = t
        self._times.append(t)
        while self._times and t - self._times[0] > self.window_s:
            self._times.popleft()

    def rate(self, now: float) -> float:
        while self._times and now - self._times[0] > self.window_s:
            self._times.popleft()
        if self._first is None:
            return 0.0
        span = min(self.window_s, now - self._first)  # the meter's first second: what it has seen
        return len(self._times) / span if span >= 0.1 else 0.0


class Pipeline:
    """Owns the driver and the estimator; hands every reading to the latest value and the sinks."""

    def __init__(
        self,
        driver: Driver,
        estimator: Estimator,
        sinks: list[Runner] | None = None,
        gravity: GravitySource | None = None,
    ) -> None:
        self.driver, self.estimator = driver, estimator
        # Gravity in B at each sample (the base turned with an arm, tilted by hand, or the file's).
        self.gravity: GravitySource = gravity or FixedGravity(estimator.ref.gravity)
        self._gravity_seen: np.ndarray | None = None
        self.sinks: list[Runner] = sinks or []
        self.latest = LatestValue()
        self.counters = Counters()
        self.rate = RateMeter()
        self.state = OperatingState.DISABLED
        self.fault: str = ""
        mech = estimator.mech
        # The model's tare: the spring stretch of the unloaded balance under gravity. Swapped whole
        # (one reference) by a tare, so that no sample sees half of one.
        self.model_offsets: npt.NDArray[np.float64] = estimator.T0 / mech.k_spring
        # The zero: the offsets (m, one per channel) and the estimator's reference they go with (the
        # tare's unloaded balance: its gravity, A's mass and centre of mass), one tuple swapped whole
        # (``set_zero``), taken up at the first sample that sees it.
        self._zero: tuple[npt.NDArray[np.float64], Reference] = (self.model_offsets.copy(), estimator.ref)
        self.correction: Fit | None = None  # swapped whole too
        self.limits: Limits | None = None
        # The actuated mode's controller: reads the drives before each estimate (the cables' winding)
        # and makes the motors' next targets after it (daq_service.actuation). None: sensing only.
        self.actuator: Actuator | None = None
        self._collectors: list[tuple[list[Reading], int, threading.Event]] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._stage = "driver"
        self._logged: set[tuple[str, type]] = set()
        self._offsets_seen = self.offsets

    @property
    def offsets(self) -> npt.NDArray[np.float64]:
        return self._zero[0]

    @offsets.setter
    def offsets(self, offsets: npt.NDArray[np.float64]) -> None:
        """New offsets with the reference in use (a replay's, a test's)."""
        self._zero = (offsets, self._zero[1])

    @property
    def reference(self) -> Reference:
        return self._zero[1]

    def set_zero(self, offsets: npt.NDArray[np.float64], reference: Reference) -> None:
        """A tare: its offsets and its reference together, in one swap (from any thread)."""
        self._zero = (offsets, reference)

    def snapshot(self, now: float | None = None) -> Snapshot:
        reading, state, fault = self.latest.reading, self.state, self.fault
        now = time.monotonic() if now is None else now
        age = now - reading.sample.t_mono if reading is not None else float("inf")
        stale = state is not OperatingState.ENABLED or age > STALL_S
        return Snapshot(reading, state, fault, age, stale)

    def start(self) -> None:
        self.driver.open()
        self.state = OperatingState.ENABLED
        self._thread = threading.Thread(target=self._run, name="acquisition", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        if self.actuator is not None:
            self.actuator.halt("the acquisition stopped")
        for runner in self.sinks:
            runner.close()
        self.driver.close()
        self.gravity.close()
        self.state = OperatingState.DISABLED

    def process(self, sample: Sample) -> Reading:
        """One sample through the estimator to every sink. ``_stage`` names the step under way,
        for the fault's reason when one raises."""
        self._stage = "tare"
        if int(sample.status) & GAP_BEFORE:
            self.estimator.reset()
        offsets, reference = self._zero
        if offsets is not self._offsets_seen:
            # A new tare: the warm start and the residuals before it say nothing of after. Here, at
            # the first sample it applies to, not on the thread that swapped it: a replay of the
            # recorded samples with the recorded tares makes the same estimates, to the last bit.
            if reference is not self.estimator.ref:
                self.estimator.use(reference)  # resets the warm start and the windows too
            self.estimator.reset()
            self.estimator.consistency.reset()
            self._offsets_seen = offsets
        elongation = sample.values - offsets
        if elongation.shape != sample.values.shape:
            raise ValueError(f"the tare has {offsets.shape} offsets for {sample.values.shape} channels")
        self._stage = "gravity"
        gravity = self.gravity.at(sample)
        if gravity.gravity is not self._gravity_seen:
            self.estimator.set_gravity(gravity.gravity)
            self._gravity_seen = gravity.gravity
        if (actuator := self.actuator) is not None:
            self._stage = "drives"
            # The encoders at the moment the springs were sampled: the device's clock on the host's,
            # else the sample's receipt.
            at = sample.t_device_host if math.isfinite(sample.t_device_host) else sample.t_wall
            actuator.read_drives(at)
            self.estimator.set_winding(actuator.winding(), actuator.winding_sigma())
        self._stage = "estimator"
        # Under an unknown orientation, for display only: it moves neither the warm start nor the windows.
        estimate = self.estimator.update(elongation, usable=not (sample.status.unusable or gravity.reason))
        valid, reason = estimate.valid, estimate.reason
        if sample.status.unusable:
            self.counters.unusable_samples += 1
            valid, reason = False, f"device status {sample.status!r}"
        elif gravity.reason:
            self.counters.unknown_gravity += 1
            valid, reason = False, gravity.reason
        elif not valid:
            self.counters.invalid_estimates += 1
        self._stage = "calibration"
        force, torque, displacement = estimate.force, estimate.torque, estimate.displacement
        sigma_force, sigma_torque = estimate.sigma_force, estimate.sigma_torque
        if (fit := self.correction) is not None:
            force, torque, displacement, sigma_force, sigma_torque = fit.correct(
                force, torque, displacement, sigma_force, sigma_torque
            )
        self._stage = "limits"
        # Limits judge valid readings only: a garbage wrench crossing a threshold is no event.
        exceeded = self.limits.exceeded(force, estimate.torque) if self.limits is not None and valid else ()
        self._stage = "sinks"
        reading = Reading(
            sample,
            estimate,
            valid,
            reason,
            force,
            displacement,
            exceeded,
            torque,
            sigma_force,
            sigma_torque,
            offsets,
            fit,
            None if gravity.reason else gravity.gravity,  # unknown: none said, never a stand-in
            reference,
        )
        self.counters.samples += 1
        for collector in self._collectors:
            readings, wanted, done = collector
            if len(readings) < wanted:
                readings.append(reading)
                if len(readings) == wanted:
                    done.set()
        if actuator is not None:
            self._stage = "actuation"
            actuator.step(reading)  # before the sinks: measured_js carries this cycle's motors
            self._stage = "sinks"
        self.rate.tick(sample.t_mono)
        self.latest.handle(reading)
        for runner in self.sinks:
            runner.offer(reading)
        return reading

    def collect(self, n: int, stall_s: float, progress: Callable[[int], None] | None = None) -> list[Reading]:
        """The next ``n`` readings, as the loop makes them (for tare, calibration and experiments).
        However long ``n`` takes at the device's rate, it fails only when no reading arrives for
        ``stall_s``. ``progress`` is told the count so far, about ten times a second."""
        entry: tuple[list[Reading], int, threading.Event] = ([], n, threading.Event())
        self._collectors = [*self._collectors, entry]
        try:
            got, since = 0, time.monotonic()
            while not entry[2].wait(min(stall_s, 0.1)):
                if len(entry[0]) != got:
                    got, since = len(entry[0]), time.monotonic()
                    if progress is not None:
                        progress(got)
                elif time.monotonic() - since >= stall_s:
                    raise TimeoutError(f"only {got} of {n} samples, and none for {stall_s:.1f} s")
            return entry[0]
        finally:
            self._collectors = [c for c in self._collectors if c is not entry]

    def _run(self) -> None:
        last = time.monotonic()
        bad_before = self.driver.counters.bad_frames
        while not self._stop.is_set():
            self._stage = "driver"
            try:
                sample = self.driver.read(timeout=0.1)
            except EndOfStream as exc:
                self.state, self.fault = OperatingState.DISABLED, str(exc)
                self._stop.wait()
                return
            except DriverError as exc:
                self._fault(str(exc))
                self._reconnect()
                continue
            except Exception as exc:  # noqa: BLE001 - supervised: whatever a driver raises is a FAULT
                self._failed(exc)
                self._reconnect()
                continue
            now = time.monotonic()
            if sample is None:
                if now - last > STALL_S:
                    bad = self.driver.counters.bad_frames - bad_before
                    why = f"no sample for {now - last:.1f} s"
                    if bad:
                        why += (
                            f", and {bad} bad frames (CRC or framing) in that time: is this the bench's"
                            " device, at the right baud rate?"
                        )
                    self._fault(why)
                continue
            last, bad_before = now, self.driver.counters.bad_frames
            try:
                self.process(sample)
            except Exception as exc:  # noqa: BLE001 - supervised: whatever a sample's path raises is a FAULT
                self._failed(exc)
                continue
            if self.state is OperatingState.FAULT:
                log.warning("samples again: ENABLED")
                self.state, self.fault = OperatingState.ENABLED, ""

    def _failed(self, exc: Exception) -> None:
        """An exception in a sample's path: FAULT with its stage, the traceback logged once per kind."""
        self.counters.loop_errors += 1
        kind = (self._stage, type(exc))
        if kind not in self._logged:
            self._logged.add(kind)
            log.error(
                "the %s stage failed on a sample (logged once; counted in loop_errors)", self._stage, exc_info=exc
            )
        self._fault(f"{self._stage} failed: {type(exc).__name__}: {exc}")

    def _fault(self, why: str) -> None:
        if self.state is not OperatingState.FAULT:
            log.error("FAULT: %s", why)
            self.counters.faults += 1
            if self.actuator is not None:  # no reading to stand on: the motors stop, at once
                self.actuator.halt(f"the acquisition faulted: {why}")
        self.state, self.fault = OperatingState.FAULT, why

    def _reconnect(self) -> None:
        attempt = 0
        while not self._stop.is_set():
            if self._stop.wait(RECONNECT_BACKOFF_S[min(attempt, len(RECONNECT_BACKOFF_S) - 1)]):
                return
            attempt += 1
            try:
                self._stage = "reopening the driver"
                try:
                    self.driver.close()
                except Exception as exc:  # noqa: BLE001 - a failing close must not keep the device from reopening
                    log.warning("closing the driver failed: %s: %s", type(exc).__name__, exc)
                self.driver.open()
                self.driver.counters.reconnects += 1
                return
            except DriverError as exc:
                self.fault = str(exc)
            except Exception as exc:  # noqa: BLE001 - supervised: a reopening that raises is retried
                self._failed(exc)

    def health(self) -> dict[str, Any]:
        return {
            "operating_state": self.state.value,
            "fault": self.fault,
            "sample_rate_hz": self.rate.rate(time.monotonic()),
            "validity": {
                "redundancy": self.estimator.redundancy,
                "note": self.estimator.redundancy_note,
                "false_alarm_rate": self.estimator.validity.alpha,
                "sensor_noise_m": self.estimator.noise_m.tolist(),
            },
            "counters": {
                **vars(self.counters),
                **self.driver.counters.as_dict(),
                # Queued sinks only: one run in the loop (zenoh) has no queue to drop from.
                "dropped_by_sinks": {r.sink.name: r.dropped for r in self.sinks if not isinstance(r, InlineRunner)},
                "sink_errors": {r.sink.name: r.errors for r in self.sinks},
                **{
                    f"{r.sink.name}_{k}": v
                    for r in self.sinks
                    if callable(counters := getattr(r.sink, "counters", None))
                    for k, v in counters().items()
                },
            },
            "transport": self.driver.transport_counters() if isinstance(self.driver, DriverBase) else {},
        }


def wait_for_samples(pipeline: Pipeline, count: int, timeout: float) -> bool:
    """Block until ``count`` samples have been processed (for start-up checks and tests)."""
    deadline = time.monotonic() + timeout
    while pipeline.counters.samples < count:
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True
