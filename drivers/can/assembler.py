"""Frames of one cycle -> one sample. A cycle with a frame missing makes an invalid sample; a frame
from another cycle is never mixed in."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drivers.can.protocol import CYCLE_MODULO, ChannelFrame, SyncFrame


@dataclass
class CanCounters:
    foreign_frames: int = 0  # identifiers not ours, or nodes not configured
    late_frames: int = 0  # a data frame of another cycle
    incomplete_cycles: int = 0
    missing_frames: int = 0


@dataclass(frozen=True, slots=True)
class Cycle:
    counter: int
    device_time_us: int
    counts: np.ndarray  # per configured channel; 0 where missing
    status: np.ndarray  # per channel, the frame's status bits
    missing: tuple[int, ...]  # channel indices without a frame


@dataclass
class CycleAssembler:
    """Collects the data frames of the current cycle; a Sync frame closes it."""

    keys: list[tuple[str, int]]  # (kind, node) per channel, in channel order
    counters: CanCounters = field(default_factory=CanCounters)

    def __post_init__(self) -> None:
        self._index = {k: i for i, k in enumerate(self.keys)}
        self._counts = np.zeros(len(self.keys), dtype=np.int64)
        self._status = np.zeros(len(self.keys), dtype=np.int64)
        self._seen = np.zeros(len(self.keys), dtype=bool)
        self._cycle: int | None = None

    def add(self, frame: ChannelFrame | SyncFrame) -> Cycle | None:
        if isinstance(frame, SyncFrame):
            return self._close(frame)
        i = self._index.get((frame.kind, frame.node))
        if i is None:
            self.counters.foreign_frames += 1
            return None
        if self._cycle is None:
            self._cycle = frame.cycle
        if frame.cycle != self._cycle:
            # The cycle changed with no Sync between: the Sync was lost. The old cycle is dropped.
            self.counters.late_frames += 1
            self._reset(frame.cycle)
        self._counts[i], self._status[i], self._seen[i] = frame.counts, frame.status, True
        return None

    def _close(self, sync: SyncFrame) -> Cycle | None:
        expected = sync.counter % CYCLE_MODULO
        if self._cycle is not None and self._cycle != expected:
            self.counters.late_frames += int(self._seen.sum())
            self._seen[:] = False
        missing = tuple(int(i) for i in np.flatnonzero(~self._seen))
        if missing:
            self.counters.incomplete_cycles += 1
            self.counters.missing_frames += len(missing)
        cycle = Cycle(sync.counter, sync.device_time_us, np.where(self._seen, self._counts, 0),
                      self._status.copy(), missing)
        self._reset(None)
        return cycle

    def _reset(self, cycle: int | None) -> None:
        self._seen[:] = False
        self._status[:] = 0
        self._cycle = cycle
