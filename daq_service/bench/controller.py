"""The bench's one owner: its tare, calibrations, simulated loads and experiments.

Every operation that changes the bench, or depends on it staying as it is for a while, goes
through the controller, which runs one at a time: a second is refused (409) with the name of the
one that holds the bench, never queued and never interleaved. An experiment holds the bench for
its whole run; its own tare and loads go through its lease. The controller is the only code that
swaps the pipeline's zero or correction.

Files, one folder per device and mechanism (two benches of one design keep separate zeros):

    DATA_DIR/<device id>/<mechanism>/tare.json              the zero in use
    DATA_DIR/<device id>/<mechanism>/tare_history.json      the zeros before it, oldest first
    DATA_DIR/<device id>/<mechanism>/calibrations/<id>.json  every calibration: points, fit, times
    DATA_DIR/<device id>/<mechanism>/calibrations/active.json  {"applied": [id, ...]}: the last is active
    DATA_DIR/<device id>/<mechanism>/runs/<id>_<protocol>/    each experiment's table, plot, metadata
"""

from __future__ import annotations

import fcntl
import os
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, TextIO

import numpy as np

from daq_service import __version__
from daq_service.bench import records
from daq_service.bench.calibration import Calibration, CalibrationError, Fit, Point, fit_points, new_calibration
from daq_service.bench.mass import (
    MassCalibration,
    MassCalibrationError,
    MassFit,
    MassPoint,
    estimator_for,
    new_mass_calibration,
    point_from,
)
from daq_service.bench.mass import fit_mass as fit_mass_points
from daq_service.bench.tare import (
    DEFAULT_SAMPLES,
    MAX_SPREAD_M,
    MAX_TURN_DEG,
    Tare,
    TareRefused,
    model_tare,
    tare_from,
)
from daq_service.gravity.sources import (
    ArmPose,
    DriverGravity,
    FixedGravity,
    GravityError,
    angle_deg,
    check_gravity,
    check_rotation,
    gravity_in_b,
)
from daq_service.pipeline import Pipeline
from daq_service.reading import Reading
from daq_service.store import write_json
from estimators.statics import to3

if TYPE_CHECKING:
    from daq_service.sinks.base import Sink
    from estimators.estimator import Reference
    from simulated_hw.bench import Truth
    from simulated_hw.physics import Balance, BenchPhysics

STALL_S = 5.0  # an average fails when no sample arrives for this long, however many it wants
# An average may lose a few samples to the validity tests' false alarms (about 0.2 % on a clean
# bench): it is refused only when more than this share is invalid, and averages the valid ones.
MAX_INVALID_FRACTION = 0.02
# A new zero far from the one in use: the force it reads under the old zero beyond this many of
# its own sigma (sensor noise and the stated stiffness uncertainty) means the bench is loaded.
TARE_MAX_SIGMAS = 5.0
# A calibration point is refused when its estimate is further than this share of the applied load
# from it (calibration.implausible): the exact model is within a few per cent of a bench whose
# springs are 10 % off; the paper's formulas, before their VF, miss bench II's loads by 57-73 %
# (daq-service experiment --protocol bench_ii --model paper).
PLAUSIBLE_RELATIVE = {"exact": 0.25, "paper": 0.75}
MAX_TARE_HISTORY = 100  # zeros kept for rollback
HOME_TOLERANCE_RAD = 1e-3  # motors this near their zero are home for a tare (2.6 counts of 16,384 a turn)
MAX_POINTS = 100  # points in one session
MAX_SESSIONS = 200  # calibration sessions kept in memory (and loaded at start): the oldest unapplied go first


class TooManyInvalid(RuntimeError):
    pass


def valid_only(readings: list[Reading]) -> list[Reading]:
    """The valid readings of an average, or TooManyInvalid naming how many were not and why."""
    bad = [r for r in readings if not r.valid]
    if len(bad) > MAX_INVALID_FRACTION * len(readings):
        raise TooManyInvalid(
            f"{len(bad)} of {len(readings)} samples invalid (at most "
            f"{MAX_INVALID_FRACTION:.0%} may be): {bad[0].reason}"
        )
    return [r for r in readings if r.valid]


class NotFound(KeyError):
    pass


class Conflict(RuntimeError):
    """The request is well formed but the bench is not in a state to do it (HTTP 409)."""


class SimControl(Protocol):
    """The simulator's side of the bench: what it has hung at P and how to hang another."""

    def hung_load(self) -> np.ndarray:
        """The load hung at P now, N, B frame (the schedule's or the one set)."""
        ...

    def set_load(self, force: np.ndarray | None) -> None:
        """Hang ``force`` (N at P, B frame), or give the bench back to its schedule (None)."""
        ...

    def override(self) -> np.ndarray | None:
        """The load set by hand, or None while the schedule runs."""
        ...

    def balance_at(self, t: float) -> Balance:
        """The bench at rest under what hangs at time ``t`` (the load set by hand, if any): its true pose."""
        ...

    @property
    def physics(self) -> BenchPhysics:
        """The simulated bench's own physics (its unloaded balance among them)."""
        ...

    def truth(self) -> Truth:
        """The newest sample's (P in B m, each cable's elastic tension N, each motor's angle rad or None, seq)."""
        ...

    def set_gravity(self, gravity: np.ndarray | None) -> None:
        """Turn the simulated bench: gravity in B (m/s^2), or None for the file's; a ValueError
        when it cannot be turned (it follows an orientation schedule, or has dynamics)."""
        ...


@dataclass
class GravitySetting:
    """A bench tilted by hand (PUT /api/v1/gravity), kept in ``gravity.json`` across restarts."""

    gravity: list[float]  # m/s^2, B frame
    rotation: list[float] | None = None  # x y z w, B in the world, when given so
    set_at: str = ""


@dataclass
class TareHistory:
    tares: list[Tare] = field(default_factory=list)  # the zeros before the one in use, oldest first


@dataclass
class Applied:
    applied: list[str] = field(default_factory=list)  # calibration ids in the order applied; the last is active


@dataclass(frozen=True)
class Lease:
    """Proof of holding the bench: operations given it run inside the holder's work."""

    holder: str


class BenchController:
    def __init__(
        self,
        data_dir: Path,
        device_id: str,
        pipeline: Pipeline,
        sim: SimControl | None = None,
        stiffness_uncertainty: float = 0.0,
        gravity_by_hand: bool = True,
    ) -> None:
        """``gravity_by_hand``: whether a tilt said by hand may set gravity (not when an arm's pose does:
        a gravity.json left from before is then not used, and said so)."""
        self.pipeline, self.sim = pipeline, sim
        mech = pipeline.estimator.mech
        self.mechanism, self.cables, self.dim = mech.name, mech.cable_names, mech.dim
        self.vector3 = mech.vector3  # a load or displacement given for it: (x, y) planar, (x, y, z) spatial
        self.file_gravity = to3(np.asarray(mech.gravity, float))  # m/s^2, B frame, 3 (planar: z = 0)
        self.gravity_by_hand = gravity_by_hand
        self.device_id = device_id
        self.dir = Path(data_dir) / device_id / mech.name
        self.stiffness_uncertainty = stiffness_uncertainty
        self.warnings: list[str] = []
        self._owner = threading.Lock()  # held by whoever holds the bench
        self._holder: str | None = None
        self._lock = threading.Lock()  # held briefly, while the state and its files change
        self.tare = model_tare(pipeline.model_offsets, self.cables)
        self.tare_history: list[Tare] = []
        self.sessions: dict[str, Calibration] = {}
        self.applied: list[str] = []
        self.mass_sessions: dict[str, MassCalibration] = {}
        self.mass_applied: list[str] = []  # mass calibration ids in the order applied; the last is A's body
        self._lockfile = self._lock_folder()
        # Recordings of experiment runs: a recorder for a path (MCAP), set by whoever runs the service.
        self.recorder_for: Callable[[Path], Sink] | None = None
        legacy = Path(data_dir) / mech.name
        if (legacy / "tare.json").exists() or (legacy / "calibrations").exists():
            self._warn(
                f"{legacy} holds a tare or calibrations from before per-device folders: not used; move "
                f"its files into {self.dir} to use them"
            )
        self._load()
        self._load_gravity()
        from daq_service.bench.experiments import Experiments

        self.experiments = Experiments(self)

    def _lock_folder(self) -> TextIO:
        """One service per device folder: a second (the same --device-id twice) would overwrite the
        first's zero and calibrations. Held until close() or the process ends, however it ends."""
        self.dir.mkdir(parents=True, exist_ok=True)
        fh = open(self.dir / ".lock", "a+", encoding="ascii")  # noqa: SIM115 - held open for the service's life
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            other = fh.read().strip() or "another process"
            fh.close()
            raise DeviceInUse(
                f"{self.dir} is in use by {other} with device id '{self.device_id}': give this "
                "service its own --device-id, or stop the other"
            ) from None
        fh.truncate(0)
        fh.write(f"pid {os.getpid()}")
        fh.flush()
        return fh

    def close(self) -> None:
        """Let another service use this device's folder."""
        if not self._lockfile.closed:
            fcntl.flock(self._lockfile, fcntl.LOCK_UN)
            self._lockfile.close()

    # ownership
    @property
    def holder(self) -> str | None:
        """What holds the bench now (an experiment, a tare, a calibration point), or None."""
        return self._holder

    def acquire(self, holder: str) -> Lease:
        """Take the bench for ``holder`` (released with ``release``, from any thread), or Conflict
        naming who holds it."""
        if not self._owner.acquire(blocking=False):
            raise Conflict(
                f"the bench is busy: {self._holder} holds it; wait for it to finish"
                + (" or cancel it" if (self._holder or "").startswith("experiment") else "")
            )
        self._holder = holder
        return Lease(holder)

    def release(self, lease: Lease) -> None:
        if self._holder != lease.holder:
            raise RuntimeError(f"{lease.holder} does not hold the bench ({self._holder} does)")
        self._holder = None
        self._owner.release()

    @contextmanager
    def hold(self, holder: str, lease: Lease | None = None) -> Iterator[Lease]:
        """Hold the bench for ``holder`` while the block runs, or Conflict naming who holds it.
        Given the current holder's lease, the block runs as part of the holder's work."""
        if lease is not None and lease.holder == self._holder:
            yield lease
            return
        lease = self.acquire(holder)
        try:
            yield lease
        finally:
            self.release(lease)

    # persistence
    def _load(self) -> None:
        for leftover in self.dir.rglob(".*.tmp") if self.dir.exists() else ():
            leftover.unlink(missing_ok=True)  # a write that a kill interrupted: never renamed, never read
        # Through a variable: unpacked at once, mypy infers T as Tare | None (python/mypy#20219).
        loaded_tare = records.load(self.dir / "tare.json", Tare, self._unusable)
        tare, warnings = loaded_tare
        self.warnings += warnings
        if tare is None and warnings:
            self._warn(f"{self.dir / 'tare.json'}: the model's zero is used (take a new tare)")
        elif tare is not None and tare.source == "measured":
            try:
                self._use_tare(tare)
            except Conflict as exc:
                self._warn(f"{self.dir / 'tare.json'}: not used, the model's zero is ({exc}); take a new tare")
        history, warnings = records.load(self.dir / "tare_history.json", TareHistory)
        self.warnings += warnings
        self.tare_history = [t for t in (history.tares if history else []) if not self._unusable(t)]
        for path in sorted((self.dir / "calibrations").glob("*.json")):
            if path.name == "active.json":
                continue
            loaded_cal = records.load(path, Calibration, self._bad_calibration, Calibration.from_dict)
            cal, warnings = loaded_cal  # through a variable, as the tare's
            self.warnings += warnings
            if cal is not None:
                self.sessions[cal.id] = cal
        active, warnings = records.load(self.dir / "calibrations" / "active.json", Applied)
        self.warnings += warnings
        self.applied = [i for i in (active.applied if active else []) if i in self.sessions]
        self._evict_sessions()
        if self.applied:
            self.pipeline.correction = self.sessions[self.applied[-1]].fit
        self._load_mass()

    def _unusable(self, tare: Tare) -> str:
        if tare.cables != list(self.cables):
            return f"it is for cables {tare.cables}, this mechanism has {list(self.cables)}"
        if len(tare.offsets_m) != len(self.cables) or not np.all(np.isfinite(tare.offsets_m)):
            return f"offsets_m must be {len(self.cables)} finite numbers, one per cable"
        if tare.gravity is not None:
            try:
                check_gravity(tare.gravity, "key 'gravity'")
            except GravityError as exc:
                return str(exc)
        return ""

    @staticmethod
    def _bad_calibration(cal: Calibration) -> str:
        """What in a calibration file would fault every sample it corrects: a map of the wrong shape,
        a number that is not finite."""
        fit = cal.fit
        if fit is None:
            return ""
        for name, value, shape in (
            ("fit.matrix", fit.matrix, (3, 3)),
            ("fit.bias", fit.bias, (3,)),
            ("fit.torque_matrix", fit.torque_matrix, (3, 3)),
            ("fit.torque_bias", fit.torque_bias, (3,)),
        ):
            try:
                a = np.asarray(value, dtype=float)
            except ValueError:
                return f"key '{name}': not a {'x'.join(map(str, shape))} array of numbers"
            if a.shape != shape:
                return f"key '{name}': shape {'x'.join(map(str, a.shape))}, not {'x'.join(map(str, shape))}"
            if not np.all(np.isfinite(a)):
                return f"key '{name}': a number that is not finite"
        for name, gain in (("fit.vf", fit.vf), ("fit.vd", fit.vd)):
            if gain is not None and not np.isfinite(gain):
                return f"key '{name}': not finite"
        return ""

    def _warn(self, warning: str) -> None:
        if warning:
            self.warnings.append(warning)

    def _save_calibration(self, cal: Calibration) -> None:
        write_json(self.dir / "calibrations" / f"{cal.id}.json", cal.as_dict())

    def _save_active(self) -> None:
        write_json(self.dir / "calibrations" / "active.json", {"applied": self.applied})

    def _evict_sessions(self) -> None:
        """At most MAX_SESSIONS in memory: the oldest never applied are forgotten (their files stay)."""
        unapplied = [i for i, c in self.sessions.items() if c.applied_at is None and i not in self.applied]
        while len(self.sessions) > MAX_SESSIONS and unapplied:
            self.sessions.pop(unapplied.pop(0))

    # averages
    def collect(
        self, samples: int, lease: Lease | None = None, progress: Callable[[int], None] | None = None
    ) -> list[Reading]:
        """The next ``samples`` readings; refused while someone else holds the bench."""
        with self.hold(f"an average of {samples} samples", lease):
            try:
                return self.pipeline.collect(samples, STALL_S, progress)
            except TimeoutError as exc:
                raise Conflict(f"no samples to average: {exc}") from exc

    def seconds_for(self, samples: int) -> float:
        """How long an average of ``samples`` takes at the device's measured rate."""
        rate = self.pipeline.rate.rate(time.monotonic())
        return samples / rate if rate > 0 else float("inf")

    # tare
    def _reference_for(self, tare: Tare) -> Reference:
        """The estimator's reference for ``tare``: its balance under the gravity it was taken at (a
        solve, a few ms, off the loop); Conflict when the mechanism has none there."""
        estimator = self.pipeline.estimator
        gravity = np.asarray(tare.gravity, float) if tare.gravity is not None else self.file_gravity
        body = self.mass_active()
        try:
            if body is None or body.fit is None:
                return estimator.reference(gravity)
            return estimator.reference(gravity, body.fit.mass_kg, body.fit.com_m)
        except ValueError as exc:  # MechanismError too: singular there
            raise Conflict(f"no zero can be taken at this orientation: {exc}") from exc

    def _use_tare(self, tare: Tare, reference: Reference | None = None) -> None:
        """Make ``tare`` the zero: its offsets, and its reference (``_reference_for``)."""
        reference = reference or self._reference_for(tare)
        if tare.source == "model":  # the model's zero is its unloaded balance: A's body moves it
            tare = model_tare(reference.T0 / self.pipeline.estimator.mech.k_spring, self.cables)
        self.tare = tare
        # One swap of both, between two samples; the pipeline takes up the reference and resets the
        # estimator's warm start at the first sample it sees the new zero (a reset from this thread
        # would land at any sample).
        self.pipeline.set_zero(np.array(tare.offsets_m), reference)

    def take_tare(
        self,
        samples: int = DEFAULT_SAMPLES,
        max_spread_m: float = MAX_SPREAD_M,
        allow_loaded: bool = False,
        lease: Lease | None = None,
        progress: Callable[[int], None] | None = None,
    ) -> Tare:
        """Average ``samples`` and make them the zero. Refused, unless ``allow_loaded``, when the
        bench is loaded: on the simulator, while it has a load hung; on hardware, when the readings
        under the zero in use (a measured one) show a force beyond their own sigma."""
        with self.hold(f"a tare ({samples} samples)", lease) as held:
            self.check_tare(allow_loaded)
            readings = self.collect(samples, held, progress)
            if (lost := _orientation_unknown(readings)) is not None:
                raise Conflict(
                    f"the base's orientation was unknown during the tare ({lost}): restore the arm's pose stream"
                )
            tare = tare_from(readings, self.cables, max_spread_m)
            # On the simulator the load hung is known (checked above); on hardware, judged from the readings.
            if not allow_loaded and self.sim is None and (why := self._loaded(readings)):
                raise Conflict(f"{why}; take the load off, or ask with allow_loaded if the zero really moved")
            reference = self._reference_for(tare)
            with self._lock:
                self._push_history()
                write_json(self.dir / "tare.json", tare.as_dict())
                self._use_tare(tare, reference)
            return tare

    def check_tare(self, allow_loaded: bool = False) -> None:
        """What refuses a tare before any sample is averaged: motors away from their zero, a load
        hung on the simulator."""
        actuator = self.pipeline.actuator
        if actuator is not None:
            # The zero is the springs' at the motors' zero (home): the estimator's reference. Taken
            # elsewhere, the windings would be counted twice (measured: 18 N read with nothing hung).
            angles = actuator.drive_state.position_rad
            i = int(np.argmax(np.abs(angles)))
            if actuator.busy or abs(float(angles[i])) > HOME_TOLERANCE_RAD:
                cable = self.pipeline.estimator.mech.cable_names[i]
                raise Conflict(
                    f"the motors are away from home (cable {cable}'s at {angles[i]:.4g} rad"
                    + (", moving" if actuator.busy else "")
                    + "): send state_command home, and tare there (the zero is the springs' at the motors' zero)"
                )
        if self.sim is not None and not allow_loaded:
            load = np.asarray(self.sim.hung_load(), float)
            if np.any(np.abs(load) > 1e-9):
                raise Conflict(
                    f"the simulator has {np.round(load, 3).tolist()} N hung at P: take it off first "
                    '(daq-service sim-load 0 0 0, or POST /api/v1/sim/load {"force": [0, 0, 0]}), '
                    "or ask with allow_loaded"
                )

    def _loaded(self, readings: list[Reading]) -> str:
        """Why these readings, under the zero in use, look loaded; empty when they do not or when
        there is no measured zero to judge by."""
        if self.tare.source != "measured":
            return ""
        estimator = self.pipeline.estimator
        if estimator.model == "paper" and self.tare.gravity is not None:
            now = next((r.gravity for r in readings if r.gravity is not None), None)
            if now is not None and angle_deg(np.asarray(self.tare.gravity), now) > MAX_TURN_DEG:
                return ""  # the paper's model cannot judge a load across poses: it has no gravity term
        valid = [r for r in readings if r.valid]
        if len(valid) < len(readings) / 2:
            reason = next(r.reason for r in readings if not r.valid)
            return (
                f"{len(readings) - len(valid)} of {len(readings)} readings are invalid under the zero in use "
                f"({reason}): the bench looks loaded"
            )
        force = np.mean([r.estimate.force for r in valid], axis=0)
        # The estimator gives every estimate its sigma; were one without, the spring rates' uncertainty
        # alone would judge it.
        sigmas = [r.estimate.sigma_force for r in valid if r.estimate.sigma_force is not None]
        sigma = np.mean(sigmas, axis=0) if sigmas else np.zeros_like(force)
        allowed = TARE_MAX_SIGMAS * np.hypot(sigma, self.stiffness_uncertainty * np.abs(force))
        if np.any(np.abs(force) > allowed):
            axis = int(np.argmax(np.abs(force) / np.maximum(allowed, 1e-12)))
            return (
                f"the bench reads {np.round(force, 3).tolist()} N under the zero in use, {'xyz'[axis]} beyond "
                f"{TARE_MAX_SIGMAS:g} sigma ({allowed[axis]:.3f} N): it looks loaded"
            )
        return ""

    def _push_history(self) -> None:
        if self.tare.source == "measured":
            self.tare_history = [*self.tare_history, self.tare][-MAX_TARE_HISTORY:]
            write_json(self.dir / "tare_history.json", records.dump(TareHistory(self.tare_history)))

    def rollback_tare(self) -> Tare:
        """Go back to the zero before the one in use (the model's when there was none)."""
        with self.hold("a tare rollback"), self._lock:
            if self.tare.source != "measured" and not self.tare_history:
                raise Conflict("no tare has been taken: the model's zero is in use, nothing to roll back")
            previous = (
                self.tare_history[-1] if self.tare_history else model_tare(self.pipeline.model_offsets, self.cables)
            )
            self.tare_history = self.tare_history[:-1]
            write_json(self.dir / "tare_history.json", records.dump(TareHistory(self.tare_history)))
            write_json(self.dir / "tare.json", previous.as_dict())
            self._use_tare(previous)
            return previous

    def describe_tare(self) -> dict:
        return {**asdict(self.tare), "warnings": self.warnings}

    # A's mass and centre of mass
    def _load_mass(self) -> None:
        folder = self.dir / "mass_calibrations"
        for path in sorted(folder.glob("*.json")):
            if path.name == "active.json":
                continue
            loaded = records.load(path, MassCalibration, None, MassCalibration.from_dict)
            cal, warnings = loaded
            self.warnings += warnings
            if cal is not None:
                self.mass_sessions[cal.id] = cal
        active, warnings = records.load(folder / "active.json", Applied)
        self.warnings += warnings
        self.mass_applied = [i for i in (active.applied if active else []) if i in self.mass_sessions]
        if self.mass_applied:
            try:
                self._use_tare(self.tare)  # the zero's reference with A's body as calibrated
            except Conflict as exc:
                self._warn(f"{folder / 'active.json'}: not used ({exc})")
                self.mass_applied = []

    def _save_mass(self, cal: MassCalibration | None = None) -> None:
        folder = self.dir / "mass_calibrations"
        if cal is not None:
            write_json(folder / f"{cal.id}.json", cal.as_dict())
        write_json(folder / "active.json", {"applied": self.mass_applied})

    def mass_active(self) -> MassCalibration | None:
        """The mass calibration whose body the estimator uses, or None (the mechanism file's)."""
        return self.mass_sessions[self.mass_applied[-1]] if self.mass_applied else None

    def mass_history(self) -> list[MassCalibration]:
        return [self.mass_sessions[i] for i in self.mass_applied]

    def new_mass_session(self) -> MassCalibration:
        cal = new_mass_calibration(self.mechanism, __version__)
        with self._lock:
            self.mass_sessions[cal.id] = cal
        return cal

    def mass_session(self, cal_id: str) -> MassCalibration:
        if cal_id not in self.mass_sessions:
            raise NotFound(f"no mass calibration session {cal_id!r}")
        return self.mass_sessions[cal_id]

    def check_mass_point(self, cal_id: str) -> MassCalibration:
        """What refuses a mass point before any sample is averaged; the session."""
        cal = self.mass_session(cal_id)
        if cal.applied_at is not None:
            raise Conflict(f"mass calibration {cal_id} has been applied: start a new session to add points")
        if self.tare.source != "measured":
            raise Conflict(
                "a mass calibration's points are relative to a measured zero: take a tare first (nothing hung, at "
                "any pose); the model's zero assumes the mass the calibration is to find"
            )
        if len(cal.points) >= MAX_POINTS:
            raise Conflict(f"mass calibration {cal_id} has {MAX_POINTS} points, the most a session takes: fit it")
        if cal.tare_offsets_m is not None and cal.tare_offsets_m != self.tare.offsets_m:
            raise Conflict(
                f"the zero changed since mass calibration {cal_id}'s first point: every point is relative to one "
                "tare; start a new session (or roll the tare back)"
            )
        if self.sim is not None and np.any(np.abs(self.sim.hung_load()) > 1e-9):
            raise Conflict("a mass point is taken with nothing hung: the simulator has a load at P, take it off first")
        return cal

    def add_mass_point(self, cal_id: str, samples: int, progress: Callable[[int], None] | None = None) -> MassPoint:
        """Average ``samples`` with no external load at the present pose into a point of ``cal_id``."""
        self.check_mass_point(cal_id)
        with self.hold(f"a mass calibration point of session {cal_id}") as held:
            cal = self.check_mass_point(cal_id)  # again, held: a tare rolled back in between is refused
            tare = self.tare
            readings = self.collect(samples, held, progress)
            if (lost := _orientation_unknown(readings)) is not None:
                raise Conflict(f"the base's orientation was unknown during the point ({lost})")
            usable = [r for r in readings if not r.sample.status.unusable and r.gravity is not None]
            if len(usable) < (1 - MAX_INVALID_FRACTION) * len(readings):
                raise Conflict(f"{len(readings) - len(usable)} of {len(readings)} samples unusable (device status)")
            tare_gravity = self.tare.gravity if self.tare.gravity is not None else self.file_gravity.tolist()
            try:
                point = point_from(
                    np.array([r.estimate.elongations for r in usable]),
                    np.array([r.gravity for r in usable]),
                    np.asarray(tare_gravity, float).tolist(),
                )
            except MassCalibrationError as exc:
                raise Conflict(str(exc)) from exc
            with self._lock:
                cal.tare_offsets_m = cal.tare_offsets_m or list(tare.offsets_m)
                cal.points.append(point)
                cal.fit = None
                self._save_mass(cal)
            return point

    def fit_mass(self, cal_id: str) -> MassFit:
        cal = self.mass_session(cal_id)
        if cal.applied_at is not None:
            raise Conflict(f"mass calibration {cal_id} has been applied: start a new session to fit another")
        try:
            fit = fit_mass_points(cal.points, self.pipeline.estimator.mech, estimator_for(self.pipeline.estimator))
        except MassCalibrationError as exc:
            raise Conflict(str(exc)) from exc
        with self._lock:
            cal.fit = fit
            self._save_mass(cal)
        return fit

    def apply_mass(self, cal_id: str) -> MassCalibration:
        """A's body from here on: the zero's reference made again with the fitted mass and centre of mass."""
        cal = self.mass_session(cal_id)
        if cal.fit is None:
            raise Conflict(f"mass calibration {cal_id} has no fit: fit it first")
        if cal.applied_at is not None:
            raise Conflict(f"mass calibration {cal_id} is applied already (at {cal.applied_at})")
        with self.hold(f"applying mass calibration {cal_id}"), self._lock:
            if cal.applied_at is not None:  # again, held: two applies at once
                raise Conflict(f"mass calibration {cal_id} is applied already (at {cal.applied_at})")
            before = list(self.mass_applied)
            self.mass_applied.append(cal_id)
            try:
                reference = self._reference_for(self.tare)
            except Conflict:
                self.mass_applied = before
                raise
            cal.applied_at = datetime.now(UTC).isoformat()
            self._save_mass(cal)
            self._use_tare(self.tare, reference)
        return cal

    def rollback_mass(self) -> MassCalibration | None:
        with self.hold("a mass calibration rollback"), self._lock:
            if not self.mass_applied:
                raise Conflict(
                    "no mass calibration is active: the mechanism file's mass is in use, nothing to roll back"
                )
            before = list(self.mass_applied)
            self.mass_applied.pop()
            try:
                reference = self._reference_for(self.tare)
            except Conflict:
                self.mass_applied = before
                raise
            self._save_mass()
            self._use_tare(self.tare, reference)
            return self.mass_active()

    # gravity
    def _fixed_gravity(self, what: str) -> FixedGravity:
        """The fixed gravity a bench tilted by hand sets, or Conflict naming where gravity comes from."""
        source = self.pipeline.gravity
        if isinstance(source, FixedGravity):
            return source
        if isinstance(source, DriverGravity) and self.sim is not None:
            return source.fallback
        if isinstance(source, ArmPose):
            raise Conflict(
                f"{what}: the base's orientation comes from the arm's pose on {source.key}; a gravity set by hand "
                "is for a bench tilted by hand (gravity.source = 'fixed')"
            )
        raise Conflict(f"{what}: the gravity comes with each sample from the driver (a recording's own)")

    def set_gravity(self, gravity: list[float] | None, rotation: list[float] | None = None) -> dict[str, Any]:
        """Say the bench is tilted: gravity in B (m/s^2), or B's rotation in the world (x y z w, the
        world's gravity -z), or neither for the mechanism file's. Kept in gravity.json; on the
        simulator, its bench turns too, so that physics and estimator see the same pose."""
        fixed = self._fixed_gravity("gravity cannot be set")
        if rotation is not None:
            g = gravity_in_b(check_rotation(rotation))
        elif gravity is not None:
            g = check_gravity(gravity)
        else:
            g = None
        with self.hold("setting gravity"), self._lock:
            if self.sim is not None:
                try:
                    # A planar bench feels gravity's in-plane part only (its plane's guide carries the rest).
                    self.sim.set_gravity(None if g is None else np.where(np.arange(3) < self.dim, g, 0.0))
                except ValueError as exc:  # it cannot be turned (a schedule of its own, dynamics)
                    raise Conflict(str(exc)) from exc
                except RuntimeError as exc:  # NoBalance: no rest under that gravity
                    raise Conflict(f"the simulated bench has no balance turned so: {exc}") from exc
            if g is None:
                fixed.set(self.file_gravity, None, "file")
                (self.dir / "gravity.json").unlink(missing_ok=True)
            else:
                rot = None if rotation is None else [float(v) for v in rotation]
                setting = GravitySetting(g.tolist(), rot, datetime.now(UTC).isoformat())
                write_json(self.dir / "gravity.json", asdict(setting))
                fixed.set(g, rot, "set")
        # The gravity set, not the latest sample's: the loop may not have had a sample since.
        return {**self.describe_gravity(), "gravity": fixed.gravity.tolist()}

    def _load_gravity(self) -> None:
        """A gravity set by hand before a restart, where gravity is fixed (it is set again)."""
        loaded = records.load(self.dir / "gravity.json", GravitySetting, self._bad_gravity)
        setting, warnings = loaded
        self.warnings += warnings
        if setting is None:
            return
        if not self.gravity_by_hand:
            self._warn(f"{self.dir / 'gravity.json'} not used: the base's orientation comes from the arm's pose")
            return
        try:
            self._fixed_gravity("gravity.json")
        except Conflict as exc:
            self._warn(f"{self.dir / 'gravity.json'} not used: {exc}")
            return
        try:
            self.set_gravity(setting.gravity if setting.rotation is None else None, setting.rotation)
        except (Conflict, GravityError) as exc:
            self._warn(f"{self.dir / 'gravity.json'} not used: {exc}")

    @staticmethod
    def _bad_gravity(setting: GravitySetting) -> str:
        try:
            check_gravity(setting.gravity)
            if setting.rotation is not None:
                check_rotation(setting.rotation)
        except GravityError as exc:
            return str(exc)
        return ""

    def describe_gravity(self) -> dict[str, Any]:
        """Where gravity comes from and what it is now (m/s^2, B frame), beside the tare's."""
        estimator = self.pipeline.estimator
        now = estimator.gravity
        tare = np.asarray(self.tare.gravity, float) if self.tare.gravity is not None else self.file_gravity
        tare = np.where(np.arange(3) < self.dim, tare, 0.0)  # as the estimator has it: a plane's in-plane part
        return {
            **self.pipeline.gravity.describe(),
            "estimated_under": now.tolist(),
            "tare_gravity": tare.tolist(),
            "turned_since_tare_deg": angle_deg(tare, now),
            "mechanism_gravity": self.file_gravity.tolist(),
        }

    # simulated loads
    def set_sim_load(self, force: list[float] | None, lease: Lease | None = None) -> None:
        """Hang a load on the simulator (N at P, B frame), or None for its schedule."""
        if self.sim is None:
            raise NotSimulated("the driver is not the simulator: hang real weights")
        load = None if force is None else np.asarray(self.vector3(force, "force"))
        with self.hold("a simulated load", lease):
            self.sim.set_load(load)

    # calibration
    def new_session(self) -> Calibration:
        """A session, in memory until its first point: an empty one is never written (a client making
        sessions in a loop fills no disk)."""
        cal = new_calibration(self.mechanism, __version__)
        with self._lock:
            self.sessions[cal.id] = cal
            self._evict_sessions()
        return cal

    def session(self, cal_id: str) -> Calibration:
        if cal_id not in self.sessions:
            raise NotFound(f"no calibration session {cal_id!r}")
        return self.sessions[cal_id]

    def add_point(
        self,
        cal_id: str,
        applied_force: list[float],
        measured_displacement: list[float] | None,
        samples: int,
        max_spread_n: float,
        applied_torque: list[float] | None = None,
        force: bool = False,
        progress: Callable[[int], None] | None = None,
    ) -> Point:
        """Average ``samples`` under a known load into a point of session ``cal_id``; refused while
        the reading moves, and (unless ``force``) when the estimate is implausibly far from the load."""
        from daq_service.bench.calibration import implausible, point_from_readings

        applied_force = self.vector3(applied_force, "applied_force")
        if measured_displacement is not None:
            measured_displacement = self.vector3(measured_displacement, "measured_displacement")
        cal = self.check_point(cal_id)
        with self.hold(f"a calibration point of session {cal_id}") as held:
            readings = self.collect(samples, held, progress)
            try:
                readings = valid_only(readings)
            except TooManyInvalid as exc:
                raise Conflict(str(exc)) from exc
            point = point_from_readings(applied_force, readings, measured_displacement, applied_torque)
            spread = np.asarray(point.spread_force)
            if np.any(spread > max_spread_n):
                raise Conflict(
                    f"the reading moves: force spreads {spread.max():.4f} N (1 sigma), "
                    f"more than {max_spread_n} N; wait for the load to settle"
                )
            # The paper's model misses bench II by up to 73 % before its VF: a wider tolerance for it.
            tolerance = PLAUSIBLE_RELATIVE[self.pipeline.estimator.model]
            if not force and (why := implausible(point, max_relative=tolerance)):
                raise Conflict(why)
            with self._lock:
                cal.points.append(point)
                cal.fit = None
                self._save_calibration(cal)
            return point

    def check_point(self, cal_id: str) -> Calibration:
        """What refuses a point before any sample is averaged (NotFound, Conflict); the session."""
        cal = self.session(cal_id)
        if cal.applied_at is not None:
            raise Conflict(f"calibration {cal_id} has been applied: start a new session to add points")
        if len(cal.points) >= MAX_POINTS:
            raise Conflict(
                f"calibration {cal_id} has {MAX_POINTS} points, the most a session takes: fit it, "
                "or start a new session"
            )
        return cal

    def fit(self, cal_id: str, kind: str = "auto") -> Fit:
        cal = self.session(cal_id)
        if cal.applied_at is not None:
            raise Conflict(
                f"calibration {cal_id} has been applied: its fit is the one in use; start a new session to fit another"
            )
        try:
            fit = fit_points(cal.points, self.dim, kind)
        except CalibrationError as exc:
            raise Conflict(str(exc)) from exc
        with self._lock:
            cal.fit = fit
            self._save_calibration(cal)
        return fit

    def apply(self, cal_id: str) -> Calibration:
        cal = self.session(cal_id)
        if cal.fit is None:
            raise Conflict(f"calibration {cal_id} has no fit: fit it first")
        with self.hold(f"applying calibration {cal_id}"), self._lock:
            cal.applied_at = datetime.now(UTC).isoformat()
            self._save_calibration(cal)
            self.applied.append(cal_id)
            self._save_active()
            self.pipeline.correction = cal.fit
        return cal

    def active(self) -> Calibration | None:
        return self.sessions[self.applied[-1]] if self.applied else None

    def history(self) -> list[Calibration]:
        return [self.sessions[i] for i in self.applied]

    def rollback(self) -> Calibration | None:
        with self.hold("a calibration rollback"), self._lock:
            if not self.applied:
                raise Conflict("no calibration is active: nothing to roll back")
            self.applied.pop()
            self._save_active()
            active = self.active()
            self.pipeline.correction = active.fit if active else None
            return active


def _orientation_unknown(readings: list[Reading]) -> str | None:
    """Why the base's orientation was unknown at one of these readings (no gravity with a usable
    sample), or None when it was known at every one."""
    return next((r.reason for r in readings if r.gravity is None and not r.sample.status.unusable), None)


class NotSimulated(Conflict):
    pass


class DeviceInUse(Conflict):
    """Another service has this device's folder."""


__all__ = [
    "BenchController",
    "Conflict",
    "DeviceInUse",
    "Lease",
    "NotFound",
    "NotSimulated",
    "SimControl",
    "TareRefused",
]
