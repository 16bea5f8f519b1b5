"""The recorder in a process of its own, so that writing a recording never competes with the
acquisition loop for the interpreter's lock.

In the service (``RecorderProcess``, run in the loop by an ``InlineRunner``): each reading is
packed into one row of float64 (a few microseconds), queued, and handed to the child in batches by
a thread of its own through a pipe (whose writes release the lock). A change of tare or calibration
and of the operating state goes down the same pipe, in order with the rows. When the child falls
behind, the queue holds ``CAPACITY`` rows (10 s at 7 kHz); beyond that a reading is dropped and
counted, the loop never waits.

In the child (``python -m daq_service.recording.process``): the rows become readings again and go
through ``McapRecorder``, the same sink that writes a replay's MCAP: CDR, the file, zstd, on its own
core. It ignores SIGINT and SIGTERM (a terminal signals the whole process group): it finishes its
file when the service says so, or when its pipe closes (the service gone, even by SIGKILL), so a
recording ends with its summary unless the child itself is killed; even then the file reads up to
its last complete chunk.

Frames on the pipe: a kind byte and a u32 length, then the payload. ``I`` (JSON, first: the path,
rotation and context), ``R`` (rows), ``T`` (a tare from the next row on: JSON), ``K`` (a calibration
likewise), ``S`` (the operating state), ``D`` (readings dropped so far), ``Q`` (finish). The child
answers on its stdout: one line, ``ready`` or ``error: ...``, once its file is open; at its end a
JSON line with its counts.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import IO, Any

import numpy as np

from daq_service.reading import Reading
from daq_service.sinks.filters import AXES

log = logging.getLogger(__name__)

FRAME = struct.Struct("<cI")
HEAD = 8  # seq, t_mono, t_wall, t_device, t_device_host, status, valid, limits exceeded (a bit per axis)
CAPACITY = 70_000  # rows queued for the child at most: 10 s at 7 kHz
PERIOD_S = 0.005  # the hand-over thread's wake-up
STATE_POLL_S = 0.05
_NAN3 = np.full(3, np.nan)  # a reading that says no gravity


def row_width(n_cables: int) -> int:
    # head; force, torque, position (3 each); orientation (4); values, lengths, tensions (n each); gravity (3)
    return HEAD + 13 + 3 * n_cables + 3


def _frame(kind: bytes, payload: bytes) -> bytes:
    return FRAME.pack(kind, len(payload)) + payload


class RecorderProcess:
    """The service's side: a sink that packs readings for the child and hands them over."""

    name = "recorder"

    def __init__(
        self,
        init: dict[str, Any],
        n_cables: int,
        state: Callable[[], dict[str, str]] | None = None,
        describe_tare: Callable[[], dict[str, Any]] | None = None,
        describe_calibration: Callable[[], dict[str, Any] | None] | None = None,
    ) -> None:
        """``init``: the child's McapRecorder arguments (``path``, ``rotate_bytes``, ``rotate_s``,
        ``context``: see ``child_main``). Raises ValueError with the child's reason when it cannot
        open its file."""
        self.n = n_cables
        self.width = row_width(n_cables)
        self.files: list[Path] = [Path(init["path"])]
        self.samples = 0  # counted by the child at its end; until then what was handed over
        self.dropped = 0
        self.failed = ""  # why the recording stopped before the service did ("" while it goes on)
        self._sent_rows = 0
        self._state_fn, self._describe_tare, self._describe_calibration = state, describe_tare, describe_calibration
        self._queue: deque[np.ndarray | bytes] = deque()  # rows, or control frames in their order
        self._offsets: object = None
        self._correction: object = None
        self._stop = threading.Event()
        self._closed = False
        self._close_lock, self._finished = threading.Lock(), False
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "daq_service.recording.process"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=False,
        )
        assert self.proc.stdin is not None and self.proc.stdout is not None  # PIPE
        self._pipe: IO[bytes] = self.proc.stdin
        self._pipe.write(_frame(b"I", json.dumps(init).encode()))
        self._pipe.flush()
        answer = self.proc.stdout.readline().decode().strip()
        if answer != "ready":
            self.proc.wait(10)
            raise ValueError(answer.removeprefix("error: ") or "the recorder's process did not start")
        self._thread = threading.Thread(target=self._hand_over, name="recorder-pipe", daemon=True)
        self._thread.start()

    # the loop's side: cheap
    def handle(self, r: Reading) -> None:
        if self._closed:
            if self.failed:  # the child is gone: every reading from here on is lost, and counted
                self.dropped += 1
            return
        if r.offsets is not self._offsets:
            self._offsets = r.offsets
            tare = self._describe_tare() if self._describe_tare is not None else None
            if r.reference is not None:  # the reading's own, not the bench's latest
                tare = {**(tare or {}), "reference": r.reference.as_dict()}
            offsets = None if r.offsets is None else r.offsets.tolist()
            self._queue.append(_frame(b"T", json.dumps({"offsets_m": offsets, "tare": tare}).encode()))
        if r.correction is not self._correction:
            self._correction = r.correction
            fit = None if r.correction is None else asdict(r.correction)
            cal = self._describe_calibration() if self._describe_calibration is not None else None
            self._queue.append(_frame(b"K", json.dumps({"fit": fit, "calibration": cal}).encode()))
        if len(self._queue) >= CAPACITY:
            self.dropped += 1
            return
        s, e = r.sample, r.estimate
        mask = sum(1 << AXES.index(a) for a in r.exceeded) if r.exceeded else 0
        lengths = e.lengths if e.lengths is not None else np.full(self.n, np.nan)
        head = (s.seq, s.t_mono, s.t_wall, s.t_device, s.t_device_host, int(s.status), r.valid, mask)
        gravity = r.gravity if r.gravity is not None else _NAN3
        self._queue.append(
            np.concatenate((head, r.force, r.torque, e.position, e.orientation, s.values, lengths, e.tensions, gravity))
        )

    # the hand-over thread: batches to the pipe
    def _hand_over(self) -> None:
        queue, last_state, last_dropped, next_poll = self._queue, None, 0, 0.0
        in_batch = 0  # rows taken from the queue and not yet written to the pipe
        try:
            while True:
                stopping = self._stop.is_set()
                now = time.monotonic()
                if self._state_fn is not None and now >= next_poll:
                    next_poll = now + STATE_POLL_S
                    if (state := self._state_fn()) != last_state:
                        queue.append(_frame(b"S", json.dumps(state).encode()))
                        last_state = state
                if self.dropped != last_dropped:
                    last_dropped = self.dropped
                    queue.append(_frame(b"D", json.dumps({"dropped": last_dropped}).encode()))
                out: list[bytes] = []
                rows: list[np.ndarray] = []
                while queue:
                    item = queue.popleft()
                    if isinstance(item, bytes):
                        if rows:
                            out.append(_frame(b"R", np.stack(rows).tobytes()))
                            rows = []
                        out.append(item)
                    else:
                        rows.append(item)
                        in_batch += 1
                if rows:
                    out.append(_frame(b"R", np.stack(rows).tobytes()))
                if out:
                    self._pipe.write(b"".join(out))  # releases the lock while the pipe is full
                    self._pipe.flush()
                    self._sent_rows += in_batch
                    in_batch = 0
                if stopping:
                    return
                self._stop.wait(PERIOD_S)
        except (BrokenPipeError, OSError, ValueError) as exc:
            self.failed = f"the recorder's process is gone ({type(exc).__name__}: {exc})"
            self._closed = True
            self.dropped += in_batch + sum(1 for item in queue if not isinstance(item, bytes))
            queue.clear()
            log.error("%s: recording stopped, acquisition goes on", self.failed)

    @property
    def handed_over(self) -> int:
        """Readings written to the child's pipe (what it records unless it dies first)."""
        return self._sent_rows

    def counters(self) -> dict[str, int]:
        return {"dropped": self.dropped, "handed_over": self._sent_rows}

    def close(self) -> None:
        """Hand over what is queued, tell the child to finish its file, and wait for its counts.
        A second call (the service's, after the pipeline's) waits for the first to end."""
        with self._close_lock:
            if not self._finished:
                self._finish()
                self._finished = True

    def _finish(self) -> None:
        self._stop.set()
        self._thread.join(30.0)
        self._closed = True
        try:
            self._pipe.write(_frame(b"Q", b""))
            self._pipe.close()
        except (BrokenPipeError, OSError, ValueError):
            pass
        self.proc.stdin = None  # closed above: communicate() reads the child's end only
        try:
            out, _ = self.proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            log.error("the recorder's process did not finish its file within 60 s: killed")
            self.proc.kill()
            out, _ = self.proc.communicate()
        if self.proc.returncode and not self.failed:
            self.failed = f"the recorder's process ended with status {self.proc.returncode}"
        lines = out.decode().strip().splitlines()
        if lines:
            try:
                end = json.loads(lines[-1])
                self.samples, self.files = int(end["samples"]), [Path(p) for p in end["files"]]
            except (ValueError, KeyError):
                pass


def _read_exact(f: IO[bytes], n: int) -> bytes | None:
    buf = f.read(n)
    return buf if buf is not None and len(buf) == n else None


def child_main() -> int:
    """The recorder's process: frames from stdin through a McapRecorder, until Q or the pipe's end."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)  # the service says when: Q, or its end (EOF)
    from daq_service.bench.calibration import Fit
    from daq_service.recording.recorder import Context, McapRecorder
    from drivers.base import Sample, Status
    from estimators.estimator import Estimate
    from estimators.mechanism import parse_mechanism

    stdin, stdout = sys.stdin.buffer, sys.stdout
    head = _read_exact(stdin, FRAME.size)
    if head is None:
        return 1
    kind, size = FRAME.unpack(head)
    init = json.loads(_read_exact(stdin, size) or b"{}")
    c = init["context"]
    import tomllib

    mech = parse_mechanism(tomllib.loads(c["mechanism_text"]), source=c["mechanism_file"])
    latest: dict[str, Any] = {"state": {"state": "ENABLED", "fault": ""}, "tare": None, "calibration": None}
    context = Context(
        c["device_id"],
        mech,
        c["mechanism_file"],
        c["mechanism_text"],
        c["settings"],
        c["software_version"],
        np.asarray(c["model_offsets"], float),
        lambda: latest["tare"],
        lambda: latest["calibration"],
    )

    drops = [0]  # the service's count of readings it could not hand over (D frames)
    try:
        rec = McapRecorder(
            Path(init["path"]),
            context,
            init.get("rotate_bytes"),
            init.get("rotate_s"),
            lambda: latest["state"],
            lambda: drops[0],
        )
    except ValueError as exc:
        print(f"error: {exc}", file=stdout, flush=True)
        return 2
    print("ready", file=stdout, flush=True)
    n, width = mech.n_cables, row_width(mech.n_cables)
    offsets: np.ndarray | None = None
    correction: Fit | None = None
    nan3 = np.full(3, np.nan)
    status = 0
    try:
        while (head := _read_exact(stdin, FRAME.size)) is not None:
            kind, size = FRAME.unpack(head)
            payload = _read_exact(stdin, size) if size else b""
            if payload is None:
                break
            if kind == b"R":
                for row in np.frombuffer(payload, dtype=np.float64).reshape(-1, width):
                    values = row[HEAD + 13 : HEAD + 13 + n]
                    sample = Sample(int(row[0]), row[1], row[2], row[3], values.copy(), Status(int(row[5])), row[4])
                    force, torque = row[HEAD : HEAD + 3], row[HEAD + 3 : HEAD + 6]
                    valid = bool(row[6])
                    estimate = Estimate(
                        force=force,
                        torque=torque,
                        position=row[HEAD + 6 : HEAD + 9],
                        displacement=nan3,
                        orientation=row[HEAD + 9 : HEAD + 13],
                        tensions=row[HEAD + 13 + 2 * n : HEAD + 13 + 3 * n],
                        elongations=values,
                        residual_m=float("nan"),
                        iterations=0,
                        valid=valid,
                        lengths=row[HEAD + 13 + n : HEAD + 13 + 2 * n],
                    )
                    mask = int(row[7])
                    exceeded = tuple(a for i, a in enumerate(AXES) if mask & (1 << i))
                    g = row[HEAD + 13 + 3 * n : HEAD + 16 + 3 * n]
                    gravity = g if np.all(np.isfinite(g)) else None
                    rec.handle(
                        Reading(
                            sample,
                            estimate,
                            valid,
                            "",
                            force,
                            None,
                            exceeded,
                            torque,
                            None,
                            None,
                            offsets,
                            correction,
                            gravity,
                        )
                    )
            elif kind == b"T":
                d = json.loads(payload)
                offsets = None if d["offsets_m"] is None else np.asarray(d["offsets_m"], float)
                latest["tare"] = d["tare"]
            elif kind == b"K":
                d = json.loads(payload)
                correction = None if d["fit"] is None else Fit.from_dict(d["fit"])
                latest["calibration"] = d["calibration"]
            elif kind == b"S":
                latest["state"] = json.loads(payload)
            elif kind == b"D":
                drops[0] = int(json.loads(payload)["dropped"])
            elif kind == b"Q":
                break
    except Exception as exc:  # noqa: BLE001 - one line for the operator (a full disk, a file in the way); the service counts the rest
        print(f"daq-service: the recording stopped: {exc}", file=sys.stderr, flush=True)
        status = 1
    finally:
        rec.close()
        print(json.dumps({"samples": rec.samples, "files": [str(p) for p in rec.files]}), file=stdout, flush=True)
    return status


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(child_main())
