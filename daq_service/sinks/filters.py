"""What the pipeline adds to a raw reading without replacing it: a low-pass wrench, force limits."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

AXES = ("fx", "fy", "fz", "mx", "my", "mz")
SETTLE_TAU = 3.0  # time constants of valid input before the low-pass output is valid
_TWO_PI = 2.0 * math.pi


class LowPass:
    """First-order low-pass on the wrench at each sample's own time step:
    y_k = y_(k-1) + a_k (x_k - y_(k-1)), a_k = 1 - exp(-2 pi fc dt_k).

    dt_k comes from consecutive samples' device time (``Sample.t_device``), or from the host's
    receipt time (``t_mono``) when the device time does not increase, or the previous step when
    neither does; so the cut-off is what it says at any rate (500 Hz CAN, 1 kHz serial, jitter),
    not only at the rate someone configured. Its delay is the time constant tau = 1 / (2 pi fc)
    at low frequencies (16 ms at 10 Hz); at fc it attenuates by 3 dB and lags 45 degrees.

    Valid samples only go in. An invalid one (or one with a non-finite number) resets the
    filter and comes out as it came in, invalid; so does a gap in the input longer than the
    settling time. After a reset the output starts at the first valid sample and is marked
    valid only once ``SETTLE_TAU`` (3) time constants of device time of consecutive valid input
    have gone by: the first sample's weight in the output is then exp(-3) = 5 % of its noise,
    below the filter's own steady-state noise (sqrt(a / (2 - a)) of the raw, 13-18 % at 5-10 Hz
    on 1 kHz). A gap of 3 tau is 0.48 / fc, just under half a period at fc: a device slower than
    about 2.1 fc (a cut-off near or above its Nyquist frequency) resets the filter at every
    sample, and the output is never valid. The raw wrench is always published beside it."""

    def __init__(self, cutoff_hz: float, settle_tau: float = SETTLE_TAU) -> None:
        if not (math.isfinite(cutoff_hz) and cutoff_hz > 0):
            raise ValueError(f"low-pass cut-off must be a positive number of Hz, not {cutoff_hz!r}")
        self.cutoff_hz = cutoff_hz
        self.delay_s = 1.0 / (_TWO_PI * cutoff_hz)
        self.settle_s = settle_tau * self.delay_s
        self.reset()

    def reset(self) -> None:
        self._y: np.ndarray | None = None
        self._t_device = self._t_mono = math.nan
        self._dt = math.nan
        self._settled_s = 0.0

    def _step(self, t_device: float, t_mono: float) -> float:
        dt = t_device - self._t_device
        if not dt > 0:
            dt = t_mono - self._t_mono
        if not dt > 0:
            dt = self._dt
        return dt

    def update(self, wrench: np.ndarray, valid: bool, t_device: float, t_mono: float) -> tuple[np.ndarray, bool]:
        """The filtered wrench for one sample and whether it is valid."""
        x = np.asarray(wrench, dtype=float)
        if not valid or not np.all(np.isfinite(x)):
            self.reset()
            return x, False
        dt = self._step(t_device, t_mono) if self._y is not None else math.nan
        if self._y is None or not dt > 0 or dt > self.settle_s:
            self.reset()
            self._y = x.copy()
        else:
            self._y = self._y + (1.0 - math.exp(-_TWO_PI * self.cutoff_hz * dt)) * (x - self._y)
            self._settled_s += dt
            self._dt = dt
        self._t_device, self._t_mono = t_device, t_mono
        return self._y.copy(), self._settled_s >= self.settle_s


@dataclass(frozen=True)
class Limits:
    """Per-axis thresholds on |force| (N) and |torque| (N m), as F/T sensors' threshold monitoring."""

    force_n: tuple[float, float, float] = (math.inf,) * 3
    torque_nm: tuple[float, float, float] = (math.inf,) * 3

    def exceeded(self, force: np.ndarray, torque: np.ndarray) -> tuple[str, ...]:
        values = np.abs(np.concatenate([force, torque]))
        limits = np.array([*self.force_n, *self.torque_nm])
        return tuple(AXES[i] for i in np.flatnonzero(values > limits))
