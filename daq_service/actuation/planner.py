"""Goals to motor angles: a pose of P (and A's orientation) -> A's pose -> cable lengths and the
tensions that hold it (``estimators.actuation``) -> each motor's angle, or the reason there is none.

The load the springs measure is taken into the distribution (``force``): the motors then wind in
what the load would stretch, and P stays at its goal under it; the paper's Fig. 16 closes the loop
the same way, on the tension and displacement errors the springs measure.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from estimators.actuation import distribute, motor_angles, pose_for_tip
from estimators.mechanism import Mechanism
from estimators.statics import Model, to3

PLAN_MARGIN = 0.05  # of the tension range: goals keep every cable this far inside it


@dataclass(frozen=True, slots=True)
class Solution:
    """The motor angles (rad) for a goal, with its cables' tensions (N) and lengths (m); or why not."""

    angles: np.ndarray | None
    tensions: np.ndarray | None
    reason: str = ""


class Planner:
    """Goals for one mechanism with motors, under its tension range and a gravity (m/s^2, B frame)."""

    def __init__(self, mech: Mechanism, gravity: np.ndarray | None = None) -> None:
        if mech.motors is None or mech.tension_range_n is None:
            raise ValueError(
                f"mechanism {mech.name!r} has no motors: the actuated mode needs a [cable.motor] table on every "
                "cable and an [actuation] table (for example the packaged mm2_bench_ii_motors)"
            )
        self.mech = mech
        self.t_min, self.t_max = mech.tension_range_n  # outside it: a fault
        # Goals are planned inside it by a margin: the tensions a goal needs are reached through the
        # drives' following and latency, and a plan at the limit would fault on the way.
        margin = PLAN_MARGIN * (self.t_max - self.t_min)
        self.plan_min, self.plan_max = self.t_min + margin, self.t_max - margin
        self.gravity = mech.gravity if gravity is None else np.asarray(gravity, float)
        self.model = Model(mech)  # built once: a servo stream solves a goal a setpoint
        self.model.weight = mech.mass_kg * to3(self.gravity)

    def solve(
        self,
        position: np.ndarray,
        rotation: np.ndarray,
        force: np.ndarray | None = None,
        prefer: np.ndarray | None = None,
    ) -> Solution:
        """P at ``position`` (m, B frame), A turned by ``rotation`` (3x3, A to B), under ``force`` at
        P, the tensions nearest ``prefer`` (N; the middle of the range if None), each within the
        range less its margin (``plan_min``, ``plan_max``)."""
        mech = self.mech
        p = pose_for_tip(mech, position, rotation)
        d = distribute(mech, p, rotation, self.plan_min, self.plan_max, force=force, prefer=prefer, model=self.model)
        if d.tensions is None:
            return Solution(None, None, d.reason)
        angles, why = motor_angles(mech, d.lengths, d.tensions, self.model)
        if angles is None:
            return Solution(None, None, why)
        return Solution(angles, d.tensions)


def parse_cp(payload: object) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A CRTK ``move_cp``/``servo_cp`` body: ``{"position": [x, y, z], "orientation": [x, y, z, w]}``
    (P in B, m; A in B, a unit quaternion; orientation optional: upright) -> (position, rotation
    matrix, unit quaternion). A ValueError that names what is wrong."""
    if not isinstance(payload, dict) or "position" not in payload:
        raise ValueError('give {"position": [x, y, z]} (P in B, m) and optionally "orientation": [x, y, z, w]')
    position = _numbers(payload["position"], "position", (3,))
    if not np.all(np.abs(position) < 1.0):
        raise ValueError(f"position {position.tolist()} m: a goal beyond a metre; give metres (P in B)")
    q = payload.get("orientation")
    if q is None:
        return position, np.eye(3), np.array([0.0, 0.0, 0.0, 1.0])
    quat = _numbers(q, "orientation", (4,))
    norm = float(np.linalg.norm(quat))
    if not abs(norm - 1.0) < 1e-3:
        raise ValueError(f"orientation {quat.tolist()}: not a unit quaternion [x, y, z, w] (norm {norm:.4g})")
    quat = quat / norm
    return position, Rotation.from_quat(quat).as_matrix(), quat


def parse_jp(payload: object, n: int) -> np.ndarray:
    """A CRTK ``move_jp``/``servo_jp`` body: ``{"position": [...]}``, the motors' angles (rad) in cable order."""
    if not isinstance(payload, dict) or "position" not in payload:
        raise ValueError(f'give {{"position": [...]}}: {n} motor angles (rad), in cable order')
    return _numbers(payload["position"], "position", (n,))


def _numbers(value: object, name: str, sizes: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        a = np.empty(0)
    if a.ndim != 1 or a.size not in sizes or not np.all(np.isfinite(a)):
        want = " or ".join(str(s) for s in sizes)
        raise ValueError(f"{name} {value!r}: give {want} finite numbers")
    return a
