"""MM1's closed form, eq. 6-22, as printed (beta = 0, frictionless pulleys of radius R).

The four cables are the paper's a, b, c, d (tensions T_a1, T_b1, T_a2, T_b2 of eq. 6), taken from
the mechanism file's ``[mm1] cables`` in that order. With delta the spring displacements:

    a11 = a10 + delta_a, ... (eq. 7-10)        a10 = sqrt(|O_a A_0|^2 - R^2), ... (eq. 11-12)
    alpha_a = -atan(a11/R) + atan(a10/R)       alpha_b = +atan(b11/R) - atan(b10/R)   (eq. 13-16)
    alpha_c = -atan(a21/R) + atan(a20/R)       alpha_d = +atan(b21/R) - atan(b20/R)
    dT = k delta (eq. 19)
    F_ex = -dT_a sin(atan(R/a11) + pi/2 - (sigma_a + alpha_a)) + dT_b cos(atan(R/b11) + alpha_b - sigma_b)
           -dT_c cos(alpha_c - sigma_c) - dT_d sin(atan(R/b21) + sigma_d + alpha_d - pi/2)          (eq. 20)
    F_ey = -dT_a cos(atan(R/a11) + pi/2 - (sigma_a + alpha_a)) + dT_b sin(atan(R/b11) + alpha_b - sigma_b)
           -dT_c sin(alpha_c - sigma_c) + dT_d cos(atan(R/b21) + sigma_d + alpha_d - pi/2) - m_A g   (eq. 21)

The tangent lengths a10.. are the cable lengths from each anchor to where it leaves its pulley at
the tare, which is what the general model's cable lengths are, so l_0 serves for eq. 11-12 directly.
sigma (eq. 17-18) is the inclination of the upper (a, b) and lower (c, d) cables from the x axis;
eq. 17-18 give it through Fig. 8's dimensions L1..L6, which the text does not print, so it is taken
from the file's geometry, the same angle. With R -> 0 and small motions this is eq. 5's force for
cables a, b pulling up-right and up-left and c, d down-right and down-left, less m_A g.

Why it departs from the exact model (tests/estimators/test_mm1.py measures by how much):
- the angles move only through alpha, a function of each cable's own length; the real turn of a
  cable depends on the whole pose of A (and beta = 0 drops part of it);
- it is linear in dT at those angles, so it misses the preload's share (Q_1 - Q_0) T_1, the term
  REFERENCE.md warns of;
- it subtracts m_A g although dT is measured from the starting balance, which already carries A's
  weight: a constant bias of m_A g on F_ey.
"""

from __future__ import annotations

import numpy as np

from estimators.mechanism import MM, Mechanism, MechanismError


class MM1ClosedForm:
    def __init__(self, mech: Mechanism, l0: np.ndarray) -> None:
        spec = mech.extra.get("mm1")
        where = f"{mech.source}: key 'mm1.cables'"
        if not isinstance(spec, dict) or not isinstance(spec.get("cables"), list) or len(spec["cables"]) != 4:
            raise MechanismError(f"{where}: MM1's closed form needs the paper's cables a, b, c, d as four names")
        missing = [c for c in spec["cables"] if c not in mech.cable_names]
        if missing:
            raise MechanismError(f"{where}: unknown cable(s) {', '.join(missing)}")
        if "pulley_radius_mm" not in mech.extra:
            raise MechanismError(f"{mech.source}: key 'pulley_radius_mm': missing (MM1's pulleys)")
        self.index = np.array([mech.cable_names.index(c) for c in spec["cables"]])
        self.R = float(mech.extra["pulley_radius_mm"]) * MM
        self.k = mech.k_eq[self.index]
        self.l0 = l0[self.index]
        d = mech.fixed[self.index] - mech.mobile[self.index]
        incl = np.arctan2(np.abs(d[:, 1]), np.abs(d[:, 0]))
        self.sigma_ab, self.sigma_cd = incl[0], incl[2]
        self.weight = mech.mass_kg * float(np.linalg.norm(mech.gravity))

    def force(self, spring_displacement: np.ndarray) -> np.ndarray:
        """(N, n) spring displacements from the tare (m) -> (N, 3) force at P, eq. 20-21."""
        delta = np.atleast_2d(spring_displacement)[:, self.index]
        R, (a10, b10, a20, b20) = self.R, self.l0
        a11, b11, a21, b21 = (self.l0 + delta).T  # eq. 7-10
        alpha_a = -np.arctan(a11 / R) + np.arctan(a10 / R)  # eq. 13-16, beta = 0
        alpha_b = np.arctan(b11 / R) - np.arctan(b10 / R)
        alpha_c = -np.arctan(a21 / R) + np.arctan(a20 / R)
        alpha_d = np.arctan(b21 / R) - np.arctan(b20 / R)
        sa = sb = self.sigma_ab  # eq. 17
        sc = sd = self.sigma_cd  # eq. 18
        dTa, dTb, dTc, dTd = (self.k * delta).T  # eq. 19
        ang_a = np.arctan(R / a11) + (np.pi / 2 - (sa + alpha_a))
        ang_b = np.arctan(R / b11) + (alpha_b - sb)
        ang_c = alpha_c - sc
        ang_d = np.arctan(R / b21) + (sd + alpha_d - np.pi / 2)
        fx = -dTa * np.sin(ang_a) + dTb * np.cos(ang_b) - dTc * np.cos(ang_c) - dTd * np.sin(ang_d)  # eq. 20
        fy = (-dTa * np.cos(ang_a) + dTb * np.sin(ang_b) - dTc * np.sin(ang_c) + dTd * np.cos(ang_d)
              - self.weight)  # eq. 21
        return np.stack([fx, fy, np.zeros_like(fx)], -1)
