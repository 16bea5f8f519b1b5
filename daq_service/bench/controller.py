"""The bench's tare and calibrations: applied to the running pipeline, persisted in the data
directory (one folder per mechanism), and kept across restarts.

    DATA_DIR/<mechanism>/tare.json
    DATA_DIR/<mechanism>/calibrations/<id>.json     every calibration: points, fit, times, version
    DATA_DIR/<mechanism>/calibrations/active.json   {"applied": [id, ...]}: the last is active
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import asdict
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from daq_service import __version__
from daq_service.bench.calibration import Calibration, CalibrationError, Point, fit_points, new_calibration
from daq_service.bench.tare import DEFAULT_SAMPLES, MAX_SPREAD_M, Tare, TareRefused, model_tare, tare_from
from daq_service.pipeline import Pipeline
from daq_service.store import read_json, write_json

STALL_S = 5.0  # a tare or a point fails when no sample arrives for this long, however many it wants
# An average may lose a few samples to the validity tests' false alarms (about 0.2 % on a clean
# bench): it is refused only when more than this share is invalid, and averages the valid ones.
MAX_INVALID_FRACTION = 0.02


class TooManyInvalid(RuntimeError):
    pass


def valid_only(readings: list) -> list:
    """The valid readings of an average, or TooManyInvalid naming how many were not and why."""
    bad = [r for r in readings if not r.valid]
    if len(bad) > MAX_INVALID_FRACTION * len(readings):
        raise TooManyInvalid(f"{len(bad)} of {len(readings)} samples invalid (at most "
                             f"{MAX_INVALID_FRACTION:.0%} may be): {bad[0].reason}")
    return [r for r in readings if r.valid]


class NotFound(KeyError):
    pass


class Conflict(RuntimeError):
    """The request is well formed but the bench is not in a state to do it (HTTP 409)."""


class BenchState:
    def __init__(self, data_dir: Path, pipeline: Pipeline, hung_load: Callable[[], np.ndarray] | None = None) -> None:
        """``hung_load``: on the simulator, the load it has hung at P now (N), so that no tare zeroes it."""
        self.pipeline = pipeline
        self.hung_load = hung_load
        mech = pipeline.estimator.mech
        self.mechanism, self.cables, self.dim = mech.name, mech.cable_names, mech.dim
        self.dir = Path(data_dir) / mech.name
        self.warnings: list[str] = []
        self._lock = threading.Lock()  # held briefly, while the state and its files change
        self._collecting = threading.Lock()  # one average at a time; another is refused, not queued
        self.tare = model_tare(pipeline.model_offsets, self.cables)
        self.sessions: dict[str, Calibration] = {}
        self._load()

    # persistence
    def _load(self) -> None:
        for leftover in self.dir.rglob(".*.tmp") if self.dir.exists() else ():
            leftover.unlink(missing_ok=True)  # a write that a kill interrupted: never renamed, never read
        doc, warning = read_json(self.dir / "tare.json")
        self._warn(warning)
        if doc is not None and not isinstance(doc, dict):
            self._warn(f"{self.dir / 'tare.json'} holds no tare object: ignored, the model's zero is used")
            doc = None
        if doc is not None:
            offsets = doc.get("offsets_m")
            if doc.get("cables") == list(self.cables) and isinstance(offsets, list) and len(offsets) == len(self.cables) \
                    and all(isinstance(x, int | float) and np.isfinite(x) for x in offsets):
                try:
                    tare = Tare(**doc)
                except TypeError as exc:  # a key missing or unknown: a file edited by hand, or another version's
                    self._warn(f"{self.dir / 'tare.json'}: {exc}: ignored, the model's zero is used (take a new tare)")
                else:
                    self._apply_tare(tare)
            elif doc.get("cables") == list(self.cables):
                self._warn(f"{self.dir / 'tare.json'}: offsets_m must be {len(self.cables)} finite numbers, one per "
                           f"cable: ignored, the model's zero is used (take a new tare)")
            else:
                self._warn(f"{self.dir / 'tare.json'} is for cables {doc.get('cables')}: ignored")
        for path in sorted((self.dir / "calibrations").glob("*.json")):
            if path.name == "active.json":
                continue
            d, warning = read_json(path)
            self._warn(warning)
            if d is not None:
                self.sessions[d["id"]] = Calibration.from_dict(d)
        active, warning = read_json(self.dir / "calibrations" / "active.json")
        self._warn(warning)
        self.applied: list[str] = [i for i in (active or {}).get("applied", []) if i in self.sessions]
        if self.applied:
            self.pipeline.correction = self.sessions[self.applied[-1]].fit

    def _warn(self, warning: str) -> None:
        if warning:
            self.warnings.append(warning)

    def _save_calibration(self, cal: Calibration) -> None:
        write_json(self.dir / "calibrations" / f"{cal.id}.json", cal.as_dict())

    def _save_active(self) -> None:
        write_json(self.dir / "calibrations" / "active.json", {"applied": self.applied})

    # tare
    def _apply_tare(self, tare: Tare) -> None:
        self.tare = tare
        self.pipeline.offsets = np.array(tare.offsets_m)  # one reference swap: between two samples
        self.pipeline.estimator.reset()

    def take_tare(self, samples: int = DEFAULT_SAMPLES, max_spread_m: float = MAX_SPREAD_M,
                  allow_loaded: bool = False) -> Tare:
        """Average ``samples`` and make them the zero; on the simulator, refused while it has a load
        hung (a tare there would zero a loaded bench and make every later reading wrong)."""
        if self.hung_load is not None and not allow_loaded:
            load = np.asarray(self.hung_load(), float)
            if np.any(np.abs(load) > 1e-9):
                raise Conflict(f"the simulator has {np.round(load, 3).tolist()} N hung at P: take it off first "
                               "(POST /api/v1/sim/load {\"force\": [0, 0, 0]}), or ask with allow_loaded")
        readings = self._collect(samples)
        tare = tare_from(readings, self.cables, max_spread_m)
        with self._lock:
            write_json(self.dir / "tare.json", tare.as_dict())
            self._apply_tare(tare)
        return tare

    def _collect(self, samples: int):
        if not self._collecting.acquire(blocking=False):
            raise Conflict("a tare or a calibration point is being averaged: wait for it to finish")
        try:
            return self.pipeline.collect(samples, STALL_S)
        except TimeoutError as exc:
            raise Conflict(f"no samples to average: {exc}") from exc
        finally:
            self._collecting.release()

    # calibration
    def new_session(self) -> Calibration:
        cal = new_calibration(self.mechanism, __version__)
        with self._lock:
            self.sessions[cal.id] = cal
            self._save_calibration(cal)
        return cal

    def session(self, cal_id: str) -> Calibration:
        if cal_id not in self.sessions:
            raise NotFound(f"no calibration session {cal_id!r}")
        return self.sessions[cal_id]

    def add_point(self, cal_id: str, applied_force: list[float], measured_displacement: list[float] | None,
                  samples: int, max_spread_n: float) -> Point:
        cal = self.session(cal_id)
        if cal.applied_at is not None:
            raise Conflict(f"calibration {cal_id} has been applied: start a new session to add points")
        readings = self._collect(samples)
        with self._lock:
            if cal.applied_at is not None:
                raise Conflict(f"calibration {cal_id} was applied while this point was averaged: not added")
            try:
                readings = valid_only(readings)
            except TooManyInvalid as exc:
                raise Conflict(str(exc)) from exc
            forces = np.array([r.estimate.force for r in readings])
            spread = forces.std(axis=0)
            if np.any(spread > max_spread_n):
                raise Conflict(f"the reading moves: force spreads {spread.max():.4f} N (1 sigma), "
                               f"more than {max_spread_n} N; wait for the load to settle")
            point = Point(list(map(float, applied_force)), forces.mean(axis=0).tolist(), spread.tolist(),
                          np.mean([r.estimate.displacement for r in readings], axis=0).tolist(), len(readings),
                          measured_displacement)
            cal.points.append(point)
            cal.fit = None
            self._save_calibration(cal)
            return point

    def fit(self, cal_id: str):
        cal = self.session(cal_id)
        try:
            cal.fit = fit_points(cal.points, self.dim)
        except CalibrationError as exc:
            raise Conflict(str(exc)) from exc
        self._save_calibration(cal)
        return cal.fit

    def apply(self, cal_id: str) -> Calibration:
        cal = self.session(cal_id)
        if cal.fit is None:
            raise Conflict(f"calibration {cal_id} has no fit: fit it first")
        with self._lock:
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
        with self._lock:
            if not self.applied:
                raise Conflict("no calibration is active: nothing to roll back")
            self.applied.pop()
            self._save_active()
            active = self.active()
            self.pipeline.correction = active.fit if active else None
            return active

    def describe_tare(self) -> dict:
        return {**asdict(self.tare), "warnings": self.warnings}


__all__ = ["BenchState", "Conflict", "NotFound", "TareRefused"]
