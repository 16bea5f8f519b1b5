"""The dashboard's live data: Server-Sent Events at a decimated rate, read from the pipeline's
snapshot, so that no browser can slow acquisition. An event goes out every 1/hz s whatever
happens: when samples stop, the events go on with the same reading marked stale and the state
(FAULT), so the page cannot freeze on the last good forces."""

from __future__ import annotations

import asyncio
import json
import math
from collections.abc import AsyncIterator, Iterator
from typing import TYPE_CHECKING, Any

from fastapi import APIRouter, HTTPException, Query, Request
from fastapi.responses import StreamingResponse
from pydantic import BaseModel, Field

from web.deps import ServiceDep
from web.errors import Problem

if TYPE_CHECKING:
    from daq_service.bench.experiments import ExperimentProtocol
    from daq_service.pipeline import Snapshot
    from daq_service.service import Service

router = APIRouter(tags=["stream"])

MAX_STREAMS = 32  # open event streams at once: each costs a task and a JSON encoding per event
_open = {"streams": 0}  # the app's event loop is one thread: a plain count


def event(service: Service, snapshot: Snapshot, reading_fields: dict[str, Any] | None) -> dict[str, Any]:
    """One event: the reading (null before the first) with its freshness, the freshness alone
    (``valid``, ``reason``, ``stale``, ``age_s``, ``operating_state``) and the health."""
    fresh = snapshot.freshness()
    if not math.isfinite(fresh["age_s"]):
        fresh["age_s"] = None  # no reading yet: JSON has no infinity
    health = {
        **service.pipeline.health(),
        "mechanism": service.mechanism.name,  # a page drawn for another mechanism reloads
        "stale": snapshot.stale,
        "last_sample_age_s": fresh["age_s"],
    }
    return {
        "reading": None if reading_fields is None else {**reading_fields, **fresh},
        "freshness": fresh,
        "health": health,
    }


@router.get(
    "/stream",
    response_class=StreamingResponse,
    responses={
        200: {
            "content": {"text/event-stream": {}},
            "description": '`data: {"reading": ... or null, "freshness": {"valid", '
            '"reason", "stale", "age_s", "operating_state"}, '
            '"health": ...}` every 1/hz s, fresh or stale',
        },
        503: {"model": Problem, "description": f"{MAX_STREAMS} streams already open"},
    },
    summary="Server-Sent Events: the latest reading, how fresh it is, and health, 1-60 times a second",
)
async def stream(request: Request, service: ServiceDep, hz: float = Query(30.0, ge=1.0, le=60.0)) -> StreamingResponse:
    cables = list(service.mechanism.cable_names)
    if _open["streams"] >= MAX_STREAMS:
        raise HTTPException(503, f"{MAX_STREAMS} event streams are open already: close one (a dashboard tab)")
    _open["streams"] += 1

    async def events() -> AsyncIterator[str]:
        last, fields = None, None  # the reading behind ``fields``: as_dict once per reading, not per event
        try:
            # The server's shutdown ends every stream at its next event, so that a graceful stop
            # (Ctrl-C with a dashboard open) has nothing to cancel.
            stopping = getattr(request.app.state, "stopping", lambda: False)
            loop = asyncio.get_running_loop()
            due = loop.time()  # on a fixed clock: hz events a second, not hz less the time each takes
            while not stopping() and not await request.is_disconnected():
                snap = service.pipeline.snapshot()
                if snap.reading is not last:
                    last = snap.reading
                    fields = None if last is None else {**last.as_dict(), "cables": cables}
                yield f"data: {json.dumps(event(service, snap, fields))}\n\n"
                due = max(due + 1.0 / hz, loop.time())  # after a stall, on from now: no burst to catch up
                await asyncio.sleep(due - loop.time())
        finally:
            _open["streams"] -= 1

    return StreamingResponse(events(), media_type="text/event-stream", headers={"Cache-Control": "no-cache"})


class MechanismOut(BaseModel):
    name: str
    model: str = Field(description="the paper's model: MM1, MM2 or MM3")
    planar: bool
    cables: list[str]
    fixed: list[list[float]] = Field(description="each cable's anchor on the base B, m, B frame")
    mobile: list[list[float]] = Field(description="each cable's anchor on the mobile part A, m, A frame")
    point_p: list[float] = Field(description="the tip P, m, A frame")
    preload_n: list[float] = Field(description="each cable's preload, N")
    simulated: bool = Field(description="the driver is the simulated bench")
    protocols: list[str] = Field(description="packaged experiment protocols for this mechanism")
    actuated: bool = Field(description="the service drives motors on its cables (/api/v1/actuation)")


@router.get(
    "/mechanism", response_model=MechanismOut, summary="The mechanism's geometry in SI (for the dashboard's sketch)"
)
def mechanism(service: ServiceDep) -> MechanismOut:
    from estimators.statics import to3

    m = service.mechanism
    return MechanismOut(
        name=m.name,
        model=m.model,
        planar=m.planar,
        cables=list(m.cable_names),
        fixed=to3(m.fixed).tolist(),
        mobile=to3(m.mobile).tolist(),
        point_p=to3(m.point_p).tolist(),
        preload_n=m.preload.tolist(),
        simulated=service.sim_bench is not None,
        protocols=[p for p, proto in _protocols_for(m.name)],
        actuated=service.actuator is not None,
    )


def _protocols_for(mechanism: str) -> Iterator[tuple[str, ExperimentProtocol]]:
    from daq_service.bench.experiments import load_protocol, packaged_protocols

    for name in sorted(packaged_protocols()):
        proto = load_protocol(name)
        if proto.mechanism == mechanism:
            yield name, proto
