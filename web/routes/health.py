from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel

from web.deps import ServiceDep

router = APIRouter(prefix="/health", tags=["health"])


class HealthCounters(BaseModel):
    samples: int
    frames: int
    bad_frames: int
    gaps: int
    invalid_estimates: int
    unusable_samples: int
    reconnects: int
    missing_frames: int
    bus_errors: int
    stuck: int
    dropped_by_sinks: dict[str, int]


class Health(BaseModel):
    operating_state: str
    fault: str
    sample_rate_hz: float
    device_id: str
    mechanism: str
    model: str
    counters: HealthCounters


@router.get("", response_model=Health, summary="Operating state (CRTK), sample rate and counters")
def get_health(service: ServiceDep) -> Health:
    s = service.settings
    return Health(device_id=s.device_id, mechanism=service.mechanism.name, model=s.model, **service.pipeline.health())
