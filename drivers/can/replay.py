"""python-can log files (.asc, .blf, .log, .csv, ...) through the same decoder as the live bus.

Each frame's time is the log's (``Message.timestamp``, what the logger recorded), so cycles are
assembled and their Sync stamped as they were live. ``log_samples`` passes the samples through the
decoder's ``DeviceClock``, as ``DriverBase.read`` does live: sequence numbers and device time come
out unwrapped and continuous (the Sync's u24 Counter and u32 DeviceTime wrap), across restarts too.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import can
from can.io.generic import MessageReader

from drivers.base import DeviceNotFound, DriverBase, DriverError, EndOfStream, Sample
from drivers.can.channels import ChannelConfig
from drivers.can.driver import CanDriver
from drivers.can.protocol import COUNTER_MODULO, DEVICE_TIME_WRAP_S


def raw_log_samples(path: Path, decoder: CanDriver) -> Iterator[Sample]:
    """The raw samples of a log (the wire's Counter and DeviceTime; t_mono and t_wall the log's
    time). Raises ``DeviceNotFound`` at once for a file that is missing or not a log."""
    path = Path(path)
    if path.is_dir():
        raise DeviceNotFound(f"{path}: a directory, not a CAN log: give the log file")
    if not path.is_file():
        raise DeviceNotFound(f"{path}: no such CAN log")
    try:
        reader = can.LogReader(str(path))
    except Exception as exc:  # each python-can reader fails in its own way on a foreign file
        raise _not_a_log(path, exc) from exc
    return _decoded(path, reader, decoder)


def _not_a_log(path: Path, exc: Exception) -> DeviceNotFound:
    reader = f"python-can's {path.suffix} reader" if path.suffix else "python-can"
    return DeviceNotFound(
        f"{path}: {reader} cannot read it ({type(exc).__name__}: {exc}); give a log python-can wrote "
        "(.asc, .blf, .log, .csv, .trc, .mf4), named by its format"
    )


def _decoded(path: Path, reader: MessageReader, decoder: CanDriver) -> Iterator[Sample]:
    with reader:
        messages = iter(reader)
        while True:
            try:
                msg = next(messages)
            except StopIteration:
                break
            except Exception as exc:  # each python-can reader fails in its own way on a foreign file
                raise _not_a_log(path, exc) from exc
            yield from decoder.feed(msg, msg.timestamp, msg.timestamp)
    yield from decoder.flush()


def log_samples(
    path: Path,
    channel_names: Sequence[str],
    channels: Sequence[ChannelConfig] | None = None,
    decoder: CanDriver | None = None,
) -> Iterator[Sample]:
    """Every sample a log holds, in order, decoded, assembled and clocked as the driver does live."""
    decoder = decoder or CanDriver({}, channel_names, channels)
    for raw in raw_log_samples(path, decoder):
        if (sample := decoder.clock.stamp(raw, decoder.counters)) is not None:
            yield sample


class ReplayDriver(DriverBase):
    """Streams a log as if it were live, at the pace of its own timestamps; ``EndOfStream`` at its end."""

    seq_modulo = COUNTER_MODULO
    device_time_wrap_s = DEVICE_TIME_WRAP_S

    def __init__(
        self, path: str, channel_names: Sequence[str], channels: Sequence[ChannelConfig] | None = None
    ) -> None:
        super().__init__(channel_names)
        self.path = Path(path)
        self._decoder = CanDriver({}, channel_names, channels)
        self._decoder.counters = self.counters  # one set of counters: the decoder's are the driver's
        self._samples: Iterator[Sample] | None = None
        self._next: Sample | None = None
        self._t0 = self._wall0 = 0.0  # this host's monotonic and unix clocks when it opened
        self._log_t0: float | None = None  # the log's time of its first sample, once read

    def open(self) -> None:
        self._samples = raw_log_samples(self.path, self._decoder)
        self._next = None
        self._t0, self._log_t0 = time.monotonic(), None
        self._wall0 = time.time()

    def close(self) -> None:
        self._samples = None

    def _read_once(self, timeout: float) -> Sample | None:
        if self._next is None:
            if self._samples is None:
                raise DriverError(f"replay of {self.path} is not open")
            self._next = next(self._samples, None)
            if self._next is None:
                raise EndOfStream(f"replay finished: {self.path} has no more samples")
        if self._log_t0 is None:
            self._log_t0 = self._next.t_mono
        wait = self._t0 + (self._next.t_mono - self._log_t0) - time.monotonic()
        if wait > timeout:
            time.sleep(max(timeout, 0.0))
            return None
        if wait > 0:
            time.sleep(wait)
        sample, self._next = self._next, None
        # Its times are the log's on this host's clocks (when it was due, not when this thread got to
        # it): a late read on a busy machine does not move a restart's device-time epoch.
        since = sample.t_mono - self._log_t0
        return dataclasses.replace(sample, t_mono=self._t0 + since, t_wall=self._wall0 + since)
