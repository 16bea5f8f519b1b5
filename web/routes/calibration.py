from __future__ import annotations

from fastapi import APIRouter, HTTPException
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from daq_service.bench_state import Conflict, NotFound
from web.deps import Authorized, ServiceDep

router = APIRouter(prefix="/calibration", tags=["calibration"])


class PointRequest(BaseModel):
    applied_force: list[float] = Field(min_length=2, max_length=3, description="the known load at P, N, B frame")
    measured_displacement: list[float] | None = Field(None, min_length=2, max_length=3,
                                                      description="the tip's measured displacement, m (for VD)")
    samples: int = Field(500, ge=10, le=100_000)
    max_spread_n: float = Field(0.05, gt=0, description="refuse while the force's 1 sigma exceeds this")


def _call(fn, *args):
    try:
        return fn(*args)
    except NotFound as exc:
        raise HTTPException(404, str(exc.args[0])) from exc
    except Conflict as exc:
        raise HTTPException(409, str(exc)) from exc


@router.post("/sessions", dependencies=[Authorized], summary="Start a calibration session")
def new_session(service: ServiceDep) -> dict:
    return {"id": service.bench.new_session().id}


@router.get("/sessions/{session_id}", summary="A session: its points and fit")
def get_session(session_id: str, service: ServiceDep) -> dict:
    return _call(service.bench.session, session_id).as_dict()


@router.post("/sessions/{session_id}/points", dependencies=[Authorized],
             summary="Record an averaged sample under a known load, with its spread")
async def add_point(session_id: str, body: PointRequest, service: ServiceDep) -> dict:
    def pad(v):
        return None if v is None else [*v, 0.0][:3]

    point = await run_in_threadpool(_call, service.bench.add_point, session_id, pad(body.applied_force),
                                    pad(body.measured_displacement), body.samples, body.max_spread_n)
    return point.__dict__


@router.post("/sessions/{session_id}/fit", dependencies=[Authorized],
             summary="Fit the correction (a matrix by least squares, or the gain VF) and its residuals per axis")
def fit(session_id: str, service: ServiceDep) -> dict:
    return _call(service.bench.fit, session_id).__dict__


@router.post("/sessions/{session_id}/apply", dependencies=[Authorized], summary="Make a fitted calibration active")
def apply(session_id: str, service: ServiceDep) -> dict:
    return _call(service.bench.apply, session_id).as_dict()


@router.get("", summary="The active calibration (null before any)")
def active(service: ServiceDep) -> dict:
    cal = service.bench.active()
    return {"active": cal.as_dict() if cal else None}


@router.get("/history", summary="Calibrations applied, oldest first; the last is active")
def history(service: ServiceDep) -> list[dict]:
    return service.bench.history()


@router.post("/rollback", dependencies=[Authorized], summary="Go back to the calibration before the active one")
def rollback(service: ServiceDep) -> dict:
    cal = _call(service.bench.rollback)
    return {"active": cal.as_dict() if cal else None}
