"""``daq-service crtk``: CRTK commands to an actuated device from the shell, over zenoh, as a
console sends them (see ``daq_service.actuation.crtk`` for the keys and bodies).

    daq-service crtk state enable            # then: state home
    daq-service crtk move-cp 0.001 0 0 --relative
    daq-service crtk circle --radius 0.001 --hz 1 --rate 1000 --duration 5

Each command waits for the device's answer on ``miri/<device>/events`` (``move_*`` until it is
reached) and prints it; a refusal or a fault is exit status 1, no answer at all 2. ``circle``
streams ``servo_cp`` on a circle in B's x-y plane through where P is now, and prints one JSON line
first (its start time, centre, radius and frequency, for whoever checks the tracking) and one at the
end (how many setpoints went out, and how late the latest was against its due time).
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from daq_service.sinks.zenoh_sink import key, open_session, zenoh_config

BAD = {"refused", "fault", "unsettled"}  # the events that end a command badly


def done_when(command: str, body: dict[str, Any]) -> set[str]:
    """The events that answer a command well: a move is reached, home homed, disable disabled."""
    if command != "state_command":
        return {"reached"}
    return {"home": {"homed"}, "disable": {"disabled"}}.get(body.get("command", ""), {"state"})


class Client:
    """One zenoh session to one device, hearing its actuation events."""

    def __init__(self, connect: list[str], device: str, config: Path | None = None, mode: str = "peer") -> None:
        self.device = device
        self.session = open_session(zenoh_config([], connect, config, mode=mode))
        self._events: list[dict[str, Any]] = []
        self._cond = threading.Condition()
        self._sub = self.session.declare_subscriber(key(device, "events"), self._on_event)

    def _on_event(self, sample: zenoh.Sample) -> None:
        try:
            event = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        if isinstance(event, dict) and event.get("type") == "actuation":
            with self._cond:
                self._events.append(event)
                self._cond.notify_all()

    def latest(self, topic: str) -> dict[str, Any] | None:
        """A key's latest value (its ``get``), or None when the device does not answer."""
        for reply in self.session.get(key(self.device, topic), timeout=5.0):
            if reply.ok is not None:
                value = json.loads(reply.ok.payload.to_bytes())
                return value if isinstance(value, dict) else None
        return None

    def put(self, command: str, body: dict[str, Any]) -> int:
        """Put a command; the number of events heard before it (to wait for its answer from)."""
        with self._cond:
            n = len(self._events)
        self.session.put(key(self.device, command), json.dumps(body))
        return n

    def answer(self, good: set[str], after: int, timeout: float) -> dict[str, Any] | None:
        """The first event after ``after`` in ``good`` or ``BAD`` (None: none within ``timeout``)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for e in self._events[after:]:
                    if e.get("event") in good | BAD:
                        return e
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def heard(self, after: int, kinds: set[str]) -> bool:
        with self._cond:
            return any(e.get("event") in kinds for e in self._events[after:])

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def send(client: Client, command: str, body: dict[str, Any], timeout: float) -> int:
    """One command and its answer, printed; the exit status."""
    after = client.put(command, body)
    event = client.answer(done_when(command, body), after, timeout)
    if event is None:
        print(
            f"no answer from {client.device} within {timeout:g} s: is it running with --accept-commands, "
            "and may this console put on its command keys?",
            file=sys.stderr,
        )
        return 2
    print(json.dumps(event))
    return 1 if event["event"] in BAD else 0


def circle(client: Client, radius: float, hz: float, rate: float, duration: float) -> int:
    """servo_cp on a circle through P's setpoint now (else where P is measured), in B's x-y plane."""
    start = client.latest("setpoint_cp") or client.latest("measured_cp")
    if start is None or "position" not in start:
        print(f"no setpoint_cp or measured_cp from {client.device}: is it running?", file=sys.stderr)
        return 2
    x, y, z = start["position"]
    centre = [x - radius, y, z]
    pub = client.session.declare_publisher(key(client.device, "servo_cp"))
    with client._cond:
        after = len(client._events)
    t0 = time.time()
    print(json.dumps({"t0": t0, "centre": centre, "radius": radius, "hz": hz}), flush=True)
    n, late = int(duration * rate), 0.0
    for k in range(n):
        if k % 100 == 0 and client.heard(after, BAD):
            n = k  # refused (or faulted): the stream stops, and says so
            break
        due = t0 + k / rate
        if (wait := due - time.time()) > 0:
            time.sleep(wait)
        now = time.time()
        late = max(late, now - due)
        a = 2.0 * math.pi * hz * (now - t0)
        p = [centre[0] + radius * math.cos(a), centre[1] + radius * math.sin(a), centre[2]]
        pub.put(json.dumps({"position": p, "orientation": [0.0, 0.0, 0.0, 1.0]}))
    pub.undeclare()
    with client._cond:
        refused = [e for e in client._events[after:] if e.get("event") in BAD]
    print(json.dumps({"sent": n, "late_max_s": round(late, 6), "refused_or_fault": refused}), flush=True)
    return 1 if refused else 0
