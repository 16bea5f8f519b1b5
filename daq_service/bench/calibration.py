"""Calibration with known loads: the paper's gains VF and VD, or a full linear correction.

Each point is an applied force (N, B frame), optionally an applied torque (N m) and a measured tip
displacement (m), beside the estimate averaged over a window with the estimator's own 1 sigma.
The fit (``fit_points``):
- ``matrix``: F_applied = C F_estimated + b, least squares, when there are at least dim + 2 points
  (so that each leave-one-out fit is still determined) and their estimated forces vary along every
  direction of the mechanism's axes (the centred set's condition at most ``MAX_CONDITION``);
- ``gain``: F_applied = VF F_estimated (the paper's force amplification value);
- ``auto``: the matrix when allowed, else the gain, with the reason in ``Fit.notes``;
- the torque the same way, T_applied = D T_estimated + c over the mechanism's torque axes (x, y, z
  when spatial, z when planar), from the points that carry an applied torque;
- VD, F's counterpart for the displacement, when points carry a measured displacement.
The residuals reported are leave-one-out: each point predicted by a fit of the same kind made
without it, so a fit that merely passes through its points does not report zero. The in-sample
residuals are beside them.
"""

from __future__ import annotations

import math
import uuid
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from functools import cached_property

import numpy as np

# A matrix is refused when the points' estimated forces (centred) vary along some direction less
# than 1 / MAX_CONDITION as much as along the direction they vary most: the slope a least-squares
# fit gives along a direction amplifies the points' errors (noise, a weight's tolerance, a hanger a
# degree off its angle) as 1 / the set's singular value along it, so at 10 the worst-determined
# direction is at most 10 times worse determined than the best. Weights hung under gravity (all
# along -z, the hangers a degree or two off it) are above it: there a gain is what the points
# determine.
MAX_CONDITION = 10.0
# A point is implausible when its estimate is off the applied force by more than a quarter of the
# applied force (an uncalibrated estimator with springs 10 % off the file reads 4-6 % off once
# tared: plausible; no load hung, the previous one still on, or a 3 N weight declared as 2 N are off
# by a third or more: refused), and by more than 0.2 N (below it a load is too small for a
# relative test: the noise of an average after a tare, a hanger's own weight) and by more than 5
# of the estimator's own 1 sigma (the error the estimator declares it may have, e.g. from a
# declared spring-rate uncertainty). The controller widens the share for the paper's formulas.
MAX_RELATIVE = 0.25
FLOOR_N = 0.2
SIGMAS = 5.0
AXIS_DEGREES = 25.0  # a direction within this angle of an axis is named after it
KINDS = ("auto", "matrix", "gain")
AXIS_NAMES = ("x", "y", "z")


class CalibrationError(ValueError):
    pass


@dataclass
class Point:
    """One known load and the estimator's averaged, uncalibrated estimate under it (B frame)."""

    applied_force: list[float]  # N
    estimated_force: list[float]  # N, mean over the window
    spread_force: list[float]  # N, standard deviation of the force over the window
    estimated_displacement: list[float]  # m, mean
    samples: int  # in the window
    measured_displacement: list[float] | None = None  # m, when the tip's motion was measured
    taken_at: str = field(default_factory=lambda: datetime.now(UTC).isoformat())
    applied_torque: list[float] | None = None  # N m about P, when the rig knows the torque it applies
    estimated_torque: list[float] | None = None  # N m, mean
    sigma_force: list[float] | None = None  # N, mean of the estimator's per-sample 1 sigma
    sigma_torque: list[float] | None = None  # N m, likewise


def _mean_or_none(rows: list) -> list[float] | None:
    """The mean of per-sample vectors, or None when a sample has none or a value is not finite."""
    if any(r is None for r in rows):
        return None
    m = np.mean(np.asarray(rows, dtype=float), axis=0)
    return m.tolist() if np.all(np.isfinite(m)) else None


def point_from_readings(
    applied_force: list[float],
    readings: list,
    measured_displacement: list[float] | None = None,
    applied_torque: list[float] | None = None,
) -> Point:
    """A point from valid readings (``daq_service.reading.Reading``) under a known load: the
    estimator's uncalibrated values averaged, the force's spread their standard deviation."""
    if not readings:
        raise CalibrationError("no readings to average: the point needs at least one valid sample")
    es = [r.estimate for r in readings]
    forces = np.array([e.force for e in es], dtype=float)
    return Point(
        [float(v) for v in applied_force],
        forces.mean(axis=0).tolist(),
        forces.std(axis=0).tolist(),
        np.mean([e.displacement for e in es], axis=0).tolist(),
        len(readings),
        None if measured_displacement is None else [float(v) for v in measured_displacement],
        applied_torque=None if applied_torque is None else [float(v) for v in applied_torque],
        estimated_torque=_mean_or_none([e.torque for e in es]),
        sigma_force=_mean_or_none([e.sigma_force for e in es]),
        sigma_torque=_mean_or_none([e.sigma_torque for e in es]),
    )


def _vec(v: Iterable[float]) -> str:
    return "(" + ", ".join(f"{x:+.3f}" for x in v) + ")"


def implausible(point: Point, max_relative: float = MAX_RELATIVE, floor_n: float = FLOOR_N) -> str | None:
    """Why a point's estimate cannot be of its applied force (no load hung, the wrong one), or None.

    Refused when |estimated - applied| exceeds max(max_relative |applied|, floor_n, SIGMAS |sigma|)."""
    applied, estimated = np.asarray(point.applied_force, float), np.asarray(point.estimated_force, float)
    off = float(np.linalg.norm(estimated - applied))
    allowed = max(max_relative * float(np.linalg.norm(applied)), floor_n)
    if point.sigma_force is not None:
        allowed = max(allowed, SIGMAS * float(np.linalg.norm(point.sigma_force)))
    if off <= allowed:
        return None
    return (
        f"the estimate {_vec(estimated)} N is {off:.3f} N from the applied force {_vec(applied)} N, more than "
        f'the {allowed:.3f} N allowed: hang the load, or add the point anyway ("force": true, or '
        "daq-service calibrate point --implausible-ok)"
    )


def _condition(E: np.ndarray, axes: list[int]) -> tuple[float, np.ndarray, np.ndarray]:
    """Of the centred rows over ``axes``: the condition (largest / smallest singular value; inf when
    they do not vary along some direction), the singular values and the directions (rows, 3-D)."""
    X = E[:, axes] - E[:, axes].mean(axis=0)
    _, s, vt = np.linalg.svd(X, full_matrices=True)
    s = np.concatenate([s, np.zeros(len(axes) - len(s))])
    directions = np.zeros((len(axes), 3))
    directions[:, axes] = vt
    cond = float(s[0] / s[-1]) if s[-1] > 0 else math.inf
    return cond, s, directions


def _direction(v: np.ndarray) -> str:
    """A unit vector with 2 decimals, after the axis it is within AXIS_DEGREES of when it is."""
    v = v if v[np.argmax(np.abs(v))] > 0 else -v
    text = "(" + ", ".join(f"{round(float(x), 2) + 0.0:+.2f}" for x in v) + ")"  # no -0.00
    i = int(np.argmax(np.abs(v)))
    return f"{AXIS_NAMES[i]} {text}" if abs(v[i]) >= math.cos(math.radians(AXIS_DEGREES)) else text


@dataclass(frozen=True)
class _Quantity:
    """The words for one corrected quantity in the fit's messages."""

    varies: str  # what varies: "loads"
    remedy: str  # what to do along a missing direction: "hang loads"
    minimum: str  # what the matrix's minimum count is: "dim + 2"
    zero: str  # why no gain when every estimate is zero


FORCE = _Quantity("loads", "hang loads", "dim + 2", "every point estimates zero force: hang known weights first")
TORQUE = _Quantity("torques", "apply torques", "torque axes + 2", "every point estimates zero torque")


def _weak(E: np.ndarray, axes: list[int], max_condition: float, q: _Quantity) -> str:
    """Why the rows do not determine a matrix, naming the directions they barely vary along."""
    cond, s, directions = _condition(E, axes)
    weak = [_direction(directions[i]) for i in range(len(axes)) if s[0] == 0 or s[i] * max_condition < s[0]]
    along = weak[0] if len(weak) == 1 else ", ".join(weak[:-1]) + " and " + weak[-1]
    return (
        f"the points' {q.varies} barely vary along {along}: condition {cond:.3g} > {max_condition:g}; "
        f"{q.remedy} along {'it' if len(weak) == 1 else 'them'} for a matrix fit, or fit a gain"
    )


@dataclass(frozen=True)
class _Linear:
    """One quantity's correction y = M x + c over some axes, with its residuals (n x 3)."""

    kind: str
    matrix: np.ndarray  # 3 x 3, identity off the axes
    bias: np.ndarray  # 3
    gain: float | None
    condition: float | None  # of the centred estimates; None when infinite or undefined
    loo: np.ndarray | None  # leave-one-out residuals; None when undefined
    in_sample: np.ndarray
    notes: tuple[str, ...] = ()


def _solve(kind: str, E: np.ndarray, A: np.ndarray, axes: list[int]) -> tuple[np.ndarray, np.ndarray, float | None]:
    """(M, c, gain) fitted by least squares; ZeroDivisionError when a gain's estimates are all zero."""
    M, c, ix = np.eye(3), np.zeros(3), np.ix_(axes, axes)
    if kind == "matrix":
        design = np.hstack([E[:, axes], np.ones((len(E), 1))])
        sol, *_ = np.linalg.lstsq(design, A[:, axes], rcond=None)
        M[ix], c[axes] = sol[:-1].T, sol[-1]
        return M, c, None
    denom = float(np.sum(E[:, axes] ** 2))
    if denom == 0.0:
        raise ZeroDivisionError("every estimate is zero")
    gain = float(np.sum(A[:, axes] * E[:, axes]) / denom)
    M[ix] = gain * np.eye(len(axes))
    return M, c, gain


def _loo(kind: str, E: np.ndarray, A: np.ndarray, axes: list[int]) -> np.ndarray | None:
    """Each point's residual under a fit of the same kind without it; None when one is undetermined."""
    if len(E) < 2:
        return None
    rows = []
    for i in range(len(E)):
        keep = np.arange(len(E)) != i
        try:
            M, c, _ = _solve(kind, E[keep], A[keep], axes)
        except ZeroDivisionError:
            return None
        rows.append(M @ E[i] + c - A[i])
    return np.array(rows)


def _fit_linear(
    E: np.ndarray, A: np.ndarray, axes: list[int], kind: str, max_condition: float, q: _Quantity
) -> _Linear:
    """The matrix when ``kind`` asks for it and the points allow it, else (``auto``) the gain."""
    n, notes = len(E), []
    cond = _condition(E, axes)[0] if n >= 2 else math.inf
    if kind in ("matrix", "auto"):
        refusal = None
        if n < len(axes) + 2:
            refusal = f"{n} point{'s' if n != 1 else ''}: a matrix needs at least {len(axes) + 2} ({q.minimum})"
        elif not cond <= max_condition:
            refusal = _weak(E, axes, max_condition, q)
        if refusal is None:
            kind = "matrix"
        elif kind == "matrix":
            raise CalibrationError(refusal)
        else:
            kind = "gain"
            notes.append(f"gain, not a matrix: {refusal}")
    try:
        M, c, gain = _solve(kind, E, A, axes)
    except ZeroDivisionError:
        raise CalibrationError(q.zero) from None
    loo = _loo(kind, E, A, axes)
    if n == 1:
        notes.append("1 point: no leave-one-out residuals (they need 2)")
    elif loo is None:
        notes.append("no leave-one-out residuals: without one of the points, the others estimate zero")
    return _Linear(kind, M, c, gain, cond if math.isfinite(cond) else None, loo, E @ M.T + c - A, tuple(notes))


def _rms(r: np.ndarray | None) -> list[float | None]:
    return [None] * 3 if r is None else np.sqrt(np.mean(r**2, axis=0)).tolist()


def _rms_defined(r: np.ndarray) -> list[float]:
    """``_rms`` of residuals that are always defined (in-sample ones)."""
    return np.sqrt(np.mean(r**2, axis=0)).tolist()


def _max(r: np.ndarray | None) -> list[float | None]:
    return [None] * 3 if r is None else np.abs(r).max(axis=0).tolist()


@dataclass
class Fit:
    """A correction: F = C F_est + b (``matrix``, ``bias``), T = D T_est + c (``torque_matrix``,
    ``torque_bias``), d = VD d_est; B frame, N, N m, m.

    Residuals are per axis (corrected minus applied). ``residual_*`` and ``torque_residual_*`` are
    leave-one-out: each point predicted by a fit of the same kind made without it, what to expect
    of a load not among the points; None where undefined (a gain from one point). The
    ``fit_residual_*`` are in-sample, the fit over its own points (0 for a matrix through exactly
    determined points, whatever its error elsewhere)."""

    kind: str  # "matrix" or "gain"
    matrix: list[list[float]]  # C (3 x 3)
    bias: list[float]  # b, N
    vf: float | None  # the gain, when kind is "gain"
    vd: float | None
    residual_rms_n: list[float | None]  # leave-one-out, N
    residual_max_n: list[float | None]  # leave-one-out, the largest magnitude, N
    fit_residual_rms_n: list[float] | None = None  # in-sample, N; None for a fit made before leave-one-out
    condition: float | None = None  # of the centred estimated forces; None when infinite (or one point)
    notes: list[str] = field(default_factory=list)  # why a gain rather than a matrix, what was not corrected
    torque_kind: str | None = None  # "matrix", "gain", or None: the torque is not corrected
    torque_matrix: list[list[float]] = field(default_factory=lambda: np.eye(3).tolist())  # D (3 x 3)
    torque_bias: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])  # c, N m
    torque_residual_rms_nm: list[float | None] | None = None  # leave-one-out, N m
    torque_residual_max_nm: list[float | None] | None = None  # leave-one-out, N m
    torque_fit_residual_rms_nm: list[float] | None = None  # in-sample, N m
    torque_condition: float | None = None  # of the centred estimated torques

    def correct(
        self,
        force: np.ndarray,
        torque: np.ndarray,
        displacement: np.ndarray,
        sigma_force: np.ndarray | None,
        sigma_torque: np.ndarray | None,
    ) -> tuple:
        """(force N, torque N m, displacement m, sigma_force N, sigma_torque N m), corrected; the
        1 sigmas through the same linear maps, axes independent: sqrt(diag(C diag(sigma^2) C^T))
        (a NaN sigma, an invalid estimate's, stays NaN; None stays None)."""
        C, b, C2, D, c, D2 = self._maps
        return (
            C @ force + b,
            D @ torque + c,
            self.correct_displacement(displacement),
            None if sigma_force is None else np.sqrt(C2 @ (sigma_force * sigma_force)),
            None if sigma_torque is None else np.sqrt(D2 @ (sigma_torque * sigma_torque)),
        )

    @cached_property
    def _maps(self) -> tuple[np.ndarray, ...]:
        """C, b, C squared elementwise, D, c, D squared, as arrays once (``correct`` runs every sample;
        a Fit is not changed once made)."""
        C, D = np.asarray(self.matrix, float), np.asarray(self.torque_matrix, float)
        return C, np.asarray(self.bias, float), C * C, D, np.asarray(self.torque_bias, float), D * D

    def correct_force(self, force: np.ndarray) -> np.ndarray:
        return np.asarray(self.matrix) @ force + np.asarray(self.bias)

    def correct_displacement(self, d: np.ndarray) -> np.ndarray:
        return d * self.vd if self.vd is not None else d

    @classmethod
    def from_dict(cls, d: dict) -> Fit:
        """A fit as saved; one saved before leave-one-out residuals has its in-sample ones moved to
        ``fit_residual_rms_n`` and no leave-one-out ones (None), with a note saying so."""
        if "fit_residual_rms_n" not in d:
            d = {
                **d,
                "fit_residual_rms_n": d["residual_rms_n"],
                "residual_rms_n": [None] * 3,
                "residual_max_n": [None] * 3,
                "notes": [*d.get("notes", []), "fitted before leave-one-out residuals: in-sample residuals only"],
            }
        return cls(**d)


def _rows(values: list, what: str) -> np.ndarray:
    a = np.array([[*v, 0.0, 0.0, 0.0][:3] for v in values], dtype=float)
    if not np.all(np.isfinite(a)):
        raise CalibrationError(f"a point's {what} is not finite")
    return a


def fit_points(points: list[Point], dim: int, kind: str = "auto", max_condition: float = MAX_CONDITION) -> Fit:
    """The correction from known loads: ``kind`` "matrix", "gain", or "auto" (the matrix when the
    points allow it, else the gain, saying why in ``notes``); ``dim`` 2 (planar) or 3."""
    if kind not in KINDS:
        raise CalibrationError(f"kind must be one of {', '.join(KINDS)}, not {kind!r}")
    if not points:
        raise CalibrationError("no points: add at least one with a known load")
    A, E = (
        _rows([p.applied_force for p in points], "applied force"),
        _rows([p.estimated_force for p in points], "estimated force"),
    )
    force = _fit_linear(E, A, list(range(dim)), kind, max_condition, FORCE)
    fit = Fit(
        force.kind,
        force.matrix.tolist(),
        force.bias.tolist(),
        force.gain,
        None,
        _rms(force.loo),
        _max(force.loo),
        _rms_defined(force.in_sample),
        force.condition,
        list(force.notes),
    )
    _fit_torque(fit, points, dim, kind, max_condition)
    with_d = [p for p in points if p.measured_displacement is not None]
    if with_d:
        md = _rows([p.measured_displacement for p in with_d], "measured displacement")
        cd = _rows([p.estimated_displacement for p in with_d], "estimated displacement")
        if np.sum(cd * cd) > 0:
            fit.vd = float(np.sum(md * cd) / np.sum(cd * cd))
    return fit


def _fit_torque(fit: Fit, points: list[Point], dim: int, kind: str, max_condition: float) -> None:
    """The torque's correction on ``fit``, from the points that carry an applied torque."""
    with_t = [p for p in points if p.applied_torque is not None]
    if not with_t:
        fit.notes.append("torque not corrected: no point carries an applied torque")
        return
    if any(p.estimated_torque is None for p in with_t):
        raise CalibrationError("a point carries an applied torque but no estimated torque")
    if len(with_t) < len(points):
        fit.notes.append(f"torque fitted on the {len(with_t)} of {len(points)} points that carry an applied torque")
    A, E = (
        _rows([p.applied_torque for p in with_t], "applied torque"),
        _rows([p.estimated_torque for p in with_t], "estimated torque"),
    )
    try:
        torque = _fit_linear(E, A, [0, 1, 2] if dim == 3 else [2], kind, max_condition, TORQUE)
    except CalibrationError as exc:
        if kind != "auto":
            raise CalibrationError(f"torque: {exc}") from exc
        fit.notes.append(f"torque not corrected: {exc}")
        return
    fit.notes.extend(f"torque: {note}" for note in torque.notes)
    fit.torque_kind, fit.torque_matrix, fit.torque_bias = torque.kind, torque.matrix.tolist(), torque.bias.tolist()
    fit.torque_residual_rms_nm, fit.torque_residual_max_nm = _rms(torque.loo), _max(torque.loo)
    fit.torque_fit_residual_rms_nm, fit.torque_condition = _rms_defined(torque.in_sample), torque.condition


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
        fit = Fit.from_dict(d["fit"]) if d.get("fit") else None
        return cls(
            d["id"],
            d["mechanism"],
            d["software_version"],
            d["created_at"],
            [Point(**p) for p in d.get("points", [])],
            fit,
            d.get("applied_at"),
        )


def new_calibration(mechanism: str, version: str) -> Calibration:
    return Calibration(uuid.uuid4().hex[:12], mechanism, version, datetime.now(UTC).isoformat())
