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
"""

from __future__ import annotations

import numpy as np

from estimators import kernels as K


def mm3_from_moment(rows: np.ndarray, direction: np.ndarray | None) -> None:
    """Replaces the kernel's force and torque (in place) by MM3's, from the moment about O."""
    tip = rows[:, K.POSITION]
    force, torque = rows[:, K.FORCE], rows[:, K.TORQUE]
    moment_o = torque[:, 2] + tip[:, 0] * force[:, 1] - tip[:, 1] * force[:, 0]
    if direction is None:
        r2 = tip[:, 0] ** 2 + tip[:, 1] ** 2
        perpendicular = np.stack([-tip[:, 1], tip[:, 0], np.zeros(len(tip))], -1) / r2[:, None]
    else:
        d = np.array([direction[0], direction[1], 0.0])
        lever = tip[:, 0] * d[1] - tip[:, 1] * d[0]
        perpendicular = d[None, :] / lever[:, None]
    rows[:, K.FORCE] = moment_o[:, None] * perpendicular
    rows[:, K.TORQUE] = 0.0
    sigma_m = rows[:, K.SIGMA_U][:, 5]
    rows[:, K.SIGMA_FORCE] = sigma_m[:, None] * np.abs(perpendicular)
    rows[:, K.SIGMA_TORQUE] = 0.0
