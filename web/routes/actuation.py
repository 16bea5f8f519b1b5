"""The actuated mode's REST equivalents of the CRTK command keys (token required): the motors'
state, and one endpoint a command. A refused command answers 409 with the reason (and publishes
the same event as on zenoh); a body of the wrong shape, 422."""

from __future__ import annotations

from typing import Any, Literal

from fastapi import APIRouter, HTTPException, Request
from pydantic import Field

from daq_service.actuation.controller import Actuator, Refused
from web.deps import Authorized, ServiceDep
from web.errors import errors
from web.limits import StrictBody

router = APIRouter(prefix="/actuation", tags=["actuation"])


class StateCommand(StrictBody):
    command: Literal["enable", "disable", "home", "pause", "resume"]


class CartesianGoal(StrictBody):
    position: list[float] = Field(min_length=3, max_length=3, description="P in B, m")
    orientation: list[float] | None = Field(
        default=None, min_length=4, max_length=4, description="A in B, a unit quaternion x, y, z, w (default upright)"
    )


class JointGoal(StrictBody):
    position: list[float] = Field(min_length=1, description="the motors' angles, rad, in cable order")


def _actuator(service: ServiceDep) -> Actuator:
    if service.actuator is None:
        raise HTTPException(
            409, f"mechanism {service.mechanism.name!r} has no motors: there is nothing to command (sensing only)"
        )
    return service.actuator


def _submit(service: ServiceDep, request: Request, command: str, body: dict[str, Any]) -> dict[str, Any]:
    actuator = _actuator(service)
    host = request.client.host if request.client is not None else "?"
    try:
        actuator.submit(command, body, f"rest {host}")
    except Refused as exc:
        raise HTTPException(409, str(exc)) from exc
    return actuator.status()


@router.get(
    "",
    responses=errors(409),
    summary="The motors: state, is_homed, is_busy, setpoints, measured angles, velocities, torques",
)
def get_actuation(service: ServiceDep) -> dict[str, Any]:
    return _actuator(service).status()


@router.post(
    "/state_command",
    dependencies=[Authorized],
    responses=errors(401, 409, body=True),
    summary="enable, disable (at once), home, pause or resume the motors",
)
def state_command(body: StateCommand, service: ServiceDep, request: Request) -> dict[str, Any]:
    return _submit(service, request, "state_command", body.model_dump())


def _cp(name: str, what: str) -> None:
    @router.post(f"/{name}", dependencies=[Authorized], responses=errors(401, 409, body=True), summary=what, name=name)
    def cp(body: CartesianGoal, service: ServiceDep, request: Request) -> dict[str, Any]:
        return _submit(service, request, name, body.model_dump(exclude_none=True))


def _jp(name: str, what: str) -> None:
    @router.post(f"/{name}", dependencies=[Authorized], responses=errors(401, 409, body=True), summary=what, name=name)
    def jp(body: JointGoal, service: ServiceDep, request: Request) -> dict[str, Any]:
        return _submit(service, request, name, body.model_dump())


_cp("move_cp", "Move P (and A's orientation) to a goal along a straight line; busy until there (409: unreachable)")
_cp("servo_cp", "Servo P to a goal at once (never busy; the watchdog holds when setpoints stop)")
_jp("move_jp", "Move the motors to these angles (rad); busy until there")
_jp("servo_jp", "Servo the motors to these angles (rad) at once")
