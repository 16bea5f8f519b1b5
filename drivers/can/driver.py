"""CAN driver: any python-can bus (SocketCAN, slcan, socketcand, PCAN, Kvaser, virtual, ...).

The bus is built from configuration handed to ``can.Bus`` as it is (interface, channel, bitrate and
any interface option), so a new adapter needs no code. Frames are decoded against ``miri.dbc`` and
assembled per cycle (``assembler``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from typing import Any

import can
import numpy as np

from drivers.base import DeviceNotFound, DriverCounters, Sample, Status
from drivers.can.assembler import Cycle, CycleAssembler
from drivers.can.channels import ChannelConfig, default_channels
from drivers.can.protocol import FrameError, decode

# python-can's socketcand client warns on every TCP read that ends mid-frame, which is normal.
logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)

SILENCE_S = 1.0  # no frame at all for this long: the adapter or the gateway is gone
STATUS_SATURATED, STATUS_FAULT = 0x1, 0x2


class CanDriver:
    def __init__(self, bus: dict[str, Any], channel_names: Sequence[str],
                 channels: Sequence[ChannelConfig] | None = None, stuck_after: int = 200) -> None:
        self.bus_config = dict(bus)
        self.channel_names = tuple(channel_names)
        channels = list(channels) if channels else default_channels(self.channel_names)
        by_cable = {c.cable: c for c in channels}
        unknown = sorted(set(by_cable) - set(self.channel_names))
        missing = [n for n in self.channel_names if n not in by_cable]
        if unknown or missing or len(by_cable) != len(channels):
            raise ValueError(f"CAN channels must map each cable once: missing {missing}, unknown {unknown}")
        self.channels = [by_cable[n] for n in self.channel_names]
        self._scale = np.array([c.m_per_count for c in self.channels])
        self._offset = np.array([c.offset for c in self.channels])
        self._low = np.array([c.range_m[0] for c in self.channels])
        self._high = np.array([c.range_m[1] for c in self.channels])
        self.stuck_after = stuck_after
        self.counters = DriverCounters()
        self.assembler = CycleAssembler([(c.kind, c.node) for c in self.channels])
        self._bus: can.BusABC | None = None
        self._last_seq: int | None = None
        self._last_frame = 0.0
        self._same = np.zeros(len(self.channels), dtype=np.int64)
        self._previous: np.ndarray | None = None

    def open(self) -> None:
        try:
            self._bus = can.Bus(**self.bus_config)
        except (can.CanError, OSError, ValueError) as exc:
            raise DeviceNotFound(f"CAN bus {self.bus_config} cannot be opened: {exc}") from exc
        self._last_frame = time.monotonic()
        self._last_seq = None

    def close(self) -> None:
        if self._bus is not None:
            try:
                self._bus.shutdown()
            except (can.CanError, OSError):
                pass
            self._bus = None

    def read(self, timeout: float) -> Sample | None:
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            try:
                msg = self._bus.recv(remaining)
            except (can.CanError, OSError, ValueError) as exc:
                raise DeviceNotFound(f"CAN bus {self.bus_config.get('interface')} failed: {exc}") from exc
            now = time.monotonic()
            if msg is None:
                if now - self._last_frame > SILENCE_S:
                    raise DeviceNotFound(f"no CAN frames for {now - self._last_frame:.1f} s")
                continue
            self._last_frame = now
            if (sample := self.feed(msg, now)) is not None:
                return sample

    def feed(self, msg: can.Message, now: float) -> Sample | None:
        """One frame in; the sample it completes, if any (also for replaying a log)."""
        if msg.is_error_frame:
            self.counters.bus_errors += 1
            return None
        try:
            frame = decode(msg.arbitration_id, bytes(msg.data))
        except FrameError:
            self.counters.bad_frames += 1
            return None
        if frame is None:
            return None
        before = self.assembler.counters.missing_frames
        cycle = self.assembler.add(frame)
        self.counters.missing_frames += self.assembler.counters.missing_frames - before
        return None if cycle is None else self._to_sample(cycle, now)

    def _to_sample(self, cycle: Cycle, t_mono: float) -> Sample:
        self.counters.frames += 1
        values = cycle.counts * self._scale + self._offset
        status = Status(0)
        if np.any(cycle.status & STATUS_SATURATED) or np.any((values < self._low) | (values > self._high)):
            status |= Status.SATURATED
        if np.any(cycle.status & STATUS_FAULT):
            status |= Status.SENSOR_FAULT
        if cycle.missing:
            status |= Status.INCOMPLETE
        if self._stuck(cycle):
            status |= Status.STUCK
        if self._last_seq is not None:
            lost = (cycle.counter - self._last_seq - 1) % 2**32
            if lost:
                self.counters.gaps += lost
                status |= Status.GAP_BEFORE
        self._last_seq = cycle.counter
        return Sample(cycle.counter, t_mono, time.time(), cycle.device_time_us * 1e-6, values, status)

    def _stuck(self, cycle: Cycle) -> bool:
        """A channel that repeats its count ``stuck_after`` times in a row, while a live sensor's
        noise moves it every few samples, has stopped measuring."""
        if not self.stuck_after or cycle.missing:
            return False
        if self._previous is not None:
            same = cycle.counts == self._previous
            self._same = np.where(same, self._same + 1, 0)
            newly = int(np.sum(self._same == self.stuck_after))
            self.counters.stuck += newly
        self._previous = cycle.counts.copy()
        return bool(np.any(self._same >= self.stuck_after))
