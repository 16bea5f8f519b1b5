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
    """``force`` and ``displacement`` are tared and calibrated; ``estimate`` is the estimator's own."""

    sample: Sample
    estimate: Estimate
    valid: bool
    reason: str
    force: object = None  # np.ndarray; the estimate's when no calibration is active
    displacement: object = None
    exceeded: tuple[str, ...] = ()  # axes beyond the configured limits

    def __post_init__(self) -> None:
        if self.force is None:
            object.__setattr__(self, "force", self.estimate.force)
        if self.displacement is None:
            object.__setattr__(self, "displacement", self.estimate.displacement)

    @property
    def seq(self) -> int:
        return self.sample.seq

    def measured_cf(self) -> dict:
        e = self.estimate
        return {"t": self.sample.t_wall, "seq": self.seq, "force": self.force.tolist(), "torque": e.torque.tolist(),
                "frame": "B", "valid": self.valid, **({"limits_exceeded": list(self.exceeded)} if self.exceeded else {})}

    def measured_js(self, names: tuple[str, ...]) -> dict:
        e = self.estimate
        return {"t": self.sample.t_wall, "seq": self.seq, "name": list(names), "length": e.lengths.tolist(),
                "elongation": e.elongations.tolist(), "tension": e.tensions.tolist(), "valid": self.valid}

    def measured_cp(self) -> dict:
        e = self.estimate
        return {"t": self.sample.t_wall, "seq": self.seq, "position": e.position.tolist(),
                "orientation": e.orientation.tolist(), "valid": self.valid}

    def as_dict(self) -> dict:
        """Everything, JSON-safe: an undefined number (an estimate that failed) is null."""
        e, s = self.estimate, self.sample
        return {k: _finite(v) if isinstance(v, list) and v and isinstance(v[0], float) else v
                for k, v in self._fields(e, s).items()}

    def _fields(self, e, s) -> dict:
        return {
            "t": s.t_wall, "t_device": s.t_device,
            "t_device_host": s.t_device_host if math.isfinite(s.t_device_host) else None, "seq": s.seq, "frame": "B",
            "force": self.force.tolist(), "torque": e.torque.tolist(),
            "position": e.position.tolist(), "displacement": self.displacement.tolist(),
            "force_uncalibrated": e.force.tolist(), "displacement_uncalibrated": e.displacement.tolist(),
            "spring_stretch": s.values.tolist(),
            "orientation": e.orientation.tolist(),
            "tensions": e.tensions.tolist(), "elongations": e.elongations.tolist(),
            "sigma_force": e.sigma_force.tolist(), "sigma_torque": e.sigma_torque.tolist(),
            "residual_m": e.residual_m if math.isfinite(e.residual_m) else None,
            "chi2": e.chi2 if math.isfinite(e.chi2) else None,
            "status": int(s.status), "valid": self.valid, "reason": self.reason,
            "limits_exceeded": list(self.exceeded),
        }
