"""What the pipeline adds to a raw reading without replacing it: a low-pass wrench, force limits."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

AXES = ("fx", "fy", "fz", "mx", "my", "mz")


class LowPass:
    """First-order low-pass on the wrench, y += a (x - y), a = 1 - exp(-2 pi fc / fs).

    Its delay is the time constant, 1 / (2 pi fc) at low frequencies (16 ms at 10 Hz); at fc it
    attenuates by 3 dB and lags 45 degrees. The raw wrench is always published beside it."""

    def __init__(self, cutoff_hz: float, rate_hz: float) -> None:
        if not 0 < cutoff_hz < rate_hz / 2:
            raise ValueError(f"low-pass cut-off must be between 0 and half the sample rate ({rate_hz / 2} Hz)")
        self.cutoff_hz = cutoff_hz
        self.alpha = 1.0 - math.exp(-2.0 * math.pi * cutoff_hz / rate_hz)
        self.delay_s = 1.0 / (2.0 * math.pi * cutoff_hz)
        self._y: np.ndarray | None = None

    def __call__(self, wrench: np.ndarray) -> np.ndarray:
        if self._y is None or not np.all(np.isfinite(self._y)):
            self._y = wrench.copy()
        else:
            self._y = self._y + self.alpha * (wrench - self._y)
        return self._y


@dataclass(frozen=True)
class Limits:
    """Per-axis thresholds on |force| (N) and |torque| (N m), as F/T sensors' threshold monitoring."""

    force_n: tuple[float, float, float] = (math.inf,) * 3
    torque_nm: tuple[float, float, float] = (math.inf,) * 3

    def exceeded(self, force: np.ndarray, torque: np.ndarray) -> tuple[str, ...]:
        values = np.abs(np.concatenate([force, torque]))
        limits = np.array([*self.force_n, *self.torque_nm])
        return tuple(AXES[i] for i in np.flatnonzero(values > limits))
