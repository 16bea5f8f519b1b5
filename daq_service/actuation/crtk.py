"""CRTK commands over zenoh, under ``miri/<device>/``: each a JSON body put on its key.

    state_command   {"command": "enable" | "disable" | "home" | "pause" | "resume"}
    move_cp         {"position": [x, y, z], "orientation": [x, y, z, w]}   P in B (m); A in B
    servo_cp        the same, followed at once (never busy), held by the watchdog when they stop
    move_jp         {"position": [...]}   the motors' angles (rad), in cable order
    servo_jp        the same, followed at once

Taken only when the service runs with ``--accept-commands`` (``[actuation] accept_commands``):
commands move hardware. A refused command publishes an event on ``miri/<device>/events`` with
the reason; every command taken is logged with its source (the zenoh session that put it, when
its put said so, and the body's own ``"source"`` if it names one). Whether a console may put on
these keys at all is zenoh's access control (see the TLS and access-control example).
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import orjson
import zenoh

from daq_service.actuation.controller import COMMANDS, Actuator, Refused
from daq_service.sinks.zenoh_sink import key

log = logging.getLogger(__name__)


class CrtkCommands:
    """The command keys' subscribers, feeding one ``Actuator``."""

    def __init__(self, session: zenoh.Session, device_id: str, actuator: Actuator) -> None:
        self.actuator = actuator
        self.received = 0
        self.refused = 0
        self._subs = [session.declare_subscriber(key(device_id, c), self._handler(c)) for c in COMMANDS]

    def _handler(self, command: str) -> Callable[[zenoh.Sample], None]:
        def on(sample: zenoh.Sample) -> None:
            self.received += 1
            source = _source(sample)
            try:
                body = orjson.loads(sample.payload.to_bytes())
            except orjson.JSONDecodeError as exc:
                body = None
                why = f"{command}: the body is not JSON ({exc}): give a JSON object"
                self.refused += 1
                log.warning("refused %s from %s: %s", command, source, why)
                self.actuator.refuse(command, source, why)
                return
            if isinstance(body, dict) and isinstance(body.get("source"), str):
                source = f"{source} ({body['source'][:80]})"
            try:
                self.actuator.submit(command, body, source)
            except Refused:
                self.refused += 1  # the actuator published the event with the reason

        return on

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def _source(sample: zenoh.Sample) -> str:
    info = sample.source_info
    sid = getattr(info, "source_id", None) if info is not None else None
    return f"zenoh {sid}" if sid is not None else "zenoh"
