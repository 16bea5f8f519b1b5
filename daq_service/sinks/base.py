"""The sink contract and the runner that keeps a slow sink from slowing the loop."""

from __future__ import annotations

import logging
import queue
import threading
from typing import Protocol

from daq_service.reading import Reading

log = logging.getLogger(__name__)


class Sink(Protocol):
    name: str

    def handle(self, reading: Reading) -> None: ...

    def close(self) -> None: ...


class SinkRunner:
    """Runs one sink on its own thread. When its queue is full the oldest reading is dropped and
    counted: the sink falls behind, the acquisition loop never waits."""

    def __init__(self, sink: Sink, capacity: int = 4096) -> None:
        self.sink = sink
        self.dropped = 0
        self.errors = 0
        self._queue: queue.Queue[Reading | None] = queue.Queue(capacity)
        self._thread = threading.Thread(target=self._run, name=f"sink-{sink.name}", daemon=True)
        self._thread.start()

    def offer(self, reading: Reading) -> None:
        try:
            self._queue.put_nowait(reading)
        except queue.Full:
            try:
                self._queue.get_nowait()
                self.dropped += 1
            except queue.Empty:
                pass
            self._queue.put_nowait(reading)

    def _run(self) -> None:
        while (reading := self._queue.get()) is not None:
            try:
                self.sink.handle(reading)
            except Exception:
                self.errors += 1
                if self.errors == 1 or self.errors % 1000 == 0:
                    log.exception("sink %s failed (%d failures so far)", self.sink.name, self.errors)

    def close(self, timeout: float = 2.0) -> None:
        """Deliver what is queued within ``timeout``, then close the sink; a sink that is stuck (a
        blocked network, a hung viewer) is left behind on its daemon thread, never waited for."""
        while True:
            try:
                self._queue.put_nowait(None)
                break
            except queue.Full:  # a full queue in front of a stuck sink: make room for the end marker
                try:
                    self._queue.get_nowait()
                    self.dropped += 1
                except queue.Empty:
                    pass
        self._thread.join(timeout)
        if self._thread.is_alive():
            log.warning("sink %s did not finish within %.1f s: left behind, not closed", self.sink.name, timeout)
            return
        closer = threading.Thread(target=self.sink.close, name=f"close-{self.sink.name}", daemon=True)
        closer.start()
        closer.join(timeout)
        if closer.is_alive():
            log.warning("sink %s did not close within %.1f s: left behind", self.sink.name, timeout)


class LatestValue:
    """The latest reading, behind the API: a reference swap, cheap enough for the loop itself."""

    name = "latest"

    def __init__(self) -> None:
        self.reading: Reading | None = None

    def handle(self, reading: Reading) -> None:
        self.reading = reading

    def close(self) -> None:
        pass
