"""The simulated bench as a USB serial device: a pseudo-terminal streaming codec frames."""

from __future__ import annotations

import contextlib
import errno
import os
import time
import tty
from dataclasses import dataclass

import numpy as np

from drivers.serial.codec import encode
from simulated_hw.bench import SimulatedBench


@dataclass
class SerialFaults:
    """Injected on the wire: a frame's bytes corrupted, or a frame never sent, at these rates."""

    corrupt_rate: float = 0.0
    drop_rate: float = 0.0


class PtySerialDevice:
    def __init__(self, bench: SimulatedBench, faults: SerialFaults | None = None, seed: int = 1) -> None:
        self.bench, self.faults = bench, faults or SerialFaults()
        self._rng = np.random.default_rng(seed)
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self._slave)
        self.sent = self.dropped = self.corrupted = self.overflowed = 0

    def _write(self, data: bytes) -> None:
        try:
            os.write(self.master, data)
        except BlockingIOError:
            self.overflowed += 1  # nobody reads: a real UART would send into the void, so do we
        except OSError as exc:
            if exc.errno != errno.EIO:
                raise

    def emit(self) -> None:
        data = encode(self.bench.tick())
        if self._rng.random() < self.faults.drop_rate:
            self.dropped += 1
            return
        if self._rng.random() < self.faults.corrupt_rate:
            buf = bytearray(data)
            buf[int(self._rng.integers(0, len(buf) - 1))] ^= 0x5A
            data = bytes(buf)
            self.corrupted += 1
        self._write(data)
        self.sent += 1

    def run(self, duration_s: float | None = None) -> None:
        t0 = time.monotonic()
        while duration_s is None or time.monotonic() - t0 < duration_s:
            due = t0 + self.bench.seq / self.bench.rate_hz
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            self.emit()

    def close(self) -> None:
        for fd in (self.master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)
