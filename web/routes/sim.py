from __future__ import annotations

from fastapi import APIRouter, HTTPException
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from daq_service.service import NotSimulated
from web.deps import Authorized, ServiceDep

router = APIRouter(prefix="/sim", tags=["simulator"])


class LoadRequest(BaseModel):
    force: list[float] | None = Field(min_length=2, max_length=3,
                                      description="N at P, B frame: the bench's weights; null for the schedule")


@router.post("/load", dependencies=[Authorized], summary="Set the load the simulated bench applies")
async def set_load(body: LoadRequest, service: ServiceDep) -> dict:
    force = None if body.force is None else [*body.force, 0.0][:3]
    try:
        await run_in_threadpool(service.set_sim_load, force)
    except NotSimulated as exc:
        raise HTTPException(409, str(exc)) from exc
    return {"force": force}
