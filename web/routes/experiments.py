from __future__ import annotations

import logging
import threading
from typing import Annotated, Literal

from fastapi import APIRouter, HTTPException, Path
from fastapi.responses import FileResponse
from pydantic import BaseModel, Field

from daq_service.bench.experiments import ExperimentError, ExperimentRun, RestOperator, Row, SimOperator, load_protocol
from web.deps import Authorized, ServiceDep
from web.errors import errors
from web.limits import StrictBody

router = APIRouter(prefix="/experiments", tags=["experiments"])
log = logging.getLogger(__name__)


class StartRequest(StrictBody):
    protocol: str = Field(pattern=r"^[A-Za-z0-9_\-]+$", description="a packaged protocol: bench_i, bench_ii")
    notes: str = Field("", max_length=2000)


class ConfirmRequest(StrictBody):
    measured_displacement: list[Annotated[float, Field(ge=-1.0, le=1.0)]] | None = Field(
        None, min_length=2, max_length=3, description="the tip's measured displacement (MD), m")


class RunOut(BaseModel):
    id: str
    protocol: str
    state: Literal["ready", "running", "done", "failed"]
    error: str = Field(description="why a failed run failed")
    steps: int
    rows: list[Row] = Field(description="one per step measured so far: MF, CF, their error, MD, CD")
    waiting_for_step: int | None = Field(description="the step whose weight the operator is to hang (0-based)")
    folder: str | None = Field(description="where the run's files are, once it is done")


def _describe(run: ExperimentRun) -> RunOut:
    return RunOut(id=run.id, protocol=run.protocol.name, state=run.state, error=run.error,
                  steps=len(run.protocol.steps), rows=list(run.rows),
                  waiting_for_step=getattr(run.operator, "waiting_for", None),
                  folder=str(run.folder) if run.folder else None)


@router.post("", response_model=RunOut, dependencies=[Authorized],
             responses=errors(401, 404, 409, body=True),
             summary="Start a protocol; on the simulator it hangs the loads itself")
def start(body: StartRequest, service: ServiceDep) -> RunOut:
    try:
        protocol = load_protocol(body.protocol)
    except ExperimentError as exc:
        raise HTTPException(404, str(exc)) from exc
    if protocol.mechanism != service.mechanism.name:
        raise HTTPException(409, f"protocol {protocol.name} is for {protocol.mechanism}; this bench is "
                                 f"{service.mechanism.name}")
    with service.experiment_lock:  # the check and the start as one: two requests cannot both pass it
        if busy := [r.id for r in service.experiments.values() if r.state in ("ready", "running")]:
            raise HTTPException(409, f"experiment {busy[0]} is already running: one at a time")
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


@router.get("/{run_id}", response_model=RunOut, responses=errors(404),
            summary="A run: its state, the step waiting for the operator, its rows")
def get_run(run_id: str, service: ServiceDep) -> RunOut:
    if run_id not in service.experiments:
        raise HTTPException(404, f"no experiment {run_id!r}")
    return _describe(service.experiments[run_id])


@router.get("/{run_id}/table.csv", response_class=FileResponse, responses={
    200: {"content": {"text/csv": {}}, "description": "step, MF, CF, errors: one row per step"}, **errors(404, 409)},
    summary="The run's table, once it is done")
def table(run_id: str, service: ServiceDep) -> FileResponse:
    run = service.experiments.get(run_id)
    if run is None:
        raise HTTPException(404, f"no experiment {run_id!r}")
    if run.folder is None:
        raise HTTPException(409, f"experiment {run_id} is {run.state}: no table yet")
    return FileResponse(run.folder / "table.csv", media_type="text/csv", filename=f"{run.id}_{run.protocol.name}.csv")


@router.post("/{run_id}/steps/{index}/confirm", response_model=RunOut, dependencies=[Authorized],
             responses=errors(401, 404, 409, body=True),
             summary="The operator has hung step index's weight (0-based), optionally with the measured MD")
def confirm(run_id: str, index: Annotated[int, Path(ge=0)], body: ConfirmRequest, service: ServiceDep) -> RunOut:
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
