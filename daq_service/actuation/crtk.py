"""CRTK commands over zenoh, under ``miri/<device>/``: each a JSON body put on its key.

    state_command   {"command": "enable" | "disable" | "home" | "pause" | "resume"}
    move_cp         {"position": [x, y, z], "orientation": [x, y, z, w]}   P in B (m); A in B
    servo_cp        the same, followed at once (never busy), held by the watchdog when they stop
    move_jp         {"position": [...]}   the motors' angles (rad), in cable order
    servo_jp        the same, followed at once

Servo setpoints are the newest wins: each key's newest body is taken by a thread of its own as soon
as the one before it is solved and taken by the loop, and one that a newer one overtook before it
was taken is dropped (counted in ``superseded``): a console streaming faster than goals can be
solved, or than the loop's rate, gets no growing lag and costs one solve a control cycle. The
other commands are taken in order, as they come.

Taken only when the service runs with ``--accept-commands`` (``[actuation] accept_commands``):
commands move hardware. A refused command publishes an event on ``miri/<device>/events`` with
the reason; every command taken is logged with its source (the zenoh session that put it, when
its put said so, and the body's own ``"source"`` if it names one). Whether a console may put on
these keys at all is zenoh's access control (see the TLS and access-control example).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

import orjson
import zenoh

from daq_service.actuation.controller import COMMANDS, Actuator, Refused
from daq_service.sinks.zenoh_sink import key

log = logging.getLogger(__name__)
SERVO_TAKEN_WAIT_S = 0.05  # the servo thread waits this long at most for the loop to take its setpoint


class Dispatch:
    """Commands to one ``Actuator`` from any transport: servo setpoints newest-wins, on a thread of
    their own; the others in order, as they come. Each comes with a ``decode`` that makes its body
    (JSON, CDR) only when it is taken, so that a setpoint overtaken costs nothing to decode."""

    def __init__(self, actuator: Actuator) -> None:
        self.actuator = actuator
        self.received = 0
        self.refused = 0
        self.superseded = 0  # servo setpoints overtaken by a newer one before they were taken
        self._newest: dict[str, tuple[Callable[[], Any], str]] = {}  # servo key -> its newest (decode, source)
        self._ready = threading.Event()
        self._stop = False
        self._servo_thread = threading.Thread(target=self._serve, name="crtk-servo", daemon=True)
        self._servo_thread.start()

    def offer(self, command: str, decode: Callable[[], Any], source: str) -> None:
        self.received += 1
        if command.startswith("servo_"):
            if self._newest.get(command) is not None:
                self.superseded += 1
            self._newest[command] = (decode, source)
            self._ready.set()
            return
        self._take(command, decode, source)

    def _serve(self) -> None:
        while True:
            self._ready.wait()
            self._ready.clear()
            if self._stop:
                return
            for command in ("servo_cp", "servo_jp"):
                item = self._newest.pop(command, None)
                if item is not None:
                    self._take(command, *item)
                    # No sooner than the loop takes it: one solve a control cycle, not one a setpoint.
                    self.actuator.servo_taken.wait(SERVO_TAKEN_WAIT_S)

    def _take(self, command: str, decode: Callable[[], Any], source: str) -> None:
        try:
            body = decode()
        except ValueError as exc:
            self.refused += 1
            why = f"{command}: {exc}"
            log.warning("refused %s from %s: %s", command, source, why)
            self.actuator.refuse(command, source, why)
            return
        if isinstance(body, dict) and isinstance(body.get("source"), str):
            source = f"{source} ({body['source'][:80]})"
        try:
            self.actuator.submit(command, body, source)
        except Refused:
            self.refused += 1  # the actuator published the event with the reason

    def close(self) -> None:
        self._stop = True
        self._ready.set()
        self._servo_thread.join(2.0)


class CrtkCommands:
    """The command keys' subscribers (JSON), feeding a ``Dispatch``."""

    def __init__(self, session: zenoh.Session, device_id: str, dispatch: Dispatch) -> None:
        self.dispatch = dispatch
        self._subs = [session.declare_subscriber(key(device_id, c), self._handler(c)) for c in COMMANDS]

    def _handler(self, command: str) -> Callable[[zenoh.Sample], None]:
        def on(sample: zenoh.Sample) -> None:
            raw = sample.payload.to_bytes()
            self.dispatch.offer(command, lambda: _json(raw), _source(sample))

        return on

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def _json(raw: bytes) -> Any:
    try:
        return orjson.loads(raw)
    except orjson.JSONDecodeError as exc:
        raise ValueError(f"the body is not JSON ({exc}): give a JSON object") from None


def _source(sample: zenoh.Sample) -> str:
    info = sample.source_info
    sid = getattr(info, "source_id", None) if info is not None else None
    return f"zenoh {sid}" if sid is not None else "zenoh"
