"""Spring elongations (relative to the tare) -> wrench at P, pose of A and motion of P.

Two wrench models, both always at hand:
- ``paper``: eq. 5, U_P = -Q_0 dT, with Q taken once at the tare pose (linear);
- ``exact``: U_P = -Q(pose_1) T_1 - U_G(pose_1), T_1 = T_0 + dT, at the pose found by forward
  kinematics.
The tensions follow from the sensors alone: a spring sensor reads dT / k_spring, so
dT = k_spring * elongation, and the cable lengthens by dT / k_eq (spring and cable in series).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from estimators.kinematics import forward_kinematics
from estimators.mechanism import Mechanism
from estimators.statics import Statics, solve_unloaded_balance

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


@dataclass
class BatchEstimate:
    """Many readings at once: arrays with one row per sample."""

    force: np.ndarray
    torque: np.ndarray
    position: np.ndarray
    displacement: np.ndarray
    orientation: np.ndarray
    tensions: np.ndarray
    residual_m: np.ndarray
    iterations: np.ndarray
    valid: np.ndarray
    slack: np.ndarray = field(repr=False)


class Estimator:
    """The estimator of one mechanism; ``update`` warm-starts from the previous sample."""

    def __init__(self, mech: Mechanism, model: WrenchModel = "exact") -> None:
        if model not in WRENCH_MODELS:
            raise ValueError(f"model must be one of {WRENCH_MODELS}, got {model!r}")
        self.mech, self.model = mech, model
        self.st = Statics(mech)
        self.p0, self.S0 = solve_unloaded_balance(self.st)
        cs0 = self.st.cables(self.p0, self.S0)
        self.l0 = cs0.length
        self.T0 = self.st.tensions(cs0.length)
        self.Q0 = self.st.structure(cs0)
        self.tip0 = self.st.tip(self.p0, self.S0)
        self._p, self._S = self.p0.copy(), self.S0.copy()

    def reset(self) -> None:
        """Forget the warm start (after a gap in the stream)."""
        self._p, self._S = self.p0.copy(), self.S0.copy()

    def _wrench(self, sol, T1: np.ndarray, dT: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        st, geo = self.st, self.st.geo
        if self.model == "paper":
            U = -np.einsum("ij,...j->...i", self.Q0, dT)
            S = np.broadcast_to(self.S0, sol.S.shape)
        else:
            U = -np.einsum("...ij,...j->...i", sol.Q, T1) - st.gravity_wrench(sol.S)
            S = sol.S
        d = geo.dim
        force, moment_g = U[..., :d], U[..., d:]
        moment_p = st.moment_about_p(S, force, moment_g)
        return geo.lift(force), geo.lift_moment(moment_p)

    def update(self, elongation: np.ndarray) -> Estimate:
        """One sample: elongations (n,) in m relative to the tare."""
        elongation = np.asarray(elongation, dtype=float)
        dT = self.mech.k_spring * elongation
        T1 = self.T0 + dT
        slack = T1 <= 0.0
        sol = forward_kinematics(self.st, self.l0 + dT / self.st.k_eq, self._p, self._S)
        force, torque = self._wrench(sol, T1, dT)
        reason = ""
        if slack.any():
            reason = "slack cable: " + ", ".join(np.array(self.mech.cable_names)[slack])
        elif not sol.converged:
            reason = f"forward kinematics did not converge in {int(sol.iterations)} iterations"
        valid = not reason
        if valid:
            self._p, self._S = sol.p, sol.S
        else:
            self.reset()
        geo = self.st.geo
        tip = self.st.tip(sol.p, sol.S)
        return Estimate(
            force=force, torque=torque, position=geo.lift(tip), displacement=geo.lift(tip - self.tip0),
            orientation=geo.quaternion(sol.S), tensions=T1, elongations=elongation,
            residual_m=float(sol.residual_m), iterations=int(sol.iterations), valid=valid, reason=reason,
        )

    def estimate_batch(self, elongation: np.ndarray, chunk: int = 16384) -> BatchEstimate:
        """Rows of elongations (N, n) in m relative to the tare, vectorised over rows."""
        elongation = np.asarray(elongation, dtype=float)
        parts = [self._batch(elongation[i : i + chunk]) for i in range(0, len(elongation), chunk)]
        if not parts:
            parts = [self._batch(np.zeros((0, self.mech.n_cables)))]
        return BatchEstimate(**{k: np.concatenate([getattr(b, k) for b in parts]) for k in BatchEstimate.__dataclass_fields__})

    def _batch(self, elongation: np.ndarray) -> BatchEstimate:
        dT = self.mech.k_spring * elongation
        T1 = self.T0 + dT
        slack = np.any(T1 <= 0.0, -1)
        sol = forward_kinematics(self.st, self.l0 + dT / self.st.k_eq, self.p0, self.S0)
        force, torque = self._wrench(sol, T1, dT)
        geo = self.st.geo
        tip = self.st.tip(sol.p, sol.S)
        return BatchEstimate(
            force=force, torque=torque, position=geo.lift(tip), displacement=geo.lift(tip - self.tip0),
            orientation=geo.quaternion(sol.S), tensions=T1, residual_m=sol.residual_m,
            iterations=sol.iterations, valid=sol.converged & ~slack, slack=slack,
        )
