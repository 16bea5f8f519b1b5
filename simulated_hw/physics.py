"""Statics of the simulated bench, written apart from ``estimators`` on purpose.

The simulator and the estimator share the physics as a definition (the mechanism file's docstring),
not as code, so that a round trip through both tests each against the other. Here the balance of A
is found as the root of the net wrench on A about B's origin, with SciPy's rotations.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from estimators.mechanism import Mechanism

STEP_N = 2.0  # a load is walked up to at most this far (N, or N m) at a time
MAX_STEPS = 1000  # beyond 2 kN from any balance known: no balance


class NoBalance(RuntimeError):
    """No rest pose under a load: the solver found none (a cable would go slack, or the load is absurd)."""


@dataclass(frozen=True)
class Balance:
    """The bench at rest under one load: pose, cable lengths, tensions, spring stretch, tip."""

    position: np.ndarray  # A's origin in B, m (3)
    rotation: np.ndarray  # 3x3, A to B
    lengths: np.ndarray  # m
    tensions: np.ndarray  # N
    spring_stretch: np.ndarray  # m, from each spring's free length: T / k_spring
    tip: np.ndarray  # P in B, m (3)
    coords: np.ndarray  # the solver's coordinates: p and rotation vector (planar x, y, angle; MM3 angle)


def _to3(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return np.concatenate([v, np.zeros((*v.shape[:-1], 3 - v.shape[-1]))], -1)


class BenchPhysics:
    """Balance solver for one mechanism, in 3-D throughout (a planar one lives in z = 0)."""

    def __init__(self, mech: Mechanism) -> None:
        self.mech = mech
        self.fixed = _to3(mech.fixed)
        self.mobile = _to3(mech.mobile)
        self.com = _to3(mech.com)
        self.point_p = _to3(mech.point_p)
        self.weight = mech.mass_kg * _to3(mech.gravity)
        ks, kc = mech.k_spring, mech.k_cable
        self.k_series = np.array([s if np.isinf(c) else 1.0 / (1.0 / s + 1.0 / c) for s, c in zip(ks, kc, strict=True)])
        self.rest = np.linalg.norm(self.fixed - self.mobile, axis=1)
        # MM3 turns about its revolute joint at O (A's and B's origin); the joint takes the forces.
        self.joint = mech.model == "MM3"
        self.n_coords = 1 if self.joint else 3 if mech.planar else 6
        x0 = self._solve(np.zeros(self.n_coords), np.zeros(6))  # from the file's nominal pose
        if x0 is None:
            raise NoBalance(f"{mech.name}: no balance even unloaded")
        self.unloaded = self.balance_at(x0)
        self._known = deque([(np.zeros(6), x0)], maxlen=256)  # (wrench, coords) balanced, all on one branch

    def pose(self, x: np.ndarray) -> tuple[np.ndarray, Rotation]:
        if self.joint:
            return np.zeros(3), Rotation.from_euler("z", x[0])
        if self.mech.planar:
            return np.array([x[0], x[1], 0.0]), Rotation.from_euler("z", x[2])
        return x[:3], Rotation.from_rotvec(x[3:])

    def state(self, x: np.ndarray) -> tuple[np.ndarray, Rotation, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """At coords x: (p, R, anchors, cables, lengths, tensions)."""
        p, R = self.pose(x)
        anchors = p + R.apply(self.mobile)
        cables = self.fixed - anchors
        lengths = np.linalg.norm(cables, axis=1)
        tensions = np.maximum(self.mech.preload + self.k_series * (lengths - self.rest), 0.0)
        return p, R, anchors, cables, lengths, tensions

    def reduce(self, f: np.ndarray, m: np.ndarray) -> np.ndarray:
        """A force and a moment (3-D) as the components over this mechanism's coordinates."""
        if self.joint:
            return m[2:]
        return np.array([f[0], f[1], m[2]]) if self.mech.planar else np.concatenate([f, m])

    def _net_wrench(self, x: np.ndarray, force: np.ndarray, moment: np.ndarray) -> np.ndarray:
        p, R, anchors, cables, lengths, tensions = self.state(x)
        pulls = cables * (tensions / lengths)[:, None]
        com, tip = p + R.apply(self.com), p + R.apply(self.point_p)
        f = pulls.sum(0) + self.weight + force
        m = np.cross(anchors, pulls).sum(0) + np.cross(com, self.weight) + np.cross(tip, force) + moment
        return self.reduce(f, m)

    def balance(self, force: np.ndarray, moment: np.ndarray | None = None) -> Balance:
        """The rest pose under a force at P (N, B frame) and a moment (N m).

        The load is walked up to from the nearest one already balanced, ``STEP_N`` at a time, as a
        bench is loaded gradually; every balance is so reached from the unloaded pose, on the branch
        connected to it. Far beyond the working loads a mechanism has more than one balance, and a
        solver started anywhere else can land on another; this way the bench takes the same one
        whatever was hung before."""
        target = np.concatenate([_to3(force), np.zeros(3) if moment is None else _to3(moment)])
        with np.errstate(over="ignore", invalid="ignore"):  # an absurd load: an infinite walk, refused
            start, coords = min(self._known, key=lambda k: np.linalg.norm(k[0] - target))
            x = self._walk(start, coords, target, STEP_N)
        if x is None:
            raise NoBalance(f"{self.mech.name}: no balance under force {target[:3]} N")
        self._known.append((target, x))
        return self.balance_at(x)

    def _walk(self, w0: np.ndarray, x: np.ndarray, w1: np.ndarray, step: float) -> np.ndarray | None:
        """From the balance x under wrench w0 to the one under w1, in steps of at most ``step``; a step
        the solver misses is walked again in quarter steps, down to 1/64 of ``STEP_N``."""
        steps = np.linalg.norm(w1 - w0) / step
        if not steps <= MAX_STEPS:  # NaN too
            return None
        n = int(np.ceil(steps))
        for i in range(1, max(n, 1) + 1):
            a, b = w0 + (i - 1) / max(n, 1) * (w1 - w0), w0 + i / max(n, 1) * (w1 - w0)
            nxt = self._solve(x, b)
            if nxt is None and step > STEP_N / 64:
                nxt = self._walk(a, x, b, step / 4)
            if nxt is None:
                return None
            x = nxt
        return x

    def _solve(self, start: np.ndarray, wrench: np.ndarray) -> np.ndarray | None:
        with np.errstate(over="ignore", invalid="ignore"):  # an absurd load overflows: that is a None here
            sol = least_squares(
                self._net_wrench, start, args=(wrench[:3], wrench[3:]), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15
            )
        return sol.x if np.all(np.isfinite(sol.fun)) and np.max(np.abs(sol.fun)) <= 1e-9 else None

    def balance_at(self, x: np.ndarray) -> Balance:
        """The bench's state at coordinates x (p and rotation vector; MM3: the angle)."""
        p, R, _, _, lengths, tensions = self.state(x)
        return Balance(
            p,
            R.as_matrix(),
            lengths,
            tensions,
            tensions / self.mech.k_spring,
            p + R.apply(self.point_p),
            np.array(x, dtype=float),
        )
