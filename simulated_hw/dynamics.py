"""Damped dynamics of the mobile part A on its cables, for the paper's multibody scenarios.

A is a rigid body with mass and inertia; each cable is a spring-damper that pulls and never pushes:
T = max(0, preload + k (l - l_nominal) + c dl/dt). In the paper's multibody models (section 4) the
springs are motor joints of stiffness k (N mm/deg) and damping c (N mm s/deg) turning pulleys of
radius R, with inextensible cables, so per cable k_lin = k 360 / (2 pi R^2) and
c_lin = c 360 / (2 pi R^2) (the paper's k = 2 pi k_eq R^2 / 360).

Equations of motion in the coordinates of ``BenchPhysics`` (A's origin, and the rotation vector:
its rate is the angular velocity to first order in the small angles here), M dv/dt = f(x, v), with
M the rigid body's mass matrix about A's origin and f the wrench of cables, gravity and the load
about that origin; velocity-product terms are dropped (motions of millimetres per second).
Integrated by linearly implicit Euler, (M + dt C + dt^2 K) v_1 = M v_0 + dt (f(x_0, v_0) + C v_0),
K = -df/dx and C = -df/dv by central differences, which stays stable for the stiffest joints of
the sweeps (330 N mm/deg) at a 1 kHz step and follows an unstable balance away as it should.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from estimators.mechanism import MM, Mechanism
from simulated_hw.physics import BenchPhysics

FD = 1e-7


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis; np.cross costs more in its axis handling than in the arithmetic."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0], out[..., 1], out[..., 2] = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    return out


def _rodrigues(x: float, y: float, z: float) -> np.ndarray:
    """The rotation matrix of the rotation vector (x, y, z)."""
    t = math.sqrt(x * x + y * y + z * z)
    if t < 1e-8:
        a, b = 1.0, 0.5
    else:
        a, b = math.sin(t) / t, (1.0 - math.cos(t)) / (t * t)
    # I + a K + b K^2, K the cross-product matrix of (x, y, z); K^2 = w w^T - |w|^2 I.
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    return np.array(
        [
            [1.0 - b * (yy + zz), b * xy - a * z, b * xz + a * y],
            [b * xy + a * z, 1.0 - b * (xx + zz), b * yz - a * x],
            [b * xz - a * y, b * yz + a * x, 1.0 - b * (xx + yy)],
        ]
    )


def per_cable(per_degree_n_mm: float, pulley_radius_m: float) -> float:
    """A motor joint's N mm/deg (or N mm s/deg) as a cable's N/m (or N s/m): x 360 / (2 pi R^2)."""
    r_mm = pulley_radius_m / MM
    return per_degree_n_mm * 360.0 / (2.0 * math.pi * r_mm**2) * 1e3


def motor_joint_mechanism(mech: Mechanism, k_n_mm_per_deg: float) -> Mechanism:
    """The mechanism with its springs replaced by motor joints of stiffness k and inextensible cables."""
    k = per_cable(k_n_mm_per_deg, motor_pulley_radius(mech))
    n = mech.n_cables
    return dataclasses.replace(mech, k_spring=np.full(n, k), k_cable=np.full(n, np.inf))


def motor_pulley_radius(mech: Mechanism) -> float:
    if "motor_pulley_radius_mm" not in mech.extra:
        raise ValueError(f"{mech.source}: key 'motor_pulley_radius_mm': missing (needed for motor-joint dynamics)")
    return float(mech.extra["motor_pulley_radius_mm"]) * MM


@dataclass
class DynamicState:
    t: float
    x: np.ndarray
    v: np.ndarray


class Dynamics:
    """A on its cables, stepped in time under a load at P. ``damping`` is per cable, N s/m."""

    def __init__(self, mech: Mechanism, damping: float, inertia_kg_m2: float | None = None) -> None:
        self.physics = BenchPhysics(mech)
        self.mech, self.damping = mech, damping
        ph = self.physics
        size = float(np.max(np.linalg.norm(ph.mobile, axis=1)))
        # A's inertia about its centre of mass: given, or that of a disc of A's size (assumed).
        self.inertia = (
            inertia_kg_m2
            if inertia_kg_m2 is not None
            else float(mech.extra.get("inertia_kg_m2", 0.5 * mech.mass_kg * size**2))
        )
        self.state = DynamicState(0.0, ph.unloaded.coords.copy(), np.zeros(ph.n_coords))
        # Cable paid out by each motor from its zero (m; the actuated mode): the springs' rest moves by it.
        self.winding = np.zeros(mech.n_cables)
        self.winding_rate = np.zeros(mech.n_cables)  # m/s: the damper sees the spring's stretch rate
        self.tensions = ph.unloaded.tensions.copy()  # N, elastic, after the last step
        self.tip = ph.unloaded.tip.copy()  # P in B (m), after the last step
        self.refresh_every = 10
        self._steps = 0
        self._KC: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # K, C and M, refreshed

    def _rotation(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(p, rotation matrix) at x."""
        p, R = self._rotations(x[None])
        return p[0], R[0]

    def _rotations(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(p, rotation matrices) at each row of X (m, n): (m, 3) and (m, 3, 3), Rodrigues' formula
        for the rotation vector (without SciPy's per-call overhead)."""
        ph, m = self.physics, len(X)
        if ph.joint or self.mech.planar:
            a = X[:, -1]
            c, s = np.cos(a), np.sin(a)
            R = np.zeros((m, 3, 3))
            R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
            p = np.zeros((m, 3))
            if not ph.joint:
                p[:, :2] = X[:, :2]
            return p, R
        if m == 1:  # a step's own pose: in floats, a few microseconds where the arrays' way takes tens
            return X[:, :3].copy(), _rodrigues(*X[0, 3:].tolist())[None]
        w = X[:, 3:]
        t = np.sqrt(np.einsum("ij,ij->i", w, w))
        small = t < 1e-8
        safe = np.where(small, 1.0, t)
        a = np.where(small, 1.0, np.sin(safe) / safe)
        b = np.where(small, 0.5, (1.0 - np.cos(safe)) / (safe * safe))
        k = np.zeros((m, 3, 3))
        k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
        k[:, 1, 0], k[:, 2, 0], k[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
        return X[:, :3].copy(), np.eye(3) + a[:, None, None] * k + b[:, None, None] * (k @ k)

    def mass_matrix(self, x: np.ndarray) -> np.ndarray:
        ph, m = self.physics, self.mech.mass_kg
        _, R = self._rotation(x)
        c = R @ ph.com
        Io = self.inertia * np.eye(3) + m * (np.dot(c, c) * np.eye(3) - np.outer(c, c))
        cx = np.array([[0, -c[2], c[1]], [c[2], 0, -c[0]], [-c[1], c[0], 0]])
        full = np.block([[m * np.eye(3), -m * cx], [m * cx, Io]])
        idx = [5] if ph.joint else [0, 1, 5] if self.mech.planar else list(range(6))
        return full[np.ix_(idx, idx)]

    def forces(self, x: np.ndarray, v: np.ndarray, load: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(f, lengths, elastic tensions): the generalised force on A about its origin."""
        f, lengths, elastic = self._forces(x[None], v[None], load)
        return f[0], lengths[0], elastic[0]

    def _forces(self, X: np.ndarray, V: np.ndarray, load: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``forces`` at each row of X and V (m, n) at once: (m, n), (m, cables), (m, cables)."""
        ph = self.physics
        p, R = self._rotations(X)
        arms = np.einsum("mij,cj->mci", R, ph.mobile)  # anchors from A's origin, B frame
        cables = ph.fixed - (p[:, None, :] + arms)
        lengths = np.sqrt(np.einsum("mci,mci->mc", cables, cables))
        r = cables / lengths[..., None]
        vel, omega = self._velocities(V)
        rate = -np.einsum("mci,mci->mc", r, vel[:, None, :] + _cross(omega[:, None, :], arms)) - self.winding_rate
        elastic = self.mech.preload + ph.k_series * (lengths - ph.rest - self.winding)
        tensions = np.maximum(elastic + self.damping * rate, 0.0)
        pulls = r * tensions[..., None]
        load = np.concatenate([load, np.zeros(3 - len(load))])
        com, tip = R @ ph.com, R @ ph.point_p
        f = pulls.sum(1) + ph.weight + load
        moment = _cross(arms, pulls).sum(1) + _cross(com, ph.weight) + _cross(tip, load)
        if ph.joint:
            reduced = moment[:, 2:]
        elif self.mech.planar:
            reduced = np.stack([f[:, 0], f[:, 1], moment[:, 2]], -1)
        else:
            reduced = np.concatenate([f, moment], 1)
        return reduced, lengths, np.maximum(elastic, 0.0)

    def _velocities(self, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P's velocity, A's angular velocity), each (m, 3), at each row of V."""
        m = len(V)
        vel, omega = np.zeros((m, 3)), np.zeros((m, 3))
        if self.physics.joint:
            omega[:, 2] = V[:, 0]
        elif self.mech.planar:
            vel[:, :2], omega[:, 2] = V[:, :2], V[:, 2]
        else:
            vel, omega = V[:, :3], V[:, 3:]
        return vel, omega

    def jacobians(self, x: np.ndarray, v: np.ndarray, load: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """K = -df/dx and C = -df/dv, central differences (the 4 n forces in one batch)."""
        n = len(x)
        e = FD * np.eye(n)
        X = np.concatenate([x + e, x - e, np.broadcast_to(x, (2 * n, n))])
        V = np.concatenate([np.broadcast_to(v, (2 * n, n)), v + e, v - e])
        f = self._forces(X, V, load)[0]
        K = -(f[:n] - f[n : 2 * n]).T / (2 * FD)
        C = -(f[2 * n : 3 * n] - f[3 * n :]).T / (2 * FD)
        return K, C

    def step(self, dt: float, load: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advance by dt under ``load`` at P; returns (spring stretch, tip) after the step.

        K, C and M change slowly with the pose; they are refreshed every ``refresh_every`` steps,
        which keeps the step implicit in the stiff springs at a fraction of the cost."""
        s = self.state
        load = np.asarray(load, float)
        if self._KC is None or self._steps % self.refresh_every == 0:
            self._KC = (*self.jacobians(s.x, s.v, load), self.mass_matrix(s.x))
        K, C, M = self._KC
        f0, _, _ = self.forces(s.x, s.v, load)
        v1 = np.linalg.solve(M + dt * C + dt * dt * K, M @ s.v + dt * (f0 + C @ s.v))
        self.state = DynamicState(s.t + dt, s.x + dt * v1, v1)
        self._steps += 1
        return self.sensors(self.state.x)

    def sensors(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(spring stretch, tip) at x: what the spring sensors read, and where P is."""
        ph = self.physics
        p, R = self._rotation(x)
        lengths = np.linalg.norm(ph.fixed - p - ph.mobile @ R.T, axis=1)
        elastic = np.maximum(self.mech.preload + ph.k_series * (lengths - ph.rest - self.winding), 0.0)
        self.tensions, self.tip = elastic, p + R @ ph.point_p
        return elastic / self.mech.k_spring, self.tip
