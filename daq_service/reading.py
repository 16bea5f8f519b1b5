"""A reading: one sample's estimate with its timestamps, and the wire forms of it."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from drivers.base import Sample
from estimators.estimator import Estimate, Reference

if TYPE_CHECKING:
    from daq_service.bench.calibration import Fit

Vector = npt.NDArray[np.float64]


def _finite(v: Iterable[float]) -> list[float | None]:
    """JSON has no NaN: an undefined sigma (an invalid estimate) is null."""
    return [float(x) if math.isfinite(x) else None for x in v]


def _tolist(a: np.ndarray | None) -> list[Any] | None:
    """An array as a list; an absent one (an estimate without sigmas or lengths) is null."""
    return None if a is None else a.tolist()


@dataclass(frozen=True, slots=True, init=False)
class Reading:
    """``force``, ``torque``, ``displacement`` and their sigmas are tared and calibrated (the
    estimate's own when no calibration is active); ``estimate`` is the estimator's own.

    The constructor takes None for any of those five for "the estimate's own" (hence an
    ``__init__`` of its own: the attributes are always arrays, the arguments may be None).

    ``offsets`` and ``correction`` are the tare (m, one per channel) and the calibration the reading
    was computed with: the pipeline's own objects, by reference (each swapped whole, never changed in
    place), so a recorder behind the loop writes a change of either at exactly the sample it first
    applied to. None when the reading was made elsewhere (a test's, an offline estimate's). So is
    ``gravity``, the gravity in B the reading was estimated under (never changed in place either;
    None when the base's orientation was unknown: the reading is then invalid), and ``reference``,
    the estimator's reference that goes with ``offsets``."""

    sample: Sample
    estimate: Estimate
    valid: bool
    reason: str
    force: Vector  # N; the estimate's when no calibration is active
    displacement: Vector  # m
    exceeded: tuple[str, ...]  # axes beyond the configured limits
    torque: Vector  # N m about P
    sigma_force: Vector | None  # 1 sigma per axis, N (None when the estimate has none)
    sigma_torque: Vector | None  # N m
    offsets: Vector | None  # m, the tare subtracted from the sample's values; None: not said
    correction: Fit | None  # the calibration applied; None: none (or not said)
    gravity: Vector | None  # m/s^2, B frame: the gravity it was estimated under; None: unknown, or not said
    reference: Reference | None  # the estimator's reference with the offsets (the tare's gravity, A's body)

    def __init__(
        self,
        sample: Sample,
        estimate: Estimate,
        valid: bool,
        reason: str,
        force: Vector | None = None,
        displacement: Vector | None = None,
        exceeded: tuple[str, ...] = (),
        torque: Vector | None = None,
        sigma_force: Vector | None = None,
        sigma_torque: Vector | None = None,
        offsets: Vector | None = None,
        correction: Fit | None = None,
        gravity: Vector | None = None,
        reference: Reference | None = None,
    ) -> None:
        init = object.__setattr__  # frozen
        init(self, "sample", sample)
        init(self, "estimate", estimate)
        init(self, "valid", valid)
        init(self, "reason", reason)
        init(self, "force", estimate.force if force is None else force)
        init(self, "displacement", estimate.displacement if displacement is None else displacement)
        init(self, "exceeded", exceeded)
        init(self, "torque", estimate.torque if torque is None else torque)
        init(self, "sigma_force", estimate.sigma_force if sigma_force is None else sigma_force)
        init(self, "sigma_torque", estimate.sigma_torque if sigma_torque is None else sigma_torque)
        init(self, "offsets", offsets)
        init(self, "correction", correction)
        init(self, "gravity", gravity)
        init(self, "reference", reference)

    @property
    def seq(self) -> int:
        return self.sample.seq

    # The zenoh streams' messages. Their vectors are numpy arrays, as the wire's encoder
    # (``zenoh_sink.dumps``, orjson) takes them: no list is made per sample.
    def measured_cf(self) -> dict[str, Any]:
        return {
            "t": self.sample.t_wall,
            "seq": self.seq,
            "force": self.force,
            "torque": self.torque,
            "frame": "B",
            "valid": self.valid,
            **({"limits_exceeded": list(self.exceeded)} if self.exceeded else {}),
        }

    def measured_js(self, names: tuple[str, ...]) -> dict[str, Any]:
        e = self.estimate
        return {
            "t": self.sample.t_wall,
            "seq": self.seq,
            "name": names,
            "length": e.lengths,
            "elongation": e.elongations,
            "tension": e.tensions,
            "valid": self.valid,
        }

    def measured_cp(self) -> dict[str, Any]:
        e = self.estimate
        return {
            "t": self.sample.t_wall,
            "seq": self.seq,
            "position": e.position,
            "orientation": e.orientation,
            "valid": self.valid,
        }

    def as_dict(self) -> dict[str, Any]:
        """Everything, JSON-safe: an undefined number (an estimate that failed) is null."""
        e, s = self.estimate, self.sample
        return {
            k: _finite(v) if isinstance(v, list) and v and isinstance(v[0], float) else v
            for k, v in self._fields(e, s).items()
        }

    def _fields(self, e: Estimate, s: Sample) -> dict[str, Any]:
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
            "gravity": _tolist(self.gravity),
            "tensions": e.tensions.tolist(),
            "elongations": e.elongations.tolist(),
            "sigma_force": _tolist(self.sigma_force),
            "sigma_torque": _tolist(self.sigma_torque),
            "sigma_force_uncalibrated": _tolist(e.sigma_force),
            "residual_m": e.residual_m if math.isfinite(e.residual_m) else None,
            "chi2": e.chi2 if math.isfinite(e.chi2) else None,
            "status": int(s.status),
            "valid": self.valid,
            "reason": self.reason,
            "limits_exceeded": list(self.exceeded),
        }
