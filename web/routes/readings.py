from __future__ import annotations

from fastapi import APIRouter, HTTPException
from pydantic import BaseModel, Field

from web.deps import ServiceDep
from web.errors import errors

router = APIRouter(prefix="/readings", tags=["readings"])


class ReadingOut(BaseModel):
    t: float = Field(description="unix time the frame was received, s")
    t_device: float = Field(description="device clock, s: unwrapped, continuous across device restarts")
    t_device_host: float | None = Field(
        description="the device's clock mapped onto the host's unix clock (offset and "
        "drift fitted online), s; null until mapped"
    )
    seq: int
    frame: str = Field(description="frame of force, torque and positions")
    force: list[float | None] = Field(description="N, at P (null where an invalid estimate has no number)")
    torque: list[float | None] = Field(description="N m, about P")
    position: list[float | None] = Field(description="tip P in B, m")
    displacement: list[float | None] = Field(description="of P from the tare, m")
    orientation: list[float | None] = Field(description="A in B, quaternion xyzw")
    gravity: list[float] | None = Field(
        description="the gravity in B the reading was estimated under, m/s^2 (the base's orientation)"
    )
    tensions: list[float] = Field(description="per cable, N")
    elongations: list[float] = Field(description="per cable, spring elongation from the tare, m")
    cables: list[str]
    force_uncalibrated: list[float | None] = Field(description="the estimator's force before the active calibration, N")
    torque_uncalibrated: list[float | None] = Field(
        description="the estimator's torque before the active calibration, N m"
    )
    displacement_uncalibrated: list[float | None]
    spring_stretch: list[float] = Field(description="raw: each spring's stretch from its free length, m")
    sigma_force: list[float | None] = Field(
        description="1-sigma of each force axis from the sensors' noise (and a "
        "declared stiffness uncertainty), through the calibration, N"
    )
    sigma_torque: list[float | None] = Field(description="1-sigma of each torque axis, through the calibration, N m")
    sigma_force_uncalibrated: list[float | None] = Field(description="the estimator's own 1-sigma of the force, N")
    chi2: float | None = Field(description="the cable-length residual's chi-square against the declared noise")
    residual_m: float | None = Field(description="rms cable-length residual of forward kinematics, m")
    limits_exceeded: list[str] = Field(description="axes beyond the configured force and torque limits")
    status: int
    valid: bool = Field(description="the estimate is valid and fresh: false when stale, whatever the estimate was")
    reason: str = Field(description="why not valid: the estimator's reason, or 'stale: STATE, fault' when stale")
    stale: bool = Field(description="the state is not ENABLED, or no sample came for 0.5 s: an old reading")
    age_s: float = Field(description="since this reading was received (host monotonic clock), s")
    operating_state: str = Field(description="CRTK state when answered: DISABLED, ENABLED or FAULT")


@router.get("/latest", response_model=ReadingOut, responses=errors(503), summary="The latest reading, and how fresh")
def latest(service: ServiceDep) -> ReadingOut:
    snap = service.pipeline.snapshot()
    if snap.reading is None:
        why = f"{snap.state.value}: {snap.fault}" if snap.fault else "the driver has delivered no sample"
        raise HTTPException(503, f"no reading yet: {why}")
    return ReadingOut(cables=list(service.mechanism.cable_names), **{**snap.reading.as_dict(), **snap.freshness()})
