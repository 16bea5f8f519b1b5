"""Driver types by name, imported only when built (a transport's dependency is needed only then)."""

from __future__ import annotations

import importlib
from typing import Any

from drivers.base import Driver, DriverError

DRIVERS: dict[str, tuple[str, str]] = {
    "can": ("drivers.can.driver", "CanDriver"),
    "mcap_replay": ("drivers.mcap_replay", "McapReplayDriver"),
    "replay": ("drivers.can.replay", "ReplayDriver"),
    "serial": ("drivers.serial.driver", "SerialDriver"),
    "sim": ("drivers.sim", "SimDriver"),
}


def create_driver(kind: str, **options: Any) -> Driver:
    if kind not in DRIVERS:
        raise DriverError(f"unknown driver type {kind!r}; known: {', '.join(DRIVERS)}")
    module, cls = DRIVERS[kind]
    return getattr(importlib.import_module(module), cls)(**options)
