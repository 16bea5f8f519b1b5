"""MM3 ([12]): one degree of freedom about a revolute joint at O, read from the moment balance.

O is A's and B's origin. The joint's reaction passes through O, so the balance about O is
    sum_i (S p_Ai) x T_i r_i + (S p_com) x m g + (S p_P) x F = 0      (z components)
which is the moment row of eq. 3, U_P[5] = -(Q T)[5] - U_G[5], with U_P[5] = (S p_P x F)_z. The two
cables observe that moment and nothing else: of F only the component perpendicular to OP is
determined,
    F = U_P[5] (z x S p_P) / |S p_P|^2,
and the rest goes into the joint; unless the bench fixes the load's direction d (weights over a
pulley), in which case F = U_P[5] / (S p_P x d)_z d. The torque about P is taken as zero: a tip
load, not a couple.

Conditioning. The last step divides the moment by a lever arm, |S p_P| or (S p_P x d)_z: with P at O,
or d along OP, there is no moment to read and the quotient is NaN, or, an arm of a micrometre away,
tens of kilonewtons with a sigma that looks small beside them. A row is refused (``ok`` False, NaN
in its force and sigma_force) when its arm is not finite or is under ``min_arm_m``, which the
estimator takes from ``Mechanism.min_arm_m``: 1e-2 of the mechanism's size, the rms distance of the
anchors from O (estimators/mechanism.py, ``MIN_ARM_FRACTION``, says why that fraction). The loader
refuses a file whose arm is already under it at the nominal pose.
"""

from __future__ import annotations

import numpy as np

from estimators import kernels as K

# The one-line reason for a refused row: MM3_ILL_CONDITIONED.format(what=..., arm=..., min_arm=...).
MM3_ILL_CONDITIONED = (
    "MM3: lever arm of {what} about O is {arm:.1e} m, below the {min_arm:.1e} m the moment balance needs"
)
MM3_NOT_FINITE = "MM3: the moment balance about O gave no finite force"


def mm3_lever(tip: np.ndarray, direction: np.ndarray | None) -> np.ndarray:
    """(N,) lever arm of the load about O (m), from the tip S p_P (N, 3): |S p_P| in the plane, or
    (S p_P x d)_z, signed, when the load's direction d is known."""
    tip = np.atleast_2d(tip)
    if direction is None:
        return np.hypot(tip[:, 0], tip[:, 1])
    return tip[:, 0] * direction[1] - tip[:, 1] * direction[0]


def mm3_from_moment(rows: np.ndarray, direction: np.ndarray | None, min_arm_m: float = 0.0) -> np.ndarray:
    """Replaces the kernel's force and torque (in place) by MM3's, from the moment about O; returns
    ok (N,), False where the lever arm is under ``min_arm_m`` (pass ``Mechanism.min_arm_m``), zero,
    or not finite, or the force is not finite. Those rows get NaN force and sigma_force; the torque
    about P is zero (a tip load) on every row."""
    tip = rows[:, K.POSITION]
    force, torque = rows[:, K.FORCE], rows[:, K.TORQUE]
    moment_o = torque[:, 2] + tip[:, 0] * force[:, 1] - tip[:, 1] * force[:, 0]
    lever = mm3_lever(tip, direction)
    ok = np.isfinite(lever) & (np.abs(lever) >= min_arm_m) & (np.abs(lever) > 0.0)
    safe = np.where(ok, lever, 1.0)
    if direction is None:
        perpendicular = np.stack([-tip[:, 1], tip[:, 0], np.zeros(len(tip))], -1) / (safe**2)[:, None]
    else:
        d = np.array([direction[0], direction[1], 0.0])
        perpendicular = d[None, :] / safe[:, None]
    rows[:, K.FORCE] = moment_o[:, None] * perpendicular
    rows[:, K.TORQUE] = 0.0
    sigma_m = rows[:, K.SIGMA_U][:, 5]
    rows[:, K.SIGMA_FORCE] = sigma_m[:, None] * np.abs(perpendicular)
    rows[:, K.SIGMA_TORQUE] = 0.0
    ok &= np.all(np.isfinite(rows[:, K.FORCE]), axis=1) & np.all(np.isfinite(rows[:, K.SIGMA_FORCE]), axis=1)
    rows[~ok, K.FORCE] = np.nan
    rows[~ok, K.SIGMA_FORCE] = np.nan
    return ok


def mm3_reason(row: np.ndarray, direction: np.ndarray | None, min_arm_m: float) -> str:
    """The one-line reason a row (one kernel row, after ``mm3_from_moment``) was refused."""
    arm = float(mm3_lever(row[K.POSITION], direction)[0])
    if np.isfinite(arm) and abs(arm) >= min_arm_m and arm != 0.0:
        return MM3_NOT_FINITE
    what = "P" if direction is None else "the load's line"
    return MM3_ILL_CONDITIONED.format(what=what, arm=abs(arm), min_arm=min_arm_m)
