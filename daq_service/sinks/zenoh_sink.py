"""Readings to zenoh, for teleoperation consoles. Key expressions, written down once:

    miri/<device>/measured_cf            wrench at P, B frame, tared and calibrated, unfiltered
    miri/<device>/measured_cf_filtered   the same through a low-pass (when configured)
    miri/<device>/measured_cp            pose of P and A
    miri/<device>/measured_js            per cable: length, elongation, tension
    miri/<device>/operating_state        CRTK state, on change and every second
    miri/<device>/events                 limit crossings, with the sample that crossed
    miri/<device>                        liveliness token, while the device runs

Each key but events also answers ``get`` with its latest value, and says how fresh it is: in
JSON with ``stale``, ``age_s`` (since the frame was received) and ``operating_state`` added, and
when it is stale (the state is not ENABLED, or no sample for ``STALL_S``) ``valid`` false and a
``reason``; in binary with the valid flag cleared and the stale flag set. Published samples are
fresh by construction (each is sent as it is made) and carry none of these fields; a subscriber
tells a stall from ``operating_state`` (on change and every second) and from samples that stop.
JSON by default; with ``encoding = "binary"`` the streams are packed little-endian structs,
declared in each sample's encoding as ``application/octet-stream;miri/<key>/v1``.

The sink runs in the acquisition loop (``InlineRunner``): a ``put`` hands the message to zenoh's
transmission queue, batched with the others while the link is busy (not express: a batch of 64 KB
holds hundreds of samples, so a millisecond's hiccup of zenoh's own threads drops nothing). The
measured streams are sent with congestion control DROP: a subscriber that keeps up gets every
sample; one whose link stays full for ``WAIT_BEFORE_DROP_US`` loses samples of its own (gaps in
its ``seq``) and holds up no one, neither the loop nor the other subscribers. A put that took that
long is counted (``zenoh_slow_puts`` in health's counters). zenoh says nothing of what it drops,
and once a link is congested it drops at once, without waiting: the count marks where congestion
began (or where this host kept the loop's thread off its core that long), not how many samples a
console lost; a console sees those as gaps in ``seq`` (``daq-service console`` shows them). Events
and the operating state block instead (rare, and never to be lost), each on a thread of its own: a
full link holds that thread, never the loop.

The low-pass sees valid samples only (``LowPass``: reset by an invalid one, valid once settled),
and a limit event fires on valid readings only; an invalid reading leaves the edge detector as
it was, so one bad sample inside a crossing does not make a second event.
"""

from __future__ import annotations

import json
import re
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import orjson
import zenoh

from daq_service.pipeline import STALL_S
from daq_service.reading import Reading
from daq_service.sinks.filters import LowPass

if TYPE_CHECKING:
    from daq_service.actuation.controller import Actuator
    from daq_service.pipeline import Snapshot

KEY_PREFIX = "miri"
STATE_PERIOD_S = 1.0
WAIT_BEFORE_DROP_US = 5000  # a measured sample waits at most this for room in zenoh's queue to a link
# A queue of zenoh's per priority (16 batches of 64 KB, TX_QUEUE): the wrench in real time, the joint
# states (the largest messages) in one of their own, so that the loop's catching up on a backlog
# (a serial read of 1,000 frames at once) does not fill one queue with all three streams.
PRIORITY = {"measured_cf": zenoh.Priority.REAL_TIME, "measured_js": zenoh.Priority.DATA_LOW}
SLOW_PUT_S = WAIT_BEFORE_DROP_US * 1e-6  # a put this slow may have been dropped for a full link
_NUMPY = orjson.OPT_SERIALIZE_NUMPY
TX_QUEUE = {
    "control": 2,
    "real_time": 16,
    "interactive_high": 2,
    "interactive_low": 2,
    "data_high": 16,
    "data": 16,
    "data_low": 16,
    "background": 4,
}

# Binary layouts, little-endian; flags (the last byte of each): bit 0 valid, bit 1 a limit
# exceeded, bit 2 stale (set only in a get's answer: the state is not ENABLED or no sample came
# for STALL_S; bit 0 is then clear).
FLAG_VALID, FLAG_LIMIT, FLAG_STALE = 1, 2, 4
CF = struct.Struct("<Qd3d3dB")  # seq, t (unix s), force (N), torque (N m about P), flags: 65 bytes
CP = struct.Struct("<Qd3d4dB")  # seq, t, position of P (m), orientation xyzw, flags: 73 bytes
JS_HEAD = struct.Struct("<QdH")  # seq, t, n; then n x (length m, elongation m, tension N) f64; then flags u8


def dumps(message: dict[str, Any]) -> bytes:
    """A message as the wire's JSON: numpy arrays as lists, NaN (an undefined value) as null."""
    return orjson.dumps(message, option=_NUMPY)


def key(device_id: str, topic: str = "") -> str:
    return f"{KEY_PREFIX}/{device_id}" + (f"/{topic}" if topic else "")


DEFAULT_LISTEN = ("tcp/127.0.0.1:7447",)


class ZenohStartError(ValueError):
    """zenoh refused the configuration, an endpoint or a port: one line naming which, and the fix."""


def _zenoh_text(exc: BaseException) -> str:
    """zenoh's message without the Rust source locations (and the JSON5 wrapper around it)."""
    text = re.sub(r" at /\S+?\.rs:\d+\.?", "", str(exc))
    if m := re.search(r'msg: "([^"]*)"', text):
        text = m.group(1)
    if (where := re.search(r"--> (\d+):(\d+)", text)) and (what := re.search(r"^\s*= (.+)$", text, re.M)):
        text = f"line {where[1]}, column {where[2]}: {what[1]}"  # JSON5's parse error, without its drawing
    text = next((line for line in text.splitlines() if line.strip()), text)
    return re.sub(r": \[(.*)\]$", r": \1", text.strip(" .")).strip(" .")


def _insert(conf: zenoh.Config, key: str, value: Any, what: str) -> None:
    try:
        conf.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise ZenohStartError(f"zenoh: {what}: {_zenoh_text(exc)}") from None


def zenoh_config(
    listen: Sequence[str] | None, connect: Sequence[str], config_file: Path | None = None, mode: str = "peer"
) -> zenoh.Config:
    """A zenoh configuration: the file's (if any), with scouting by multicast off and our endpoints.
    With ``listen`` None, the file's listen endpoints stand, or ``DEFAULT_LISTEN`` without a file.
    A bad file or endpoint is a ``ZenohStartError`` that names it."""
    try:
        conf = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    except zenoh.ZError as exc:
        raise ZenohStartError(
            f"zenoh configuration file {config_file}: {_zenoh_text(exc)}; fix the file, or the path given "
            "by --zenoh-config, zenoh.config_file or ZENOH_CONFIG"
        ) from None
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen is None and not config_file:
        listen = DEFAULT_LISTEN
    for endpoints, key, flag in ((listen, "listen", "--zenoh-listen"), (connect, "connect", "--zenoh-connect")):
        for e in endpoints or ():  # one at a time, to name the bad one
            _insert(zenoh.Config(), f"{key}/endpoints", [e], f"{key} endpoint {e!r} ({flag})")
    if listen is not None:  # [] listens nowhere: a client of the others, bound to no interface
        _insert(conf, "listen/endpoints", list(listen), "listen endpoints")
    if connect:
        _insert(conf, "connect/endpoints", list(connect), "connect endpoints")
    # zenoh's queues hold batches (up to 64 KB each): the defaults, 2 a priority, leave a
    # millisecond's hiccup on this side no room.
    conf.insert_json5("transport/link/tx/queue/size", json.dumps(TX_QUEUE))
    conf.insert_json5(
        "transport/link/tx/queue/congestion_control/drop/wait_before_drop", json.dumps(WAIT_BEFORE_DROP_US)
    )
    return conf


def open_session(conf: zenoh.Config) -> zenoh.Session:
    """``zenoh.open``, with a port in use or an address this host does not have said in one line."""
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        text = _zenoh_text(exc)
        if "in use" in text:
            fix = (
                "another daq-service (or zenoh router) holds it: give this one --zenoh-listen "
                "tcp/127.0.0.1:<another port> (and its consoles --connect to it), or --no-zenoh"
            )
        elif "assign requested address" in text:
            fix = "this host has no such address: listen on one of its own (e.g. tcp/127.0.0.1:7447)"
        else:
            fix = "check --zenoh-listen, --zenoh-connect and the zenoh configuration file"
        raise ZenohStartError(f"zenoh cannot open its session: {text}; {fix}") from None


def binary_encoding(topic: str) -> zenoh.Encoding:
    return zenoh.Encoding(f"application/octet-stream;{KEY_PREFIX}/{topic}/v1")


def _flags(r: Reading, valid: bool | None = None) -> int:
    return (FLAG_VALID if (r.valid if valid is None else valid) else 0) | (FLAG_LIMIT if r.exceeded else 0)


def pack_cf(
    r: Reading, force: np.ndarray | None = None, torque: np.ndarray | None = None, valid: bool | None = None
) -> bytes:
    f = r.force if force is None else force
    m = r.torque if torque is None else torque
    return CF.pack(r.seq, r.sample.t_wall, *f, *m, _flags(r, valid))


def mark_stale(payload: bytes) -> bytes:
    """A binary sample with its valid flag cleared and its stale flag set (flags are the last byte)."""
    return payload[:-1] + bytes([(payload[-1] & ~FLAG_VALID) | FLAG_STALE])


def pack_cp(r: Reading) -> bytes:
    return CP.pack(r.seq, r.sample.t_wall, *r.estimate.position, *r.estimate.orientation, _flags(r))


def pack_js(r: Reading) -> bytes:
    e = r.estimate
    # The estimator gives every estimate its lengths; were one without, they would go out as NaN.
    lengths = e.lengths if e.lengths is not None else np.full(len(e.tensions), np.nan)
    body = np.column_stack([lengths, e.elongations, e.tensions]).astype("<f8").tobytes()
    return JS_HEAD.pack(r.seq, r.sample.t_wall, len(e.tensions)) + body + bytes([_flags(r)])


def unpack_cf(payload: bytes) -> dict:
    seq, t, fx, fy, fz, mx, my, mz, flags = CF.unpack(payload)
    return {
        "seq": seq,
        "t": t,
        "force": [fx, fy, fz],
        "torque": [mx, my, mz],
        "valid": bool(flags & FLAG_VALID),
        "limit": bool(flags & FLAG_LIMIT),
        "stale": bool(flags & FLAG_STALE),
    }


class ZenohSink:
    name = "zenoh"

    def __init__(
        self,
        session: zenoh.Session,
        device_id: str,
        cable_names: Sequence[str],
        encoding: str = "json",
        lowpass: LowPass | None = None,
        state: Callable[[], dict[str, str]] | None = None,
        snapshot: Callable[[], Snapshot] | None = None,
        actuator: Actuator | None = None,
    ) -> None:
        """``snapshot`` (``Pipeline.snapshot``) gives a get's answer the state and the staleness;
        without it, a value is stale when it is older than ``STALL_S`` and no state is named."""
        self.session, self.device_id, self.cables = session, device_id, tuple(cable_names)
        self.binary = encoding == "binary"
        self.lowpass, self._state_fn, self._snapshot = lowpass, state, snapshot
        # Reliable: every sample reaches every subscriber that keeps up. The measured streams give
        # way (DROP) only on a link whose queue stays full for WAIT_BEFORE_DROP_US, counted in
        # slow_puts: the loop is never held longer. A subscriber that cannot keep up may also
        # subscribe with a ring channel (as `daq-service console` does): it loses its own oldest
        # samples, seen as gaps in seq.
        self.actuator = actuator
        topics = ["measured_cf", "measured_cp", "measured_js"] + (["measured_cf_filtered"] if lowpass else [])
        topics += ["setpoint_js", "setpoint_cp"] if actuator is not None else []
        self._enc = {t: self._encoding(t) for t in [*topics, "operating_state", "events"]}
        self._pub = {
            t: session.declare_publisher(
                key(device_id, t),
                encoding=self._enc[t],
                priority=PRIORITY.get(t, zenoh.Priority.DATA),
                congestion_control=(
                    zenoh.CongestionControl.DROP
                    if t.startswith(("measured_", "setpoint_"))
                    else zenoh.CongestionControl.BLOCK
                ),
                reliability=zenoh.Reliability.RELIABLE,
            )
            for t in [*topics, "operating_state", "events"]
        }
        self.slow_puts = 0  # measured samples whose put took WAIT_BEFORE_DROP_US: maybe lost to a link
        # topic -> (payload as published, its reading, its JSON message); swapped whole
        self._latest: dict[str, tuple[bytes, Reading | None, dict | None]] = {}
        self._queryables = [
            session.declare_queryable(key(device_id, t), self._answer(t)) for t in [*topics, "operating_state"]
        ]
        self._token = session.liveliness().declare_token(key(device_id))
        self._exceeded: tuple[str, ...] = ()
        self._stop = threading.Event()
        self._events: deque[bytes] = deque()
        self._event_ready = threading.Event()
        self._events_thread = threading.Thread(target=self._publish_events, daemon=True, name="zenoh-events")
        self._events_thread.start()
        self._state_thread = None
        if state is not None:
            self._state_thread = threading.Thread(target=self._publish_states, daemon=True, name="zenoh-state")
            self._state_thread.start()

    def _encoding(self, topic: str) -> zenoh.Encoding:
        if self.binary and topic.startswith("measured_"):
            return binary_encoding(topic)
        return zenoh.Encoding.APPLICATION_JSON

    def _answer(self, topic: str) -> Callable[[zenoh.Query], None]:
        def reply(query: zenoh.Query) -> None:
            if (entry := self._latest.get(topic)) is not None:
                query.reply(key(self.device_id, topic), self._answer_payload(*entry), encoding=self._enc[topic])

        return reply

    def freshness(self, reading: Reading) -> dict[str, Any]:
        """How fresh the latest value of a topic is: its age, and stale when the pipeline's
        snapshot is (state not ENABLED, or no sample for STALL_S) or the value itself is older
        than STALL_S (this sink behind the pipeline)."""
        age = time.monotonic() - reading.sample.t_mono
        snap = self._snapshot() if self._snapshot is not None else None
        stale = age > STALL_S or (snap is not None and snap.stale)
        out: dict[str, Any] = {"stale": stale, "age_s": age}
        if snap is not None:
            out["operating_state"] = snap.state.value
        if stale:
            out["reason"] = snap.reason if snap is not None and snap.stale else f"stale: no sample for {age:.2f} s"
        return out

    def _answer_payload(self, payload: bytes, reading: Reading | None, message: dict | None) -> bytes:
        if reading is None:  # operating_state: always current
            return payload
        fresh = self.freshness(reading)
        if self.binary:
            return mark_stale(payload) if fresh["stale"] else payload
        if message is None:  # a JSON topic's value is always put with its message: never here
            return payload
        return dumps({**message, **fresh, **({"valid": False} if fresh["stale"] else {})})

    def _put(self, topic: str, payload: bytes, reading: Reading | None = None, message: dict | None = None) -> None:
        self._latest[topic] = (payload, reading, message)
        t = time.perf_counter()
        self._pub[topic].put(payload)
        if time.perf_counter() - t > SLOW_PUT_S and reading is not None:  # a measured stream's
            self.slow_puts += 1

    def _put_json(self, topic: str, message: dict, reading: Reading) -> None:
        self._put(topic, dumps(message), reading, message)

    def counters(self) -> dict[str, int]:
        return {"slow_puts": self.slow_puts}

    def handle(self, reading: Reading) -> None:
        if self.binary:
            self._put("measured_cf", pack_cf(reading), reading)
            self._put("measured_cp", pack_cp(reading), reading)
            self._put("measured_js", pack_js(reading), reading)
        else:
            self._put_json("measured_cf", reading.measured_cf(), reading)
            self._put_json("measured_cp", reading.measured_cp(), reading)
            js = reading.measured_js(self.cables)
            if (actuator := self.actuator) is not None:  # the motors of this cycle, and where they were sent
                js["motor"] = actuator.motors_message()
                setpoint_js, setpoint_cp = actuator.setpoints()
                head = {"t": reading.sample.t_wall, "seq": reading.seq}
                self._put_json("setpoint_js", {**head, "name": self.cables, **setpoint_js}, reading)
                if setpoint_cp is not None:
                    self._put_json("setpoint_cp", {**head, **setpoint_cp}, reading)
            self._put_json("measured_js", js, reading)
        if self.lowpass is not None:
            s = reading.sample
            w, valid = self.lowpass.update(
                np.concatenate([reading.force, reading.torque]), reading.valid, s.t_device, s.t_mono
            )
            if self.binary:
                self._put("measured_cf_filtered", pack_cf(reading, w[:3], w[3:], valid), reading)
            else:
                self._put_json(
                    "measured_cf_filtered",
                    {
                        **reading.measured_cf(),
                        "force": w[:3].tolist(),
                        "torque": w[3:].tolist(),
                        "valid": valid,
                        "cutoff_hz": self.lowpass.cutoff_hz,
                        "delay_s": self.lowpass.delay_s,
                    },
                    reading,
                )
        # Events on valid readings only (the pipeline computes limits for those alone; this holds
        # whatever a reading says). An invalid reading does not move the edge detector.
        if reading.valid:
            if reading.exceeded and not set(reading.exceeded) <= set(self._exceeded):
                event = {
                    "type": "limit",
                    "t": reading.sample.t_wall,
                    "seq": reading.seq,
                    "axes": [a for a in reading.exceeded if a not in self._exceeded],
                    "sample": reading.measured_cf(),
                }
                self._events.append(dumps(event))  # sent by the events thread: its put may block
                self._event_ready.set()
            self._exceeded = reading.exceeded

    def event(self, event: dict[str, Any]) -> None:
        """Publish one event on miri/<device>/events (from any thread; the events thread sends it)."""
        self._events.append(dumps(event))
        self._event_ready.set()

    def _publish_events(self) -> None:
        """Events, in order, with congestion control BLOCK: a console's full link holds this thread
        (up to zenoh's wait_before_close, when zenoh closes that link), never the loop."""
        while True:
            self._event_ready.wait()
            self._event_ready.clear()
            while self._events:
                self._pub["events"].put(self._events.popleft())
            if self._stop.is_set():
                return

    def _publish_states(self) -> None:
        state_fn = self._state_fn
        if state_fn is None:  # the thread runs only with one
            return
        last, last_t = None, 0.0
        while not self._stop.wait(0.05):
            state = state_fn()
            now = time.monotonic()
            if state != last or now - last_t > STATE_PERIOD_S:
                self._put("operating_state", dumps({"t": time.time(), **state}))
                last, last_t = state, now

    def close(self) -> None:
        self._stop.set()
        self._event_ready.set()
        self._events_thread.join(1.0)  # the events queued are sent, unless a link holds them
        if self._state_thread is not None:
            self._state_thread.join(1.0)
        self._token.undeclare()
        for q in self._queryables:
            q.undeclare()
        for p in self._pub.values():
            p.undeclare()
