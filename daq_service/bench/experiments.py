"""Bench experiments (section 3.2): a protocol is the plan, a list of load steps; a run is its
execution by an operator (the simulator, a person at the terminal, or one over REST). At each step
the run waits for the reading to settle, averages a window, and records MF beside CF and MD beside
CD with their errors.

A run holds the bench (the controller's lease) from its start to its end: its own tare and loads
go through the lease, anyone else's are refused. Each run has a folder,
``controller.dir / "runs" / "<id>_<protocol>"``:

    metadata.json   written when the run is made, then at its tare, at every step and at its end:
                    protocol, mechanism, device, model, software version, notes, tare, calibration,
                    configuration (without the token), times, state, error, and the rows so far
    table.csv, table.parquet   one row per step done, rewritten at every step (before metadata.json,
                    so a kill leaves them every step it holds, and at most one more): MF, CF, its
                    1 sigma, MD and CD per axis, their magnitudes and errors (TABLE_COLUMNS)
    plot.png        CF - MF per step and axis in mN with its 1 sigma, and MD beside CD, drawn at
                    the end (whatever the end)
    run.mcap        the run's recording, from its start to its end, as ``run --record`` writes
                    them (raw samples, readings, tare, context): ``daq-service replay`` re-runs it

States: ``ready`` (made, not begun), ``running``, then one of ``completed``, ``failed`` (``error``
says why), ``cancelled`` (over REST) and ``interrupted`` (Ctrl-C or SIGTERM in the CLI, or the
service stopping). A run is never left without its metadata.json, and a folder on disk whose run
was killed (its process gone, its state still ``running``) is listed as ``interrupted``.
"""

from __future__ import annotations

import builtins
import json
import logging
import os
import re
import select
import sys
import threading
import time
import tomllib
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TextIO

import numpy as np

from daq_service import __version__
from daq_service.bench import records
from daq_service.bench.controller import Conflict, Lease, NotFound, TooManyInvalid, valid_only
from daq_service.store import write_json

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from daq_service.bench.controller import BenchController
    from daq_service.reading import Reading
    from daq_service.settings import Settings

log = logging.getLogger(__name__)

SETTLE_WINDOW = 100  # samples whose force spread says whether the reading has settled
SETTLE_TIMEOUT_S = 60.0  # a step whose reading has not settled by then fails the run (a protocol may say otherwise)
POLL_S = 0.1  # how often a wait (for the operator, for samples) looks whether the run is to stop
STOP_WAIT_S = 5.0  # how long a cancel waits for the run to end before answering with its state then
MAX_RUNS_IN_MEMORY = 32  # runs kept in memory (the live one and recent ones); the others are read from disk
_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")
_ID = re.compile(r"^\d{8}-\d{6}-[0-9a-f]{6}$")

RunState = Literal["ready", "running", "completed", "failed", "cancelled", "interrupted"]
LIVE: tuple[RunState, ...] = ("ready", "running")


class ExperimentError(ValueError):
    pass


class Stopped(Exception):
    """The run was asked to stop (a cancel, a signal): raised at its next wait."""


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
    settle_spread_n: float = 0.02  # settled when the force's 1 sigma over SETTLE_WINDOW samples is below this, N
    window_samples: int = 500  # averaged once settled (and for the tare)
    tare_first: bool = True
    settle_timeout_s: float = SETTLE_TIMEOUT_S  # a step not settled by then fails the run, s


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
        from estimators.mechanism import MechanismError, VectorError, load_mechanism

        try:
            mech = load_mechanism(doc["mechanism"])
        except MechanismError as exc:
            raise ExperimentError(f"{path}: key 'mechanism': {exc}") from exc
        steps = []
        for i, s in enumerate(doc["step"]):
            try:  # two numbers on a spatial bench are a mistake, never (x, y, 0)
                fx, fy, fz = mech.vector3(s["force"], "force")
            except (VectorError, TypeError) as exc:
                raise ExperimentError(f"{path}: key 'step[{i}].force': {exc}") from exc
            steps.append(Step((fx, fy, fz), s.get("label", f"{np.linalg.norm((fx, fy, fz)):.2f} N")))
        timeout = float(doc.get("settle_timeout_s", SETTLE_TIMEOUT_S))
        if not timeout > 0:
            raise ExperimentError(f"{path}: key 'settle_timeout_s': must be above 0 s, got {timeout}")
        return ExperimentProtocol(
            doc["name"],
            doc["mechanism"],
            doc.get("description", ""),
            tuple(steps),
            float(doc.get("settle_spread_n", 0.02)),
            int(doc.get("window_samples", 500)),
            bool(doc.get("tare_first", True)),
            timeout,
        )
    except KeyError as exc:
        raise ExperimentError(f"{path}: key {exc.args[0]!r}: missing") from exc


class Operator:
    """Who hangs the weights. ``begin`` gives it the bench for the run: its loads go through
    ``lease``, and its waits call ``check``, which raises Stopped once the run is to stop."""

    name = "operator"  # as metadata.json names it

    def begin(self, bench: BenchController, lease: Lease, check: Callable[[], None]) -> None:
        self.bench, self.lease, self.check = bench, lease, check

    def apply(self, step: Step, index: int) -> None:
        """Hang ``step``'s load (the ``index``-th, 0-based); return once it hangs."""

    def measured_displacement(self) -> np.ndarray | None:
        """The tip's measured displacement (MD) under the load just hung, m; None when unmeasured."""
        return None

    def unload(self) -> None:
        """Take every load off."""

    def end(self) -> None:
        """The run is over, however it ended: give the bench back as it was found."""


class SimOperator(Operator):
    """The simulator hangs the loads itself and knows the tip's true displacement (MD). At the end
    it hangs what it found: the load set by hand, or none (the simulator's schedule)."""

    name = "simulator"

    def begin(self, bench: BenchController, lease: Lease, check: Callable[[], None]) -> None:
        if bench.sim is None:
            raise ExperimentError("the driver is not the simulator: hang real weights (a REST or terminal operator)")
        super().begin(bench, lease, check)
        self.found = bench.sim.override()  # N at P, or None: the schedule's

    def apply(self, step: Step, index: int) -> None:
        self.bench.set_sim_load(list(step.force), self.lease)

    def measured_displacement(self) -> np.ndarray | None:
        sim = self.bench.sim  # a SimulatedBench: its own physics, with its stiffness error if any
        if sim is None:  # begin refused a bench without the simulator
            return None
        return sim.balance_at(0.0).tip - sim.physics.unloaded.tip

    def unload(self) -> None:
        self.bench.set_sim_load([0.0, 0.0, 0.0], self.lease)

    def end(self) -> None:
        self.bench.set_sim_load(None if self.found is None else self.found.tolist(), self.lease)


class TerminalOperator(Operator):
    """Asks the person at the bench to hang each weight, and optionally for the dial gauge's MD.
    Reads the answers from the terminal's file descriptor in short polls, so a run stopped by a
    signal ends at once rather than at the next Enter."""

    name = "terminal"

    def __init__(self, stdin: TextIO | None = None, stdout: TextIO | None = None) -> None:
        self.stdin, self.stdout = stdin or sys.stdin, stdout or sys.stdout
        self._md: np.ndarray | None = None  # the displacement typed for the step hung last, m
        self._pending = b""  # read from the descriptor, not yet a whole line

    def apply(self, step: Step, index: int) -> None:
        prompt = (
            f"step {index + 1}: hang {step.label} at P ({list(step.force)} N), then Enter "
            "[or type the measured displacement of P in mm, x y z]: "
        )
        while True:
            answer = self._ask(prompt).strip()
            if not answer:
                self._md = None
                return
            try:
                mm = [float(v) for v in answer.split()]
                if not np.all(np.isfinite(mm)):
                    raise ValueError("not finite")
                self._md = np.array(self.bench.vector3(mm, "the displacement")) * 1e-3  # (x, y) planar only
                return
            except ValueError as exc:  # not numbers, or as many as the mechanism does not take
                axes = "x y" if self.bench.dim == 2 else "x y z"
                prompt = f"{answer!r} is not a displacement ({exc}): type {axes} in mm, or only Enter: "

    def measured_displacement(self) -> np.ndarray | None:
        return self._md

    def unload(self) -> None:
        self._ask("remove the weights, then Enter: ")

    def _ask(self, prompt: str) -> str:
        print(prompt, end="", file=self.stdout, flush=True)
        try:
            fd = self.stdin.fileno()
        except (OSError, ValueError):  # not a file (a test's stand-in): wait for its line
            return self._line(self.stdin.readline())
        while b"\n" not in self._pending:
            self.check()
            if select.select([fd], [], [], POLL_S)[0]:
                self.check()  # a signal that came while waiting wins over what came in with it
                chunk = os.read(fd, 4096)
                if not chunk:  # end of input: what is left, then nothing
                    rest, self._pending = self._pending, b""
                    return self._line(rest.decode(errors="replace"))
                self._pending += chunk
        line, self._pending = self._pending.split(b"\n", 1)
        return line.decode(errors="replace")

    @staticmethod
    def _line(line: str) -> str:
        if not line:
            raise ExperimentError("standard input closed while waiting for the operator: run with a terminal")
        return line


class RestOperator(Operator):
    """Waits for ``POST /api/v1/experiments/{id}/steps/{n}/confirm``."""

    name = "REST"

    def __init__(self) -> None:
        self.waiting_for: int | None = None  # the step whose weight is to be hung (0-based), or None
        self._confirmed = threading.Event()
        self._lock = threading.Lock()  # a confirm and the next step's wait never interleave
        self._md: np.ndarray | None = None

    def apply(self, step: Step, index: int) -> None:
        with self._lock:
            self._confirmed.clear()
            self._md, self.waiting_for = None, index
        try:
            while not self._confirmed.wait(POLL_S):
                self.check()
        finally:
            with self._lock:
                self.waiting_for = None

    def confirm(self, index: int, measured_displacement: list[float] | None) -> None:
        with self._lock:
            if self.waiting_for != index:
                raise ExperimentError(f"step {index} is not waiting for the operator (waiting: {self.waiting_for})")
            self._md = None if measured_displacement is None else np.array(measured_displacement, float)
            self.waiting_for = None
            self._confirmed.set()

    def measured_displacement(self) -> np.ndarray | None:
        return self._md


@dataclass
class Row:
    step: int
    label: str
    mf_n: list[float]
    cf_n: list[float]
    mf_magnitude_n: float
    cf_magnitude_n: float
    force_error_pct: float | None  # null where a percentage says nothing (no load, a load within the noise)
    cf_sigma_n: list[float]
    md_m: list[float] | None  # the tip's measured displacement, m
    cd_m: list[float]  # its computed displacement, m
    displacement_error_m: float | None
    samples: int


@dataclass
class Metadata:
    """metadata.json: the run as it stands (written atomically at each change)."""

    id: str
    protocol: ExperimentProtocol
    mechanism: str
    device_id: str
    model: str  # "exact" or "paper"
    software_version: str
    notes: str
    operator: str  # "simulator", "REST", "terminal"
    tare: dict[str, Any]  # the zero in use: at the start, then the run's own once taken
    calibration: dict[str, Any] | None  # the active calibration, or None
    configuration: dict[str, Any]  # the service's settings, without the token
    started_at: str  # ISO 8601, UTC
    finished_at: str | None
    state: RunState
    error: str  # why it failed, was cancelled or interrupted; empty when it completed
    pid: int  # the process that ran it: a run still "running" on disk whose process is gone was killed
    rows: list[Row]
    # The process beyond its pid, which another may reuse: the boot and its start tick ("" if unknown).
    process: str = ""


@dataclass
class RunRecord:
    """A run as served: from memory while it is live or recent, else from its metadata.json."""

    id: str
    protocol: str
    state: RunState
    error: str
    notes: str
    started_at: str
    finished_at: str | None
    steps_done: int
    steps_total: int
    folder: Path
    rows: list[Row]
    waiting_for_step: int | None = None  # the step whose weight the operator is to hang (0-based)
    activity: str = ""  # what a live run is doing now, in words ("" once it has ended)

    @classmethod
    def of(cls, meta: Metadata, folder: Path, waiting_for_step: int | None = None, activity: str = "") -> RunRecord:
        return cls(
            meta.id,
            meta.protocol.name,
            meta.state,
            meta.error,
            meta.notes,
            meta.started_at,
            meta.finished_at,
            len(meta.rows),
            len(meta.protocol.steps),
            folder,
            list(meta.rows),
            waiting_for_step,
            activity,
        )


def configuration(settings: Settings) -> dict:
    """The settings as metadata.json keeps them: everything but the token."""
    return json.loads(settings.model_dump_json(exclude={"token"}))


def _new_id() -> str:
    return datetime.now(UTC).strftime("%Y%m%d-%H%M%S-") + uuid.uuid4().hex[:6]


def _now() -> str:
    return datetime.now(UTC).isoformat()


@dataclass
class ExperimentRun:
    """One execution of a protocol on the bench, holding it through ``lease`` until it ends."""

    protocol: ExperimentProtocol
    bench: BenchController
    operator: Operator
    lease: Lease
    meta: Metadata
    folder: Path
    progress: Callable[[int, int], None] | None = None  # told (steps done, steps in all) after each step
    _stop: threading.Event = field(default_factory=threading.Event)
    _stop_as: tuple[RunState, str] = ("cancelled", "")  # the state and reason a stop ends the run with
    _ended: threading.Event = field(default_factory=threading.Event)
    _begun: bool = False  # the operator has the bench: it gives it back at the end
    _recorder: Any = None  # the run's recording (a sink in the pipeline while the run lasts)
    activity: str = "taking the bench"  # what it is doing now, for whoever watches it live

    @property
    def id(self) -> str:
        return self.meta.id

    @property
    def state(self) -> RunState:
        return self.meta.state

    @property
    def rows(self) -> list[Row]:
        return self.meta.rows

    def record(self) -> RunRecord:
        waiting = getattr(self.operator, "waiting_for", None)
        live = self.meta.state in ("ready", "running")
        doing = "waiting for the operator to hang the weight" if waiting is not None else self.activity
        return RunRecord.of(self.meta, self.folder, waiting, doing if live else "")

    def stop(self, state: RunState, reason: str) -> None:
        """Ask the run to end as ``state`` (cancelled, interrupted) with ``reason``: it does at its
        next wait, within POLL_S while samples come (STALL_S when none do)."""
        if not self._stop.is_set():
            self._stop_as = (state, reason)
            self._stop.set()

    def wait(self, timeout: float) -> bool:
        """Whether the run has ended (its files written, the bench released) within ``timeout``."""
        return self._ended.wait(timeout)

    def check(self) -> None:
        """Raise Stopped when the run is to stop."""
        if self._stop.is_set():
            raise Stopped(self._stop_as[1])

    def _tick(self, _samples: int) -> None:
        self.check()

    def execute(self) -> RunRecord:
        """Run the protocol in this thread; whatever happens, the run ends with its state, files and
        metadata.json, the simulator's load as found, and the bench released. A KeyboardInterrupt
        ends it ``interrupted`` and is raised again."""
        state: RunState = "failed"
        error, phase = "", "start"
        try:
            self.meta.state = "running"
            self._record()
            self.operator.begin(self.bench, self.lease, self.check)
            self._begun = True
            self._save()
            if self.protocol.tare_first:
                phase = "tare"
                self.activity = f"taring: averaging {self.protocol.window_samples} samples, unloaded"
                self.operator.unload()  # the tare of step 3 is taken unloaded, whatever was hung before
                self.bench.take_tare(self.protocol.window_samples, lease=self.lease, progress=self._tick)
                self.meta.tare = self.bench.describe_tare()
                self._save()
            total = len(self.protocol.steps)
            for i, step in enumerate(self.protocol.steps):
                phase = f"step {i + 1} ({step.label})"
                self.check()
                self.activity = f"step {i + 1}: hanging {step.label}"
                self.operator.apply(step, i)
                self.meta.rows.append(self._row(i, step, self._settled()))
                # Each step is on disk as soon as it is measured: a kill loses at most the step under way.
                # The table first: a kill between the two leaves it holding every step metadata.json
                # holds (and perhaps the one after), never fewer.
                self._write_table()
                self._save()
                if self.progress:
                    self.progress(i + 1, total)
            phase = "unloading"
            self.activity = "unloading the bench"
            self.operator.unload()
            state = "completed"
        except Stopped:
            state, error = self._stop_as[0], f"{self._stop_as[1]}, at {phase}"
        except Exception as exc:  # noqa: BLE001 - whatever a step raises is the run's failure, in its metadata
            if self._stop.is_set():  # asked to stop, then stopped otherwise (an average that stalled): as asked
                state, error = self._stop_as[0], f"{self._stop_as[1]}, at {phase} ({exc})"
            else:
                state, error = "failed", f"{phase}: {exc}"
                log.info("experiment %s failed: %s", self.id, error)  # an outcome, told to whoever started it
        except BaseException:  # KeyboardInterrupt in the calling thread
            state, error = "interrupted", f"{phase}: interrupted"
            raise
        finally:
            self._finish(state, error)
        return self.record()

    def _record(self) -> None:
        """The run's recording: a sink of the pipeline's from here to the run's end."""
        if (make := self.bench.recorder_for) is None:
            return
        from daq_service.sinks.base import InlineRunner

        self._recorder = InlineRunner(make(self.folder / "run.mcap"))
        pipeline = self.bench.pipeline
        pipeline.sinks = [*pipeline.sinks, self._recorder]  # a new list: the loop iterates the old one whole

    def _stop_recording(self) -> None:
        if (runner := self._recorder) is None:
            return
        pipeline = self.bench.pipeline
        pipeline.sinks = [r for r in pipeline.sinks if r is not runner]
        runner.sink.close()
        self._recorder = None

    def _finish(self, state: RunState, error: str) -> None:
        try:
            self._stop_recording()
        except Exception as exc:  # noqa: BLE001 - the run's other files are still written and the bench released
            log.error("experiment %s: its recording was not finished: %s", self.id, exc)
        try:
            if self._begun:
                self.operator.end()
        except Exception as exc:  # noqa: BLE001 - the run's files are still written and the bench released
            log.error("experiment %s: the bench was not given back as found: %s", self.id, exc)
            error = error or f"the bench was not given back as found: {exc}"
        try:
            if self.rows:
                self._write_table()
                self._plot(self.folder / "plot.png")
        except Exception as exc:  # noqa: BLE001 - metadata.json is still written and the bench released
            log.error("experiment %s: its table or plot was not written: %s", self.id, exc)
            state, error = ("failed", f"writing the table or plot: {exc}") if state == "completed" else (state, error)
        self.meta.error, self.meta.finished_at = error, _now()
        try:
            self._save(state)
        finally:
            self.bench.release(self.lease)
            self.meta.state = state  # after the release: a run seen ended leaves the bench free
            self._ended.set()

    def _save(self, state: RunState | None = None) -> None:
        meta = self.meta if state is None else replace(self.meta, state=state)
        write_json(self.folder / "metadata.json", records.dump(meta))

    def _settled(self) -> list[Reading]:
        """Windows of readings until one is valid and still, then the averaging window."""
        p = self.protocol
        deadline = time.monotonic() + p.settle_timeout_s
        last = "no window looked at yet"
        started = time.monotonic()
        while time.monotonic() < deadline:
            waited = f"{time.monotonic() - started:.0f} of {p.settle_timeout_s:g} s"
            self.activity = f"settling ({waited}): last, {last}; settled under {p.settle_spread_n} N"
            window = self.bench.collect(SETTLE_WINDOW, self.lease, self._tick)
            try:
                spread = np.array([r.force for r in valid_only(window)]).std(axis=0).max()
            except TooManyInvalid as exc:
                last = str(exc)
                continue
            last = f"the force spread {spread:.4f} N (1 sigma over {SETTLE_WINDOW} samples)"
            if spread < p.settle_spread_n:
                self.activity = f"averaging {p.window_samples} samples ({last})"
                try:
                    return valid_only(self.bench.collect(p.window_samples, self.lease, self._tick))
                except TooManyInvalid as exc:
                    last = str(exc)
        hint = (
            " (on a bench whose springs may differ from the mechanism file, declare it: "
            "--stiffness-uncertainty, e.g. 0.1 for springs of +-10 %)"
            if "above its declared level" in last or "lengths disagree" in last
            else ""
        )
        raise ExperimentError(
            f"the reading did not settle within {p.settle_timeout_s:g} s: last, {last}{hint}; "
            f"settled means under {p.settle_spread_n} N (the protocol's settle_spread_n)"
        )

    def _row(self, i: int, step: Step, readings: list[Reading]) -> Row:
        cf = np.mean([r.force for r in readings], axis=0)
        sigma = np.std([r.force for r in readings], axis=0)
        cd = np.mean([r.displacement for r in readings], axis=0)
        mf = np.array(step.force)
        md = self.operator.measured_displacement()
        return Row(
            i + 1,
            step.label,
            mf.tolist(),
            cf.tolist(),
            float(np.linalg.norm(mf)),
            float(np.linalg.norm(cf)),
            force_error_pct(mf, cf, sigma)[0],
            sigma.tolist(),
            None if md is None else md.tolist(),
            cd.tolist(),
            None if md is None else float(np.linalg.norm(cd - md)),
            len(readings),
        )

    def _write_table(self) -> None:
        write_table(self.folder, self.rows)

    def _plot(self, path: Path) -> None:
        fig = plot_figure(self.meta, self.rows)
        _replace(path, lambda tmp: fig.savefig(tmp, dpi=PLOT_DPI, format="png"))


# The run's table and plot ---------------------------------------------------------------------

ERR_PCT_FLOOR_N = 1e-9  # below this |MF| a step has no load: its error in % is undefined
PLOT_DPI = 100
PLOT_SIZE_IN = (13.0, 5.2)  # 1300 x 520 pixels at PLOT_DPI
MAX_STEPS_WITH_COMPONENTS = 4  # up to this many steps, a tick gives the load's components beside its magnitude
_AXES = "xyz"
# table.csv and table.parquet, in order: (name, type). MF, CF and their 1 sigma per axis in N, MD and
# CD per axis in m, and the magnitudes named as such; a value that is not there (no MD measured, an
# error % undefined) is empty in the CSV and null in the Parquet file.
TABLE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("step", "int"),
    ("label", "str"),
    ("samples", "int"),
    *((f"mf_{a}_n", "float") for a in _AXES),
    ("mf_norm_n", "float"),
    *((f"cf_{a}_n", "float") for a in _AXES),
    ("cf_norm_n", "float"),
    *((f"cf_sigma_{a}_n", "float") for a in _AXES),
    ("force_err_norm_n", "float"),  # |CF - MF|
    ("force_err_pct", "float"),  # |CF - MF| / |MF| 100; empty when |MF| is no load or within the noise
    ("force_err_pct_note", "str"),  # why force_err_pct is empty; empty when it is not
    *((f"md_{a}_m", "float") for a in _AXES),
    ("md_norm_m", "float"),
    *((f"cd_{a}_m", "float") for a in _AXES),
    ("cd_norm_m", "float"),
    ("disp_err_norm_m", "float"),  # |CD - MD|
)


def force_error_pct(mf: np.ndarray, cf: np.ndarray, sigma: np.ndarray) -> tuple[float | None, str]:
    """(|CF - MF| / |MF| in %, "") where that says something; (None, why) where it does not: no
    load (|MF| under ERR_PCT_FLOOR_N), or a load within the noise (|MF| under |sigma|, the norm of
    CF's 1 sigma per axis), or a CF that is not finite."""
    load, noise = float(np.linalg.norm(mf)), float(np.linalg.norm(sigma))
    if not np.all(np.isfinite(cf)):
        return None, "CF is not finite: no error %"
    if load < ERR_PCT_FLOOR_N:
        return None, f"no load (|MF| under {ERR_PCT_FLOOR_N:g} N): error % undefined, see force_err_norm_n"
    if np.isfinite(noise) and load <= noise:
        return None, (
            f"|MF| {load:.3g} N is within the noise (|1 sigma| {noise:.3g} N): error % undefined, see force_err_norm_n"
        )
    return float(np.linalg.norm(cf - mf) / load * 100), ""


def _finite(x: float | np.floating) -> float | None:
    return float(x) if np.isfinite(x) else None


def table_rows(rows: list[Row]) -> list[dict[str, Any]]:
    """The rows as table.csv and table.parquet hold them, one dict per step with TABLE_COLUMNS' keys."""
    out = []
    for r in rows:
        mf, cf, sigma, cd = (np.asarray(v, dtype=float) for v in (r.mf_n, r.cf_n, r.cf_sigma_n, r.cd_m))
        md = None if r.md_m is None else np.asarray(r.md_m, dtype=float)
        pct, note = force_error_pct(mf, cf, sigma)
        row: dict[str, Any] = {"step": r.step, "label": r.label, "samples": r.samples}
        row |= {f"mf_{a}_n": _finite(v) for a, v in zip(_AXES, mf, strict=True)}
        row["mf_norm_n"] = _finite(np.linalg.norm(mf))
        row |= {f"cf_{a}_n": _finite(v) for a, v in zip(_AXES, cf, strict=True)}
        row["cf_norm_n"] = _finite(np.linalg.norm(cf))
        row |= {f"cf_sigma_{a}_n": _finite(v) for a, v in zip(_AXES, sigma, strict=True)}
        row["force_err_norm_n"] = _finite(np.linalg.norm(cf - mf))
        row["force_err_pct"], row["force_err_pct_note"] = pct, note
        row |= {f"md_{a}_m": None if md is None else _finite(md[i]) for i, a in enumerate(_AXES)}
        row["md_norm_m"] = None if md is None else _finite(np.linalg.norm(md))
        row |= {f"cd_{a}_m": _finite(v) for a, v in zip(_AXES, cd, strict=True)}
        row["cd_norm_m"] = _finite(np.linalg.norm(cd))
        row["disp_err_norm_m"] = None if md is None else _finite(np.linalg.norm(cd - md))
        out.append(row)
    return out


def write_table(folder: Path, rows: list[Row]) -> None:
    """``folder``'s table.csv and table.parquet: the rows as table_rows gives them, each file
    replaced whole."""
    import pyarrow as pa
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    types = {"int": pa.int64(), "str": pa.string(), "float": pa.float64()}
    schema = pa.schema([(name, types[kind]) for name, kind in TABLE_COLUMNS])
    table = pa.Table.from_pylist(table_rows(rows), schema=schema)
    _replace(folder / "table.csv", lambda tmp: pacsv.write_csv(table, str(tmp)))
    _replace(folder / "table.parquet", lambda tmp: pq.write_table(table, str(tmp)))


def load_label(force: list[float] | np.ndarray, components: bool = True) -> str:
    """A load as a tick says it: "0 N", "-2 N z" along an axis, else "3.25 N" and, with
    ``components``, "(1.37, 0, -2.95)" on a second line."""
    f = np.asarray(force, dtype=float)
    if not np.all(np.isfinite(f)):
        return "not finite"
    on = [i for i, v in enumerate(f) if abs(v) >= ERR_PCT_FLOOR_N]
    if not on:
        return "0 N"
    if len(on) == 1:
        return f"{f[on[0]]:.4g} N {_AXES[on[0]]}"
    return f"{np.linalg.norm(f):.3g} N" + ("\n(" + ", ".join(f"{v:.3g}" for v in f) + ")" if components else "")


def _mechanism_family(mechanism: str) -> str:
    m = re.match(r"^(mm\d)", mechanism, re.IGNORECASE)
    return f"{m.group(1).upper()} " if m else ""


def _title(meta: Metadata, steps_done: int) -> str:
    try:
        started = datetime.fromisoformat(meta.started_at).astimezone(UTC).strftime("%Y-%m-%d %H:%M UTC")
    except ValueError:
        started = meta.started_at
    cal = meta.calibration
    calibration = f"calibration {cal.get('id', '?')}" if cal else "uncalibrated"
    return (
        f"{meta.protocol.name}: run {meta.id}, {started}\n"
        f"{_mechanism_family(meta.mechanism)}{meta.mechanism}, {meta.model} model, {calibration}, "
        f"{meta.operator} operator; {steps_done} of {len(meta.protocol.steps)} steps"
    )


def _no_pct(mf: np.ndarray, cf: np.ndarray) -> str:
    """Why a step's tick has no error %, in three words."""
    if not np.all(np.isfinite(cf)):
        return "CF not finite"
    return "no load: no %" if np.linalg.norm(mf) < ERR_PCT_FLOOR_N else "in the noise: no %"


def _shown_axes(*vectors: np.ndarray) -> list[int]:
    """The axes along which anything is other than zero (z is left out for a planar mechanism)."""
    stacked = np.abs(np.nan_to_num(np.vstack(vectors), nan=1.0, posinf=1.0, neginf=1.0))
    shown = [i for i in range(3) if stacked[:, i].max(initial=0.0) > ERR_PCT_FLOOR_N]
    return shown or [0, 1, 2]


def plot_figure(meta: Metadata, rows: list[Row]) -> Figure:
    """plot.png's figure: CF - MF per step and axis in mN with the samples' 1 sigma, and MD beside
    CD per step and axis in mm, the steps labelled by their load and error %. Drawn without pyplot
    (runs end in their own threads). Zero loads, missing MD and values that are not finite are said,
    not drawn as numbers."""
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    fig = Figure(figsize=PLOT_SIZE_IN, layout="constrained")
    fig.suptitle(_title(meta, len(rows)), fontsize=11)
    force_ax, disp_ax = fig.subplots(1, 2)
    n = len(rows)
    x = np.arange(n, dtype=float)
    mf = np.array([r.mf_n for r in rows], dtype=float).reshape(n, 3)
    cf = np.array([r.cf_n for r in rows], dtype=float).reshape(n, 3)
    sigma = np.array([r.cf_sigma_n for r in rows], dtype=float).reshape(n, 3)
    cd = np.array([r.cd_m for r in rows], dtype=float).reshape(n, 3)
    md = np.array([r.md_m if r.md_m is not None else [np.nan] * 3 for r in rows], dtype=float).reshape(n, 3)
    with np.errstate(invalid="ignore"):
        err_mn = np.where(np.isfinite(cf - mf), (cf - mf) * 1e3, np.nan)
    sigma_mn = np.where(np.isfinite(sigma), sigma * 1e3, 0.0)
    axes = _shown_axes(mf, cf, cd, np.nan_to_num(md))
    width = 0.6 / len(axes)
    offsets = {a: (k - (len(axes) - 1) / 2) * width for k, a in enumerate(axes)}
    colours = {0: "tab:blue", 1: "tab:orange", 2: "tab:green"}
    ticks = []
    for r, m, c, s in zip(rows, mf, cf, sigma, strict=True):
        pct, _ = force_error_pct(m, c, s)
        ticks.append(
            f"{r.step}: {load_label(m, n <= MAX_STEPS_WITH_COMPONENTS)}\n"
            + (f"{pct:.3g} %" if pct is not None else _no_pct(m, c))
        )

    samples = np.array([max(r.samples, 1) for r in rows], dtype=float)
    for a in axes:
        force_ax.errorbar(
            x + offsets[a],
            err_mn[:, a],
            yerr=sigma_mn[:, a],
            fmt="o",
            ms=5,
            capsize=3,
            lw=0.8,
            color=colours[a],
            label=_AXES[a],
        )
        # The mean's own 1 sigma, sigma / sqrt(n): whether CF's offset from MF is more than noise.
        force_ax.errorbar(
            x + offsets[a],
            err_mn[:, a],
            yerr=sigma_mn[:, a] / np.sqrt(samples),
            fmt="none",
            lw=4,
            alpha=0.5,
            color=colours[a],
        )
    force_ax.axhline(0.0, color="black", lw=0.8)
    bad = [i for i in range(n) if not np.all(np.isfinite(err_mn[i, axes]))]
    for i in bad:
        force_ax.annotate("CF not finite", (x[i], 0.0), xytext=(0, 8), textcoords="offset points", ha="center")
    force_ax.set_xticks(x, ticks, fontsize=8)
    force_ax.set_xlim(-0.6, n - 0.4)
    force_ax.set_ylabel("CF \u2212 MF, mN")
    force_ax.set_title(
        "force error per step and axis; bars 1 \u03c3: thin, of the samples; thick, of their mean (\u03c3/\u221an)",
        fontsize=10,
    )
    force_ax.grid(axis="y", alpha=0.3)

    has_md = bool(np.isfinite(md).any())
    for a in axes:
        disp_ax.plot(x + offsets[a], cd[:, a] * 1e3, "x", ms=8, mew=1.5, color=colours[a])
        if has_md:
            disp_ax.plot(x + offsets[a], md[:, a] * 1e3, "o", ms=10, mfc="none", color=colours[a])
    disp_ax.axhline(0.0, color="black", lw=0.8)
    for i in range(n) if has_md else ():
        if np.all(np.isfinite(md[i])) and np.all(np.isfinite(cd[i])):
            said = f"|CD \u2212 MD|\n{np.linalg.norm(cd[i] - md[i]) * 1e6:.2g} \u00b5m"
        else:
            said = "no MD"
        disp_ax.annotate(
            said,
            (x[i], 1.0),
            xycoords=("data", "axes fraction"),
            xytext=(0, -4),
            textcoords="offset points",
            ha="center",
            va="top",
            fontsize=7,
        )
    if not has_md:
        disp_ax.text(
            0.5,
            0.97,
            "no MD measured: CD only",
            transform=disp_ax.transAxes,
            ha="center",
            va="top",
            fontsize=12,
            color="grey",
        )
    disp_ax.set_xticks(x, ticks, fontsize=8)
    disp_ax.set_xlim(-0.6, n - 0.4)
    disp_ax.margins(y=0.25)
    disp_ax.set_ylabel("tip displacement, mm")
    disp_ax.set_title("MD (measured) and CD (computed) per step and axis", fontsize=10)
    disp_ax.grid(axis="y", alpha=0.3)
    handles = [Line2D([], [], color=colours[a], marker="s", ls="", label=f"{_AXES[a]} axis") for a in axes]
    handles.append(Line2D([], [], color="grey", marker="x", ls="", ms=8, mew=1.5, label="CD"))
    if has_md:
        handles.append(Line2D([], [], color="grey", marker="o", mfc="none", ls="", ms=10, label="MD"))
    fig.legend(handles=handles, fontsize=9, loc="outside right center")
    return fig


def _replace(path: Path, write: Callable[[Path], None]) -> None:
    """Write ``path`` through a temporary file beside it, renamed over it: a kill leaves the old
    file or the new one, never half of one (the controller removes such leftovers at start)."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def process_identity(pid: int) -> str:
    """The boot and the start time (in clock ticks since boot) of process ``pid``: with its pid, a
    name no later process has, even after a reboot or a pid reused. "" where /proc cannot say."""
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text(encoding="ascii").strip()
        stat = Path(f"/proc/{pid}/stat").read_text(encoding="ascii")
        return f"{boot}:{stat.rsplit(')', 1)[1].split()[19]}"  # field 22, counted after the command's name
    except (OSError, IndexError):
        return ""


def _alive(pid: int, process: str = "") -> bool:
    """Whether process ``pid`` still runs and is the one that started the run (this one is never
    asked about its own runs: they are in memory)."""
    if pid == os.getpid():
        return False
    if process and process_identity(pid) != process:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class Experiments:
    """The bench's runs: one at a time, each holding the bench; live and recent ones in memory
    (at most MAX_RUNS_IN_MEMORY), every one on disk under ``folder``."""

    def __init__(self, bench: BenchController, capacity: int = MAX_RUNS_IN_MEMORY) -> None:
        self.bench, self.capacity = bench, capacity
        self._runs: dict[str, ExperimentRun] = {}  # oldest first
        self._lock = threading.Lock()

    @property
    def folder(self) -> Path:
        """Where the runs' folders are: DATA_DIR/<device id>/<mechanism>/runs."""
        return self.bench.dir / "runs"

    def begin(
        self,
        protocol: ExperimentProtocol,
        operator: Operator,
        notes: str = "",
        progress: Callable[[int, int], None] | None = None,
        settings: Settings | None = None,
    ) -> ExperimentRun:
        """A ``ready`` run holding the bench, its folder and metadata.json written; ``execute`` runs
        it. Conflict when the protocol is for another mechanism or the bench is held (naming by what)."""
        if protocol.mechanism != self.bench.mechanism:
            raise Conflict(
                f"protocol {protocol.name} is for {protocol.mechanism}; this bench is {self.bench.mechanism}"
            )
        run_id = _new_id()
        lease = self.bench.acquire(f"experiment {run_id} ({protocol.name})")
        try:
            cal = self.bench.active()
            meta = Metadata(
                run_id,
                protocol,
                self.bench.mechanism,
                self.bench.device_id,
                self.bench.pipeline.estimator.model,
                __version__,
                notes,
                operator.name,
                self.bench.describe_tare(),
                None if cal is None else records.dump(cal),
                configuration(settings) if settings is not None else {},
                _now(),
                None,
                "ready",
                "",
                os.getpid(),
                [],
                process_identity(os.getpid()),
            )
            folder = self.folder / f"{run_id}_{protocol.name}"
            folder.mkdir(parents=True, exist_ok=False)
            run = ExperimentRun(protocol, self.bench, operator, lease, meta, folder, progress)
            try:
                run._save()
            except BaseException:
                folder.rmdir()  # no folder without its metadata.json
                raise
        except BaseException:
            self.bench.release(lease)
            raise
        with self._lock:
            self._runs[run_id] = run
            finished = [i for i, r in self._runs.items() if r.state not in LIVE]
            while len(self._runs) > self.capacity and finished:
                self._runs.pop(finished.pop(0))
        return run

    def start(
        self,
        protocol: ExperimentProtocol,
        operator: Operator,
        notes: str = "",
        progress: Callable[[int, int], None] | None = None,
        settings: Settings | None = None,
    ) -> ExperimentRun:
        """``begin`` a run, then execute it in a daemon thread."""
        run = self.begin(protocol, operator, notes, progress, settings)
        threading.Thread(target=run.execute, daemon=True, name=f"experiment-{run.id}").start()
        return run

    def list(self) -> list[RunRecord]:
        """Every run, newest first: live and recent ones from memory, the others from their metadata.json."""
        with self._lock:
            found = {i: r.record() for i, r in self._runs.items()}
        for meta_file in self.folder.glob("*/metadata.json") if self.folder.is_dir() else ():
            if meta_file.parent.name.split("_", 1)[0] not in found and (rec := self._read(meta_file.parent)):
                found[rec.id] = rec
        return sorted(found.values(), key=lambda r: r.started_at, reverse=True)

    def get(self, run_id: str) -> RunRecord:
        """A run by id, live or past; NotFound when there is none."""
        if (run := self._runs.get(run_id)) is not None:
            return run.record()
        if _ID.match(run_id):
            for folder in self.folder.glob(f"{run_id}_*"):
                if (rec := self._read(folder)) is not None:
                    return rec
        raise NotFound(f"no experiment {run_id!r} in {self.folder}")

    def live(self, run_id: str) -> ExperimentRun:
        """The run ``run_id`` while it is ready or running; NotFound or Conflict (naming its state) else."""
        run = self._runs.get(run_id)
        if run is not None and run.state in LIVE:
            return run
        rec = self.get(run_id)
        if rec.state in LIVE:
            raise Conflict(f"experiment {run_id} is {rec.state} in another process: stop it there")
        raise Conflict(f"experiment {run_id} is {rec.state}: it has ended")

    def cancel(self, run_id: str) -> RunRecord:
        """Stop a live run as ``cancelled``; the run as it stands once it has ended (or after
        STOP_WAIT_S, still ending). Conflict naming the state of a run that has ended."""
        run = self.live(run_id)
        run.stop("cancelled", "cancelled over REST")
        run.wait(STOP_WAIT_S)
        return run.record()

    # builtins.list: in this class ``list`` is the method above.
    def confirm(self, run_id: str, index: int, measured_displacement: builtins.list[float] | None) -> RunRecord:
        """The REST operator has hung step ``index``'s weight (0-based)."""
        run = self.live(run_id)
        if not isinstance(run.operator, RestOperator):
            raise Conflict(f"experiment {run_id}'s loads are hung by the {run.operator.name}: nothing to confirm")
        if measured_displacement is not None:
            measured_displacement = self.bench.vector3(measured_displacement, "measured_displacement")
        try:
            run.operator.confirm(index, measured_displacement)
        except ExperimentError as exc:
            raise Conflict(str(exc)) from exc
        return run.record()

    def interrupt(self, reason: str, timeout: float = STOP_WAIT_S) -> None:
        """End every live run as ``interrupted`` (the service stopping), waiting up to ``timeout`` for each."""
        with self._lock:
            live = [r for r in self._runs.values() if r.state in LIVE]
        for run in live:
            run.stop("interrupted", reason)
        for run in live:
            run.wait(timeout)

    def _read(self, folder: Path) -> RunRecord | None:
        meta, _ = records.load(folder / "metadata.json", Metadata)  # a bad file is logged by records
        if meta is None:
            return None
        rec = RunRecord.of(meta, folder)
        if rec.state in LIVE and not _alive(meta.pid, meta.process):
            rec.state = "interrupted"
            rec.error = (
                f"its process (pid {meta.pid}) ended before the run did (killed, or the machine stopped); "
                f"metadata.json holds the {rec.steps_done} steps done"
            )
        return rec
