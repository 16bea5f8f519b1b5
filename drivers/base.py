"""The driver contract: what every transport hands to the acquisition loop.

``DriverBase`` owns what every transport needs the same way, as python-can's ``BusABC.recv``
wraps each backend's ``_recv_internal``: the read deadline (a driver's ``_read_once`` is called
until a sample comes or the time is up, so a port that delivers only garbage still returns), and
the device's clock (``drivers.clock``: sequence wraps and restarts, device-time wraps, the
device-to-host time mapping).
"""

from __future__ import annotations

import abc
import enum
import math
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


class Status(enum.IntFlag):
    """Status bits of a sample. The low byte travels on the wire; the rest the driver sets."""

    SATURATED = 1 << 0  # a channel beyond its range
    SENSOR_FAULT = 1 << 1  # the device reports a channel it cannot read
    DEVICE_OVERRUN = 1 << 2  # the device dropped samples of its own
    GAP_BEFORE = 1 << 8  # frames were lost between this sample and the previous one
    INCOMPLETE = 1 << 9  # a channel's frame is missing from this cycle
    STUCK = 1 << 10  # a channel has repeated the same count for too long
    DEVICE_RESTART = 1 << 11  # the device's sequence started again (a reset): a new epoch of its clock

    @property
    def unusable(self) -> bool:
        return bool(self._value_ & _UNUSABLE)

    @classmethod
    def of(cls, bits: int) -> Status:
        """The status of these bits; the common ones made once (an enum's call costs a microsecond,
        and the loop makes one a sample)."""
        try:
            return _STATUS[bits]
        except KeyError:
            return cls(bits)


# The same bits as plain ints, for the per-sample path (an IntFlag's & and | go through enum's
# Python code, a microsecond each).
SATURATED, SENSOR_FAULT, DEVICE_OVERRUN = int(Status.SATURATED), int(Status.SENSOR_FAULT), int(Status.DEVICE_OVERRUN)
GAP_BEFORE, INCOMPLETE, STUCK = int(Status.GAP_BEFORE), int(Status.INCOMPLETE), int(Status.STUCK)
DEVICE_RESTART = int(Status.DEVICE_RESTART)
_UNUSABLE = SATURATED | SENSOR_FAULT | INCOMPLETE | STUCK
_STATUS = {b: Status(b) for b in (0, GAP_BEFORE, DEVICE_RESTART | GAP_BEFORE, SATURATED, INCOMPLETE)}
WIRE_STATUS_MASK = 0xFF


@dataclass(frozen=True, slots=True)
class Sample:
    """One cycle of every channel.

    ``values`` are in SI (m of spring elongation from the spring's free length, or rad for an
    encoder); ``t_mono`` and ``t_wall`` are taken when the driver received the frame (or are the
    adapter's hardware timestamp where it gives one). Out of ``DriverBase.read``, ``seq`` counts
    up without wrapping, across device restarts too, and ``t_device`` (s) is unwrapped and
    continuous; ``t_device_host`` is the device's time mapped onto the host's unix clock (offset
    and drift estimated online, ``drivers.clock``), NaN until the mapping has enough samples.
    ``gravity`` (m/s^2, B frame, 3) is set by a driver that knows the base's orientation at the
    sample (the simulator, which turns its bench; a recording's replay); None for the rest.
    """

    seq: int
    t_mono: float
    t_wall: float
    t_device: float
    values: np.ndarray
    status: Status
    t_device_host: float = math.nan
    gravity: np.ndarray | None = None


@dataclass
class DriverCounters:
    frames: int = 0
    bad_frames: int = 0  # CRC failures, undecodable frames, wrong channel count
    gaps: int = 0  # samples missing by sequence number
    reconnects: int = 0
    missing_frames: int = 0  # CAN: channel frames absent from their cycle
    bus_errors: int = 0  # CAN error frames
    stuck: int = 0  # times a channel was found stuck
    restarts: int = 0  # the device's sequence started again
    overruns: int = 0  # samples the device itself flagged DEVICE_OVERRUN
    duplicates: int = 0  # samples that repeated the previous sequence number (dropped)

    def as_dict(self) -> dict[str, int]:
        return dict(vars(self))


@dataclass(frozen=True)
class ChannelScale:
    """counts -> SI: value = counts * scale + offset."""

    scale: float = 1e-7
    offset: float = 0.0


class DriverError(Exception):
    """Base of driver errors; ``code`` is stable for programs, the message for people."""

    code = "driver_error"


class DeviceNotFound(DriverError):
    code = "device_not_found"


class ProtocolError(DriverError):
    code = "protocol_error"


class EndOfStream(DriverError):
    """A recording has no more samples (the replay driver): not a fault, the end."""

    code = "end_of_stream"


@runtime_checkable
class Driver(Protocol):
    channel_names: tuple[str, ...]
    counters: DriverCounters

    def open(self) -> None: ...

    def read(self, timeout: float) -> Sample | None:
        """The next sample, or None when none came within ``timeout`` seconds; raises
        ``EndOfStream`` at the end of a recording and ``DriverError`` when the device failed."""

    def close(self) -> None: ...


class DriverBase(abc.ABC):
    """What every driver shares: the read deadline and the device's clock.

    A driver implements ``open``, ``close`` and ``_read_once(timeout)``, which returns the next
    sample as the wire gives it (raw sequence number and device time) or None, and must itself
    return within about ``timeout`` whatever bytes arrive. ``seq_modulo`` and
    ``device_time_wrap_s`` describe the wire's counters."""

    seq_modulo: int = 1 << 32
    device_time_wrap_s: float | None = None

    def __init__(self, channel_names: Iterable[str]) -> None:
        from drivers.clock import DeviceClock

        self.channel_names = tuple(channel_names)
        self.counters = DriverCounters()
        self.clock = DeviceClock(self.seq_modulo, self.device_time_wrap_s)

    @abc.abstractmethod
    def open(self) -> None: ...

    @abc.abstractmethod
    def close(self) -> None: ...

    @abc.abstractmethod
    def _read_once(self, timeout: float) -> Sample | None: ...

    def transport_counters(self) -> dict[str, int]:
        """Counters of this transport's own (a CAN assembler's late or repeated frames, ...)."""
        return {}

    def read(self, timeout: float) -> Sample | None:
        deadline = time.monotonic() + timeout
        while True:
            raw = self._read_once(max(deadline - time.monotonic(), 0.0))
            if raw is not None and (sample := self.clock.stamp(raw, self.counters)) is not None:
                return sample
            if time.monotonic() >= deadline:
                return None
