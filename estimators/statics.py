"""A mechanism as the kernels see it (3-D arrays in SI), and its starting balance under gravity."""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from estimators import kernels
from estimators.mechanism import Mechanism


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b of two 3-vectors (the compiled kernel's: np.cross costs tens of microseconds in its axis handling)."""
    out = np.empty(3)
    kernels.cross(np.asarray(a, float), np.asarray(b, float), out)
    return out


def to3(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return np.concatenate([v, np.zeros((*v.shape[:-1], 3 - v.shape[-1]))], -1)


class Model:
    """Geometry padded to 3-D, stiffness and preload; the physics of the mechanism file's docstring."""

    def __init__(self, mech: Mechanism) -> None:
        self.mech = mech
        self.fixed, self.mobile = to3(mech.fixed), to3(mech.mobile)
        self.com, self.point_p = to3(mech.com), to3(mech.point_p)
        self.weight = mech.mass_kg * to3(mech.gravity)
        self.k_spring, self.k_eq, self.preload = mech.k_spring, mech.k_eq, mech.preload
        self.l_nominal = mech.l_nominal
        self.dofs = np.array(mech.dofs)
        self.size_m = mech.size_m

    def pose(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A pose from its coordinates over the mechanism's degrees of freedom, from the nominal."""
        twist = np.zeros(6)
        twist[self.dofs] = x
        return twist[:3].copy(), kernels.rotate_by(twist[3:].copy(), np.eye(3))

    def cables(self, p: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Q (6, n) and the cable lengths (n,) at a pose (eq. 1-2)."""
        n = len(self.fixed)
        Q, length = np.empty((6, n)), np.empty(n)
        kernels.cables(self.fixed, self.mobile, np.asarray(p, float), np.asarray(S, float), Q, length)
        return Q, length

    def tensions(self, length: np.ndarray) -> np.ndarray:
        """preload + k_eq (l - l_nominal), never below zero."""
        return np.maximum(self.preload + self.k_eq * (length - self.l_nominal), 0.0)

    def gravity_wrench(self, S: np.ndarray) -> np.ndarray:
        """U_G = [m g ; (S p_com) x m g], about A's origin G."""
        return np.concatenate([self.weight, cross3(S @ self.com, self.weight)])

    def tip(self, p: np.ndarray, S: np.ndarray) -> np.ndarray:
        return p + S @ self.point_p


def solve_unloaded_balance(model: Model) -> tuple[np.ndarray, np.ndarray]:
    """The starting balance under gravity with no external load (the model's tare), as (p, S)."""
    return solve_balance(model, np.zeros(3))


def solve_balance(model: Model, force: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The balance under gravity and a force at P (N, B frame), as (p, S): eq. 3 solved for the pose."""
    force = to3(force)

    def residual(x: np.ndarray) -> np.ndarray:
        p, S = model.pose(x)
        Q, length = model.cables(p, S)
        load = np.concatenate([force, np.cross(S @ model.point_p, force)])
        return (Q @ model.tensions(length) + model.gravity_wrench(S) + load)[model.dofs]

    sol = least_squares(residual, np.zeros(len(model.dofs)), xtol=1e-15, ftol=1e-15, gtol=1e-15, method="lm")
    worst = float(np.max(np.abs(sol.fun)))
    if worst > 1e-9:
        raise ValueError(f"{model.mech.source}: no balance found under {force} N (residual {worst:.3g} N)")
    return model.pose(sol.x)
