from __future__ import annotations

from collections.abc import Callable

from fastapi import APIRouter, HTTPException
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field

from daq_service.bench.controller import Conflict
from daq_service.bench.tare import DEFAULT_SAMPLES, MAX_SAMPLES, MAX_SPREAD_M
from web.deps import Authorized, ServiceDep
from web.errors import errors
from web.limits import Count, StrictBody
from web.routes.jobs import accepted, average

router = APIRouter(prefix="/tare", tags=["tare"])


class TareRequest(StrictBody):
    samples: Count = Field(
        default=DEFAULT_SAMPLES, ge=10, le=MAX_SAMPLES, description="samples to average (at the device's rate)"
    )
    max_spread_m: float = Field(
        default=MAX_SPREAD_M, gt=0, le=1.0, description="refuse when a channel's 1 sigma exceeds this, m"
    )
    allow_loaded: bool = Field(
        default=False,
        description="tare even though the bench looks loaded (a load hung on the "
        "simulator, or a reading far from the zero in use)",
    )


class TareOut(BaseModel):
    offsets_m: list[float] = Field(description="spring stretch taken as zero, per cable, m")
    cables: list[str]
    taken_at: str = Field(description="ISO 8601, UTC; empty for the model's tare")
    samples: int
    spread_m: list[float]
    source: str = Field(description="'measured', or 'model' before any tare")
    gravity: list[float] | None = Field(
        default=None, description="the gravity it was taken under, m/s^2, B frame (null: the mechanism file's)"
    )
    warnings: list[str] = []


@router.get("", response_model=TareOut, summary="The offsets in use and when they were taken")
def get_tare(service: ServiceDep) -> TareOut:
    return TareOut(**service.bench.describe_tare())


@router.post(
    "",
    response_model=TareOut,
    dependencies=[Authorized],
    responses={**accepted(), **errors(401, 409, body=True)},
    summary="Average N samples at the current state and make them the zero (409 while it moves or looks "
    "loaded; 202 with a job when it takes more than about a second)",
)
async def post_tare(service: ServiceDep, body: TareRequest | None = None) -> TareOut | JSONResponse:
    body = body or TareRequest()

    def work(progress: Callable[[int], None] | None) -> TareOut:
        service.bench.take_tare(body.samples, body.max_spread_m, body.allow_loaded, progress=progress)
        return TareOut(**service.bench.describe_tare())

    return await average(
        service,
        "tare",
        body.samples,
        work,
        refused="tare refused: ",
        check=lambda: service.bench.check_tare(body.allow_loaded),
    )


@router.get("/history", response_model=list[TareOut], summary="The zeros before the one in use, oldest first")
def history(service: ServiceDep) -> list[TareOut]:
    return [TareOut(**t.as_dict()) for t in service.bench.tare_history]


@router.post(
    "/rollback",
    response_model=TareOut,
    dependencies=[Authorized],
    responses=errors(401, 409, 413),
    summary="Go back to the zero before the one in use (the model's when there was none)",
)
def rollback(service: ServiceDep) -> TareOut:
    try:
        service.bench.rollback_tare()
    except Conflict as exc:
        raise HTTPException(409, str(exc)) from exc
    return TareOut(**service.bench.describe_tare())
