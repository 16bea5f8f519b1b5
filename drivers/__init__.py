"""Drivers turn bytes from a device into ``Sample`` objects in SI units."""

from drivers.base import (
    ChannelScale,
    DeviceNotFound,
    Driver,
    DriverCounters,
    DriverError,
    ProtocolError,
    Sample,
    Status,
)
from drivers.registry import DRIVERS, create_driver

__all__ = [
    "DRIVERS",
    "ChannelScale",
    "DeviceNotFound",
    "Driver",
    "DriverCounters",
    "DriverError",
    "ProtocolError",
    "Sample",
    "Status",
    "create_driver",
]
