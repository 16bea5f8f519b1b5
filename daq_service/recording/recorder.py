"""Recording in MCAP: the raw samples, the published readings in ROS 2's profile, events, operating
states and the whole context, so that a recording is enough to re-process it (``daq_service.recording.replay``).

Channels (``<ns>`` is ``/miri/<device>``):

    <ns>/raw                    json  miri_daq/RawSample     every sample as the driver delivered it
    <ns>/context/tare           json  miri_daq/Tare          at each file's start and at every change
    <ns>/context/calibration    json  miri_daq/Calibration   likewise (fit null: no calibration)
    <ns>/events                 json  miri_daq/Event         limits crossed, state changes, tares, drops
    <ns>/measured_cf            cdr   geometry_msgs/msg/WrenchStamped
    <ns>/measured_cf_filtered   cdr   geometry_msgs/msg/WrenchStamped (with a low-pass configured)
    <ns>/measured_cp            cdr   geometry_msgs/msg/PoseStamped
    <ns>/measured_js            cdr   sensor_msgs/msg/JointState
    <ns>/operating_state        cdr   crtk_msgs/msg/OperatingState (at each change, and once a second)

A sample's messages (raw, the measured ones, a context change that applies from it) carry its
host receipt time (``t_wall``, ns) as their log time: the raw message's JSON gives that sample's
seq, and the measured channels hold one message per sample in the raw channel's order. Metadata
``miri_daq`` (version, device, mechanism, model, ...) and attachments ``mechanism.toml`` (the
file's text), ``settings.json`` (the service's settings, without the token), ``tare.json`` and
``calibration.json`` (the context at the file's first sample) are in every file.

The writer is Foxglove's (``foxglove-sdk``, in Rust: about 1 us a message, where the pure-Python
``mcap`` writer took 10 to 20 and kept a fifth of the samples at 7 kHz); every reader here is the
``mcap`` library's. The file is written in chunks (zstd) of at most ``CHUNK_BYTES``, and flushed
at least every ``FLUSH_S``: a kill at any moment leaves a file readable up to its last complete
chunk. An existing file is never overwritten. A clean
stop writes the summary (MCAP's index). Rotation by size or duration starts a new file
(``PATH-0001.mcap``, ``PATH-0002.mcap``, ...), each with its context again.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import socket
import threading
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import foxglove
import numpy as np
import orjson
from foxglove.mcap import MCAPCompression, MCAPWriteOptions, MCAPWriter

from daq_service.reading import Reading
from daq_service.ros2.interfaces import msgdef, serialize
from daq_service.ros2.messages import TYPES, CdrEncoder, RosEncoder
from daq_service.sinks.filters import LowPass
from drivers.mcap_replay import RAW_SCHEMA

if TYPE_CHECKING:
    from daq_service.bench.calibration import Fit
    from estimators.mechanism import Mechanism

log = logging.getLogger(__name__)

PROFILE = "ros2"
CHUNK_BYTES = 256 * 1024
FLUSH_S = 1.0
STATE_PERIOD_S = 1.0
SIZE_CHECK_S = 0.5  # how often a rotation by size looks at the file's size
LAYOUT = "1"
TARE_SCHEMA, CALIBRATION_SCHEMA, EVENT_SCHEMA = "miri_daq/Tare", "miri_daq/Calibration", "miri_daq/Event"

_NUMBERS = {"type": "array", "items": {"type": ["number", "null"]}}
SCHEMAS: dict[str, dict[str, Any]] = {
    RAW_SCHEMA: {
        "title": RAW_SCHEMA,
        "description": "one sample as the driver delivered it: m of spring elongation, host and device times in s",
        "type": "object",
        "properties": {
            "seq": {"type": "integer", "description": "the sample's sequence number, unwrapped"},
            "t_mono": {"type": "number", "description": "host monotonic time of receipt, s"},
            "t_wall": {"type": "number", "description": "host unix time of receipt, s"},
            "t_device": {"type": "number", "description": "device time, unwrapped, s"},
            "t_device_host": {"type": ["number", "null"], "description": "device time on the host's clock, s"},
            "values_m": {**_NUMBERS, "description": "one value per cable (the channel's cables), m"},
            "status": {"type": "integer", "description": "status bits (drivers.base.Status)"},
            "gravity": {
                "type": ["array", "null"],
                "items": {"type": "number"},
                "description": "the gravity in B the sample was estimated under, m/s^2 (the base's "
                "orientation); null: unknown (no arm pose, or one too old), the reading invalid",
            },
        },
        "required": ["seq", "t_mono", "t_wall", "t_device", "t_device_host", "values_m", "status"],
    },
    TARE_SCHEMA: {
        "title": TARE_SCHEMA,
        "description": "the tare (zero) subtracted from every sample from seq on",
        "type": "object",
        "properties": {
            "seq": {"type": "integer", "description": "the first sample it applies to"},
            "t_wall": {"type": "number"},
            "offsets_m": {**_NUMBERS, "description": "one per cable, m"},
            "cables": {"type": "array", "items": {"type": "string"}},
            "source": {"enum": ["model", "measured"]},
            "tare": {"type": ["object", "null"], "description": "the bench's record of it, when it is the bench's"},
        },
        "required": ["seq", "t_wall", "offsets_m", "cables", "source"],
    },
    CALIBRATION_SCHEMA: {
        "title": CALIBRATION_SCHEMA,
        "description": "the calibration applied to every reading from seq on",
        "type": "object",
        "properties": {
            "seq": {"type": "integer", "description": "the first sample it applies to"},
            "t_wall": {"type": "number"},
            "fit": {"type": ["object", "null"], "description": "daq_service.bench.calibration.Fit; null: none"},
        },
        "required": ["seq", "t_wall", "fit"],
    },
    EVENT_SCHEMA: {
        "title": EVENT_SCHEMA,
        "type": "object",
        "properties": {
            "type": {"enum": ["started", "limit", "operating_state", "tare", "calibration", "dropped"]},
            "t": {"type": "number", "description": "host unix time, s"},
            "seq": {"type": ["integer", "null"]},
        },
        "required": ["type", "t"],
    },
}


def _ns(t: float) -> int:
    return max(0, round(t * 1e9))


def _json(obj: Any) -> bytes:
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()


def _finite(values: np.ndarray) -> list[float | None]:
    return [float(x) if math.isfinite(x) else None for x in values.tolist()]


def rotated_path(path: Path, index: int) -> Path:
    """``run.mcap`` -> ``run-0001.mcap`` for file ``index`` (from 1)."""
    return path.with_name(f"{path.stem}-{index:04d}{path.suffix}")


def check_record_path(path: Path) -> Path:
    """A path a recording can be written at, or a ValueError saying how to fix it (an existing
    recording is never overwritten)."""
    path = Path(path)
    if path.suffix.lower() != ".mcap":
        raise ValueError(f"record path {path}: give a file name ending in .mcap (the format is MCAP)")
    if path.is_dir():
        raise ValueError(f"record path {path}: a directory; give a file in it, e.g. {path / 'run.mcap'}")
    folder = path.parent
    if not folder.is_dir():
        raise ValueError(
            f"record path {path}: the folder {folder} does not exist; create it (mkdir -p {folder}) "
            "or give --record a path in an existing folder"
        )
    if path.exists():
        raise ValueError(f"record path {path}: the file exists and is kept; give another name, or move it away")
    return path


def mechanism_source(name_or_path: str | Path) -> tuple[str, str]:
    """(file name, text) of a mechanism given by packaged name or path, for a recording's attachment."""
    from estimators.mechanism import packaged_mechanisms

    packaged = packaged_mechanisms()
    path = packaged.get(str(name_or_path), Path(name_or_path))
    return path.name, path.read_text(encoding="utf-8")


def fit_dict(fit: Fit | None) -> dict[str, Any] | None:
    return None if fit is None else dataclasses.asdict(fit)


@dataclasses.dataclass
class Context:
    """What a recording needs beside its samples, fixed for a service's run."""

    device_id: str
    mechanism: Mechanism
    mechanism_file: str  # the file's name
    mechanism_text: str
    settings: dict[str, Any]  # Settings.model_dump(mode="json") without the token
    software_version: str
    model_offsets: np.ndarray | None = None  # the model's tare, to tell it from a measured one
    describe_tare: Callable[[], dict[str, Any]] | None = None  # the bench's record of the tare in use
    describe_calibration: Callable[[], dict[str, Any] | None] | None = None  # the bench's active calibration


class McapRecorder:
    """A sink writing MCAP: in the recorder's process for a live service (``recording.process``),
    in the caller's thread for a replay's output. ``state`` gives the operating state (as
    ``Service._state``), written at each change and once a second from a thread of its own; without
    it, no operating_state messages. ``dropped`` gives the readings lost before they reached it (the
    service's count), written as ``dropped`` events."""

    name = "recorder"

    def __init__(
        self,
        path: Path,
        context: Context,
        rotate_bytes: int | None = None,
        rotate_s: float | None = None,
        state: Callable[[], dict[str, str]] | None = None,
        dropped: Callable[[], int] | None = None,
    ) -> None:
        self.path = check_record_path(path)
        self.context = context
        self.rotate_bytes, self.rotate_s = rotate_bytes, rotate_s
        mech = context.mechanism
        self.ns = f"/miri/{context.device_id}"
        self.encoder = RosEncoder(mech.frame_id, mech.cable_names)  # the operating state's (its own thread)
        self.cdr = CdrEncoder(mech.frame_id, mech.cable_names)  # the readings' (the sink's thread)
        lowpass_hz = (context.settings.get("zenoh") or {}).get("lowpass_hz")
        self.lowpass = LowPass(lowpass_hz) if lowpass_hz else None
        self._dropped_fn = dropped
        self.files: list[Path] = []
        self.samples = 0
        self.messages = 0
        self._lock = threading.Lock()  # the writer: the sink's thread and the state thread
        self._dropped_seen = 0
        self._writer: MCAPWriter | None = None
        self._ctx: foxglove.Context | None = None
        self._channels: dict[str, foxglove.Channel] = {}
        self._fresh = True  # the current file has had no sample yet: its context goes first
        self._offsets: np.ndarray | None = None
        self._correction: Fit | None = None
        self._exceeded: tuple[str, ...] = ()
        self._opened_mono = self._size_checked = 0.0
        self._flushed_mono = 0.0
        self._closed = False
        self._open(self._next_path())
        self._state_fn = state
        self._stop = threading.Event()
        self._state_thread: threading.Thread | None = None
        if state is not None:
            self._state_thread = threading.Thread(target=self._record_states, name="recorder-state", daemon=True)
            self._state_thread.start()

    # files
    def _next_path(self) -> Path:
        rotating = self.rotate_bytes is not None or self.rotate_s is not None
        return rotated_path(self.path, len(self.files) + 1) if rotating else self.path

    def _open(self, path: Path) -> None:
        if path.exists():  # a rotation's next name, or a file made since the start's check
            raise ValueError(f"record path {path}: the file exists and is kept; give another --record PATH")
        ctx = foxglove.Context()  # this file's channels only
        options = MCAPWriteOptions(profile=PROFILE, chunk_size=CHUNK_BYTES, compression=MCAPCompression.Zstd)
        try:
            writer = foxglove.open_mcap(str(path), context=ctx, writer_options=options)
        except Exception as exc:  # noqa: BLE001 - the SDK's own error type; the path and the reason, in one line
            raise ValueError(f"record path {path}: cannot be written ({exc}); give another --record PATH") from None
        self.files.append(path)
        self._writer, self._ctx, self._channels = writer, ctx, {}
        cables = ",".join(self.context.mechanism.cable_names)
        meta = {"cables": cables, "mechanism": self.context.mechanism.name, "units": "m"}
        for topic, schema in (
            ("raw", RAW_SCHEMA),
            ("context/tare", TARE_SCHEMA),
            ("context/calibration", CALIBRATION_SCHEMA),
            ("events", EVENT_SCHEMA),
        ):
            self._channels[topic] = foxglove.Channel(
                f"{self.ns}/{topic}",
                schema=foxglove.Schema(name=schema, encoding="jsonschema", data=_json(SCHEMAS[schema])),
                message_encoding="json",
                context=ctx,
                metadata=meta if topic == "raw" else {},
            )
        ros_topics = ["measured_cf", "measured_cp", "measured_js", "operating_state"]
        if self.lowpass is not None:
            ros_topics.insert(1, "measured_cf_filtered")
        for topic in ros_topics:
            type_name = TYPES[topic]
            self._channels[topic] = foxglove.Channel(
                f"{self.ns}/{topic}",
                schema=foxglove.Schema(name=type_name, encoding="ros2msg", data=msgdef(type_name).encode()),
                message_encoding="cdr",
                context=ctx,
            )
        self._fresh = True
        self._opened_mono = self._flushed_mono = self._size_checked = time.monotonic()

    def _write_context(self, r: Reading) -> None:
        """A file's first sample: the metadata, the attachments, the tare and calibration in use."""
        w, c, s = self._writer, self.context, r.sample
        assert w is not None
        t = _ns(s.t_wall)
        w.write_metadata(
            "miri_daq",
            {
                "layout": LAYOUT,
                "software_version": c.software_version,
                "device_id": c.device_id,
                "mechanism": c.mechanism.name,
                "mechanism_file": c.mechanism_file,
                "model": str(c.settings.get("model", "")),
                "driver": str((c.settings.get("driver") or {}).get("type", "")),
                "rate_hz": str(c.settings.get("rate_hz", "")),
                "cables": ",".join(c.mechanism.cable_names),
                "file_index": str(len(self.files)),
                "first_seq": str(s.seq),
                "started_at": datetime.now(UTC).isoformat(),
                "host": socket.gethostname(),
            },
        )

        def attach(name: str, media_type: str, data: bytes) -> None:
            w.attach(log_time=t, create_time=t, name=name, media_type=media_type, data=data)

        attach("mechanism.toml", "application/toml", c.mechanism_text.encode())
        attach("settings.json", "application/json", _json(c.settings))
        tare = self._tare_message(r)
        attach("tare.json", "application/json", _json(tare))
        calibration = (c.describe_calibration() if c.describe_calibration is not None else None) or {}
        if calibration.get("fit") != fit_dict(r.correction):
            calibration = {}  # the bench's active one is not what this reading used
        attach("calibration.json", "application/json", _json(calibration or {"fit": fit_dict(r.correction)}))
        self._add_json("context/tare", tare, r)
        self._add_json("context/calibration", self._calibration_message(r), r)
        self._offsets, self._correction = r.offsets, r.correction
        self._event({"type": "started", "t": s.t_wall, "seq": s.seq, "file": self.files[-1].name})

    def _tare_message(self, r: Reading) -> dict[str, Any]:
        c, offsets = self.context, r.offsets
        values = np.asarray(offsets if offsets is not None else np.full(c.mechanism.n_cables, np.nan), float)
        model = c.model_offsets is not None and np.array_equal(values, c.model_offsets)
        bench = c.describe_tare() if c.describe_tare is not None else None
        # The estimator's reference with these offsets: the reading's own (handed over with the tare's
        # record by the recorder's parent), kept even when the bench's record is of a later tare.
        reference = r.reference.as_dict() if r.reference is not None else (bench or {}).get("reference")
        if bench is not None and bench.get("offsets_m") != values.tolist():
            bench = None  # the bench's record is of another tare (it changed since)
        if reference is not None:
            bench = {**(bench or {}), "reference": reference}
        return {
            "seq": r.seq,
            "t_wall": r.sample.t_wall,
            "offsets_m": _finite(values),
            "cables": list(c.mechanism.cable_names),
            "source": "model" if model else "measured",
            "tare": bench,
        }

    def _calibration_message(self, r: Reading) -> dict[str, Any]:
        return {"seq": r.seq, "t_wall": r.sample.t_wall, "fit": fit_dict(r.correction)}

    def _rotate_due(self, now: float) -> bool:
        if self.rotate_s is not None and now - self._opened_mono >= self.rotate_s:
            return True
        if self.rotate_bytes is None or now - self._size_checked < SIZE_CHECK_S:
            return False
        self._size_checked = now  # a stat twice a second, not per sample
        return self.files[-1].stat().st_size >= self.rotate_bytes

    def _finish_file(self) -> None:
        if self._writer is not None:
            self._writer.close()  # the summary: MCAP's index
        self._writer = None

    # writing
    def _add(self, topic: str, data: bytes | bytearray, r: Reading | None, t: float | None = None) -> None:
        ns = _ns(r.sample.t_wall if r is not None else (t or time.time()))
        self._channels[topic].log(bytes(data), log_time=ns)
        self.messages += 1

    def _add_json(self, topic: str, obj: dict[str, Any], r: Reading | None) -> None:
        self._add(topic, _json(obj), r, obj.get("t"))

    def _event(self, event: dict[str, Any]) -> None:
        self._add("events", _json(event), None, event["t"])

    def handle(self, reading: Reading) -> None:
        with self._lock:
            if self._closed:
                return
            now = time.monotonic()
            if not self._fresh and self._rotate_due(now):
                self._finish_file()
                self._open(self._next_path())
            if self._fresh:
                self._write_context(reading)
                self._fresh = False
            self._write(reading)
            self.samples += 1
            if now - self._flushed_mono >= FLUSH_S:
                assert self._writer is not None
                self._writer.flush()  # the chunk so far, to the file: what a kill would lose is bounded
                self._flushed_mono = now

    def _write(self, r: Reading) -> None:
        s = r.sample
        if r.offsets is not self._offsets:
            tare = self._tare_message(r)
            self._add_json("context/tare", tare, r)
            self._event({"type": "tare", "t": s.t_wall, "seq": r.seq, "offsets_m": tare["offsets_m"]})
            self._offsets = r.offsets
        if r.correction is not self._correction:
            self._add_json("context/calibration", self._calibration_message(r), r)
            self._event({"type": "calibration", "t": s.t_wall, "seq": r.seq, "applied": r.correction is not None})
            self._correction = r.correction
        if self._dropped_fn is not None and (dropped := self._dropped_fn()) != self._dropped_seen:
            lost, self._dropped_seen = dropped - self._dropped_seen, dropped
            self._event({"type": "dropped", "t": s.t_wall, "seq": r.seq, "readings": lost})
        raw = {
            "seq": s.seq,
            "t_mono": s.t_mono,
            "t_wall": s.t_wall,
            "t_device": s.t_device,
            "t_device_host": s.t_device_host,  # NaN (no mapping yet) is null
            "values_m": s.values,
            "status": int(s.status),
            "gravity": r.gravity,
        }
        self._add("raw", orjson.dumps(raw, option=orjson.OPT_SERIALIZE_NUMPY), r)  # floats to the last bit
        cdr = self.cdr
        self._add("measured_cf", cdr.wrench(r), r)
        if self.lowpass is not None:
            w, valid = self.lowpass.update(np.concatenate([r.force, r.torque]), r.valid, s.t_device, s.t_mono)
            self._add("measured_cf_filtered", cdr.wrench(r, w[:3], w[3:], valid), r)
        self._add("measured_cp", cdr.pose(r), r)
        self._add("measured_js", cdr.joint_state(r), r)
        if r.valid:
            if r.exceeded and not set(r.exceeded) <= set(self._exceeded):
                new = [a for a in r.exceeded if a not in self._exceeded]
                self._event({"type": "limit", "t": s.t_wall, "seq": r.seq, "axes": new})
            self._exceeded = r.exceeded

    def _record_states(self) -> None:
        state_fn = self._state_fn
        assert state_fn is not None
        last, last_t = "", 0.0
        while not self._stop.wait(0.05):
            st = state_fn()
            now = time.monotonic()
            if st["state"] != last or now - last_t >= STATE_PERIOD_S:
                t = time.time()
                with self._lock:
                    if self._closed or self._writer is None:
                        return
                    message = self.encoder.operating_state(st["state"], t)
                    self._add("operating_state", serialize(message), None, t)
                    if st["state"] != last:
                        self._event({"type": "operating_state", "t": t, "seq": None, **st})
                last, last_t = st["state"], now

    def counters(self) -> dict[str, int]:
        return {"files": len(self.files), "samples": self.samples}

    def close(self) -> None:
        """Finish the file (its summary: MCAP's index); idempotent."""
        self._stop.set()
        if self._state_thread is not None and self._state_thread is not threading.current_thread():
            self._state_thread.join(1.0)
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._finish_file()
