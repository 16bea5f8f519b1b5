"""Jobs: work that takes longer than a request should wait (an average of many samples), run in
a thread and polled at its URL. The store is bounded: past ``capacity`` the oldest finished jobs
are forgotten, so a client starting jobs in a loop cannot grow the service."""

from __future__ import annotations

import itertools
import logging
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

log = logging.getLogger(__name__)

JobState = Literal["running", "done", "failed"]


@dataclass
class Job:
    id: str
    kind: str  # "tare", "calibration point"
    total: int  # samples wanted
    done: int = 0  # samples averaged so far
    state: JobState = "running"
    result: Any = None
    error: str = ""
    status: int = 200  # the HTTP status the work would have answered with (409 for a refusal)
    started: float = field(default_factory=time.monotonic)

    def progress(self, done: int) -> None:
        self.done = done


class Jobs:
    def __init__(self, capacity: int = 64) -> None:
        self.capacity = capacity
        self._jobs: dict[str, Job] = {}
        self._lock = threading.Lock()
        self._counter = itertools.count(1)

    def submit(
        self, kind: str, total: int, work: Callable[[Job], Any], refusal: Callable[[Exception], int | None]
    ) -> Job:
        """Run ``work(job)`` in a thread; an exception that ``refusal`` maps to a status ends the
        job ``failed`` with that status and the exception's message; any other is a 500."""
        job = Job(f"{next(self._counter)}-{uuid.uuid4().hex[:8]}", kind, total)
        with self._lock:
            self._jobs[job.id] = job
            self._evict()

        def run() -> None:
            try:
                job.result = work(job)
                job.done, job.state = job.total, "done"
            except Exception as exc:
                status = refusal(exc)
                if status is None:
                    log.exception("job %s (%s) failed", job.id, job.kind)
                job.error, job.status, job.state = str(exc), status or 500, "failed"

        threading.Thread(target=run, daemon=True, name=f"job-{job.id}").start()
        return job

    def get(self, job_id: str) -> Job | None:
        return self._jobs.get(job_id)

    def __len__(self) -> int:
        return len(self._jobs)

    def _evict(self) -> None:
        finished = [j for j in self._jobs.values() if j.state != "running"]
        while len(self._jobs) > self.capacity and finished:
            self._jobs.pop(finished.pop(0).id)
