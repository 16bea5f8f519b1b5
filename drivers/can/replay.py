"""python-can log files (.asc, .blf, .log, .csv, ...) through the same decoder as the live bus."""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import can

from drivers.base import DeviceNotFound, DriverCounters, EndOfStream, Sample
from drivers.can.channels import ChannelConfig
from drivers.can.driver import CanDriver


def log_samples(path: Path, channel_names: Sequence[str], channels: Sequence[ChannelConfig] | None = None,
                decoder: CanDriver | None = None) -> Iterator[Sample]:
    """Every sample a log holds, in order, decoded and assembled as the driver does live."""
    path = Path(path)
    if not path.is_file():
        raise DeviceNotFound(f"{path}: no such CAN log")
    decoder = decoder or CanDriver({}, channel_names, channels)
    try:
        reader = can.LogReader(str(path))
    except (ValueError, OSError) as exc:
        raise DeviceNotFound(f"{path}: not a CAN log python-can reads ({exc})") from exc
    with reader:
        for msg in reader:
            if (sample := decoder.feed(msg, msg.timestamp)) is not None:
                yield sample


class ReplayDriver:
    """Streams a log as if it were live, at the pace of its own timestamps."""

    def __init__(self, path: str, channel_names: Sequence[str], channels: Sequence[ChannelConfig] | None = None) -> None:
        self.path = Path(path)
        self.channel_names = tuple(channel_names)
        self._decoder = CanDriver({}, channel_names, channels)
        self.counters: DriverCounters = self._decoder.counters
        self._samples: Iterator[Sample] | None = None
        self._t0 = self._log_t0 = 0.0

    def open(self) -> None:
        self._samples = log_samples(self.path, self.channel_names, decoder=self._decoder)
        self._t0, self._log_t0 = time.monotonic(), None

    def close(self) -> None:
        self._samples = None

    def read(self, timeout: float) -> Sample | None:
        sample = next(self._samples, None)
        if sample is None:
            raise EndOfStream(f"replay finished: {self.path} has no more samples")
        if self._log_t0 is None:
            self._log_t0 = sample.t_mono
        wait = self._t0 + (sample.t_mono - self._log_t0) - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        t_mono = time.monotonic()
        return Sample(sample.seq, t_mono, time.time(), sample.t_device, sample.values, sample.status)
