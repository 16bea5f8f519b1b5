"""The live line in the terminal: force, tip displacement, sample rate and state."""

from __future__ import annotations

import sys
import threading

import numpy as np

from daq_service.pipeline import Pipeline


def format_line(pipeline: Pipeline) -> str:
    h = pipeline.health()
    r = pipeline.latest.reading
    c = h["counters"]
    tail = f"{h['sample_rate_hz']:7.1f} Hz  {h['operating_state']}  bad={c['bad_frames']} gaps={c['gaps']} invalid={c['invalid_estimates']}"
    if r is None:
        return f"waiting for samples  {tail}"
    f, d = r.estimate.force, r.estimate.displacement * 1e3
    flag = "" if r.valid else f"  INVALID ({r.reason})"
    return (f"F=[{f[0]:+6.3f} {f[1]:+6.3f} {f[2]:+6.3f}] N |F|={np.linalg.norm(f):6.3f} N  "
            f"tip=[{d[0]:+6.3f} {d[1]:+6.3f} {d[2]:+6.3f}] mm  {tail}{flag}")


class StatusLine:
    """Rewrites one line on a terminal (10 Hz); prints a line a second when not a terminal."""

    def __init__(self, pipeline: Pipeline, stream=None) -> None:
        self.pipeline = pipeline
        self.stream = stream or sys.stderr
        self._stop = threading.Event()
        self._tty = self.stream.isatty()
        self._thread = threading.Thread(target=self._run, name="status-line", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        period = 0.1 if self._tty else 1.0
        while not self._stop.wait(period):
            line = format_line(self.pipeline)
            self.stream.write(f"\r\x1b[2K{line}" if self._tty else line + "\n")
            self.stream.flush()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        if self._tty:
            self.stream.write("\n")
