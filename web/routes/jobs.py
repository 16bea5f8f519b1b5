"""Averages that take longer than a request should wait: run as jobs, polled at their URL."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Literal

from fastapi import APIRouter, HTTPException
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from daq_service.bench.controller import Conflict, NotFound
from daq_service.bench.jobs import Job
from daq_service.bench.tare import TareRefused
from web.deps import ServiceDep
from web.errors import errors

if TYPE_CHECKING:
    from daq_service.service import Service

router = APIRouter(prefix="/jobs", tags=["jobs"])

MAX_WAIT_S = 1.0  # an average expected to take longer than this at the device's rate is answered 202, as a job


class JobOut(BaseModel):
    id: str
    kind: str = Field(description="'tare' or 'calibration point'")
    state: Literal["running", "done", "failed"]
    done: int = Field(description="samples averaged so far")
    total: int = Field(description="samples wanted")
    url: str = Field(description="where to poll it")
    status: int = Field(description="once finished: 200, or the status of the refusal (409) or of an error (500)")
    error: str = Field(description="why it failed")
    result: Any = Field(None, description="once done: what the request would have answered (the tare, the point)")


def describe(job: Job) -> JobOut:
    result = job.result.model_dump() if isinstance(job.result, BaseModel) else job.result
    return JobOut(
        id=job.id,
        kind=job.kind,
        state=job.state,
        done=job.done,
        total=job.total,
        url=f"/api/v1/jobs/{job.id}",
        status=job.status,
        error=job.error,
        result=result,
    )


def _refusal(exc: Exception) -> int | None:
    if isinstance(exc, NotFound):
        return 404
    return 409 if isinstance(exc, Conflict | TareRefused) else None


async def average(
    service: Service,
    kind: str,
    samples: int,
    work: Callable[[Callable[[int], None] | None], Any],
    refused: str = "",
    check: Callable[[], object] | None = None,
) -> Any:
    """Run ``work(progress)``: here when it takes at most MAX_WAIT_S at the device's rate, else as a
    job answered 202 with its URL. A refusal is 409 (404 for an unknown session) either way, with
    ``refused`` before its message; ``check`` refuses what can be refused before any sample, at once."""
    bench = service.bench
    try:
        if bench.holder is not None:  # who holds the bench comes first: nothing else matters until it lets go
            raise Conflict(f"the bench is busy: {bench.holder} holds it; wait for it to finish")
        if check is not None:
            check()
    except (Conflict, NotFound) as exc:
        raise HTTPException(404 if isinstance(exc, NotFound) else 409, f"{refused}{exc.args[0]}") from exc
    if bench.seconds_for(samples) <= MAX_WAIT_S:
        try:
            return await run_in_threadpool(work, None)
        except Exception as exc:
            if (status := _refusal(exc)) is None:
                raise
            raise HTTPException(status, f"{refused}{exc.args[0] if isinstance(exc, NotFound) else exc}") from exc
    job = service.jobs.submit(kind, samples, lambda job: work(job.progress), _refusal)
    out = describe(job)
    return JSONResponse(out.model_dump(), status_code=202, headers={"Location": out.url})


def accepted() -> dict:
    """``responses=`` entry for an endpoint that may answer 202 with a job."""
    return {202: {"model": JobOut, "description": "the average takes more than about a second: a job, poll its url"}}


@router.get(
    "/{job_id}",
    response_model=JobOut,
    responses=errors(404),
    summary="A job: its progress, then its result (or why it failed)",
)
def get_job(job_id: str, service: ServiceDep) -> JobOut:
    job = service.jobs.get(job_id)
    if job is None:
        raise HTTPException(404, f"no job {job_id!r} (finished jobs are kept until newer ones push them out)")
    return describe(job)
