from __future__ import annotations

import logging
import threading
from dataclasses import asdict

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse
from pydantic import BaseModel, Field

from daq_service.experiments import ExperimentError, ExperimentRun, RestOperator, SimOperator, load_protocol
from web.deps import Authorized, ServiceDep

router = APIRouter(prefix="/experiments", tags=["experiments"])
log = logging.getLogger(__name__)


class StartRequest(BaseModel):
    protocol: str = Field(pattern=r"^[A-Za-z0-9_\-]+$", description="a packaged protocol: bench_i, bench_ii")
    notes: str = Field("", max_length=2000)


class ConfirmRequest(BaseModel):
    measured_displacement: list[float] | None = Field(None, min_length=2, max_length=3,
                                                      description="the tip's measured displacement (MD), m")


def _describe(run: ExperimentRun) -> dict:
    op = run.operator
    return {"id": run.id, "protocol": run.protocol.name, "state": run.state, "error": run.error,
            "steps": len(run.protocol.steps), "rows": [asdict(r) for r in run.rows],
            "waiting_for_step": getattr(op, "waiting_for", None), "folder": str(run.folder) if run.folder else None}


@router.post("", dependencies=[Authorized], summary="Start a protocol; on the simulator it hangs the loads itself")
def start(body: StartRequest, service: ServiceDep) -> dict:
    try:
        protocol = load_protocol(body.protocol)
    except ExperimentError as exc:
        raise HTTPException(404, str(exc)) from exc
    if protocol.mechanism != service.mechanism.name:
        raise HTTPException(409, f"protocol {protocol.name} is for {protocol.mechanism}; this bench is "
                                 f"{service.mechanism.name}")
    if any(r.state == "running" for r in service.experiments.values()):
        raise HTTPException(409, "an experiment is already running")
    operator = SimOperator(service) if service.sim_bench is not None else RestOperator()
    run = ExperimentRun(protocol, service, operator, service.settings.data_dir, body.notes)
    service.experiments[run.id] = run
    threading.Thread(target=_run_quietly, args=(run,), daemon=True, name=f"experiment-{run.id}").start()
    return _describe(run)


def _run_quietly(run: ExperimentRun) -> None:
    try:
        run.run()
    except Exception:
        log.exception("experiment %s failed", run.id)


@router.get("/{run_id}", summary="A run: its state, the step waiting for the operator, its rows")
def get_run(run_id: str, service: ServiceDep) -> dict:
    if run_id not in service.experiments:
        raise HTTPException(404, f"no experiment {run_id!r}")
    return _describe(service.experiments[run_id])


@router.get("/{run_id}/table.csv", summary="The run's table, once it is done")
def table(run_id: str, service: ServiceDep) -> FileResponse:
    run = service.experiments.get(run_id)
    if run is None:
        raise HTTPException(404, f"no experiment {run_id!r}")
    if run.folder is None:
        raise HTTPException(409, f"experiment {run_id} is {run.state}: no table yet")
    return FileResponse(run.folder / "table.csv", media_type="text/csv", filename=f"{run.id}_{run.protocol.name}.csv")


@router.post("/{run_id}/steps/{index}/confirm", dependencies=[Authorized],
             summary="The operator has hung step index's weight (0-based), optionally with the measured MD")
def confirm(run_id: str, index: int, body: ConfirmRequest, service: ServiceDep) -> dict:
    run = service.experiments.get(run_id)
    if run is None:
        raise HTTPException(404, f"no experiment {run_id!r}")
    if not isinstance(run.operator, RestOperator):
        raise HTTPException(409, "this run's loads are hung by the simulator: nothing to confirm")
    try:
        run.operator.confirm(index, body.measured_displacement)
    except ExperimentError as exc:
        raise HTTPException(409, str(exc)) from exc
    return _describe(run)
