"""``daq-service crtk``: CRTK commands to an actuated device from the shell, over zenoh, as a
console sends them (see ``daq_service.actuation.crtk`` for the keys and bodies).

    daq-service crtk state enable            # then: state home
    daq-service crtk move-cp 0.001 0 0 --relative
    daq-service crtk circle --radius 0.001 --hz 1 --rate 1000 --duration 5

Each command waits for the device's answer on ``miri/<device>/events`` (``move_*`` and home until
reached) and prints it; a refusal, a fault, or a move cut short (a disable or pause from anywhere)
is exit status 1, no answer at all 2 (the device is not up, takes no commands, or zenoh's access
control does not route this console's). ``circle`` streams ``servo_cp`` on a circle in B's x-y plane
through where P is now, once the motors are enabled and homed; it prints one JSON line first (its
start time, centre, radius and frequency, for whoever checks the tracking) and one at the end (how
many setpoints went out, how late the latest was against its due time, and what stopped it early:
a servo_cp refusal, a fault, a disable or a pause, from this console or another).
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
INTERRUPTED = {"disabled", "state"}  # ... and a move's, cut short by a disable or a pause from anywhere


def done_when(command: str, body: dict[str, Any]) -> set[str]:
    """The events that answer a command well: a move is reached, home homed, disable disabled."""
    if command != "state_command":
        return {"reached"}
    return {"home": {"homed"}, "disable": {"disabled"}}.get(body.get("command", ""), {"state"})


def bad_when(command: str, body: dict[str, Any]) -> set[str]:
    """The events that end a command badly (a move or home interrupted too)."""
    moving = command != "state_command" or body.get("command") == "home"
    return BAD | INTERRUPTED if moving else BAD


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

    def heard(self) -> int:
        """How many events have been heard: where to wait for an answer from."""
        with self._cond:
            return len(self._events)

    def put(self, command: str, body: dict[str, Any]) -> int:
        """Put a command; the number of events heard before it (to wait for its answer from)."""
        n = self.heard()
        self.session.put(key(self.device, command), json.dumps(body))
        return n

    def answer(self, good: set[str], bad: set[str], after: int, timeout: float) -> dict[str, Any] | None:
        """The first event after ``after`` in ``good`` or ``bad`` (None: none within ``timeout``)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for e in self._events[after:]:
                    if e.get("event") in good | bad:
                        return e
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def stopped(self, after: int) -> list[dict[str, Any]]:
        """The events since ``after`` that stop a servo_cp stream: its refusals (the device says them
        once a second at most: its first, then a count), a fault, a disable, a pause."""
        with self._cond:
            return [
                e
                for e in self._events[after:]
                if (e.get("event") == "refused" and e.get("command") == "servo_cp")
                or e.get("event") in ("fault", "disabled")
                or (e.get("event") == "state" and e.get("state") != "ENABLED")
            ]

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def send(client: Client, command: str, body: dict[str, Any], timeout: float) -> int:
    """One command and its answer, printed; the exit status."""
    good, bad = done_when(command, body), bad_when(command, body)
    after = client.put(command, body)
    event = client.answer(good, bad - good, after, timeout)
    if event is None:
        print(
            f"no answer from {client.device} within {timeout:g} s: is it running with --accept-commands, "
            "and may this console put on its command keys?",
            file=sys.stderr,
        )
        return 2
    print(json.dumps(event))
    return 0 if event["event"] in good else 1


def circle(client: Client, radius: float, hz: float, rate: float, duration: float) -> int:
    """servo_cp on a circle through P's setpoint now (else where P is measured), in B's x-y plane."""
    state = client.latest("operating_state") or {}
    if state.get("state") != "ENABLED" or not state.get("is_homed"):
        # The device says a refused stream once a second at most: a stream it would refuse from the
        # start could end before it says so. Not sent at all, then.
        fix = (
            "resume them first (daq-service crtk state resume)"
            if state.get("state") == "PAUSED"
            else "enable and home them first (daq-service crtk state enable; ... state home)"
        )
        where = state.get("state", "not heard from") + ("" if state.get("is_homed", True) else ", not homed")
        print(f"{client.device}'s motors are {where}: {fix}", file=sys.stderr)
        return 1 if state else 2
    start = client.latest("setpoint_cp") or client.latest("measured_cp")
    if start is None or "position" not in start:
        print(f"no setpoint_cp or measured_cp from {client.device}: is it running?", file=sys.stderr)
        return 2
    x, y, z = start["position"]
    centre = [x - radius, y, z]
    pub = client.session.declare_publisher(key(client.device, "servo_cp"))
    after = client.heard()
    t0 = time.time()
    print(json.dumps({"t0": t0, "centre": centre, "radius": radius, "hz": hz}), flush=True)
    n, late = int(duration * rate), 0.0
    for k in range(n):
        if k % 20 == 0 and client.stopped(after):
            n = k  # refused, faulted, disabled or paused: the stream stops, and says so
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
    time.sleep(0.05)  # the device's answer to the last ones
    stopped = client.stopped(after)
    print(json.dumps({"sent": n, "late_max_s": round(late, 6), "stopped_by": stopped}), flush=True)
    return 1 if stopped else 0
