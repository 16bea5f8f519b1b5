"""A device's clock as the host sees it: sequence numbers, device time, and their mapping to host time.

Devices count samples and microseconds in fixed-width fields that wrap (the serial frame's u32
sequence, CAN's u32 ``Counter`` and u32 ``DeviceTime``, which wraps every 71.6 minutes), and they
restart (a reset, a firmware update, a power cycle), which sends both counters back to zero.
``DeviceClock`` turns those fields into what consumers need:

- ``seq`` that only counts up: wraps unwrapped; a restart continues from the last sequence
  number (flagged ``DEVICE_RESTART`` and ``GAP_BEFORE``, counted in ``restarts``) instead of
  adding 2^32 missing samples to ``gaps``. A counter that went back is a restart; so is one (or a
  device time) that went forward by more than the host's clock saw pass, which tells a restart
  from a wrap or a gap however far the counters had run;
- ``t_device`` that is continuous: wraps unwrapped, and after a restart the new epoch placed after
  the old one by the host time that passed between them;
- ``t_device_host``: device time on the host's unix clock, from an online fit of offset and drift
  (or as the driver gave it: a device whose clock is the host's, as the simulator paced by it, says
  so in its raw sample's ``t_device_host``, and that is kept).
  The fit uses the lower envelope of (host receipt - device time): receipt is always late by the
  transport's delay, and the least-delayed samples of each second show the clocks' true relation
  (the approach of NTP's and PTP's minimum filters). It is refitted once a second over the last
  minute of those minima, and reset at a restart or when the relation jumps (a second whose
  least-delayed sample is 50 ms off the fit, or a sample received before the fit says it was
  sent: a device clock that paused or was set, a host clock that stepped).

A sample the device flags ``DEVICE_OVERRUN`` (it dropped samples of its own) is a gap too:
``GAP_BEFORE`` is set so the estimator forgets its warm start.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from drivers.base import DEVICE_OVERRUN, DEVICE_RESTART, GAP_BEFORE, DriverCounters, Sample, Status

PLAUSIBLE_SLACK_S = 1.0  # host scheduling, adapters' buffers: how far a device may seem ahead of the host
JUMP_S = 0.05  # the least-delayed sample of a second this far off the fit: the clocks jumped
FIT_BLOCK_S = 1.0  # one minimum of (host - device) per block of device time
FIT_BLOCKS = 60  # the fit spans the last minute
MIN_BLOCKS = 3


class HostTimeMap:
    """t_host ~ t_device + offset + drift (t_device - t_ref), fitted on per-block minimum delays."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._blocks: deque[tuple[float, float]] = deque(maxlen=FIT_BLOCKS)
        self._block_start = math.nan
        self._block_min = math.inf
        self._block_t = math.nan
        self.offset_s = math.nan
        self.drift = 0.0  # s per s (1e-6 is 1 ppm)
        self._t_ref = 0.0

    def add(self, t_device: float, t_host: float) -> None:
        d = t_host - t_device
        if (
            math.isfinite(self.offset_s)
            and abs(t_host - self.to_host(t_device)) > JUMP_S
            and t_host < self.to_host(t_device)
        ):
            # Received before it was sent, by the fit: the clocks' relation jumped (a device clock
            # that paused or was set, a host clock stepped). Start the fit again from here.
            self.reset()
        if not t_device - self._block_start < FIT_BLOCK_S:  # also true for the first (NaN) block
            if math.isfinite(self._block_t):
                if (
                    math.isfinite(self.offset_s)
                    and abs(self._block_t + self._block_min - self.to_host(self._block_t)) > JUMP_S
                ):
                    self._blocks.clear()  # a whole second late by more than a jump: a new relation
                self._blocks.append((self._block_t, self._block_min))
                self._fit()
            self._block_start, self._block_min, self._block_t = t_device, math.inf, math.nan
        if d < self._block_min:
            self._block_min, self._block_t = d, t_device

    def _fit(self) -> None:
        if len(self._blocks) < MIN_BLOCKS:
            t, d = self._blocks[-1]
            self._t_ref, self.offset_s, self.drift = t, d, 0.0
            return
        t, d = np.array(self._blocks).T
        self._t_ref = float(t[-1])
        drift, offset = np.polyfit(t - self._t_ref, d, 1)
        self.offset_s, self.drift = float(offset), float(drift)

    def to_host(self, t_device: float) -> float:
        return t_device + self.offset_s + self.drift * (t_device - self._t_ref)


class DeviceClock:
    def __init__(self, seq_modulo: int = 1 << 32, device_time_wrap_s: float | None = None) -> None:
        self.seq_modulo, self.wrap_s = seq_modulo, device_time_wrap_s
        self.host = HostTimeMap()
        self._raw_seq: int | None = None
        self._raw_t = 0.0
        self._seq = -1
        self._t_offset = 0.0
        self._t_out = 0.0
        self._t_mono = 0.0
        self._period = 0.0  # device time per sample, s (a running mean; 0 until known)

    def stamp(self, raw: Sample, counters: DriverCounters) -> Sample | None:
        """The sample with continuous seq and t_device, or None for a duplicate of the last one."""
        status = int(raw.status)  # plain int bits here: see drivers.base
        if status & DEVICE_OVERRUN:
            counters.overruns += 1
            status |= GAP_BEFORE
        if self._raw_seq is None:
            seq = self._seq + 1
            self._t_offset = self._new_epoch_offset(raw)
        else:
            step = (raw.seq - self._raw_seq) % self.seq_modulo
            if step == 0:
                counters.duplicates += 1
                return None
            dt = raw.t_device - self._raw_t
            elapsed = max(raw.t_mono - self._t_mono, 0.0) + PLAUSIBLE_SLACK_S
            unwrap_s = 0.0  # the device time wrap taken off this step, s (0 when it did not wrap)
            if dt < 0 and self.wrap_s is not None and dt + self.wrap_s <= elapsed:
                unwrap_s = self.wrap_s
                dt += unwrap_s
            # The host's clock tells a restart from a wrap or a gap: a device cannot have moved on by
            # more time, nor by more samples, than the host saw pass.
            skipped_s = (step - 1) * self._period if self._period else 0.0
            restart = step > self.seq_modulo // 2 or dt < 0 or dt > elapsed or skipped_s > elapsed
            if not restart and dt > 0:
                self._period = dt / step if not self._period else 0.99 * self._period + 0.01 * dt / step
            if restart:
                counters.restarts += 1
                status |= DEVICE_RESTART | GAP_BEFORE
                seq = self._seq + 1
                self._t_offset = self._new_epoch_offset(raw)
                self.host.reset()
            else:
                if step > 1:
                    counters.gaps += step - 1
                    status |= GAP_BEFORE
                seq = self._seq + step
                self._t_offset += unwrap_s
        self._raw_seq, self._raw_t, self._seq, self._t_mono = raw.seq, raw.t_device, seq, raw.t_mono
        t_device = raw.t_device + self._t_offset
        self._t_out = t_device
        self.host.add(t_device, raw.t_wall)
        return Sample(
            seq,
            raw.t_mono,
            raw.t_wall,
            t_device,
            raw.values,
            raw.status if status == raw.status else Status.of(status),
            raw.t_device_host if math.isfinite(raw.t_device_host) else self.host.to_host(t_device),
            raw.gravity,
        )

    def _new_epoch_offset(self, raw: Sample) -> float:
        """Device time after a restart or reconnection continues after the last, by the host time between."""
        if self._seq < 0:
            return 0.0
        return self._t_out + max(raw.t_mono - self._t_mono, 0.0) - raw.t_device
