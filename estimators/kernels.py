"""Compiled kernels (numba) for the per-sample path: forward kinematics and both wrench models.

Everything here works in 3-D; a planar mechanism lives in z = 0 and solves only for the degrees
of freedom x, y and the rotation about z (``dofs`` = [0, 1, 5]). Rows of the structure matrix Q
are [force x y z, moment x y z]; a planar Q is the same matrix's rows 0, 1 and 5.

Forward kinematics (eq. 1) is Gauss-Newton on the cable lengths. With the twist (dp, omega) in B's
frame, dl_i = -r_i . dp - ((S p_Ai) x r_i) . omega, so the Jacobian of the lengths is exactly -Q^T:
the structure matrix of eq. 2 serves both the statics and the kinematics. The step solves
(Q Q^T) step = Q (l - l_measured), the least-squares step when there are more cables than degrees
of freedom; the remaining length residual is reported.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

# Columns of one estimate row.
FORCE, TORQUE, POSITION, DISPLACEMENT, QUAT = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 16)
RESIDUAL, ITERATIONS, CONVERGED, SLACK = 16, 17, 18, 19
ROW = 20

MAX_ITERATIONS = 30
# Gauss-Newton converges quadratically here: after a step of 1 nm the pose is off by ~1e-16 m.
STEP_TOL_M = 1e-9
STEP_TOL_RAD = 1e-7


@njit(cache=True)
def cross(a, b, out):
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


@njit(cache=True)
def rotate_by(omega, S):
    """exp(omega) S, Rodrigues' formula; exact at small angles too."""
    x, y, z = omega[0], omega[1], omega[2]
    t2 = x * x + y * y + z * z
    if t2 < 1e-16:
        a, b = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0
    else:
        t = math.sqrt(t2)
        a, b = math.sin(t) / t, (1.0 - math.cos(t)) / t2
    R = np.empty((3, 3))
    R[0, 0] = 1.0 - b * (y * y + z * z)
    R[1, 1] = 1.0 - b * (x * x + z * z)
    R[2, 2] = 1.0 - b * (x * x + y * y)
    R[0, 1], R[1, 0] = b * x * y - a * z, b * x * y + a * z
    R[0, 2], R[2, 0] = b * x * z + a * y, b * x * z - a * y
    R[1, 2], R[2, 1] = b * y * z - a * x, b * y * z + a * x
    return R @ S


@njit(cache=True)
def cables(fixed, mobile, p, S, Q, length):
    """eq. 1-2 at pose (p, S): fills Q (6, n) = [r_i ; (S p_Ai) x r_i] and the lengths (n,)."""
    arm = np.empty(3)
    r = np.empty(3)
    m = np.empty(3)
    for i in range(fixed.shape[0]):
        for k in range(3):
            arm[k] = S[k, 0] * mobile[i, 0] + S[k, 1] * mobile[i, 1] + S[k, 2] * mobile[i, 2]
        for k in range(3):
            r[k] = fixed[i, k] - p[k] - arm[k]
        li = math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
        length[i] = li
        for k in range(3):
            r[k] /= li
        cross(arm, r, m)
        for k in range(3):
            Q[k, i] = r[k]
            Q[3 + k, i] = m[k]


@njit(cache=True)
def solve_spd(A, b, x):
    """x with A x = b for symmetric positive-definite A, by Cholesky in place of A's lower
    triangle; False (x untouched) when A is singular."""
    n = b.shape[0]
    scale = 1e-300
    for j in range(n):
        scale = max(scale, abs(A[j, j]))
    for j in range(n):
        d = A[j, j]
        for k in range(j):
            d -= A[j, k] * A[j, k]
        if not d > 1e-14 * scale:
            return False
        d = math.sqrt(d)
        A[j, j] = d
        for i in range(j + 1, n):
            v = A[i, j]
            for k in range(j):
                v -= A[i, k] * A[j, k]
            A[i, j] = v / d
    for i in range(n):
        v = b[i]
        for k in range(i):
            v -= A[i, k] * x[k]
        x[i] = v / A[i, i]
    for i in range(n - 1, -1, -1):
        v = x[i]
        for k in range(i + 1, n):
            v -= A[k, i] * x[k]
        x[i] = v / A[i, i]
    return True


@njit(cache=True)
def solve_pose(fixed, mobile, target, p, S, dofs, Q, length):
    """Gauss-Newton from (p, S), updated in place; returns (iterations, converged).

    Q and length are left evaluated at the final pose."""
    nd = dofs.shape[0]
    A = np.empty((nd, nd))
    g = np.empty(nd)
    step = np.empty(nd)
    twist = np.zeros(6)
    for it in range(1, MAX_ITERATIONS + 1):
        cables(fixed, mobile, p, S, Q, length)
        for a in range(nd):
            g[a] = 0.0
            for i in range(length.shape[0]):
                g[a] += Q[dofs[a], i] * (length[i] - target[i])
            for b in range(nd):
                s = 0.0
                for i in range(length.shape[0]):
                    s += Q[dofs[a], i] * Q[dofs[b], i]
                A[a, b] = s
        if not solve_spd(A, g, step) or not np.all(np.isfinite(step)):
            return it, False
        twist[:] = 0.0
        for a in range(nd):
            twist[dofs[a]] = step[a]
        p += twist[:3]
        S[:, :] = rotate_by(twist[3:], S)
        if np.max(np.abs(twist[:3])) < STEP_TOL_M and np.max(np.abs(twist[3:])) < STEP_TOL_RAD:
            cables(fixed, mobile, p, S, Q, length)
            return it, True
    cables(fixed, mobile, p, S, Q, length)
    return MAX_ITERATIONS, False


@njit(cache=True)
def quaternion_xyzw(S, out):
    """Rotation matrix -> unit quaternion xyzw with w >= 0 (Shepperd's method)."""
    tr = S[0, 0] + S[1, 1] + S[2, 2]
    if tr >= S[0, 0] and tr >= S[1, 1] and tr >= S[2, 2]:
        q = np.array([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1], 1.0 + tr])
    elif S[0, 0] >= S[1, 1] and S[0, 0] >= S[2, 2]:
        q = np.array([1.0 + 2.0 * S[0, 0] - tr, S[0, 1] + S[1, 0], S[0, 2] + S[2, 0], S[2, 1] - S[1, 2]])
    elif S[1, 1] >= S[2, 2]:
        q = np.array([S[0, 1] + S[1, 0], 1.0 + 2.0 * S[1, 1] - tr, S[1, 2] + S[2, 1], S[0, 2] - S[2, 0]])
    else:
        q = np.array([S[0, 2] + S[2, 0], S[1, 2] + S[2, 1], 1.0 + 2.0 * S[2, 2] - tr, S[1, 0] - S[0, 1]])
    q /= math.sqrt(np.sum(q * q))
    if q[3] < 0:
        q = -q
    out[:] = q


@njit(cache=True)
def estimate_one(fixed, mobile, vectors, springs, Q0, S0, dofs, paper, elongation, p, S, out):
    """One sample, warm-started from (p, S) (updated in place when the estimate is valid).

    vectors rows: com, point_p, weight (m g), tip0, p0; springs rows: k_spring, k_eq, T0, l0.
    Tensions: T_1 = T_0 + dT with dT = k_spring * elongation; lengths l = l_0 + dT / k_eq.
    Wrench, paper (eq. 5): U_P = -Q_0 dT; exact: U_P = -Q_1 T_1 - U_G(pose_1). Moments are about
    A's origin G, and the torque reported is about P.
    """
    n = fixed.shape[0]
    com, point_p, weight, tip0 = vectors[0], vectors[1], vectors[2], vectors[3]
    k_spring, k_eq, T0, l0 = springs[0], springs[1], springs[2], springs[3]
    dT = k_spring * elongation
    T1 = T0 + dT
    target = l0 + dT / k_eq
    Q = np.empty((6, n))
    length = np.empty(n)
    pw, Sw = p.copy(), S.copy()
    iterations, converged = solve_pose(fixed, mobile, target, pw, Sw, dofs, Q, length)
    U = np.zeros(6)
    arm_g = np.empty(3)
    arm_p = np.empty(3)
    tmp = np.empty(3)
    if paper:
        Sf = S0
        for k in range(6):
            U[k] = -np.sum(Q0[k] * dT)
    else:
        Sf = Sw
        for k in range(6):
            U[k] = -np.sum(Q[k] * T1)
        arm_g[:] = Sw @ com
        cross(arm_g, weight, tmp)
        U[:3] -= weight
        U[3:] -= tmp
    arm_p[:] = Sf @ point_p
    force = U[:3]
    cross(arm_p, force, tmp)
    out[FORCE] = force
    out[TORQUE] = U[3:] - tmp
    tip = pw + Sw @ point_p
    out[POSITION] = tip
    out[DISPLACEMENT] = tip - tip0
    q = np.empty(4)
    quaternion_xyzw(Sw, q)
    out[QUAT] = q
    out[RESIDUAL] = math.sqrt(np.mean((length - target) ** 2))
    out[ITERATIONS] = iterations
    slack = np.any(T1 <= 0.0)
    out[SLACK] = 1.0 if slack else 0.0
    ok = converged and not slack and np.isfinite(out[RESIDUAL])
    out[CONVERGED] = 1.0 if converged and np.isfinite(out[RESIDUAL]) else 0.0
    if ok:
        p[:] = pw
        S[:, :] = Sw
    else:
        p[:] = vectors[4]
        S[:, :] = S0
    return ok


@njit(cache=True, parallel=True)
def estimate_rows(fixed, mobile, vectors, springs, Q0, S0, dofs, paper, elongations, chunk, out):
    """Many rows, in parallel chunks; within a chunk each row warm-starts from the one before."""
    N = elongations.shape[0]
    chunks = (N + chunk - 1) // chunk
    for c in prange(chunks):
        p = vectors[4].copy()
        S = S0.copy()
        for row in range(c * chunk, min(N, (c + 1) * chunk)):
            estimate_one(fixed, mobile, vectors, springs, Q0, S0, dofs, paper, elongations[row], p, S, out[row])
