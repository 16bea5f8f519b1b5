"""Readings to zenoh. Key expressions, written down once:

    miri/<device>/measured_cf   wrench at P, B frame (JSON)
    miri/<device>/measured_cp   pose of P and A (JSON)
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import zenoh

from daq_service.reading import Reading

KEY_PREFIX = "miri"


def key(device_id: str, topic: str) -> str:
    return f"{KEY_PREFIX}/{device_id}/{topic}"


def zenoh_config(listen: Sequence[str], connect: Sequence[str], config_file: Path | None = None,
                 mode: str = "peer") -> zenoh.Config:
    """A zenoh configuration: the file's (if any), with scouting by multicast off and our endpoints."""
    conf = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return conf


class ZenohSink:
    name = "zenoh"

    def __init__(self, session: zenoh.Session, device_id: str) -> None:
        # Reliable and blocking: a stalled network holds this sink's thread, never the acquisition
        # loop, whose queue in front of the sink drops (and counts) what cannot be sent.
        opts = {"encoding": zenoh.Encoding.APPLICATION_JSON, "congestion_control": zenoh.CongestionControl.BLOCK,
                "reliability": zenoh.Reliability.RELIABLE, "express": True}
        self._cf = session.declare_publisher(key(device_id, "measured_cf"), priority=zenoh.Priority.REAL_TIME, **opts)
        self._cp = session.declare_publisher(key(device_id, "measured_cp"), **opts)

    def handle(self, reading: Reading) -> None:
        self._cf.put(json.dumps(reading.measured_cf()))
        self._cp.put(json.dumps(reading.measured_cp()))

    def close(self) -> None:
        self._cf.undeclare()
        self._cp.undeclare()
