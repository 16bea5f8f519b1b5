"""A recording of the service (MCAP, ``daq_service.recording.recorder``) as a live device: its raw samples,
paced by their device time, with new host times.

The raw samples are the channel whose schema is ``miri_daq/RawSample`` (JSON: seq, t_mono,
t_wall, t_device, t_device_host, values_m, status), as the driver delivered them: seq unwrapped,
device time continuous. They are read in file order (the order they were written), linearly, so a
file that a kill cut short is read up to its last complete chunk (``McapMessages.truncated`` says
it was cut); MCAP's seeking reader needs the summary at the end, which such a file lacks.
"""

from __future__ import annotations

import json
import math
import struct
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader
from mcap.records import Channel, Message, Schema

from drivers.base import DeviceNotFound, Driver, DriverCounters, DriverError, EndOfStream, Sample, Status

RAW_SCHEMA = "miri_daq/RawSample"
MAGIC = b"\x89MCAP0\r\n"


class RecordingError(DriverError):
    """A file that is not a usable recording: missing, not MCAP, or without raw samples."""

    code = "recording_error"


# What the mcap library raises for a file that ends mid-record (a kill, a full disk): in a chunk, in
# the header or in the summary. Every linear reader here stops on these and says the file was cut.
CUT_SHORT = (McapError, EOFError, ValueError, struct.error)


def check_recording(path: str | Path) -> Path:
    """The path, if it names an MCAP file; else a RecordingError saying what to give instead."""
    path = Path(path)
    if path.is_dir():
        raise RecordingError(f"{path}: a directory, not a recording: give the .mcap file")
    if not path.is_file():
        raise RecordingError(f"{path}: no such recording: give an .mcap file that daq-service run --record wrote")
    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
    if head != MAGIC:
        raise RecordingError(
            f"{path}: not an MCAP file (it does not begin with MCAP's magic bytes): give a recording "
            "daq-service run --record wrote"
        )
    return path


class McapMessages:
    """Every message of an MCAP file in file order, as (schema, channel, message); a tail cut
    short (a kill, a full disk) ends the iteration with ``truncated`` set, not an exception."""

    def __init__(self, path: str | Path) -> None:
        self.path = check_recording(path)
        self.truncated = ""  # why the file ended early, when it did

    def __iter__(self) -> Iterator[tuple[Schema | None, Channel, Message]]:
        with open(self.path, "rb") as f:
            yield from self._read(f)

    def _read(self, f: IO[bytes]) -> Iterator[tuple[Schema | None, Channel, Message]]:
        messages = NonSeekingReader(f).iter_messages(log_time_order=False)
        while True:
            try:
                item = next(messages)
            except StopIteration:
                return
            except CUT_SHORT as exc:
                self.truncated = f"{type(exc).__name__}: {exc}".rstrip(": ")
                return
            yield item


def sample_of(data: bytes | memoryview) -> Sample:
    """A raw sample from its recorded JSON."""
    d: dict[str, Any] = json.loads(bytes(data))
    host = d.get("t_device_host")
    return Sample(
        int(d["seq"]),
        float(d["t_mono"]),
        float(d["t_wall"]),
        float(d["t_device"]),
        np.asarray(d["values_m"], dtype=float),
        Status.of(int(d["status"])),
        math.nan if host is None else float(host),
        _gravity(d),
    )


def _gravity(d: dict[str, Any]) -> np.ndarray | None:
    """A raw sample's gravity: None in older files (none recorded); NaN when it was unknown live."""
    if "gravity" not in d:
        return None
    return np.full(3, np.nan) if d["gravity"] is None else np.asarray(d["gravity"], dtype=float)


def raw_samples(path: str | Path, channel_names: Sequence[str] | None = None) -> Iterator[Sample]:
    """The recording's raw samples in the order they were recorded. ``channel_names``: the
    mechanism's cables, checked against the recording's (its raw channel's ``cables``)."""
    checked = False
    for schema, channel, message in McapMessages(path):
        if schema is None or schema.name != RAW_SCHEMA:
            continue
        if not checked and channel_names is not None:
            cables = [c for c in channel.metadata.get("cables", "").split(",") if c]
            if cables and cables != list(channel_names):
                raise RecordingError(
                    f"{path}: recorded with cables {', '.join(cables)}; this mechanism has "
                    f"{', '.join(channel_names)}: give the recording's mechanism (--mechanism "
                    f"{channel.metadata.get('mechanism', '<its name>')})"
                )
            checked = True
        yield sample_of(message.data)


class McapReplayDriver:
    """Streams a recording's raw samples at their own pace (device time), with new host times;
    ``EndOfStream`` at the end. The seqs and device times are the recording's."""

    def __init__(self, path: str, channel_names: Sequence[str]) -> None:
        self.path = check_recording(path)
        self.channel_names = tuple(channel_names)
        self.counters = DriverCounters()
        self._samples: Iterator[Sample] | None = None
        self._next: Sample | None = None
        self._t0 = 0.0
        self._device_t0: float | None = None
        self._last_seq: int | None = None

    def open(self) -> None:
        if not self.path.is_file():
            raise DeviceNotFound(f"{self.path}: the recording is gone")
        # Reopened (after a fault), it goes on after the last sample it gave, never from the start again.
        after = self._last_seq
        samples = raw_samples(self.path, self.channel_names)
        self._samples = samples if after is None else (s for s in samples if s.seq > after)
        self._next, self._device_t0 = None, None

    def close(self) -> None:
        self._samples = None

    def read(self, timeout: float) -> Sample | None:
        if self._next is None:
            if self._samples is None:
                raise DriverError(f"replay of {self.path} is not open")
            self._next = next(self._samples, None)
            if self._next is None:
                if self._last_seq is None:
                    raise RecordingError(f"{self.path}: no raw samples in it: give a recording made with --record")
                raise EndOfStream(f"replay finished: {self.path} has no more samples")
        now = time.monotonic()
        if self._device_t0 is None:
            self._t0, self._device_t0 = now, self._next.t_device
        wait = self._t0 + (self._next.t_device - self._device_t0) - now
        if wait > timeout:
            time.sleep(max(timeout, 0.0))
            return None
        if wait > 0:
            time.sleep(wait)
        s, self._next = self._next, None
        self.counters.frames += 1
        if self._last_seq is not None and s.seq > self._last_seq + 1:
            self.counters.gaps += s.seq - self._last_seq - 1
        self._last_seq = s.seq
        # New host times; the recording's device-to-host mapping was that run's, not this one's.
        return Sample(s.seq, time.monotonic(), time.time(), s.t_device, s.values, s.status, gravity=s.gravity)


def _is_driver(d: McapReplayDriver) -> Driver:
    return d  # mypy: the class meets the Driver protocol
