"""Bench experiments (section 3.2): a protocol is the plan, a list of load steps; a run is its
execution by an operator (the simulator, a person at the terminal, or one over REST). At each step
the run waits for the reading to settle, averages a window, and records MF beside CF and MD beside
CD with their errors. Each run gets a folder: the table (CSV and Parquet), a plot, and metadata.
"""

from __future__ import annotations

import json
import re
import threading
import time
import tomllib
import uuid
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from importlib import resources
from pathlib import Path
from typing import Protocol as TypingProtocol

import numpy as np

from daq_service import __version__
from daq_service.bench.controller import TooManyInvalid, valid_only
from daq_service.store import write_json

SETTLE_WINDOW = 100
SETTLE_TIMEOUT_S = 60.0
_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")


class ExperimentError(ValueError):
    pass


@dataclass(frozen=True)
class Step:
    force: tuple[float, float, float]
    label: str

    @property
    def magnitude(self) -> float:
        return float(np.linalg.norm(self.force))


@dataclass(frozen=True)
class ExperimentProtocol:
    name: str
    mechanism: str
    description: str
    steps: tuple[Step, ...]
    settle_spread_n: float = 0.02
    window_samples: int = 500
    tare_first: bool = True


def packaged_protocols() -> dict[str, Path]:
    folder = resources.files("daq_service.bench") / "protocols"
    return {Path(str(p)).stem: Path(str(p)) for p in folder.iterdir() if str(p).endswith(".toml")}


def load_protocol(name_or_path: str | Path) -> ExperimentProtocol:
    """A packaged protocol by name, or a protocol file by path (never a name that walks out of the
    packaged folder: names are plain words)."""
    packaged = packaged_protocols()
    key = str(name_or_path)
    if key in packaged:
        path = packaged[key]
    elif _NAME.match(key):
        raise ExperimentError(f"no packaged protocol {key!r}; known: {', '.join(sorted(packaged))}")
    else:
        path = Path(key)
        if not path.is_file():
            raise ExperimentError(f"{key}: no such protocol file")
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ExperimentError(f"{path}: not valid TOML: {exc}") from exc
    try:
        steps = []
        for i, s in enumerate(doc["step"]):
            f = [float(x) for x in s["force"]]
            if len(f) not in (2, 3):
                raise ExperimentError(f"{path}: key 'step[{i}].force': expected 2 or 3 numbers, got {s['force']}")
            f3 = (*f, 0.0)[:3]
            steps.append(Step(f3, s.get("label", f"{np.linalg.norm(f3):.2f} N")))
        return ExperimentProtocol(doc["name"], doc["mechanism"], doc.get("description", ""), tuple(steps),
                                  float(doc.get("settle_spread_n", 0.02)), int(doc.get("window_samples", 500)),
                                  bool(doc.get("tare_first", True)))
    except KeyError as exc:
        raise ExperimentError(f"{path}: key {exc.args[0]!r}: missing") from exc


class Operator(TypingProtocol):
    """Who hangs the weights."""

    def apply(self, step: Step, index: int) -> None: ...

    def measured_displacement(self) -> np.ndarray | None: ...

    def unload(self) -> None: ...


class SimOperator:
    """The simulator hangs the loads itself and knows the tip's true displacement (MD)."""

    def __init__(self, service) -> None:
        self.service = service
        self.bench = service.sim_bench

    def apply(self, step: Step, index: int) -> None:
        self.service.set_sim_load(list(step.force))

    def measured_displacement(self) -> np.ndarray | None:
        return self.bench.balance_at(0.0).tip - self.bench.physics.unloaded.tip

    def unload(self) -> None:
        self.service.set_sim_load([0.0, 0.0, 0.0])


class TerminalOperator:
    """Asks the person at the bench to hang each weight, and optionally for the dial gauge's MD."""

    def __init__(self, ask=input) -> None:
        self.ask, self._md = ask, None

    def apply(self, step: Step, index: int) -> None:
        answer = self.ask(f"step {index + 1}: hang {step.label} at P ({list(step.force)} N), then Enter "
                          "[or type the measured displacement of P in mm, x y z]: ").strip()
        self._md = np.array([float(v) for v in answer.split()] + [0.0] * 3)[:3] * 1e-3 if answer else None

    def measured_displacement(self) -> np.ndarray | None:
        return self._md

    def unload(self) -> None:
        self.ask("remove the weights, then Enter: ")


class RestOperator:
    """Waits for ``POST /api/v1/experiments/{id}/steps/{n}/confirm``."""

    def __init__(self) -> None:
        self.waiting_for: int | None = None
        self._confirmed = threading.Event()
        self._md: np.ndarray | None = None
        self.cancelled = False

    def apply(self, step: Step, index: int) -> None:
        self.waiting_for = index
        self._confirmed.clear()
        while not self._confirmed.wait(0.5):
            if self.cancelled:
                raise ExperimentError("cancelled")
        self.waiting_for = None

    def confirm(self, index: int, measured_displacement: list[float] | None) -> None:
        if self.waiting_for != index:
            raise ExperimentError(f"step {index} is not waiting for the operator (waiting: {self.waiting_for})")
        self._md = None if measured_displacement is None else np.array([*measured_displacement, 0.0][:3])
        self._confirmed.set()

    def measured_displacement(self) -> np.ndarray | None:
        return self._md

    def unload(self) -> None:
        pass


@dataclass
class Row:
    step: int
    label: str
    mf_n: list[float]
    cf_n: list[float]
    mf_magnitude_n: float
    cf_magnitude_n: float
    force_error_pct: float
    cf_sigma_n: list[float]
    md_m: list[float] | None  # the tip's measured displacement, m
    cd_m: list[float]  # its computed displacement, m
    displacement_error_m: float | None
    samples: int


@dataclass
class ExperimentRun:
    protocol: ExperimentProtocol
    service: object
    operator: Operator
    data_dir: Path
    notes: str = ""
    progress: object = None  # callable(done, total)
    id: str = field(default_factory=lambda: datetime.now(UTC).strftime("%Y%m%d-%H%M%S-") + uuid.uuid4().hex[:6])
    rows: list[Row] = field(default_factory=list)
    state: str = "ready"  # ready, running, done, failed
    error: str = ""
    folder: Path | None = None

    def run(self) -> Path:
        self.state = "running"
        try:
            pipeline = self.service.pipeline
            if self.protocol.tare_first:
                self.operator.unload()  # the tare of step 3 is taken unloaded, whatever was hung before
                self.service.bench.take_tare(self.protocol.window_samples)
            self.folder = Path(self.data_dir) / "runs" / f"{self.id}_{self.protocol.name}"
            self.folder.mkdir(parents=True, exist_ok=False)
            for i, step in enumerate(self.protocol.steps):
                self.operator.apply(step, i)
                readings = self._settled(pipeline)
                self.rows.append(self._row(i, step, readings))
                # Each step is on disk as soon as it is measured: a kill loses at most the step under way.
                write_json(self.folder / "rows.json", {"state": "running", "rows": [asdict(r) for r in self.rows]})
                if self.progress:
                    self.progress(i + 1, len(self.protocol.steps))
            self.operator.unload()
            self._write()
            write_json(self.folder / "rows.json", {"state": "done", "rows": [asdict(r) for r in self.rows]})
            self.state = "done"
            return self.folder
        except Exception as exc:
            self.state, self.error = "failed", str(exc)
            raise

    def _settled(self, pipeline):
        """Windows of readings until one is valid and still, then the averaging window."""
        deadline = time.monotonic() + SETTLE_TIMEOUT_S
        while time.monotonic() < deadline:
            window = pipeline.collect(SETTLE_WINDOW, 10.0)
            try:
                forces = np.array([r.force for r in valid_only(window)])
            except TooManyInvalid:
                continue
            if forces.std(axis=0).max() < self.protocol.settle_spread_n:
                try:
                    return valid_only(pipeline.collect(self.protocol.window_samples, 30.0))
                except TooManyInvalid:
                    continue
        raise ExperimentError(f"the reading did not settle within {SETTLE_TIMEOUT_S:.0f} s")

    def _row(self, i: int, step: Step, readings) -> Row:
        cf = np.mean([r.force for r in readings], axis=0)
        sigma = np.std([r.force for r in readings], axis=0)
        cd = np.mean([r.displacement for r in readings], axis=0)
        mf = np.array(step.force)
        md = self.operator.measured_displacement()
        return Row(i + 1, step.label, mf.tolist(), cf.tolist(), float(np.linalg.norm(mf)), float(np.linalg.norm(cf)),
                   float(np.linalg.norm(cf - mf) / max(np.linalg.norm(mf), 1e-12) * 100), sigma.tolist(),
                   None if md is None else md.tolist(), cd.tolist(),
                   None if md is None else float(np.linalg.norm(cd - md)), len(readings))

    def _write(self) -> Path:
        import pyarrow as pa
        import pyarrow.csv as pacsv
        import pyarrow.parquet as pq

        folder = self.folder
        flat = []
        for r in self.rows:
            d = asdict(r)
            flat.append({
                "step": d["step"], "label": d["label"], "mf_n": d["mf_magnitude_n"], "cf_n": d["cf_magnitude_n"],
                "force_error_pct": d["force_error_pct"],
                **{f"mf_{a}_n": v for a, v in zip("xyz", d["mf_n"])}, **{f"cf_{a}_n": v for a, v in zip("xyz", d["cf_n"])},
                **{f"cf_sigma_{a}_n": v for a, v in zip("xyz", d["cf_sigma_n"])},
                "md_m": None if d["md_m"] is None else float(np.linalg.norm(d["md_m"])),
                "cd_m": float(np.linalg.norm(d["cd_m"])), "displacement_error_m": d["displacement_error_m"],
                "samples": d["samples"],
            })
        table = pa.Table.from_pylist(flat)
        pacsv.write_csv(table, folder / "table.csv")
        pq.write_table(table, folder / "table.parquet")
        self._plot(folder / "plot.png")
        s = self.service.settings
        cal = self.service.bench.active()
        meta = {"id": self.id, "protocol": asdict(self.protocol), "mechanism": self.service.mechanism.name,
                "model": s.model, "software_version": __version__, "notes": self.notes,
                "finished_at": datetime.now(UTC).isoformat(), "tare": self.service.bench.describe_tare(),
                "calibration": cal.as_dict() if cal else None,
                "configuration": json.loads(s.model_dump_json(exclude={"token"})), "rows": [asdict(r) for r in self.rows]}
        (folder / "metadata.json").write_text(json.dumps(meta, indent=1))
        return folder

    def _plot(self, path: Path) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        mf = [r.mf_magnitude_n for r in self.rows]
        cf = [r.cf_magnitude_n for r in self.rows]
        fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
        a.plot(mf, mf, "k:", label="MF = CF")
        a.plot(mf, cf, "o-", label="CF")
        a.set_xlabel("MF, N")
        a.set_ylabel("CF, N")
        a.legend()
        b.bar([r.step for r in self.rows], [r.force_error_pct for r in self.rows])
        b.set_xlabel("step")
        b.set_ylabel("force error, %")
        fig.suptitle(f"{self.protocol.name}: {self.service.mechanism.name}")
        fig.tight_layout()
        fig.savefig(path, dpi=90)
        plt.close(fig)
