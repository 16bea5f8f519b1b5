"""A reading: one sample's estimate with its timestamps, and the wire forms of it."""

from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.base import Sample
from estimators.estimator import Estimate


def _finite(v) -> list[float | None]:
    """JSON has no NaN: an undefined sigma (an invalid estimate) is null."""
    return [float(x) if math.isfinite(x) else None for x in v]


@dataclass(frozen=True, slots=True)
class Reading:
    """``force``, ``torque``, ``displacement`` and their sigmas are tared and calibrated (the
    estimate's own when no calibration is active); ``estimate`` is the estimator's own."""

    sample: Sample
    estimate: Estimate
    valid: bool
    reason: str
    force: object = None  # np.ndarray; the estimate's when no calibration is active
    displacement: object = None
    exceeded: tuple[str, ...] = ()  # axes beyond the configured limits
    torque: object = None  # np.ndarray, N m about P
    sigma_force: object = None  # np.ndarray, 1 sigma per axis, N
    sigma_torque: object = None  # np.ndarray, N m

    def __post_init__(self) -> None:
        for name in ("force", "displacement", "torque", "sigma_force", "sigma_torque"):
            if getattr(self, name) is None:
                object.__setattr__(self, name, getattr(self.estimate, name))

    @property
    def seq(self) -> int:
        return self.sample.seq

    def measured_cf(self) -> dict:
        return {
            "t": self.sample.t_wall,
            "seq": self.seq,
            "force": self.force.tolist(),
            "torque": self.torque.tolist(),
            "frame": "B",
            "valid": self.valid,
            **({"limits_exceeded": list(self.exceeded)} if self.exceeded else {}),
        }

    def measured_js(self, names: tuple[str, ...]) -> dict:
        e = self.estimate
        return {
            "t": self.sample.t_wall,
            "seq": self.seq,
            "name": list(names),
            "length": e.lengths.tolist(),
            "elongation": e.elongations.tolist(),
            "tension": e.tensions.tolist(),
            "valid": self.valid,
        }

    def measured_cp(self) -> dict:
        e = self.estimate
        return {
            "t": self.sample.t_wall,
            "seq": self.seq,
            "position": e.position.tolist(),
            "orientation": e.orientation.tolist(),
            "valid": self.valid,
        }

    def as_dict(self) -> dict:
        """Everything, JSON-safe: an undefined number (an estimate that failed) is null."""
        e, s = self.estimate, self.sample
        return {
            k: _finite(v) if isinstance(v, list) and v and isinstance(v[0], float) else v
            for k, v in self._fields(e, s).items()
        }

    def _fields(self, e, s) -> dict:
        return {
            "t": s.t_wall,
            "t_device": s.t_device,
            "t_device_host": s.t_device_host if math.isfinite(s.t_device_host) else None,
            "seq": s.seq,
            "frame": "B",
            "force": self.force.tolist(),
            "torque": self.torque.tolist(),
            "position": e.position.tolist(),
            "displacement": self.displacement.tolist(),
            "force_uncalibrated": e.force.tolist(),
            "torque_uncalibrated": e.torque.tolist(),
            "displacement_uncalibrated": e.displacement.tolist(),
            "spring_stretch": s.values.tolist(),
            "orientation": e.orientation.tolist(),
            "tensions": e.tensions.tolist(),
            "elongations": e.elongations.tolist(),
            "sigma_force": self.sigma_force.tolist(),
            "sigma_torque": self.sigma_torque.tolist(),
            "sigma_force_uncalibrated": e.sigma_force.tolist(),
            "residual_m": e.residual_m if math.isfinite(e.residual_m) else None,
            "chi2": e.chi2 if math.isfinite(e.chi2) else None,
            "status": int(s.status),
            "valid": self.valid,
            "reason": self.reason,
            "limits_exceeded": list(self.exceeded),
        }
