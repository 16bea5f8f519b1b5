"""ZenohSink on real zenoh sessions on loopback: limit events and the low-pass see valid readings
only, and a get's answer says how fresh it is. Readings are made by the real estimator."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
import zenoh

from daq_service.pipeline import STALL_S
from daq_service.reading import Reading
from daq_service.sinks.filters import SETTLE_TAU, LowPass
from daq_service.sinks.zenoh_sink import CF, FLAG_STALE, FLAG_VALID, ZenohSink, unpack_cf, zenoh_config
from drivers.base import Sample, Status
from estimators import Estimator, load_mechanism

from ..conftest import free_port, wait_until

pytestmark = pytest.mark.hil

MECH = load_mechanism("mm2_bench_ii")
RATE = 1000.0


@pytest.fixture(scope="module")
def estimate():
    return Estimator(MECH).update(np.zeros(MECH.n_cables))


@pytest.fixture
def sessions():
    ep = f"tcp/127.0.0.1:{free_port()}"
    service = zenoh.open(zenoh_config([ep], []))
    client = None
    try:

        def connect():
            s = zenoh.open(zenoh_config([], [ep]))
            if list(s.info.peers_zid()):
                return s
            s.close()
            return None

        client = wait_until(connect, timeout=20)
        yield service, client
    finally:
        if client is not None:
            client.close()
        service.close()


def reading(estimate, seq, valid=True, exceeded=(), force=None, t_mono=None):
    sample = Sample(
        seq, time.monotonic() if t_mono is None else t_mono, time.time(), seq / RATE, np.zeros(MECH.n_cables), Status(0)
    )
    return Reading(sample, estimate, valid, "" if valid else "cable lengths disagree", force, None, tuple(exceeded))


PROBE = b'{"probe": true}'


class Heard(list):
    """What a subscriber got, less the handshake's probes (counted apart)."""

    probes = 0


def collect(session, keyexpr):
    got, lock = Heard(), threading.Lock()

    def on(s):
        payload = s.payload.to_bytes()
        with lock:
            if payload == PROBE:
                got.probes += 1
            else:
                got.append((str(s.key_expr), payload))

    sub = session.declare_subscriber(keyexpr, on)
    return got, sub


def until_heard(sink, topics, lists):
    """Probe each topic's publisher until its subscriber hears it: the subscriptions have reached
    the service's session (a handshake, not a sleep); the probes are kept out of the lists."""
    for topic, got in zip(topics, lists, strict=True):
        wait_until(lambda t=topic, g=got: (sink._pub[t].put(PROBE), g.probes > 0)[1], timeout=30)


def test_limit_events_fire_on_valid_readings_only(sessions, estimate):
    service, client = sessions
    sink = ZenohSink(service, "arm", MECH.cable_names)
    events, sub = collect(client, "miri/arm/events")
    cf, sub_cf = collect(client, "miri/arm/measured_cf")
    try:
        until_heard(sink, ["events", "measured_cf"], [events, cf])
        big = np.array([0.0, 0.0, -9.0])
        script = [
            (True, ()),  # 0: under the limit
            (False, ("fz",)),  # 1: an invalid reading "over" it: garbage, no event
            (False, ("fz",)),  # 2: still garbage
            (True, ("fz",)),  # 3: a valid crossing: the event
            (False, ()),  # 4: one bad sample inside the crossing: the edge detector holds
            (True, ("fz",)),  # 5: the same crossing goes on: no second event
            (True, ()),  # 6: back under
            (True, ("fz", "fx")),  # 7: a new crossing: the second event
        ]
        for seq, (valid, exceeded) in enumerate(script):
            sink.handle(reading(estimate, seq, valid, exceeded, big if exceeded else None))
        wait_until(lambda: len(cf) == len(script), timeout=10)
        # Events travel on their own publisher: a marker put on it after the script arrives after
        # every event the script made (one publisher keeps its order).
        sink._pub["events"].put(b'{"marker": true}')
        wait_until(lambda: any(b"marker" in p for _, p in events), timeout=10)
    finally:
        sub.undeclare()
        sub_cf.undeclare()
        sink.close()
    got = [e for _, p in events if "seq" in (e := json.loads(p))]
    assert [e["seq"] for e in got] == [3, 7], got
    assert got[0]["axes"] == ["fz"] and set(got[1]["axes"]) == {"fz", "fx"}
    assert all(e["sample"]["valid"] for e in got)


def test_the_filtered_stream_is_valid_only_on_settled_valid_input(sessions, estimate):
    service, client = sessions
    lp = LowPass(10.0)
    sink = ZenohSink(service, "arm", MECH.cable_names, lowpass=lp)
    filt, sub = collect(client, "miri/arm/measured_cf_filtered")
    raw, sub_raw = collect(client, "miri/arm/measured_cf")
    settle = int(np.ceil(SETTLE_TAU * lp.delay_s * RATE - 1e-9))  # 48 samples at 1 kHz, 10 Hz
    n_first, n_after = 100, 100  # valid readings, one invalid (seq 100), then valid ones again
    try:
        until_heard(sink, ["measured_cf_filtered", "measured_cf"], [filt, raw])
        for seq in range(n_first + n_after):
            valid = seq != n_first
            force = np.array([1e6, 0, 0]) if not valid else None  # the invalid estimate's garbage
            sink.handle(reading(estimate, seq, valid, force=force))
        wait_until(lambda: len(filt) == n_first + n_after, timeout=10)
        wait_until(lambda: len(raw) == n_first + n_after, timeout=10)
    finally:
        sub.undeclare()
        sub_raw.undeclare()
        sink.close()
    msgs = sorted((json.loads(p) for _, p in filt), key=lambda m: m["seq"])
    valid = [m["valid"] for m in msgs]
    assert valid[:settle] == [False] * settle and all(valid[settle:n_first])  # settling from the start
    assert valid[n_first] is False  # the invalid one
    after = msgs[n_first + 1 :]
    assert [m["valid"] for m in after] == [False] * settle + [True] * (len(after) - settle)
    assert max(abs(m["force"][0]) for m in after) < 1.0  # nothing of the 1e6 leaked into the filter
    assert all(m["cutoff_hz"] == 10.0 for m in msgs)
    raw_valid = {json.loads(p)["seq"]: json.loads(p)["valid"] for _, p in raw}
    assert raw_valid[n_first] is False and raw_valid[n_first + 1] is True  # the raw stream: its own validity


def _get(client, key):
    replies = [r.ok for r in client.get(key, timeout=5) if r.ok]
    assert len(replies) == 1, key
    return replies[0].payload.to_bytes()


def test_a_get_says_how_fresh_its_answer_is(sessions, estimate):
    service, client = sessions
    sink = ZenohSink(service, "arm", MECH.cable_names)  # no snapshot: staleness by age alone
    try:
        sink.handle(reading(estimate, 1))
        fresh = json.loads(_get(client, "miri/arm/measured_cf"))
        sink.handle(reading(estimate, 2, t_mono=time.monotonic() - 3 * STALL_S))  # a reading 1.5 s old
        old = {t: json.loads(_get(client, f"miri/arm/{t}")) for t in ("measured_cf", "measured_cp", "measured_js")}
    finally:
        sink.close()
    assert fresh["valid"] is True and fresh["stale"] is False and fresh["age_s"] >= 0 and "reason" not in fresh
    for topic, m in old.items():
        assert m["seq"] == 2 and m["valid"] is False and m["stale"] is True, topic
        assert m["age_s"] > 3 * STALL_S and "stale" in m["reason"], topic


def test_a_binary_get_clears_the_valid_flag_and_sets_the_stale_one(sessions, estimate):
    service, client = sessions
    sink = ZenohSink(service, "arm", MECH.cable_names, encoding="binary")
    try:
        sink.handle(reading(estimate, 1))
        fresh = _get(client, "miri/arm/measured_cf")
        sink.handle(reading(estimate, 2, t_mono=time.monotonic() - 3 * STALL_S))
        old = {t: _get(client, f"miri/arm/{t}") for t in ("measured_cf", "measured_cp", "measured_js")}
    finally:
        sink.close()
    assert len(fresh) == CF.size and unpack_cf(fresh)["valid"] and not unpack_cf(fresh)["stale"]
    msg = unpack_cf(old["measured_cf"])
    assert len(old["measured_cf"]) == CF.size and msg["seq"] == 2 and not msg["valid"] and msg["stale"]
    for topic, payload in old.items():
        assert payload[-1] & FLAG_STALE and not payload[-1] & FLAG_VALID, topic
