from __future__ import annotations

import math

from fastapi import APIRouter
from pydantic import BaseModel, Field

from web.deps import ServiceDep

router = APIRouter(prefix="/health", tags=["health"])


class HealthCounters(BaseModel):
    samples: int
    frames: int
    bad_frames: int
    gaps: int
    invalid_estimates: int
    unusable_samples: int
    unknown_gravity: int = Field(
        description="readings invalid because the base's orientation was unknown (no arm pose, or one too old)"
    )
    reconnects: int
    missing_frames: int
    bus_errors: int
    stuck: int
    restarts: int = Field(description="the device's sequence started again (a reset)")
    overruns: int = Field(description="samples the device flagged DEVICE_OVERRUN (it dropped some of its own)")
    duplicates: int = Field(description="samples that repeated the previous sequence number, dropped")
    loop_errors: int = Field(description="exceptions in a sample's path, each a FAULT; the loop went on")
    faults: int = Field(description="times the state entered FAULT")
    dropped_by_sinks: dict[str, int] = Field(
        description="readings a queued sink (rerun) dropped because it fell behind; zenoh publishes in "
        "the loop and has no queue, so it is not listed"
    )
    sink_errors: dict[str, int] = Field(description="readings a sink failed on (logged: the first, then every 1000th)")
    zenoh_slow_puts: int = Field(
        0,
        description="measured samples whose zenoh put took 5 ms or more: where a console's link became "
        "congested (zenoh then drops for that console at once, and the console sees gaps in seq; zenoh "
        "does not say how many), or where this host kept the loop off its core as long",
    )


class Validity(BaseModel):
    redundancy: int = Field(description="cables - degrees of freedom: what the consistency tests have to work with")
    note: str = Field(description="what that redundancy can and cannot detect")
    false_alarm_rate: float = Field(
        description="alpha of the per-sample consistency test on a clean bench; the "
        "three tests together mark about 1.7 alpha of its samples"
    )
    sensor_noise_m: list[float] = Field(description="declared noise per channel with the resolution's share, m")


class Health(BaseModel):
    operating_state: str
    fault: str
    sample_rate_hz: float
    device_id: str
    mechanism: str
    model: str
    counters: HealthCounters
    validity: Validity
    transport: dict[str, int] = Field(
        description="the transport's own counters; CAN: foreign_frames, late_frames, "
        "duplicate_frames, incomplete_cycles, missing_frames, lost_syncs, "
        "host_timestamps (bus stamps not believed), receive_timestamps "
        "(1 when the adapter's are used)"
    )
    stale: bool = Field(description="the latest reading is stale: the state is not ENABLED, or no sample for 0.5 s")
    last_sample_age_s: float | None = Field(description="since the latest sample was received, s; null before any")


@router.get("", response_model=Health, summary="Operating state (CRTK), sample rate and counters")
def get_health(service: ServiceDep) -> Health:
    s = service.settings
    snap = service.pipeline.snapshot()
    return Health(
        **{
            **service.pipeline.health(),
            "device_id": s.device_id,
            "mechanism": service.mechanism.name,
            "model": s.model,
            "stale": snap.stale,
            "last_sample_age_s": snap.age_s if math.isfinite(snap.age_s) else None,
        }
    )
