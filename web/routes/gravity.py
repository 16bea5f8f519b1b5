"""Gravity in the base's frame B: where it comes from, and a bench tilted by hand."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException
from pydantic import BaseModel, Field, model_validator

from daq_service.bench.controller import Conflict
from daq_service.gravity.sources import GravityError
from web.deps import Authorized, ServiceDep
from web.errors import errors, field_error
from web.limits import StrictBody

router = APIRouter(prefix="/gravity", tags=["gravity"])


class GravityRequest(StrictBody):
    rotation: list[float] | None = Field(
        default=None,
        min_length=4,
        max_length=4,
        description="B's orientation in the world (whose gravity is -z), a unit quaternion x, y, z, w",
    )
    gravity: list[float] | None = Field(
        default=None, min_length=3, max_length=3, description="gravity in B, m/s^2 (x, y, z)"
    )

    @model_validator(mode="after")
    def _one(self) -> GravityRequest:
        if (self.rotation is None) == (self.gravity is None):
            raise ValueError("give one of 'rotation' (x, y, z, w: B in the world) or 'gravity' (m/s^2 in B)")
        return self


class GravityOut(BaseModel):
    source: str = Field(
        description="'fixed' (the file's or one set here), 'driver' (the simulator's, a recording's), 'arm'"
    )
    gravity: list[float] | None = Field(description="the source's gravity now, m/s^2, B frame (null: no arm pose yet)")
    estimated_under: list[float] = Field(description="the gravity the latest sample was estimated under, m/s^2, B")
    tare_gravity: list[float] = Field(description="the gravity the zero in use was taken under, m/s^2, B")
    turned_since_tare_deg: float = Field(description="the angle between the two, degrees")
    mechanism_gravity: list[float] = Field(description="the mechanism file's gravity, m/s^2, B")
    origin: str | None = Field(default=None, description="fixed: 'file', or 'set' (by PUT)")
    rotation: list[float] | None = Field(default=None, description="fixed: the rotation it was set by, x y z w")
    details: dict[str, Any] = Field(default_factory=dict, description="the arm's: key, age_s, poses received ...")


def _out(d: dict[str, Any]) -> GravityOut:
    known = set(GravityOut.model_fields) - {"details"}
    return GravityOut(
        **{k: v for k, v in d.items() if k in known}, details={k: v for k, v in d.items() if k not in known}
    )


@router.get("", response_model=GravityOut, summary="Gravity in B now, where it comes from, and the tare's")
def get_gravity(service: ServiceDep) -> GravityOut:
    return _out(service.bench.describe_gravity())


@router.put(
    "",
    response_model=GravityOut,
    dependencies=[Authorized],
    responses=errors(401, 409, body=True),
    summary="Say the bench is tilted by hand: B's rotation in the world, or gravity in B (kept across restarts; "
    "on the simulator its bench turns too; 409 when an arm's pose or the driver gives gravity)",
)
def put_gravity(body: GravityRequest, service: ServiceDep) -> GravityOut:
    try:
        return _out(service.bench.set_gravity(body.gravity, body.rotation))
    except GravityError as exc:
        field = "rotation" if body.rotation is not None else "gravity"
        raise field_error(field, exc, getattr(body, field)) from exc
    except Conflict as exc:
        raise HTTPException(409, str(exc)) from exc


@router.delete(
    "",
    response_model=GravityOut,
    dependencies=[Authorized],
    responses=errors(401, 409),
    summary="Back to the mechanism file's gravity (the bench upright)",
)
def delete_gravity(service: ServiceDep) -> GravityOut:
    try:
        return _out(service.bench.set_gravity(None, None))
    except Conflict as exc:
        raise HTTPException(409, str(exc)) from exc
