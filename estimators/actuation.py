"""The actuated mode's statics (the paper's Fig. 16): a goal pose of A -> cable lengths, and the
cable tensions that hold A there, each between a minimum (no slack) and a maximum.

Inverse kinematics is eq. 1 read the other way: at a pose (p, S) of A each cable's length is the
distance from its exit on B to its anchor on A, l_i = |b_i - (p + S a_i)|.

Force distribution, as cable-driven parallel robots do it: the balance of A under gravity and an
external force f at P is Q T = -(U_G + U_P) over the mechanism's degrees of freedom, d equations
for n tensions; with more cables than degrees of freedom, n - d tensions are free. Of those that
balance A exactly and stay within [T_min, T_max], the one nearest the middle of the range is taken
(the least squares of T - (T_min + T_max) / 2, SciPy's SLSQP with the balance as equalities and the
range as bounds; where no bound is reached, that is the least-norm step from the middle onto the
balance, in closed form): each cable as far from slack and from its maximum as the others allow. A pose
that no tensions in the range can hold (outside the workspace for these limits, or needing a slack
cable) is refused with the reason, and nothing is to move: first a linear program (HiGHS) says
whether any exist, then the least squares picks one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog, lsq_linear, minimize

from estimators.mechanism import Mechanism
from estimators.statics import Model, cross3, to3

BALANCE_TOL_N = 1e-9  # the distribution's balance, N (and N m over the mechanism's size)


@dataclass(frozen=True)
class Distribution:
    """Tensions (N, one per cable) that hold A at a pose, or why there are none ("" when there are)."""

    tensions: np.ndarray | None
    lengths: np.ndarray  # m, each cable's exit-to-anchor length at the pose
    reason: str = ""

    @property
    def feasible(self) -> bool:
        return self.tensions is not None


def cable_lengths(mech: Mechanism, p: np.ndarray, S: np.ndarray) -> np.ndarray:
    """Each cable's exit-to-anchor length (m) with A at position p (m, B frame) and rotation S."""
    model = Model(mech)
    return np.linalg.norm(model.fixed - (to3(np.asarray(p, float)) + model.mobile @ np.asarray(S, float).T), axis=1)


def pose_for_tip(mech: Mechanism, tip: np.ndarray, S: np.ndarray) -> np.ndarray:
    """A's position that puts P at ``tip`` (m, B frame) with A turned by S."""
    return to3(np.asarray(tip, float)) - np.asarray(S, float) @ to3(mech.point_p)


def distribute(
    mech: Mechanism,
    p: np.ndarray,
    S: np.ndarray,
    t_min: float | np.ndarray,
    t_max: float | np.ndarray,
    force: np.ndarray | None = None,
    gravity: np.ndarray | None = None,
    prefer: np.ndarray | None = None,
    model: Model | None = None,
) -> Distribution:
    """The tensions that hold A at (p, S) under gravity (m/s^2, B frame; the file's if None) and a
    force at P (N, B frame), each within [t_min, t_max] (N, one value or one per cable): those
    nearest ``prefer`` (N, one per cable; the middle of the range if None), as a controller moving
    from one distribution to another asks for. ``model``: the mechanism's, built once by a caller
    that solves many goals (under ``gravity``, which is then not given)."""
    n = mech.n_cables
    lo = np.broadcast_to(np.asarray(t_min, float), (n,)).astype(float)
    hi = np.broadcast_to(np.asarray(t_max, float), (n,)).astype(float)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo >= 0) and np.all(hi > lo)):
        raise ValueError(f"tension limits [{lo.tolist()}, {hi.tolist()}] N: give 0 <= minimum < maximum, finite")
    if model is None:
        model = Model(mech)
        if gravity is not None:
            model.weight = mech.mass_kg * to3(np.asarray(gravity, float))
    elif gravity is not None:
        raise ValueError("distribute: give the gravity in the model, or the gravity without a model")
    p, S = to3(np.asarray(p, float)), np.asarray(S, float)
    Q, lengths = model.cables(p, S)
    f = np.zeros(3) if force is None else to3(np.asarray(force, float))
    load = np.concatenate([f, cross3(S @ model.point_p, f)])
    dofs = list(mech.dofs)
    scale = np.where(np.asarray(dofs) < 3, 1.0, 1.0 / model.size_m)  # moments in N over the size L
    A = Q[dofs] * scale[:, None]
    b = -(model.gravity_wrench(S) + load)[dofs] * scale
    mid = (lo + hi) / 2 if prefer is None else np.asarray(prefer, float)
    # Where no bound is reached, the nearest the middle is the least-norm step from it onto the
    # balance (microseconds, where the programs take milliseconds: a servoed goal at 1 kHz).
    central = mid + np.linalg.lstsq(A, b - A @ mid, rcond=None)[0]
    if np.all((central >= lo) & (central <= hi)) and float(np.max(np.abs(A @ central - b))) <= BALANCE_TOL_N:
        return Distribution(central, lengths)
    bounds = list(zip(lo.tolist(), hi.tolist(), strict=True))
    found = linprog(np.zeros(n), A_eq=A, b_eq=b, bounds=bounds, method="highs")
    if found.status != 0:
        nearest = lsq_linear(A, b, bounds=(lo, hi))
        left = float(np.max(np.abs(A @ nearest.x - b)))
        return Distribution(
            None,
            lengths,
            f"no tensions within [{lo.min():g}, {hi.max():g}] N hold A at this pose (the nearest leave {left:.3g} N "
            "unbalanced): the goal is outside the workspace for these limits",
        )
    best = minimize(
        lambda t: float(np.sum((t - mid) ** 2)),
        np.clip(found.x, lo, hi),
        jac=lambda t: 2 * (t - mid),
        method="SLSQP",
        bounds=bounds,
        constraints=[{"type": "eq", "fun": lambda t: A @ t - b, "jac": lambda t: A}],
        options={"ftol": 1e-15, "maxiter": 200},
    )
    tensions = np.clip(best.x, lo, hi)
    if not best.success or float(np.max(np.abs(A @ tensions - b))) > BALANCE_TOL_N:
        tensions = np.clip(found.x, lo, hi)  # the linear program's: feasible, if not the most central
    return Distribution(tensions, lengths)


def motor_angles(
    mech: Mechanism, lengths: np.ndarray, tensions: np.ndarray, model: Model | None = None
) -> tuple[np.ndarray | None, str]:
    """The motors' angles (rad) that give each cable its ``lengths`` (exit to anchor, m) at its
    ``tensions`` (N), and "" ; or None and why not (a motor beyond its travel or its torque).

    A motor turned by theta pays out r theta / G of cable (drum radius r, gear ratio G), so the
    spring in series sees the cable's length less that: T = preload + k_eq (l - l_nominal - r theta / G)
    (the mechanism file's law, the motor at 0 giving the sensing bench). Hence
    theta = G (l - l_nominal - (T - preload) / k_eq) / r; the motor's torque is T r / G."""
    if mech.motors is None:
        raise ValueError(f"{mech.name} has no motors: give each [[cable]] a [cable.motor] table")
    r = np.array([m.pulley_radius_m for m in mech.motors])
    gear = np.array([m.gear_ratio for m in mech.motors])
    tensions = np.asarray(tensions, float)
    model = model or Model(mech)
    theta = gear * (np.asarray(lengths, float) - model.l_nominal - (tensions - model.preload) / model.k_eq) / r
    for name, m, angle, torque in zip(mech.cable_names, mech.motors, theta, tensions * r / gear, strict=True):
        if not m.angle_min_rad <= angle <= m.angle_max_rad:
            return None, (
                f"cable {name}'s motor would turn to {angle:.4g} rad, beyond its travel "
                f"[{m.angle_min_rad:g}, {m.angle_max_rad:g}] rad"
            )
        if torque > m.torque_max_nm:
            return None, f"cable {name}'s motor would hold {torque:.3g} N m, beyond its {m.torque_max_nm:g} N m"
    return theta, ""
