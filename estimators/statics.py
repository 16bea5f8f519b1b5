"""The balance of part A, eq. 1-3, evaluated at a pose; batched over leading axes.

Moments are taken about A's origin G at its current position, so the lower rows of Q are
``(S p_Ai) x r_i`` exactly as printed in eq. 2; at the nominal pose G is B's origin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from estimators.geometry import geometry_for
from estimators.mechanism import Mechanism


@dataclass
class CableState:
    """Cable vectors at a pose: lengths (..., n), units r (..., n, d) and lever arms S p_A (..., n, d)."""

    length: np.ndarray
    unit: np.ndarray
    arm: np.ndarray


class Statics:
    """Q, cable lengths, tensions and the gravity wrench of one mechanism."""

    def __init__(self, mech: Mechanism) -> None:
        self.mech = mech
        self.geo = geometry_for(mech.planar)
        self.k_eq = mech.k_eq
        self.l_nominal = mech.l_nominal
        self.weight = mech.mass_kg * mech.gravity

    def cables(self, p: np.ndarray, S: np.ndarray) -> CableState:
        """eq. 1: C_i = p_Bi - p_G - S p_Ai."""
        arm = np.einsum("...ij,nj->...ni", S, self.mech.mobile)
        C = self.mech.fixed - p[..., None, :] - arm
        length = np.linalg.norm(C, axis=-1)
        return CableState(length, C / length[..., None], arm)

    def structure(self, cs: CableState) -> np.ndarray:
        """eq. 2: Q = [r_i ; (S p_Ai) x r_i], shape (..., dof, n)."""
        return np.concatenate([cs.unit, self.geo.cross(cs.arm, cs.unit)], -1).swapaxes(-1, -2)

    def tensions(self, length: np.ndarray) -> np.ndarray:
        """preload + k_eq (l - l_nominal), never below zero."""
        return np.maximum(self.mech.preload + self.k_eq * (length - self.l_nominal), 0.0)

    def gravity_wrench(self, S: np.ndarray) -> np.ndarray:
        """U_G = [m g ; (S p_com) x m g] about G."""
        arm = np.einsum("...ij,j->...i", S, self.mech.com)
        w = np.broadcast_to(self.weight, arm.shape)
        return np.concatenate([w, self.geo.cross(arm, w)], -1)

    def load_wrench(self, S: np.ndarray, force: np.ndarray, moment: np.ndarray) -> np.ndarray:
        """U_P = [F ; (S p_P) x F + M_P] about G, for a force at P and a moment (dof - d components)."""
        arm = np.einsum("...ij,j->...i", S, self.mech.point_p)
        return np.concatenate([force, self.geo.cross(arm, force) + moment], -1)

    def tip(self, p: np.ndarray, S: np.ndarray) -> np.ndarray:
        """Position of P in B's frame."""
        return p + np.einsum("...ij,j->...i", S, self.mech.point_p)

    def moment_about_p(self, S: np.ndarray, force: np.ndarray, moment_g: np.ndarray) -> np.ndarray:
        arm = np.einsum("...ij,j->...i", S, self.mech.point_p)
        return moment_g - self.geo.cross(arm, force)


def pose_from_vector(geo, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return x[: geo.dim], geo.exp(x[geo.dim :])


def solve_unloaded_balance(st: Statics) -> tuple[np.ndarray, np.ndarray]:
    """The starting balance under gravity with no external load (the model's tare), as (p, S)."""
    geo = st.geo

    def residual(x):
        p, S = pose_from_vector(geo, x)
        cs = st.cables(p, S)
        return st.structure(cs) @ st.tensions(cs.length) + st.gravity_wrench(S)

    sol = least_squares(residual, np.zeros(geo.dof), xtol=1e-15, ftol=1e-15, gtol=1e-15, method="lm")
    worst = float(np.max(np.abs(sol.fun)))
    if worst > 1e-9:
        raise ValueError(f"{st.mech.source}: no balance under gravity found (residual {worst:.3g} N)")
    return pose_from_vector(geo, sol.x)
