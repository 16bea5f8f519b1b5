"""Spring elongations (relative to the tare) -> wrench at P, pose of A and motion of P.

Two wrench models, both always at hand:
- ``paper``: eq. 5, U_P = -Q_0 dT, with Q taken once at the tare pose (linear);
- ``exact``: U_P = -Q(pose_1) T_1 - U_G(pose_1), T_1 = T_0 + dT, at the pose found by forward
  kinematics.
The tensions follow from the sensors alone: a spring sensor reads dT / k_spring, so
dT = k_spring * elongation, and the cable lengthens by dT / k_eq (spring and cable in series).
The paper's model of an MM1 mechanism is its closed form, eq. 20-22 (``mm1``), for the force; its
torque stays eq. 5's. With the paper's model, a mechanism's amplification values scale the results:
CF = VF x F and CD = VD x displacement (Fig. 15). MM3 is read from the moment balance about its
joint (``mm3``).
Every estimate carries a 1-sigma per axis from the sensors' noise (``kernels.wrench_sigma``).
The same declared noise (per channel: noise and resolution) calibrates validity (``validity``):
an estimate is valid only when forward kinematics converged with every cable taut, the cable
lengths agree within that noise (per sample and over sliding windows), Q is well conditioned, and
the model's last step (MM1's closed form, MM3's lever) is well conditioned.
The arithmetic is in ``kernels``; this module holds the state and the shapes.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from estimators import kernels as K
from estimators.mechanism import Mechanism, validate_tare
from estimators.mm1 import MM1ClosedForm
from estimators.mm3 import mm3_from_moment, mm3_reason
from estimators.statics import Model, to3
from estimators.validity import DEFAULT_VALIDITY, ConsistencyTest, ValidityConfig, redundancy_note

WrenchModel = Literal["exact", "paper"]
WRENCH_MODELS: tuple[str, ...] = ("exact", "paper")


@dataclass
class Estimate:
    """One reading in SI: N, N m about P, m, quaternion xyzw (A in B)."""

    force: np.ndarray
    torque: np.ndarray
    position: np.ndarray
    displacement: np.ndarray
    orientation: np.ndarray
    tensions: np.ndarray
    elongations: np.ndarray
    residual_m: float
    iterations: int
    valid: bool
    reason: str = ""
    sigma_force: np.ndarray | None = None
    sigma_torque: np.ndarray | None = None
    lengths: np.ndarray | None = None  # cable lengths, anchor to exit, m
    chi2: float = float("nan")  # of the cable-length residual against the declared noise


@dataclass
class BatchEstimate:
    """Many readings at once: one row per sample."""

    force: np.ndarray
    torque: np.ndarray
    position: np.ndarray
    displacement: np.ndarray
    orientation: np.ndarray
    tensions: np.ndarray
    residual_m: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    slack: np.ndarray
    sigma_force: np.ndarray
    sigma_torque: np.ndarray
    consistent: np.ndarray
    chi2: np.ndarray
    reason: list[str]

    @property
    def valid(self) -> np.ndarray:
        return self.converged & ~self.slack & self.consistent


def per_cable(value: float | np.ndarray, name: str, mech: Mechanism) -> np.ndarray:
    """A figure given once or once per cable, as one value per cable."""
    v = np.asarray(value, float)
    if v.ndim and v.shape != (mech.n_cables,):
        raise ValueError(f"{name} has {v.size} values for {mech.n_cables} cables: give one, or one per cable")
    return np.broadcast_to(v, (mech.n_cables,)).copy()


# The kernels' leading arguments: fixed, mobile, vectors, springs, Q0, S0, dofs, paper.
KernelArgs = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]
GRAVITY_ROW = 2  # the row of the kernels' ``vectors`` that holds A's weight now (m g, N)


@dataclass(frozen=True)
class Reference:
    """What elongations are measured from: A's unloaded balance under ``gravity`` (m/s^2, B frame)
    with the body the estimator assumes (``mass_kg``, ``com`` in m, A frame). A tare taken at one
    orientation of the base is its reference; at another, the exact model carries the difference
    between the two unloaded balances (``Estimator.set_gravity``). Built off the loop (a solve, a few
    ms), swapped in whole at a sample boundary (``Estimator.use``)."""

    gravity: np.ndarray  # 3, m/s^2, B frame
    mass_kg: float
    com: np.ndarray  # 3, m, A frame
    weight: np.ndarray  # 3, N: A's weight under ``gravity`` (the paper's model holds it constant)
    p0: np.ndarray
    S0: np.ndarray
    Q0: np.ndarray
    l0: np.ndarray
    T0: np.ndarray
    tip0: np.ndarray
    vectors: np.ndarray  # the kernels' rows: com, point_p, m g now, tip0, p0, (L, 0, 0)
    args: KernelArgs
    closed_form: MM1ClosedForm | None

    def as_dict(self) -> dict[str, Any]:
        """What makes it again (``Estimator.reference``), JSON-safe: gravity, mass_kg, com_m."""
        return {"gravity": self.gravity.tolist(), "mass_kg": self.mass_kg, "com_m": self.com.tolist()}


class Estimator:
    """The estimator of one mechanism; ``update`` warm-starts from the previous valid sample.

    Gravity: ``set_gravity`` gives the current gravity in B (the base turned with an arm); the
    tare's balance is ``ref`` (``reference`` makes one for another gravity or body, ``use`` swaps it).
    """

    def __init__(
        self,
        mech: Mechanism,
        model: WrenchModel = "exact",
        sensor_noise_m: float | np.ndarray = 1e-6,
        resolution_m: float | np.ndarray = 1e-7,
        validity: ValidityConfig = DEFAULT_VALIDITY,
        stiffness_uncertainty: float | np.ndarray = 0.0,
    ) -> None:
        if model not in WRENCH_MODELS:
            raise ValueError(f"model must be one of {WRENCH_MODELS}, got {model!r}")
        self.mech, self.model = mech, model
        self.m = Model(mech)
        if mech.n_cables > K.MAX_CABLES:
            raise ValueError(f"{mech.name}: {mech.n_cables} cables, the estimator handles at most {K.MAX_CABLES}")
        # Quantisation adds the variance of a uniform error over one count.
        sensor = per_cable(sensor_noise_m, "sensor_noise_m", mech)
        resolution = per_cable(resolution_m, "resolution_m", mech)
        self.noise_m = np.sqrt(sensor**2 + resolution**2 / 12.0)
        self.stiffness_uncertainty = per_cable(stiffness_uncertainty, "stiffness_uncertainty", mech)
        self.validity = validity
        self.redundancy = mech.n_cables - mech.dof
        self.redundancy_note = redundancy_note(self.redundancy)
        self.consistency = ConsistencyTest(self.redundancy, mech.cable_names, validity)
        self._names = np.array(mech.cable_names)
        self.ref = self.reference(mech.gravity)  # refuses a geometry that is singular at its tare
        self._gravity = self.ref.gravity.copy()
        self._args = self.ref.args
        self._vectors = self.ref.vectors
        self._closed_form = self.ref.closed_form
        # Cable paid out by each motor since the reference (m; the actuated mode): see set_winding.
        self._winding = np.zeros(mech.n_cables)
        self._winding_sigma: np.ndarray | None = None  # m, the winding's uncertainty beyond the declared noise
        self._p, self._S = self.p0.copy(), self.S0.copy()
        self._row = np.empty(K.ROW)
        self._all_ok = np.ones(1, dtype=bool)
        self._all_ok.flags.writeable = False  # shared by every one-row _finish
        self.update(np.zeros(mech.n_cables))  # compiles the kernel now (or loads it from the cache)
        self.consistency.reset()

    # The reference's balance, as the rest of the service reads it.
    @property
    def p0(self) -> np.ndarray:
        return self.ref.p0

    @property
    def S0(self) -> np.ndarray:
        return self.ref.S0

    @property
    def Q0(self) -> np.ndarray:
        return self.ref.Q0

    @property
    def l0(self) -> np.ndarray:
        return self.ref.l0

    @property
    def T0(self) -> np.ndarray:
        return self.ref.T0

    @property
    def tip0(self) -> np.ndarray:
        return self.ref.tip0

    @property
    def gravity(self) -> np.ndarray:
        """The gravity the next sample is estimated under, m/s^2, B frame (3)."""
        return self._gravity.copy()

    def reference(
        self, gravity: np.ndarray, mass_kg: float | None = None, com_m: np.ndarray | None = None
    ) -> Reference:
        """The unloaded balance under ``gravity`` (m/s^2, B frame; a planar mechanism takes its
        in-plane part: the plane's guide carries the rest), with A's mass and centre of mass (m, A
        frame) if given, else the mechanism file's. A MechanismError when the geometry is singular
        there; a ValueError when there is no balance."""
        mech = self.mech
        g = np.asarray(gravity, dtype=float).reshape(-1)
        if g.shape != (3,) and g.shape != (mech.dim,):
            raise ValueError(f"gravity has {g.size} components: give 3 (x, y, z), m/s^2, B frame")
        g = to3(g)
        if mech.planar:
            g[2] = 0.0
        com = to3(mech.com) if com_m is None else to3(np.asarray(com_m, float).reshape(-1))
        if mech.planar:
            com[2] = 0.0
        mass = mech.mass_kg if mass_kg is None else float(mass_kg)
        body = dataclasses.replace(mech, gravity=g[: mech.dim], mass_kg=mass, com=com[: mech.dim])
        model = Model(body)
        p0, S0 = validate_tare(body)
        Q0, l0 = model.cables(p0, S0)
        T0 = model.tensions(l0)
        tip0 = model.tip(p0, S0)
        size = float(np.sqrt(np.mean(np.sum(model.mobile**2, axis=1)))) or 1.0
        vectors = np.stack([model.com, model.point_p, model.weight, tip0, p0, [size, 0.0, 0.0]])
        springs = np.stack([mech.k_spring, model.k_eq, T0, l0, self.noise_m, self.stiffness_uncertainty])
        args = (model.fixed, model.mobile, vectors, springs, Q0, S0, model.dofs, self.model == "paper")
        closed = MM1ClosedForm(body, l0, (p0, S0)) if mech.model == "MM1" and self.model == "paper" else None
        return Reference(g, mass, com, model.weight, p0, S0, Q0, l0, T0, tip0, vectors, args, closed)

    def use(self, ref: Reference) -> None:
        """Estimate from ``ref`` on (on the loop's thread, between two samples); the gravity now stays."""
        self.ref, self._args, self._vectors, self._closed_form = ref, ref.args, ref.vectors, ref.closed_form
        self.set_gravity(self._gravity)
        self.set_winding(self._winding, self._winding_sigma)
        self.reset()
        self.consistency.reset()

    def set_gravity(self, gravity: np.ndarray) -> None:
        """The gravity the next samples are estimated under (m/s^2, B frame, 3): three numbers written."""
        g = self._gravity
        g[:] = gravity
        if self.mech.planar:
            g[2] = 0.0
        np.multiply(g, self.ref.mass_kg, out=self._vectors[GRAVITY_ROW])

    def set_winding(self, winding_m: np.ndarray, sigma_m: np.ndarray | None = None) -> None:
        """The cable each motor has paid out since the reference (m, one per cable; the actuated
        mode, where a cable's length is its motor's winding plus its spring's stretch): the next
        samples' lengths are l_0 + winding + dT / k_eq. The reference is the balance with every
        motor at its zero; n numbers written. ``sigma_m``: how well the winding is known now beyond
        what the declared noise has (m, 1 sigma; drives read between their samples), added to each
        cable length's uncertainty for the next samples (the chi-square, the validity, sigma_force)."""
        w = self._winding
        w[:] = winding_m
        springs = self._args[3]
        np.add(self.ref.l0, w, out=springs[3])
        if sigma_m is not None or self._winding_sigma is not None:
            self._winding_sigma = None if sigma_m is None else np.asarray(sigma_m, dtype=float).copy()
            if sigma_m is None:
                springs[4] = self.noise_m
            else:  # the kernel scales the noise by k_spring / k_eq into length: the winding's is length already
                springs[4] = np.sqrt(self.noise_m**2 + (self._winding_sigma * springs[1] / springs[0]) ** 2)

    def reset(self) -> None:
        """Forget the warm start (after a gap in the stream)."""
        self._p[:], self._S[:] = self.p0, self.S0

    def update(self, elongation: np.ndarray, usable: bool = True) -> Estimate:
        """One sample: elongations (n,) in m relative to the tare. A sample the device marked
        unusable (saturated, faulty, a channel missing) is estimated for display only: it moves
        neither the warm start nor the validity windows."""
        elongation = np.ascontiguousarray(elongation, dtype=float)
        row = self._row
        tensions = self.T0 + self.mech.k_spring * elongation
        if not usable:
            p, S = self._p.copy(), self._S.copy()
            K.estimate_one(*self._args, elongation, p, S, row)
            out, _ = self._finish(row[None, :], elongation[None, :])
            return self._estimate(out, row, elongation, tensions, "the device marked the sample unusable")
        fk_ok = K.estimate_one(*self._args, elongation, self._p, self._S, row)
        inconsistent = self.consistency.check(row[K.CHI2], row[K.W_TEST][: self.mech.n_cables])
        if fk_ok and inconsistent:
            self.reset()  # a sensor that disagrees must not steer the next sample's start
        out, model_ok = self._finish(row[None, :], elongation[None, :])
        reason = (
            self._reason(out[0], tensions, elongation, inconsistent, model_ok[0])
            or self._turned(out[0])
            or self._moved()
        )
        return self._estimate(out, row, elongation, tensions, reason)

    def _turned(self, row: np.ndarray) -> str:
        """The paper's model (eq. 5) has no gravity term: it holds A's weight where it was at the
        tare. Once the base has turned so far that the weight's change would show above the
        reading's noise (3 of its sigma), its reading cannot be stood behind; "" until then."""
        if self.model != "paper":
            return ""
        change = float(np.linalg.norm(self._vectors[GRAVITY_ROW] - self.ref.weight))
        allowed = 3.0 * float(np.linalg.norm(row[K.SIGMA_FORCE]))
        if not change > allowed:
            return ""
        g0, g1 = self.ref.gravity, self._gravity
        angle = np.degrees(np.arccos(np.clip(g0 @ g1 / (np.linalg.norm(g0) * np.linalg.norm(g1) or 1.0), -1, 1)))
        return (
            f"the base has turned {angle:.1f} deg since the tare: the paper's model (eq. 5) holds A's weight "
            f"constant, and its change ({change:.3g} N) exceeds 3 sigma; tare again here or use the exact model"
        )

    def _moved(self) -> str:
        """The paper's model (eq. 5) is linear about the reference's pose: once the motors have moved
        A (more cable paid out or wound in than one sensor's noise), its reading cannot be stood
        behind; "" until then, and always for the exact model."""
        if self.model != "paper":
            return ""
        moved = float(np.max(np.abs(self._winding)))
        if not moved > float(np.min(self.noise_m)):
            return ""
        return (
            f"the motors have moved the cables {moved * 1e3:.3g} mm since the reference: the paper's model (eq. 5) "
            "is linear about the reference's pose; use the exact model in the actuated mode"
        )

    def _reason(
        self, row: np.ndarray, tensions: np.ndarray, elongation: np.ndarray, inconsistent: str, model_ok: bool
    ) -> str:
        """Why one row is invalid: the first check it fails, in the data path's order; "" when valid."""
        if row[K.SLACK]:
            return "slack cable: " + ", ".join(self._names[tensions <= 0.0])
        if not row[K.CONVERGED]:
            return f"forward kinematics did not converge in {int(row[K.ITERATIONS])} iterations"
        if inconsistent:
            return inconsistent
        if not row[K.COND] <= self.validity.max_condition:
            return self._condition_reason(row[K.COND])
        return "" if model_ok else self._model_reason(row, elongation)

    def _estimate(
        self, out: np.ndarray, row: np.ndarray, elongation: np.ndarray, tensions: np.ndarray, reason: str
    ) -> Estimate:
        """One sample's Estimate, valid exactly when there is no reason against it."""
        return Estimate(
            force=out[0, K.FORCE],
            torque=out[0, K.TORQUE],
            position=out[0, K.POSITION],
            displacement=out[0, K.DISPLACEMENT],
            orientation=out[0, K.QUAT],
            tensions=tensions,
            elongations=elongation,
            residual_m=float(row[K.RESIDUAL]),
            iterations=int(row[K.ITERATIONS]),
            valid=not reason,
            reason=reason,
            sigma_force=out[0, K.SIGMA_FORCE],
            sigma_torque=out[0, K.SIGMA_TORQUE],
            lengths=self.l0 + self._winding + (tensions - self.T0) / self.m.k_eq,
            chi2=float(row[K.CHI2]),
        )

    def _condition_reason(self, cond: float) -> str:
        return (
            f"structure matrix ill-conditioned at this pose: cond(Q) {cond:.3g} above "
            f"{self.validity.max_condition:g}, the wrench would amplify the sensors' noise beyond use"
        )

    def _finish(self, rows: np.ndarray, elongation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The model-specific last step on kernel rows (a copy): MM1's closed form, MM3's moment
        balance, VF and VD; with the rows where that step is well conditioned."""
        out = rows.copy()
        mech = self.mech
        if self._closed_form is None and mech.model != "MM3" and self.model != "paper":
            return out, self._all_ok if len(out) == 1 else np.ones(len(out), dtype=bool)  # nothing to do
        ok = np.ones(len(out), dtype=bool)
        if self._closed_form is not None:
            out[:, K.FORCE], ok = self._closed_form.force(elongation)
        if mech.model == "MM3":
            ok = ok & mm3_from_moment(out, mech.load_direction, mech.min_arm_m)
        if self.model == "paper":
            if self.mech.vf is not None:
                out[:, K.FORCE] *= self.mech.vf
                out[:, K.TORQUE] *= self.mech.vf
                out[:, K.SIGMA_FORCE] *= self.mech.vf
                out[:, K.SIGMA_TORQUE] *= self.mech.vf
            if self.mech.vd is not None:
                out[:, K.DISPLACEMENT] *= self.mech.vd
        return out, ok

    def _model_reason(self, row: np.ndarray, elongation: np.ndarray) -> str:
        """Why the model's last step refused one row (``_finish``'s output row and its elongations)."""
        if self._closed_form is not None and not self._closed_form.force(elongation[None, :])[1][0]:
            return self._closed_form.reason(elongation[None, :])
        return mm3_reason(row, self.mech.load_direction, self.mech.min_arm_m)

    def estimate_batch(self, elongation: np.ndarray, chunk: int = 4096) -> BatchEstimate:
        """Rows of elongations (N, n) in m relative to the tare, in parallel chunks of rows; each row's
        reason is ``update``'s (``_reason``), worked out once per distinct reason where it depends
        only on the slack cables or the iteration count."""
        n = self.mech.n_cables
        elongation = np.ascontiguousarray(elongation, dtype=float).reshape(-1, n)
        limit = self.validity.max_condition
        out = np.empty((K.ROW, len(elongation))).T  # column-major: each field's columns contiguous
        K.estimate_rows(*self._args, elongation, chunk, out, float(limit))
        if self._closed_form is not None or self.mech.model == "MM3" or self.model == "paper":
            out, model_ok = self._finish(out, elongation)
        else:  # nothing to finish: no copy of the rows
            model_ok = np.ones(len(out), dtype=bool)
        reasons = ConsistencyTest(self.redundancy, self.mech.cable_names, self.validity).check_rows(
            out[:, K.CHI2], out[:, K.W_TEST][:, :n]
        )
        converged, slack = out[:, K.CONVERGED] > 0, out[:, K.SLACK] > 0
        tensions = self.T0 + self.mech.k_spring * elongation
        # Slack rows: the reason names the slack cables; rows that did not converge: the iterations.
        slack_rows = np.flatnonzero(slack)
        lost_rows = np.flatnonzero(~converged & ~slack)
        for rows, keys in (
            (slack_rows, (tensions[slack_rows] <= 0.0) @ (1 << np.arange(n, dtype=np.int64))),
            (lost_rows, out[lost_rows, K.ITERATIONS]),
        ):
            _, first, group = np.unique(keys, return_index=True, return_inverse=True)
            said = [self._reason(out[i], tensions[i], elongation[i], reasons[i], model_ok[i]) for i in rows[first]]
            for i, g in zip(rows.tolist(), group.ravel().tolist(), strict=True):
                reasons[i] = said[g]
        # The rest (ill-conditioned, or the model's last step refused) one by one: they are rare.
        other = converged & ~slack & (~(out[:, K.COND] <= limit) | ~model_ok)
        for i in np.flatnonzero(other).tolist():
            reasons[i] = self._reason(out[i], tensions[i], elongation[i], reasons[i], model_ok[i])
        if self.model == "paper" and np.any(self._vectors[GRAVITY_ROW] != self.ref.weight):
            for i in range(len(reasons)):
                reasons[i] = reasons[i] or self._turned(out[i])
        consistent = np.fromiter(map(len, reasons), np.int64, len(reasons)) == 0
        return BatchEstimate(
            force=out[:, K.FORCE],
            torque=out[:, K.TORQUE],
            position=out[:, K.POSITION],
            displacement=out[:, K.DISPLACEMENT],
            orientation=out[:, K.QUAT],
            tensions=tensions,
            residual_m=out[:, K.RESIDUAL],
            iterations=out[:, K.ITERATIONS].astype(np.int64),
            converged=converged,
            slack=slack,
            sigma_force=out[:, K.SIGMA_FORCE],
            sigma_torque=out[:, K.SIGMA_TORQUE],
            consistent=consistent,
            chi2=out[:, K.CHI2],
            reason=reasons,
        )
