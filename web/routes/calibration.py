from __future__ import annotations

from collections.abc import Callable
from typing import Annotated, Literal, ParamSpec, TypeVar

import numpy as np
from fastapi import APIRouter, HTTPException
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field

from daq_service.bench.calibration import Calibration, Fit, Point
from daq_service.bench.controller import Conflict, NotFound
from daq_service.bench.mass import MassCalibration, MassFit, MassPoint
from daq_service.bench.tare import MAX_SAMPLES
from estimators.mechanism import VectorError
from web.deps import Authorized, ServiceDep
from web.errors import errors, field_error
from web.limits import Count, StrictBody
from web.routes.jobs import accepted, average

router = APIRouter(prefix="/calibration", tags=["calibration"])

Newtons = Annotated[float, Field(ge=-1000.0, le=1000.0)]
Metres = Annotated[float, Field(ge=-1.0, le=1.0)]
NewtonMetres = Annotated[float, Field(ge=-100.0, le=100.0)]


class PointRequest(StrictBody):
    applied_force: list[Newtons] | None = Field(
        default=None,
        min_length=2,
        max_length=3,
        description="the known load at P, N, B frame (a force session needs it; a mass session's points have none)",
    )
    measured_displacement: list[Metres] | None = Field(
        default=None, min_length=2, max_length=3, description="the tip's measured displacement, m (for VD)"
    )
    samples: Count = Field(default=500, ge=10, le=MAX_SAMPLES, description="samples to average (at the device's rate)")
    max_spread_n: float = Field(
        default=0.05, gt=0, le=1000.0, description="refuse while the force's 1 sigma exceeds this, N"
    )
    applied_torque: list[NewtonMetres] | None = Field(
        default=None, min_length=3, max_length=3, description="the known torque at P, N m, B frame (to correct torque)"
    )
    force: bool = Field(
        default=False, description="add the point even when its estimate is implausibly far from the load"
    )


class FitRequest(StrictBody):
    kind: Literal["auto", "matrix", "gain"] = Field(
        default="auto",
        description="'matrix' (refused, naming the missing directions, when the points do not span the "
        "force space well), 'gain' (the paper's VF), or 'auto': the matrix when it may be made",
    )


class SessionRequest(StrictBody):
    kind: Literal["force", "mass"] = Field(
        default="force",
        description="'force': known loads at P (a correction of the wrench); 'mass': unloaded poses of the base "
        "(A's mass and centre of mass)",
    )


class SessionId(BaseModel):
    id: str
    kind: str = "force"


class MassActive(BaseModel):
    active: MassCalibration | None = Field(description="the mass calibration whose body is in use, null: the file's")
    mass_kg: float = Field(description="A's mass the estimator uses, kg")
    com_mm: list[float] = Field(description="A's centre of mass the estimator uses, mm, A frame")


class Active(BaseModel):
    active: Calibration | None = Field(description="the calibration in use, null before any")


P = ParamSpec("P")
R = TypeVar("R")


def _call(fn: Callable[P, R], *args: P.args, **kwargs: P.kwargs) -> R:
    """``fn(*args)``, its NotFound answered 404 and its Conflict 409."""
    try:
        return fn(*args, **kwargs)
    except NotFound as exc:
        raise HTTPException(404, str(exc.args[0])) from exc
    except Conflict as exc:
        raise HTTPException(409, str(exc)) from exc


@router.post(
    "/sessions",
    response_model=SessionId,
    dependencies=[Authorized],
    responses=errors(401, body=True),
    summary='Start a calibration session: of the force (known loads), or with {"kind": "mass"} of A\'s mass',
)
def new_session(service: ServiceDep, body: SessionRequest | None = None) -> SessionId:
    if body is not None and body.kind == "mass":
        return SessionId(id=service.bench.new_mass_session().id, kind="mass")
    return SessionId(id=service.bench.new_session().id)


@router.get(
    "/sessions/{session_id}",
    response_model=Calibration | MassCalibration,
    responses=errors(404),
    summary="A session: its points and fit",
)
def get_session(session_id: str, service: ServiceDep) -> Calibration | MassCalibration:
    if session_id in service.bench.mass_sessions:
        return service.bench.mass_sessions[session_id]
    return _call(service.bench.session, session_id)


@router.post(
    "/sessions/{session_id}/points",
    response_model=Point | MassPoint,
    dependencies=[Authorized],
    responses={**accepted(), **errors(401, 404, 409, body=True)},
    summary="Record an averaged sample under a known load (a mass session: unloaded, at the present pose), with "
    "its spread (409 while it moves or when its estimate is implausibly far from the load; 202 with a job when "
    "it takes more than about a second)",
)
async def add_point(session_id: str, body: PointRequest, service: ServiceDep) -> Point | MassPoint | JSONResponse:
    bench = service.bench
    # Which fields a point takes is the session's kind, the service's state: a 409, not a 422.
    if session_id in bench.mass_sessions:
        for name in ("applied_force", "measured_displacement", "applied_torque"):
            if getattr(body, name) is not None:
                raise HTTPException(
                    409, f"session {session_id} is a mass session: its points are unloaded poses, leave out {name}"
                )

        def mass_work(progress: Callable[[int], None] | None) -> MassPoint:
            return bench.add_mass_point(session_id, body.samples, progress)

        return await average(
            service, "mass calibration point", body.samples, mass_work, check=lambda: bench.check_mass_point(session_id)
        )
    if body.applied_force is None:
        if session_id not in bench.sessions:
            raise HTTPException(404, f"no calibration session {session_id!r}")
        raise HTTPException(
            409, f"session {session_id} calibrates the force: its point needs applied_force, the known load at P, N"
        )
    try:  # two numbers on a spatial mechanism are a mistake, not (x, y, 0): a 422 now, not in a job
        applied = bench.vector3(body.applied_force, "applied_force")
        md = (
            None
            if body.measured_displacement is None
            else bench.vector3(body.measured_displacement, "measured_displacement")
        )
    except VectorError as exc:
        field = str(exc).split()[0]
        raise field_error(field, exc, getattr(body, field)) from exc

    def work(progress: Callable[[int], None] | None) -> Point:
        return service.bench.add_point(
            session_id,
            applied,
            md,
            body.samples,
            body.max_spread_n,
            body.applied_torque,
            body.force,
            progress,
        )

    # An unknown session (404) or one that takes no more points (409) is refused now, not as a job.
    return await average(
        service, "calibration point", body.samples, work, check=lambda: service.bench.check_point(session_id)
    )


@router.post(
    "/sessions/{session_id}/fit",
    response_model=Fit | MassFit,
    dependencies=[Authorized],
    responses=errors(401, 404, 409, body=True),
    summary="Fit the correction (a matrix by least squares, or the gain VF) and its leave-one-out residuals; a "
    "mass session: A's mass and centre of mass, their 1 sigma and the residuals at each pose",
)
def fit(session_id: str, service: ServiceDep, body: FitRequest | None = None) -> Fit | MassFit:
    if session_id in service.bench.mass_sessions:
        return _call(service.bench.fit_mass, session_id)
    return _call(service.bench.fit, session_id, (body or FitRequest()).kind)


@router.post(
    "/sessions/{session_id}/apply",
    response_model=Calibration | MassCalibration,
    dependencies=[Authorized],
    responses=errors(401, 404, 409, 413),
    summary="Make a fitted calibration active",
)
def apply(session_id: str, service: ServiceDep) -> Calibration | MassCalibration:
    if session_id in service.bench.mass_sessions:
        return _call(service.bench.apply_mass, session_id)
    return _call(service.bench.apply, session_id)


@router.get("", response_model=Active, summary="The active calibration (null before any)")
def active(service: ServiceDep) -> Active:
    return Active(active=service.bench.active())


@router.get(
    "/history", response_model=list[Calibration], summary="Calibrations applied, oldest first; the last is active"
)
def history(service: ServiceDep) -> list[Calibration]:
    return service.bench.history()


@router.post(
    "/rollback",
    response_model=Active,
    dependencies=[Authorized],
    responses=errors(401, 409, 413),
    summary="Go back to the calibration before the active one",
)
def rollback(service: ServiceDep) -> Active:
    return Active(active=_call(service.bench.rollback))


def _mass_active(service: ServiceDep) -> MassActive:
    ref = service.bench.pipeline.reference  # the one set (the loop takes it up at its next sample)
    return MassActive(
        active=service.bench.mass_active(), mass_kg=ref.mass_kg, com_mm=(np.asarray(ref.com) * 1e3).tolist()
    )


@router.get("/mass", response_model=MassActive, summary="A's mass and centre of mass in use, and their calibration")
def mass(service: ServiceDep) -> MassActive:
    return _mass_active(service)


@router.get("/mass/history", response_model=list[MassCalibration], summary="Mass calibrations applied, oldest first")
def mass_history(service: ServiceDep) -> list[MassCalibration]:
    return service.bench.mass_history()


@router.post(
    "/mass/rollback",
    response_model=MassActive,
    dependencies=[Authorized],
    responses=errors(401, 409, 413),
    summary="Go back to A's body before the active mass calibration (the mechanism file's when none)",
)
def mass_rollback(service: ServiceDep) -> MassActive:
    _call(service.bench.rollback_mass)
    return _mass_active(service)
