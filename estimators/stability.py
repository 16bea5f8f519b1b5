"""Stability of a balance (section 2.4): the stiffness matrix, its eigenvalues, Q's conditioning.

K = -dW/dx, W the wrench of cables and gravity on A and x the twist over A's degrees of freedom:
- elastic: K_e = Q k_eq Q^T (the cables stretch: dT = -k_eq Q^T dx);
- geometric: K_g = -d(Q T + U_G)/dx at fixed tensions (the cables and A's weight turn with the
  pose; preload makes this term as large as the elastic one).
The balance is stable when every eigenvalue of K's symmetric part is positive. Rotations are
scaled by the mechanism's size L (the rms distance of the anchors from A's origin), so that the
eigenvalues of D K D, D = diag(1, .., 1/L), are all in N/m and comparable; the sign of each is
that of K's (Sylvester). Q's condition number is that of its rows scaled the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimators import kernels
from estimators.mechanism import Mechanism
from estimators.statics import Model, solve_balance, to3


@dataclass
class Stability:
    mechanism: str
    load_n: list[float]
    length_scale_m: float
    stiffness: np.ndarray  # D K D, N/m
    elastic: np.ndarray
    geometric: np.ndarray
    eigenvalues: np.ndarray  # of the symmetric part, ascending, N/m
    condition_q: float
    min_tension_n: float

    @property
    def stable(self) -> bool:
        return bool(self.eigenvalues[0] > 0.0)

    @property
    def min_eigenvalue(self) -> float:
        return float(self.eigenvalues[0])

    def as_dict(self) -> dict:
        return {
            "mechanism": self.mechanism,
            "load_n": self.load_n,
            "length_scale_m": self.length_scale_m,
            "min_eigenvalue": self.min_eigenvalue,
            "eigenvalues": self.eigenvalues.tolist(),
            "stable": self.stable,
            "condition_q": self.condition_q,
            "min_tension_n": self.min_tension_n,
            "stiffness_n_per_m": self.stiffness.tolist(),
        }


def analyze(mech: Mechanism, force: np.ndarray | None = None) -> Stability:
    """The stiffness at the balance under gravity and ``force`` at P (N, B frame; none by default)."""
    model = Model(mech)
    force = np.zeros(mech.dim) if force is None else np.asarray(force, float)
    p, S = solve_balance(model, force)
    Q, length = model.cables(p, S)
    T = model.tensions(length)
    dofs = model.dofs
    Qd = Q[dofs]
    elastic = Qd @ np.diag(model.k_eq) @ Qd.T
    G = kernels.balance_jacobian(model.fixed, model.mobile, model.com, model.weight, p, S, T, dofs)
    # The load at P turns with A too: its moment arm S p_P moves.
    h = 1e-7  # rad: the load's moment arm turning, by central differences
    Gload = np.zeros((6, len(dofs)))
    f3 = to3(force)
    for a, dof in enumerate(dofs):
        w = []
        for sign in (1.0, -1.0):
            twist = np.zeros(6)
            twist[dof] = sign * h
            Sp = kernels.rotate_by(twist[3:].copy(), S)
            w.append(np.concatenate([f3, np.cross(Sp @ model.point_p, f3)]))
        Gload[:, a] = (w[0] - w[1]) / (2 * h)
    geometric = -(G + Gload)[dofs]
    L = float(np.sqrt(np.mean(np.sum(model.mobile**2, axis=1)))) or 1.0
    D = np.diag([1.0 if d < 3 else 1.0 / L for d in dofs])
    K = D @ (elastic + geometric) @ D
    eig = np.sort(np.linalg.eigvalsh(0.5 * (K + K.T)))
    cond = float(np.linalg.cond(np.diag([1.0 if d < 3 else 1.0 / L for d in dofs]) @ Qd))
    return Stability(mech.name, f3.tolist(), L, K, D @ elastic @ D, D @ geometric @ D, eig, cond, float(T.min()))


def format_report(st: Stability) -> str:
    lines = [
        f"{st.mechanism}: balance under gravity" + (f" and {st.load_n} N at P" if any(st.load_n) else ""),
        f"  stable: {'yes' if st.stable else 'NO'} (smallest eigenvalue {st.min_eigenvalue:.4g} N/m)",
        f"  eigenvalues of K, N/m (rotations scaled by L = {st.length_scale_m * 1e3:.2f} mm): "
        + ", ".join(f"{e:.4g}" for e in st.eigenvalues),
        f"  condition number of Q: {st.condition_q:.4g}",
        f"  lowest cable tension: {st.min_tension_n:.3f} N",
        "  K = elastic + geometric (N/m):",
    ]
    for name, M in (("elastic", st.elastic), ("geometric", st.geometric)):
        lines.append(f"    {name}:")
        lines += ["      " + " ".join(f"{v:11.4g}" for v in row) for row in M]
    return "\n".join(lines)
