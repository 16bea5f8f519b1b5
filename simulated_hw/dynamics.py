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
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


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
        """(p, rotation matrix) at x, without SciPy's per-call overhead for the planar cases."""
        ph = self.physics
        if ph.joint or self.mech.planar:
            a = x[-1]
            c, s = math.cos(a), math.sin(a)
            p = np.zeros(3) if ph.joint else np.array([x[0], x[1], 0.0])
            return p, np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        w = x[3:]
        t = math.sqrt(float(w @ w))
        k = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
        if t < 1e-8:
            return x[:3], np.eye(3) + k + 0.5 * k @ k
        return x[:3], np.eye(3) + math.sin(t) / t * k + (1.0 - math.cos(t)) / (t * t) * (k @ k)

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
        ph = self.physics
        p, R = self._rotation(x)
        anchors = p + ph.mobile @ R.T
        cables = ph.fixed - anchors
        lengths = np.linalg.norm(cables, axis=1)
        r = cables / lengths[:, None]
        vel, omega = self._velocity(v)
        rate = -np.einsum("ij,ij->i", r, vel + _cross(omega, anchors - p)) - self.winding_rate
        elastic = self.mech.preload + ph.k_series * (lengths - ph.rest - self.winding)
        tensions = np.maximum(elastic + self.damping * rate, 0.0)
        pulls = r * tensions[:, None]
        load = np.concatenate([load, np.zeros(3 - len(load))])
        com, tip = R @ ph.com, R @ ph.point_p
        f = pulls.sum(0) + ph.weight + load
        m = _cross(anchors - p, pulls).sum(0) + _cross(com, ph.weight) + _cross(tip, load)
        return ph.reduce(f, m), lengths, np.maximum(elastic, 0.0)

    def _velocity(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.physics.joint:
            return np.zeros(3), np.array([0.0, 0.0, v[0]])
        if self.mech.planar:
            return np.array([v[0], v[1], 0.0]), np.array([0.0, 0.0, v[2]])
        return v[:3], v[3:]

    def jacobians(self, x: np.ndarray, v: np.ndarray, load: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """K = -df/dx and C = -df/dv, central differences."""
        n = len(x)
        K, C = np.empty((n, n)), np.empty((n, n))
        for j in range(n):
            e = np.zeros(n)
            e[j] = FD
            K[:, j] = -(self.forces(x + e, v, load)[0] - self.forces(x - e, v, load)[0]) / (2 * FD)
            C[:, j] = -(self.forces(x, v + e, load)[0] - self.forces(x, v - e, load)[0]) / (2 * FD)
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
