"""Mass calibration: A's mass and centre of mass from poses of the base with no external load.

A tare is the springs' zero at one orientation of the base (gravity ``g0`` in B); its estimator
reference is the model's unloaded balance there with the body the estimator assumes
(``Estimator.reference(g0, mass_kg, com_m)``). Turned to another pose (gravity ``g_k``), the exact
model carries the change of A's weight between the two balances, so an unloaded instrument reads
zero there only when the assumed mass and centre of mass are A's: with the file's mass 20 % off,
the reading shows the weight's error. The fit (``fit_mass``) finds the body that makes every pose
read zero:

- unknowns x = (mass_kg, com_m over the mechanism's axes: x, y, z spatial; x, y planar, where
  gravity lives in the plane and the plane's guide carries the rest);
- rows: each point's estimated force (over the mechanism's axes) and torque about P (x, y, z
  spatial; z planar), each divided by the point's standard error, the estimate's own 1 sigma over
  sqrt(samples) (``SIGMA_FLOOR`` keeps an axis the noise hardly reaches from dominating), taken at
  the file's body and then held fixed, so that the fit is one weighted least squares;
- ``scipy.optimize.least_squares`` from the file's body, on an Estimator of its own (model
  ``exact``, never the live one: the fit swaps its reference at every evaluation, dozens of times);
- the 1 sigma from the weighted Jacobian at the solution (``fit_mass`` says how it is scaled).
  A point's force and torque rows come from the same springs and so are correlated; the weights
  take each row's variance only. On the simulator (bench II and I, 1 um per sample, 1000 samples
  a point, 40 seeds) the errors over the 1 sigma spread 0.76-1.04: the sigma is, if anything,
  conservative.

What the points determine: only the change of gravity from the tare's, d_k = g_k - g0, reaches the
readings (at the tare's own pose every body reads zero). The force rows give the mass from any
d_k; the torque rows give (m com) x d_k, blind to the centre of mass along d_k, so the d_k must span
two directions. ``fit_mass`` refuses points whose d_k (over |g0|) have a second singular value
under ``MIN_SPAN``, about an in-plane spread of 20 deg with the tare at one end, and names the turn
that is missing; a span just above it determines the centre of mass along the direction gravity
moved most only weakly, which the fit's notes say (its 1 sigma at least ``WEAK_RATIO`` times the best direction's).

Not modelled: the tare's own noise, common to every point's elongations (take the tare over at least
as many samples as a point, it then adds at most as much as one point's noise, correlated over the
points); a spring rate off the file's (calibrate the force first: a stiffness error reads as a mass
error). MM3 cannot be fitted: its joint carries A's weight and the springs sense the moment of the
weight about O only, m com, whatever m is.
"""

from __future__ import annotations

import math
import uuid
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime

import numpy as np
from scipy.optimize import least_squares

from daq_service.bench.tare import MAX_TURN_DEG
from estimators.estimator import Estimator
from estimators.mechanism import MM, Mechanism

MIN_POINTS = 3
# The gravity changes d_k = (g_k - g0) / |g0| over the points must have a second singular value of
# at least this: an in-plane spread of 20 deg gives 0.0136 with the tare at one end, 0.0215 with it
# in the middle; turns of 0.6 deg about two axes give 0.01. The centre of mass's weakest 1 sigma
# grows as 1 / that value.
MIN_SPAN = 0.01
WEAK_RATIO = 3.0  # a com direction whose 1 sigma is this many times the best one's is weakly determined
SIGMA_FLOOR = 1e-3  # a row's standard error is at least this share of the largest of its kind at its point
MAX_EVALUATIONS = 100  # of the residuals, by least_squares (each: a balance solve and one estimate per point)
STEP = 1e-4  # the Jacobian's central-difference step, in the scaled unknowns (mass / file's, com / size)
AXIS_DEGREES = 25.0  # a direction within this angle of an axis is named after it
AXIS_NAMES = ("x", "y", "z")


class MassCalibrationError(ValueError):
    """Points that cannot be fitted, or a fit that failed; the message says what and how to fix it."""


@dataclass
class MassPoint:
    """One pose of the base, unloaded: springs and gravity averaged over a window (SI, B frame)."""

    gravity: list[float]  # m/s^2, B frame, the mean over the window (3)
    elongation_m: list[float]  # per cable, the mean, relative to the tare's offsets
    spread_m: list[float]  # per cable, the standard deviation over the window
    samples: int
    taken_at: str
    tare_gravity: list[float]  # m/s^2, B frame: the gravity of the tare the elongations are relative to


def point_from(
    elongations: np.ndarray, gravities: np.ndarray, tare_gravity: Sequence[float], taken_at: str | None = None
) -> MassPoint:
    """A point from a window of samples: elongations (N, n cables), m, relative to the tare's offsets;
    gravities (N, 3), m/s^2, B frame. Refused (``MassCalibrationError``) when the base turned during
    the window: a sample's gravity more than ``MAX_TURN_DEG`` from the mean, as for a tare."""
    e = np.asarray(elongations, dtype=float)
    g = np.asarray(gravities, dtype=float)
    g0 = np.asarray(tare_gravity, dtype=float).reshape(-1)
    if e.ndim != 2 or len(e) == 0:
        raise MassCalibrationError(f"elongations have shape {e.shape}: give (samples, cables), at least one sample")
    if g.shape != (len(e), 3):
        raise MassCalibrationError(f"gravities have shape {g.shape}: give one gravity (x, y, z) per sample, {len(e)}")
    if g0.shape != (3,):
        raise MassCalibrationError(f"tare gravity has {g0.size} components: give 3 (x, y, z), m/s^2, B frame")
    if not (np.all(np.isfinite(e)) and np.all(np.isfinite(g)) and np.all(np.isfinite(g0))):
        raise MassCalibrationError("a sample's elongation or gravity is not finite: leave such samples out")
    mean = g.mean(axis=0)
    norms = np.linalg.norm(g, axis=1) * np.linalg.norm(mean)
    if not np.all(norms > 0):
        raise MassCalibrationError("a sample's gravity is zero: give the gravity in B, m/s^2")
    cos = (g @ mean) / norms
    turned = float(np.degrees(np.arccos(np.clip(cos.min(), -1.0, 1.0))))
    if turned > MAX_TURN_DEG:
        raise MassCalibrationError(
            f"the base turned during the point: its gravity moved {turned:.2f} deg (more than {MAX_TURN_DEG} deg) "
            f"over {len(e)} samples; hold the instrument still and take the point again"
        )
    return MassPoint(
        mean.tolist(),
        e.mean(axis=0).tolist(),
        e.std(axis=0).tolist(),
        len(e),
        taken_at or datetime.now(UTC).isoformat(),
        g0.tolist(),
    )


@dataclass
class MassFit:
    """A's mass (kg) and centre of mass, with their 1 sigma and the fit's residuals.

    ``com_mm`` and ``sigma_com_mm`` are in mm, A frame (x, y, z; z is 0 for a planar mechanism), as
    a mechanism file writes ``com_mm``; everything else is SI. The residuals are each point's
    estimated force (N, B frame) and torque about P (N m) under the fitted body: what an unloaded
    instrument reads there once the fit is applied. ``chi2`` is reduced: the weighted residuals'
    sum of squares over (rows - unknowns)."""

    mass_kg: float
    com_mm: list[float]
    sigma_mass_kg: float
    sigma_com_mm: list[float]
    residual_force_n: list[list[float]]  # per point, 3
    residual_torque_nm: list[list[float]]  # per point, 3
    rms_force_n: float  # over the points, of the force residual's magnitude
    rms_torque_nm: float  # likewise
    chi2: float
    poses: int
    notes: list[str] = field(default_factory=list)
    file_mass_kg: float = math.nan
    file_com_mm: list[float] = field(default_factory=lambda: [math.nan] * 3)

    @property
    def com_m(self) -> np.ndarray:
        """The centre of mass in m (3, A frame), as ``Estimator.reference`` takes it."""
        return np.asarray(self.com_mm, dtype=float) * MM


def estimator_for(live: Estimator) -> Callable[[], Estimator]:
    """A factory of fitting estimators for the live one's mechanism: model ``exact``, the live one's
    sensor noise (its quantisation included) and validity. Not its stiffness uncertainty: that error
    is the same in every sample and does not average down over a window, as the weights assume."""
    return lambda: Estimator(
        live.mech, "exact", sensor_noise_m=live.noise_m.copy(), resolution_m=0.0, validity=live.validity
    )


def _axis_name(v: np.ndarray) -> str:
    """A direction (3) as its axis when within ``AXIS_DEGREES`` of one, else its components."""
    v = v / (np.linalg.norm(v) or 1.0)
    v = v if v[np.argmax(np.abs(v))] > 0 else -v
    i = int(np.argmax(np.abs(v)))
    if abs(v[i]) >= math.cos(math.radians(AXIS_DEGREES)):
        return AXIS_NAMES[i]
    return "(" + ", ".join(f"{round(float(x), 2) + 0.0:+.2f}" for x in v) + ")"


def _turn_for(u: np.ndarray, g0: np.ndarray) -> str:
    """The axis to turn the base about so that gravity moves across ``u`` (3): along w, normal to u
    and to g0, which a turn about g0 x w gives."""
    g = g0 / (np.linalg.norm(g0) or 1.0)
    w = np.cross(u, g)
    if np.linalg.norm(w) < 0.1 * (np.linalg.norm(u) or 1.0):  # u along gravity: any turn across it
        w = np.eye(3)[int(np.argmin(np.abs(g)))]
        w = w - (w @ g) * g
    return _axis_name(np.cross(g, w))


def _perpendicular_axes(g0: np.ndarray) -> str:
    """The two of B's axes most nearly normal to the tare's gravity."""
    order = np.argsort(np.abs(g0))
    first, second = sorted(order[:2].tolist())
    return f"{AXIS_NAMES[first]} and {AXIS_NAMES[second]}"


def _in_plane_angles(points: list[MassPoint], g0: np.ndarray) -> str:
    a0 = math.atan2(g0[1], g0[0])
    angles = [math.degrees(math.remainder(math.atan2(p.gravity[1], p.gravity[0]) - a0, math.tau)) for p in points]
    return ", ".join(f"{a:+.1f}" for a in angles)


def _check_span(points: list[MassPoint], mech: Mechanism, g0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Refuses points whose gravity changes from the tare's do not determine the centre of mass;
    returns those changes' singular values (over |g0|) and directions (rows, over the axes)."""
    dim = mech.dim
    scale = float(np.linalg.norm(g0)) or 1.0
    D = np.array([np.asarray(p.gravity, float)[:dim] - g0[:dim] for p in points]) / scale
    _, s, vt = np.linalg.svd(D, full_matrices=True)
    if s[1] >= MIN_SPAN:
        return s, vt
    if mech.planar:
        raise MassCalibrationError(
            f"the poses do not determine the centre of mass: in the plane, the points' gravity is at "
            f"{_in_plane_angles(points, g0)} deg from the tare's; turn the base about z (the plane's normal, "
            "the plane upright) to at least two directions besides the tare's, spread over 20 deg or more"
        )
    if s[0] < MIN_SPAN:
        raise MassCalibrationError(
            "the poses do not determine the mass nor the centre of mass: every point's gravity is within "
            f"{math.degrees(2 * math.asin(min(s[0], 2.0) / 2)):.1f} deg of the tare's; "
            f"turn the base about {_perpendicular_axes(g0)}"
        )
    along = np.zeros(3)
    along[:dim] = vt[0]
    raise MassCalibrationError(
        f"the poses do not determine the centre of mass: the points' gravity moves from the tare's along "
        f"{_axis_name(along)} only (second singular value {s[1]:.3g} < {MIN_SPAN:g}), which leaves the centre "
        f"of mass along it undetermined; turn the base about {_turn_for(along, g0)} as well"
    )


def _check_points(points: list[MassPoint], mech: Mechanism) -> np.ndarray:
    """Refuses what cannot be fitted before any estimate; returns the tare's gravity (3)."""
    if mech.model == "MM3":
        raise MassCalibrationError(
            f"{mech.name} is an MM3: its joint carries A's weight and the springs sense only the weight's "
            "moment about O (mass times centre of mass), so mass and centre of mass cannot be told apart; "
            "keep the file's mass and correct com_mm so that their product reads zero in every pose"
        )
    if len(points) < MIN_POINTS:
        raise MassCalibrationError(
            f"{len(points)} point{'s' if len(points) != 1 else ''}: the fit needs at least {MIN_POINTS} poses "
            "of the base, unloaded, turned about two axes"
        )
    for i, p in enumerate(points):
        if len(p.elongation_m) != mech.n_cables:
            raise MassCalibrationError(
                f"point {i} has {len(p.elongation_m)} elongations for {mech.name}'s {mech.n_cables} cables: "
                "take it with this mechanism"
            )
        if p.samples < 1:
            raise MassCalibrationError(f"point {i} averages {p.samples} samples: take it again")
        values = [*p.elongation_m, *p.gravity, *p.tare_gravity]
        if len(p.gravity) != 3 or len(p.tare_gravity) != 3 or not np.all(np.isfinite(values)):
            raise MassCalibrationError(f"point {i}'s gravity or elongations are not 3 finite numbers: take it again")
    g0 = np.asarray(points[0].tare_gravity, dtype=float)
    for i, p in enumerate(points[1:], start=1):
        if not np.allclose(p.tare_gravity, g0, rtol=1e-9, atol=1e-9):
            raise MassCalibrationError(
                f"point {i} was taken under another tare (gravity {np.round(p.tare_gravity, 3).tolist()} "
                f"m/s^2, point 0's {np.round(g0, 3).tolist()}): take every point under one tare"
            )
    if not np.linalg.norm(g0[: mech.dim]) > 0:
        raise MassCalibrationError(
            "the tare's gravity has no component in the mechanism's axes: tare with gravity in B (m/s^2)"
        )
    return g0


class _Problem:
    """The weighted residuals of the scaled unknowns u = (mass / mass scale, com / size)."""

    def __init__(self, est: Estimator, points: list[MassPoint], g0: np.ndarray) -> None:
        mech = est.mech
        self.est, self.points, self.g0 = est, points, g0
        self.dim = mech.dim
        self.force_axes = list(range(mech.dim))
        self.torque_axes = [2] if mech.planar else [0, 1, 2]
        self.scale = np.array([mech.mass_kg if mech.mass_kg > 0 else 0.01, *([mech.size_m] * mech.dim)])
        self.elongations = [np.asarray(p.elongation_m, dtype=float) for p in points]
        self.gravities = [np.asarray(p.gravity, dtype=float) for p in points]
        self.weights = np.ones(len(points) * (len(self.force_axes) + len(self.torque_axes)))

    def body(self, u: np.ndarray) -> tuple[float, np.ndarray]:
        x = u * self.scale
        com = np.zeros(3)
        com[: self.dim] = x[1:]
        return float(x[0]), com

    def wrenches(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[str]]:
        """Per point under the body u: force (N, 3), torque (N, 3), their 1 sigma, and why invalid."""
        est = self.est
        mass, com = self.body(u)
        try:
            est.use(est.reference(self.g0, mass, com))
        except ValueError as exc:  # MechanismError too: no balance, or a singular one, with that body
            raise MassCalibrationError(
                f"the fit did not converge: at mass {mass:.4g} kg, com {np.round(com / MM, 3).tolist()} mm the model "
                f"has no usable unloaded balance ({exc}); check the points were taken unloaded"
            ) from exc
        rows = []
        for g, e in zip(self.gravities, self.elongations, strict=True):
            est.set_gravity(g)
            est.reset()  # every point from the reference's pose: the residuals depend on u alone
            rows.append(est.update(e))
        forces = np.array([r.force for r in rows])
        torques = np.array([r.torque for r in rows])
        nan3 = np.full(3, np.nan)
        sf = np.array([nan3 if r.sigma_force is None else r.sigma_force for r in rows])
        st = np.array([nan3 if r.sigma_torque is None else r.sigma_torque for r in rows])
        return forces, torques, sf, st, [r.reason for r in rows]

    def set_weights(self, u: np.ndarray) -> None:
        """Each row's standard error, from the estimates at u, floored (``SIGMA_FLOOR``)."""
        _, _, sf, st, _ = self.wrenches(u)
        n = np.array([p.samples for p in self.points], dtype=float)[:, None]
        se_f, se_t = sf[:, self.force_axes] / np.sqrt(n), st[:, self.torque_axes] / np.sqrt(n)
        if not (np.all(np.isfinite(se_f)) and np.all(np.isfinite(se_t))):
            bad = int(np.flatnonzero(~np.isfinite(se_f).all(1) | ~np.isfinite(se_t).all(1))[0])
            raise MassCalibrationError(
                f"point {bad} has no estimate at the file's body ({self.wrenches(u)[4][bad] or 'no sigma'}): "
                "leave it out or take it again"
            )
        se_f = np.maximum(se_f, SIGMA_FLOOR * se_f.max(axis=1, keepdims=True))
        se_t = np.maximum(se_t, SIGMA_FLOOR * se_t.max(axis=1, keepdims=True))
        se = np.hstack([se_f, se_t])
        if not np.all(se > 0):
            raise MassCalibrationError("the estimator declares no noise: give the fit's estimator a sensor noise")
        self.weights = 1.0 / se.ravel()

    def residuals(self, u: np.ndarray) -> np.ndarray:
        forces, torques, *_ = self.wrenches(u)
        r = np.hstack([forces[:, self.force_axes], torques[:, self.torque_axes]]).ravel() * self.weights
        if not np.all(np.isfinite(r)):
            raise MassCalibrationError(
                "the fit did not converge: an estimate is not finite on its way; check the points were taken unloaded"
            )
        return r

    def jacobian(self, u: np.ndarray) -> np.ndarray:
        """Central differences: the residuals are nearly linear in u, so the step is not critical."""
        columns = []
        for i in range(len(u)):
            h = np.zeros(len(u))
            h[i] = STEP
            columns.append((self.residuals(u + h) - self.residuals(u - h)) / (2 * STEP))
        return np.array(columns).T


def _weak_notes(cov_com: np.ndarray, mech: Mechanism, g0: np.ndarray, span: tuple[np.ndarray, np.ndarray]) -> list[str]:
    """A note when the centre of mass is much less well determined along one direction, with its
    cause: the poses (gravity moved mostly along that direction, the others' changes are small) or
    the noise (the torques it makes are the noisier ones)."""
    values, vectors = np.linalg.eigh(cov_com)
    if not values[0] > 0 or math.sqrt(values[-1] / values[0]) < WEAK_RATIO:
        return []
    weak = np.zeros(3)
    weak[: mech.dim] = vectors[:, -1]
    best, worst = math.sqrt(values[0]) / MM, math.sqrt(values[-1]) / MM
    s, vt = span
    if s[1] * WEAK_RATIO < s[0] and abs(vectors[:, -1] @ vt[0]) > math.cos(math.radians(45.0)):
        cause = "the points' gravity moved mostly along it, " + (
            "spread the in-plane gravity further (turn the base about z, the plane's normal)"
            if mech.planar
            else f"turn the base about {_turn_for(weak, g0)} as well"
        )
    else:
        cause = "the torques it makes are the estimator's noisier ones: average longer or add poses to narrow it"
    return [
        f"the centre of mass along {_axis_name(weak)} is weakly determined: 1 sigma {worst:.3g} mm against "
        f"{best:.3g} mm along the best-determined direction; {cause}"
    ]


def fit_mass(
    points: list[MassPoint],
    mech: Mechanism,
    make_estimator: Callable[[], Estimator],
    max_evaluations: int = MAX_EVALUATIONS,
) -> MassFit:
    """A's mass and centre of mass from unloaded poses of the base (``MassPoint``), all under one tare.

    ``make_estimator`` makes the fit's own estimator (model ``exact``) for ``mech``, whose mass and
    centre of mass are the fit's start and the ``file_*`` figures (``estimator_for`` makes one like
    the live estimator). The 1 sigma is from the weighted Jacobian J at the solution, (J^T J)^-1,
    scaled by the reduced chi-square when it exceeds 1 (the points scatter more than the
    estimator's declared noise says); when it does not, it is left unscaled (the declared noise is
    not taken to be better than declared). The notes say which. Refused (``MassCalibrationError``):
    fewer than ``MIN_POINTS`` points, points under different tares, poses whose gravity does not
    vary enough (naming the missing turn), an MM3, a fit that does not converge."""
    g0 = _check_points(points, mech)
    span = _check_span(points, mech, g0)
    est = make_estimator()
    if est.model != "exact" or est.mech.name != mech.name or est.mech.n_cables != mech.n_cables:
        raise MassCalibrationError(
            f"the fit's estimator is {est.model!r} for {est.mech.name}: make an 'exact' one for {mech.name}"
        )
    problem = _Problem(est, points, g0)
    u0 = np.array([mech.mass_kg, *np.asarray(mech.com, float)[: mech.dim]]) / problem.scale
    problem.set_weights(u0)
    lower = np.full(len(u0), -np.inf)
    lower[0] = 0.0
    sol = least_squares(
        problem.residuals,
        u0,
        jac=problem.jacobian,
        bounds=(lower, np.inf),
        method="trf",
        x_scale=1.0,
        xtol=1e-12,
        ftol=1e-12,
        gtol=1e-12,
        max_nfev=max_evaluations,
    )
    if sol.status <= 0:
        raise MassCalibrationError(
            f"the fit did not converge in {sol.nfev} evaluations ({sol.message}): check the points were taken "
            "unloaded and the tare at rest"
        )
    mass, com = problem.body(sol.x)
    if not mass > 0:
        raise MassCalibrationError(
            "the points fit no positive mass: check they were taken unloaded, under the tare they name"
        )
    forces, torques, _, _, reasons = problem.wrenches(sol.x)
    invalid = [(i, why) for i, why in enumerate(reasons) if why]
    if invalid:
        i, why = invalid[0]
        raise MassCalibrationError(
            f"point {i} (taken at {points[i].taken_at}) reads invalid under the fitted body: {why}; "
            "leave it out or take it again"
        )
    r = problem.residuals(sol.x)
    J = problem.jacobian(sol.x)
    dof = len(r) - len(sol.x)
    chi2 = float(r @ r / dof) if dof > 0 else math.nan
    JTJ = J.T @ J
    if not np.linalg.cond(JTJ) < 1e12:
        raise MassCalibrationError(
            "the fit did not converge to a determined body: the points' readings do not change with the mass "
            "or the centre of mass; turn the base further between the points"
        )
    cov_u = np.linalg.inv(JTJ)
    notes = []
    if chi2 > 1.0:
        cov_u = cov_u * chi2
        notes.append(
            f"reduced chi-square {chi2:.3g} > 1: the points scatter more than the estimator's noise says; "
            "the 1 sigma is scaled by its square root"
        )
    else:
        notes.append(f"reduced chi-square {chi2:.3g} <= 1: the 1 sigma is the declared noise's, unscaled")
    cov = cov_u * np.outer(problem.scale, problem.scale)
    sigma = np.sqrt(np.diag(cov))
    sigma_com = np.zeros(3)
    sigma_com[: mech.dim] = sigma[1:]
    notes.extend(_weak_notes(cov[1:, 1:], mech, g0, span))
    if span[0][1] < 3 * MIN_SPAN:
        notes.append(
            f"the poses barely determine the centre of mass (gravity's second singular value {span[0][1]:.3g}, "
            f"{MIN_SPAN:g} the least accepted)"
        )
    file_com = np.zeros(3)
    file_com[: mech.dim] = np.asarray(mech.com, float)
    return MassFit(
        mass_kg=mass,
        com_mm=(com / MM).tolist(),
        sigma_mass_kg=float(sigma[0]),
        sigma_com_mm=(sigma_com / MM).tolist(),
        residual_force_n=forces.tolist(),
        residual_torque_nm=torques.tolist(),
        rms_force_n=float(np.sqrt(np.mean(np.sum(forces**2, axis=1)))),
        rms_torque_nm=float(np.sqrt(np.mean(np.sum(torques**2, axis=1)))),
        chi2=chi2,
        poses=len(points),
        notes=notes,
        file_mass_kg=float(mech.mass_kg),
        file_com_mm=(file_com / MM).tolist(),
    )


@dataclass
class MassCalibration:
    """A mass calibration session: unloaded points at poses of the base, all under one tare (its
    offsets kept from the first point), their fit, and when it was applied."""

    id: str
    mechanism: str
    software_version: str
    created_at: str
    kind: str = "mass"
    tare_offsets_m: list[float] | None = None
    points: list[MassPoint] = field(default_factory=list)
    fit: MassFit | None = None
    applied_at: str | None = None

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> MassCalibration:
        return cls(
            d["id"],
            d["mechanism"],
            d["software_version"],
            d["created_at"],
            d.get("kind", "mass"),
            d.get("tare_offsets_m"),
            [MassPoint(**p) for p in d.get("points", [])],
            MassFit(**d["fit"]) if d.get("fit") else None,
            d.get("applied_at"),
        )


def new_mass_calibration(mechanism: str, version: str) -> MassCalibration:
    return MassCalibration("m" + uuid.uuid4().hex[:11], mechanism, version, datetime.now(UTC).isoformat())
