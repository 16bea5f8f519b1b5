"""The live line in the terminal: force, tip displacement, sample rate and state. It reads the
pipeline's snapshot: a stale reading (state not ENABLED, or no sample for 0.5 s) says so in
front, with its age and the fault, rather than passing its old numbers off as live."""

from __future__ import annotations

import sys
import threading
from typing import TextIO

import numpy as np

from daq_service.pipeline import Pipeline

RED, RESET = "\x1b[1;31m", "\x1b[0m"


def format_line(pipeline: Pipeline, color: bool = False) -> str:
    snap = pipeline.snapshot()
    h = pipeline.health()
    c = h["counters"]
    state = snap.state.value
    if color and state != "ENABLED":
        state = f"{RED}{state}{RESET}"
    tail = (
        f"{h['sample_rate_hz']:7.1f} Hz  {state}  bad={c['bad_frames']} gaps={c['gaps']} "
        f"invalid={c['invalid_estimates']}" + (f" no-pose={c['unknown_gravity']}" if c["unknown_gravity"] else "")
    )
    r = snap.reading
    if r is None:
        return f"waiting for samples  {tail}" + (f"  ({snap.fault})" if snap.fault else "")
    f, d = r.estimate.force, r.estimate.displacement * 1e3
    values = (
        f"F=[{f[0]:+6.3f} {f[1]:+6.3f} {f[2]:+6.3f}] N |F|={np.linalg.norm(f):6.3f} N  "
        f"tip=[{d[0]:+6.3f} {d[1]:+6.3f} {d[2]:+6.3f}] mm"
    )
    if snap.stale:
        head = f"STALE {snap.age_s:5.1f} s old"
        head = f"{RED}{head}{RESET}" if color else head
        return f"{head}  {values}  {tail}  ({snap.reason})"
    flag = "" if snap.valid else f"  INVALID ({snap.reason})"
    return f"{values}  {tail}{flag}"


class StatusLine:
    """Rewrites one line on a terminal (10 Hz); prints a line a second when not a terminal."""

    def __init__(self, pipeline: Pipeline, stream: TextIO | None = None) -> None:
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
            line = format_line(self.pipeline, color=self._tty)
            self.stream.write(f"\r\x1b[2K{line}" if self._tty else line + "\n")
            self.stream.flush()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        if self._tty:
            self.stream.write("\n")
