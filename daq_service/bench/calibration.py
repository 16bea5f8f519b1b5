"""Calibration with known loads: the paper's gains VF and VD, or a full linear correction.

Each point is an applied force (N, B frame) and, optionally, a measured tip displacement (m),
beside the estimate averaged over a window. The fit:
- ``matrix`` when the points span the force space (at least dim + 1 of them, their estimates of
  full rank): F_applied = C F_estimated + b, least squares;
- ``gain`` otherwise: F_applied = VF F_estimated (the paper's force amplification value);
- VD, F's counterpart for the displacement, when points carry a measured displacement.
The residuals per axis are those of the fit over its own points.
"""

from __future__ import annotations

import uuid
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime

import numpy as np


class CalibrationError(ValueError):
    pass


@dataclass
class Point:
    applied_force: list[float]
    estimated_force: list[float]
    spread_force: list[float]
    estimated_displacement: list[float]
    samples: int
    measured_displacement: list[float] | None = None
    taken_at: str = field(default_factory=lambda: datetime.now(UTC).isoformat())


@dataclass
class Fit:
    kind: str  # "matrix" or "gain"
    matrix: list[list[float]]  # C (3 x 3)
    bias: list[float]  # b (N)
    vf: float | None
    vd: float | None
    residual_rms_n: list[float]  # per axis
    residual_max_n: list[float]

    def correct_force(self, force: np.ndarray) -> np.ndarray:
        return np.asarray(self.matrix) @ force + np.asarray(self.bias)

    def correct_displacement(self, d: np.ndarray) -> np.ndarray:
        return d * self.vd if self.vd is not None else d


def fit_points(points: list[Point], dim: int) -> Fit:
    if not points:
        raise CalibrationError("no points: add at least one with a known load")
    A = np.array([p.applied_force for p in points])[:, :3]
    E = np.array([p.estimated_force for p in points])[:, :3]
    axes = slice(0, dim)
    design = np.hstack([E[:, axes], np.ones((len(E), 1))])
    if len(points) >= dim + 1 and np.linalg.matrix_rank(design) == dim + 1:
        sol, *_ = np.linalg.lstsq(design, A[:, axes], rcond=None)
        C = np.eye(3)
        C[axes, axes] = sol[:dim].T
        b = np.zeros(3)
        b[axes] = sol[dim]
        kind, vf = "matrix", None
    else:
        denom = float(np.sum(E * E))
        if denom == 0.0:
            raise CalibrationError("every point estimates zero force: hang known weights first")
        vf = float(np.sum(A * E) / denom)
        C, b, kind = np.eye(3) * vf, np.zeros(3), "gain"
    vd = None
    with_d = [p for p in points if p.measured_displacement is not None]
    if with_d:
        md = np.array([p.measured_displacement for p in with_d])
        cd = np.array([p.estimated_displacement for p in with_d])
        if np.sum(cd * cd) > 0:
            vd = float(np.sum(md * cd) / np.sum(cd * cd))
    residual = (E @ C.T + b) - A
    return Fit(kind, C.tolist(), b.tolist(), vf, vd, np.sqrt(np.mean(residual**2, axis=0)).tolist(),
               np.abs(residual).max(axis=0).tolist())


@dataclass
class Calibration:
    id: str
    mechanism: str
    software_version: str
    created_at: str
    points: list[Point] = field(default_factory=list)
    fit: Fit | None = None
    applied_at: str | None = None

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Calibration:
        fit = Fit(**d["fit"]) if d.get("fit") else None
        return cls(d["id"], d["mechanism"], d["software_version"], d["created_at"],
                   [Point(**p) for p in d.get("points", [])], fit, d.get("applied_at"))


def new_calibration(mechanism: str, version: str) -> Calibration:
    return Calibration(uuid.uuid4().hex[:12], mechanism, version, datetime.now(UTC).isoformat())
