"""Forward kinematics: the pose of A from the cable lengths (eq. 1), by Gauss-Newton.

With the twist (dp, omega) in B's frame, d l_i = -r_i . dp - ((S p_Ai) x r_i) . omega, so the
Jacobian of the lengths is exactly -Q^T: the structure matrix of eq. 2 serves both the statics
and the kinematics. With more cables than degrees of freedom the step is the least-squares one
and the remaining length residual is reported.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimators.statics import CableState, Statics

STEP_TOL_M = 1e-11
STEP_TOL_RAD = 1e-9
MAX_ITERATIONS = 30


@dataclass
class PoseSolution:
    p: np.ndarray
    S: np.ndarray
    cables: CableState
    Q: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    residual_m: np.ndarray  # rms of l(pose) - l_measured


def forward_kinematics(st: Statics, length: np.ndarray, p: np.ndarray, S: np.ndarray,
                       max_iterations: int = MAX_ITERATIONS) -> PoseSolution:
    """Solve for the pose from lengths (..., n), starting at (p, S); batched over leading axes."""
    d = st.geo.dim
    batch = length.shape[:-1]
    p = np.broadcast_to(p, batch + p.shape[-1:]).copy()
    S = np.broadcast_to(S, batch + S.shape[-2:]).copy()
    iterations = np.zeros(batch, dtype=np.int64)
    active = np.ones(batch, dtype=bool)
    for _ in range(max_iterations):
        cs = st.cables(p, S)
        Q = st.structure(cs)
        e = cs.length - length
        A = Q @ Q.swapaxes(-1, -2)
        b = (Q @ e[..., None])
        try:
            step = np.linalg.solve(A, b)[..., 0]
        except np.linalg.LinAlgError:
            step = _solve_guarded(A, b)
        step = np.where(active[..., None], step, 0.0)
        p = p + step[..., :d]
        S = st.geo.exp(step[..., d:]) @ S
        iterations += active
        small = (np.max(np.abs(step[..., :d]), -1) < STEP_TOL_M) & (np.max(np.abs(step[..., d:]), -1) < STEP_TOL_RAD)
        active &= ~small & np.all(np.isfinite(step), -1)
        if not active.any():
            break
    cs = st.cables(p, S)
    Q = st.structure(cs)
    residual = np.sqrt(np.mean((cs.length - length) ** 2, -1))
    finite = np.isfinite(residual) & np.all(np.isfinite(p), -1)
    converged = ~active & finite
    return PoseSolution(p, S, cs, Q, iterations, converged, residual)


def _solve_guarded(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Singular normal equations (a degenerate pose): NaN steps mark those rows as failed."""
    out = np.full(b.shape[:-1], np.nan)
    ok = np.linalg.matrix_rank(A) == A.shape[-1]
    if np.ndim(ok) == 0:
        return np.linalg.solve(A, b)[..., 0] if ok else out
    out[ok] = np.linalg.solve(A[ok], b[ok])[..., 0]
    return out
