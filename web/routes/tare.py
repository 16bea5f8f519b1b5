from __future__ import annotations

from fastapi import APIRouter, HTTPException
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from daq_service.bench.controller import Conflict
from daq_service.bench.tare import DEFAULT_SAMPLES, MAX_SAMPLES, MAX_SPREAD_M, TareRefused
from web.deps import Authorized, ServiceDep
from web.errors import errors
from web.limits import Count, StrictBody

router = APIRouter(prefix="/tare", tags=["tare"])


class TareRequest(StrictBody):
    samples: Count = Field(DEFAULT_SAMPLES, ge=10, le=MAX_SAMPLES, description="samples to average (at the device's rate)")
    max_spread_m: float = Field(MAX_SPREAD_M, gt=0, le=1.0, description="refuse when a channel's 1 sigma exceeds this, m")
    allow_loaded: bool = Field(False, description="on the simulator, tare even with a load hung (zeroing it)")


class TareOut(BaseModel):
    offsets_m: list[float] = Field(description="spring stretch taken as zero, per cable, m")
    cables: list[str]
    taken_at: str = Field(description="ISO 8601, UTC; empty for the model's tare")
    samples: int
    spread_m: list[float]
    source: str = Field(description="'measured', or 'model' before any tare")
    warnings: list[str] = []


@router.get("", response_model=TareOut, summary="The offsets in use and when they were taken")
def get_tare(service: ServiceDep) -> TareOut:
    return TareOut(**service.bench.describe_tare())


@router.post("", response_model=TareOut, dependencies=[Authorized], responses=errors(401, 409, body=True),
             summary="Average N samples at the current state and make them the zero (409 while it moves)")
async def post_tare(service: ServiceDep, body: TareRequest | None = None) -> TareOut:
    body = body or TareRequest()
    try:
        await run_in_threadpool(service.bench.take_tare, body.samples, body.max_spread_m, body.allow_loaded)
    except (TareRefused, Conflict) as exc:
        raise HTTPException(409, f"tare refused: {exc}") from exc
    return TareOut(**service.bench.describe_tare())
