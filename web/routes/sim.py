from __future__ import annotations

from typing import TYPE_CHECKING, Annotated

from fastapi import APIRouter, HTTPException
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from daq_service.bench.controller import Conflict
from estimators.mechanism import VectorError
from simulated_hw.physics import NoBalance
from web.deps import Authorized, ServiceDep
from web.errors import errors, field_error
from web.limits import StrictBody

if TYPE_CHECKING:
    from daq_service.service import Service

router = APIRouter(prefix="/sim", tags=["simulator"])

MAX_LOAD_N = 100.0  # per axis: far beyond a surgical instrument's working loads (a few N)


class LoadRequest(StrictBody):
    force: list[Annotated[float, Field(ge=-MAX_LOAD_N, le=MAX_LOAD_N)]] | None = Field(
        min_length=2, max_length=3, description="N at P, B frame: the bench's weights; null for the schedule"
    )


class LoadOut(BaseModel):
    force: list[float] | None = Field(description="the load set by hand, N at P, B frame; null: the schedule's")
    hung: list[float] = Field(description="the load hung at P now (the hand-set one or the schedule's), N, B frame")
    schedule: str = Field(description="the simulator's load schedule: 'none' (nothing hung unless set) or 'bench_ii'")


def _describe(service: Service) -> LoadOut:
    sim = service.bench.sim
    if sim is None:
        raise HTTPException(
            409, f"the driver is {service.settings.driver.type!r}, not the simulator: there is no simulated load"
        )
    override = sim.override()
    return LoadOut(
        force=None if override is None else override.tolist(),
        hung=sim.hung_load().tolist(),
        schedule=service.settings.driver.schedule,
    )


@router.get("/load", response_model=LoadOut, responses=errors(409), summary="The load the simulated bench applies")
def get_load(service: ServiceDep) -> LoadOut:
    return _describe(service)


@router.post(
    "/load",
    response_model=LoadOut,
    dependencies=[Authorized],
    responses=errors(401, 409, body=True),
    summary="Set the load the simulated bench applies (409 while an experiment or an average holds the bench)",
)
async def set_load(body: LoadRequest, service: ServiceDep) -> LoadOut:
    try:
        await run_in_threadpool(service.bench.set_sim_load, body.force)
    except Conflict as exc:
        raise HTTPException(409, f"load not set: {exc}") from exc
    except (NoBalance, VectorError) as exc:  # no rest pose under it (a cable would go slack); 2 numbers, spatial
        raise field_error("force", exc, body.force) from exc
    return _describe(service)


class TruthOut(BaseModel):
    tip: list[float] = Field(description="P in B now, m: the simulator's truth")
    tensions: list[float] = Field(description="each cable's elastic tension now, N")
    motors: list[float] | None = Field(description="each motor's shaft angle now, rad (null: no motors)")
    seq: int = Field(description="the sample these are at (the readings' seq; -1: none yet)")


@router.get("/truth", response_model=TruthOut, responses=errors(409), summary="The simulated bench's truth now")
def get_truth(service: ServiceDep) -> TruthOut:
    _describe(service)  # 409 when the driver is not the simulator
    sim = service.bench.sim
    assert sim is not None
    tip, tensions, motors, seq = sim.truth()
    return TruthOut(
        tip=tip.tolist(), tensions=tensions.tolist(), motors=None if motors is None else motors.tolist(), seq=seq
    )
