"""The driver contract: what every transport hands to the acquisition loop."""

from __future__ import annotations

import enum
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

    @property
    def unusable(self) -> bool:
        return bool(self & (Status.SATURATED | Status.SENSOR_FAULT | Status.INCOMPLETE | Status.STUCK))


WIRE_STATUS_MASK = 0xFF


@dataclass(frozen=True, slots=True)
class Sample:
    """One cycle of every channel.

    ``values`` are in SI (m of spring elongation from the spring's free length, or rad for an
    encoder); ``t_mono`` and ``t_wall`` are taken when the driver received the frame.
    """

    seq: int
    t_mono: float
    t_wall: float
    t_device: float
    values: np.ndarray
    status: Status


@dataclass
class DriverCounters:
    frames: int = 0
    bad_frames: int = 0  # CRC failures, undecodable frames, wrong channel count
    gaps: int = 0  # samples missing by sequence number
    reconnects: int = 0
    missing_frames: int = 0  # CAN: channel frames absent from their cycle
    bus_errors: int = 0  # CAN error frames
    stuck: int = 0  # times a channel was found stuck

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


@runtime_checkable
class Driver(Protocol):
    channel_names: tuple[str, ...]
    counters: DriverCounters

    def open(self) -> None: ...

    def read(self, timeout: float) -> Sample | None:
        """The next sample, or None when none came within ``timeout`` seconds."""

    def close(self) -> None: ...
