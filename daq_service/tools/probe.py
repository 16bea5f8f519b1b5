"""An outside console, for the benchmarks and the soak: a process of its own that subscribes to one
zenoh key and counts what arrives.

    python -m daq_service.tools.probe ENDPOINT KEY SECONDS

prints ``ready`` once subscribed, then after SECONDS (or at SIGTERM or SIGINT) one JSON line: the messages received, the
gaps in their ``seq`` (samples that never came), and the latency of each (its arrival on this
host's clock minus the message's ``t``, the host time at which the service received the frame;
one host, one clock). JSON and the binary layout (``measured_cf``'s or a raw baseline's) are told
apart by the sample's encoding; a ROS 2 WrenchStamped on rmw_zenoh's key (``0/miri/bench/measured_cf/**``)
by its 33-byte attachment, whose sequence number it counts (the latency from its header's stamp,
for valid readings: an invalid one's stamp is zero). The callback does as little as it can: a console that keeps up.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from array import array
from typing import Any

import numpy as np
import orjson
import zenoh

from daq_service.ros2.interfaces import deserialize
from daq_service.ros2.rmw_zenoh import read_attachment
from daq_service.sinks.zenoh_sink import CF, zenoh_config

READY = "ready"


def summary(seqs: np.ndarray, latencies_s: np.ndarray) -> dict[str, Any]:
    """Counts and latency percentiles (ms) of what a probe received, in the order it came."""
    if len(seqs) == 0:
        return {"n": 0, "gaps": 0, "out_of_order": 0, "p50_ms": None, "p99_ms": None, "max_ms": None}
    steps = np.diff(seqs)
    ms = latencies_s * 1e3 if len(latencies_s) else np.full(1, np.nan)
    return {
        "n": len(seqs),
        "first_seq": int(seqs[0]),
        "last_seq": int(seqs[-1]),
        "gaps": int(np.sum(steps[steps > 1] - 1)),
        "gaps_after": [int(q) for q in seqs[:-1][steps > 1][:10]],  # where the first ones began
        "out_of_order": int(np.sum(steps <= 0)),
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
    }


def probe(endpoint: str, key: str, seconds: float) -> dict[str, Any]:
    session = zenoh.open(zenoh_config([], [endpoint]))
    seqs, lat = array("q"), array("d")
    now, loads, unpack = time.time, orjson.loads, CF.unpack_from

    def on(s: zenoh.Sample) -> None:
        raw = s.payload.to_bytes()
        t = now()
        if s.attachment is not None:  # ROS 2 on rmw_zenoh: CDR, the sequence number in the attachment
            seqs.append(read_attachment(s.attachment)[0])
            stamp = deserialize(raw, "geometry_msgs/msg/WrenchStamped").header.stamp
            if stamp.sec:
                lat.append(t - (stamp.sec + stamp.nanosec * 1e-9))
        elif not str(s.encoding).startswith("application/octet-stream"):
            m = loads(raw)
            if "seq" not in m:  # a state or an event, under a key expression with wildcards
                return
            seqs.append(m["seq"])
            lat.append(t - m["t"])
        else:  # measured_cf's binary layout: seq, t first
            seq, t_msg = unpack(raw)[:2]
            seqs.append(seq)
            lat.append(t - t_msg)

    done = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    sub = session.declare_subscriber(key, on)
    time.sleep(0.3)  # the subscription reaches the publisher
    print(READY, flush=True)
    deadline = time.monotonic() + seconds
    # In slices: a signal taken by one of zenoh's threads runs its handler only when this one wakes.
    while not done.wait(0.1) and time.monotonic() < deadline:
        pass
    sub.undeclare()
    session.close()
    return summary(np.frombuffer(seqs, dtype=np.int64), np.frombuffer(lat, dtype=np.float64))


def start(endpoint: str, key: str, seconds: float) -> subprocess.Popen[str]:
    """A probe process, subscribed once this returns; its summary is the last line of its output."""
    p = subprocess.Popen(
        [sys.executable, "-m", "daq_service.tools.probe", endpoint, key, str(seconds)],
        stdout=subprocess.PIPE,
        text=True,
    )
    if p.stdout is None or p.stdout.readline().strip() != READY:  # not an assert: python -O
        p.kill()
        raise RuntimeError(f"the zenoh probe on {key} did not start")
    return p


def result(p: subprocess.Popen[str], timeout: float) -> dict[str, Any]:
    out, _ = p.communicate(timeout=timeout)
    return json.loads(out.strip().splitlines()[-1])


if __name__ == "__main__":
    print(json.dumps(probe(sys.argv[1], sys.argv[2], float(sys.argv[3]))), flush=True)
