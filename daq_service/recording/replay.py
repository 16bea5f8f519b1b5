"""Re-processing an MCAP recording (``daq_service.recording.recorder``): its raw samples through the live
pipeline's own ``Pipeline.process`` (a Pipeline without its thread; its driver never opened),
with the recording's context: the mechanism from the attached file's text, the model, declared
noise and resolution, validity, stiffness uncertainty and limits from the attached settings, and
each tare and calibration from the sample it applied to live. So the readings are the live ones,
to the last bit, when nothing is overridden; ``mechanism``, ``model`` or ``calibration`` replace
the recording's.

The output by its extension: CSV or Parquet (``estimate``'s columns, with seq and times first),
or MCAP (the recording's channels, made again from the replayed readings).
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from daq_service.bench.calibration import Fit
from daq_service.gravity.sources import DriverGravity, FixedGravity
from daq_service.pipeline import Pipeline
from daq_service.reading import Reading
from daq_service.recording.recorder import CALIBRATION_SCHEMA, TARE_SCHEMA, Context, McapRecorder
from daq_service.sinks.filters import Limits
from drivers.base import DriverCounters, DriverError, Sample
from drivers.mcap_replay import CUT_SHORT, RAW_SCHEMA, RecordingError, check_recording, raw_samples
from estimators.estimator import Estimator, Reference
from estimators.mechanism import Mechanism, MechanismError, load_mechanism, parse_mechanism

OUTPUTS = (".csv", ".parquet", ".mcap")


@dataclass
class Recording:
    """What a recording holds beside its raw samples."""

    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    # (seq, offsets m, source, the estimator's reference: gravity, mass_kg, com_m; None in older files)
    tares: list[tuple[int, np.ndarray, str, dict[str, Any] | None]] = field(default_factory=list)
    calibrations: list[tuple[int, Fit | None]] = field(default_factory=list)
    raw_messages: int = 0
    truncated: str = ""  # why the file ended early (a kill), "" when it was finished

    def settings(self) -> dict[str, Any]:
        if "settings.json" not in self.attachments:
            raise RecordingError(f"{self.path}: no settings.json attached: not a recording of daq-service run --record")
        out: dict[str, Any] = json.loads(self.attachments["settings.json"])
        return out

    def mechanism(self) -> Mechanism:
        text = self.attachments.get("mechanism.toml")
        if text is None:
            raise RecordingError(f"{self.path}: no mechanism attached: give one with --mechanism")
        name = self.metadata.get("miri_daq", {}).get("mechanism_file", "mechanism.toml")
        return parse_mechanism(tomllib.loads(text.decode("utf-8")), source=f"{self.path}:{name}")


def read_recording(path: str | Path) -> Recording:
    """A recording's metadata, attachments and context changes (one linear pass; a tail cut short
    by a kill ends the pass, noted in ``truncated``)."""
    rec = Recording(check_recording(path))
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(rec.path, "rb") as f:
        records = StreamReader(f).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except CUT_SHORT as exc:
                rec.truncated = f"{type(exc).__name__}: {exc}".rstrip(": ")
                break
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Metadata):
                rec.metadata.setdefault(record.name, record.metadata)
            elif isinstance(record, Attachment):
                rec.attachments.setdefault(record.name, record.data)
            elif isinstance(record, Message) and record.channel_id in channels:
                schema = schemas.get(channels[record.channel_id].schema_id)
                name = schema.name if schema is not None else ""
                if name == RAW_SCHEMA:
                    rec.raw_messages += 1
                elif name == TARE_SCHEMA:
                    d = json.loads(record.data)
                    offsets = np.array([np.nan if x is None else x for x in d["offsets_m"]], dtype=float)
                    reference = (d.get("tare") or {}).get("reference")
                    rec.tares.append((int(d["seq"]), offsets, str(d.get("source", "measured")), reference))
                elif name == CALIBRATION_SCHEMA:
                    d = json.loads(record.data)
                    rec.calibrations.append((int(d["seq"]), None if d["fit"] is None else Fit.from_dict(d["fit"])))
    if rec.raw_messages == 0:
        raise RecordingError(
            f"{rec.path}: no raw samples in it (no {RAW_SCHEMA} channel with messages): give a recording made "
            "with daq-service run --record"
        )
    return rec


def load_calibration(path: Path) -> Fit:
    """A calibration JSON as the bench stores it (``calibrations/<id>.json``: its ``fit``), or a fit alone."""
    try:
        d = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"--calibration {path}: no such file: give a calibration JSON the bench saved") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"--calibration {path}: not JSON ({exc}): give a calibration JSON the bench saved") from None
    fit = d.get("fit", d) if isinstance(d, dict) else None
    if fit is None:
        raise ValueError(f"--calibration {path}: the calibration has no fit yet: fit it first (calibrate fit)")
    try:
        return Fit.from_dict(fit)
    except TypeError as exc:
        raise ValueError(f"--calibration {path}: not a calibration's fit ({exc})") from None


class _NoDriver:
    """The replay pipeline's driver: never opened (samples come from the file)."""

    def __init__(self, channel_names: tuple[str, ...]) -> None:
        self.channel_names = channel_names
        self.counters = DriverCounters()

    def open(self) -> None:
        raise DriverError("a replay's pipeline has no driver to open")

    def read(self, timeout: float) -> Sample | None:
        raise DriverError("a replay's pipeline has no driver to read")

    def close(self) -> None:
        pass


@dataclass
class Replayer:
    """The recording's (or the overriding) context, and a pipeline to run samples through."""

    recording: Recording
    mechanism: Mechanism
    settings: dict[str, Any]  # what the readings are computed with (the recording's, overridden)
    pipeline: Pipeline
    calibration: Fit | None = None  # --calibration: every sample, instead of the recorded ones
    mechanism_text: str = ""
    _references: dict[str, Reference] = field(default_factory=dict)

    def reference(self, d: dict[str, Any]) -> Reference:
        """The estimator's reference a tare message names (solved once per distinct one)."""
        key = json.dumps(d, sort_keys=True)
        if key not in self._references:
            est = self.pipeline.estimator
            self._references[key] = est.reference(np.asarray(d["gravity"], float), d["mass_kg"], np.asarray(d["com_m"]))
        return self._references[key]

    def readings(self) -> Any:
        """Every raw sample's reading, in the recording's order."""
        pipe, rec = self.pipeline, self.recording
        tares, cals = sorted(rec.tares, key=lambda t: t[0]), sorted(rec.calibrations, key=lambda c: c[0])
        it, ic, first = 0, 0, True
        if self.calibration is not None:
            pipe.correction, cals = self.calibration, []
        for sample in raw_samples(rec.path, self.mechanism.cable_names):
            while it < len(tares) and tares[it][0] <= sample.seq:
                _, offsets, source, reference = tares[it]
                # The balance the zero was taken at (its gravity, A's body); older files: the one in use.
                ref = self.reference(reference) if reference is not None else pipe.reference
                # The model's zero at the start is the pipeline's own: live, no reset came with it.
                if not (first and source == "model" and np.array_equal(offsets, pipe.model_offsets)):
                    pipe.set_zero(offsets, ref)
                elif ref is not pipe.estimator.ref:
                    pipe.set_zero(pipe.offsets, ref)
                    pipe.estimator.use(ref)
                it += 1
            while ic < len(cals) and cals[ic][0] <= sample.seq:
                pipe.correction = cals[ic][1]
                ic += 1
            first = False
            yield pipe.process(sample)


def replayer(
    path: str | Path,
    mechanism: str | Path | None = None,
    model: str | None = None,
    calibration: Path | None = None,
) -> Replayer:
    from daq_service.service import declared_noise
    from daq_service.settings import Settings

    rec = read_recording(path)
    recorded = rec.settings()
    if mechanism is not None:
        mech = load_mechanism(mechanism)
        from daq_service.recording.recorder import mechanism_source

        text = mechanism_source(mechanism)[1]
    else:
        mech = rec.mechanism()
        text = rec.attachments["mechanism.toml"].decode("utf-8")
    over = {**recorded, **({"model": model} if model else {}), "mechanism": str(mechanism or mech.name)}
    over.pop("record", None)
    s = Settings(**over)
    noise, resolution = declared_noise(s, mech)
    est = Estimator(
        mech, s.model, noise, resolution, s.validity.config(), np.asarray(s.driver.stiffness_uncertainty, float)
    )
    # Each raw sample carries the gravity it was estimated under (the file's for older recordings).
    pipe = Pipeline(_NoDriver(mech.cable_names), est, gravity=DriverGravity(FixedGravity(est.ref.gravity)))
    lim = s.limits
    if lim.force_n or lim.torque_nm:
        from daq_service.service import _per_axis

        pipe.limits = Limits(_per_axis(lim.force_n), _per_axis(lim.torque_nm))
    fit = load_calibration(calibration) if calibration is not None else None
    return Replayer(rec, mech, s.model_dump(mode="json", exclude={"token"}), pipe, fit, text)


@dataclass
class ReplayResult:
    samples: int
    output: Path
    truncated: str
    gaps: int  # samples missing by seq in the recording

    def summary(self) -> str:
        cut = (
            f"; the recording ends early ({self.truncated}): replayed up to its last complete chunk"
            if self.truncated
            else ""
        )
        gaps = f"; {self.gaps} samples missing by seq" if self.gaps else ""
        return f"{self.samples} samples -> {self.output}{gaps}{cut}"


COLUMNS = (
    ("f", "force"),
    ("m", "torque"),
    ("tip_d", "displacement"),
)


def _table(readings: list[Reading]) -> pa.Table:
    n = len(readings)
    out: dict[str, Any] = {
        "seq": np.fromiter((r.seq for r in readings), np.int64, n),
        "t": np.fromiter((r.sample.t_wall for r in readings), float, n),
        "t_device": np.fromiter((r.sample.t_device for r in readings), float, n),
        "status": np.fromiter((int(r.sample.status) for r in readings), np.int64, n),
    }
    for prefix, attr in COLUMNS:
        a = np.array([getattr(r, attr) for r in readings], dtype=float).reshape(n, 3)
        for i, axis in enumerate("xyz"):
            out[f"{prefix}{axis}"] = a[:, i]
    out["valid"] = np.fromiter((r.valid for r in readings), bool, n)
    sig = np.array(
        [r.sigma_force if r.sigma_force is not None else np.full(3, np.nan) for r in readings], dtype=float
    ).reshape(n, 3)
    for i, axis in enumerate("xyz"):
        out[f"sigma_f{axis}"] = sig[:, i]
    out["residual_m"] = np.fromiter((r.estimate.residual_m for r in readings), float, n)
    out["chi2"] = np.fromiter((r.estimate.chi2 for r in readings), float, n)
    out["iterations"] = np.fromiter((r.estimate.iterations for r in readings), np.int64, n)
    out["reason"] = pa.array([r.reason for r in readings], pa.string())
    raw = np.array([r.estimate.force for r in readings], dtype=float).reshape(n, 3)
    for i, axis in enumerate("xyz"):
        out[f"f{axis}_uncalibrated"] = raw[:, i]
    return pa.table(out)


def replay_recording(
    path: str | Path,
    output: str | Path,
    mechanism: str | Path | None = None,
    model: str | None = None,
    calibration: Path | None = None,
) -> ReplayResult:
    """Replay ``path`` to ``output`` (.csv, .parquet or .mcap)."""
    output = Path(output)
    if output.suffix.lower() not in OUTPUTS:
        raise ValueError(f"--output {output}: give a file ending in .csv, .parquet or .mcap")
    if not output.parent.is_dir():
        raise ValueError(f"--output {output}: the folder {output.parent} does not exist; create it first")
    if output.exists():
        raise ValueError(f"--output {output}: the file exists and is kept; give another name, or move it away")
    try:
        rp = replayer(path, mechanism, model, calibration)
    except (tomllib.TOMLDecodeError, MechanismError) as exc:
        raise RecordingError(f"{path}: its mechanism cannot be used ({exc}): give one with --mechanism") from None
    n, gaps, last = 0, 0, None
    if output.suffix.lower() == ".mcap":
        from daq_service import __version__

        s = rp.settings
        context = Context(
            str(s["device_id"]),
            rp.mechanism,
            rp.recording.metadata.get("miri_daq", {}).get("mechanism_file", "mechanism.toml"),
            rp.mechanism_text,
            s,
            __version__,
            rp.pipeline.model_offsets,
        )
        recorder = McapRecorder(output, context)
        try:
            for r in rp.readings():
                recorder.handle(r)
                gaps += 0 if last is None else max(r.seq - last - 1, 0)
                n, last = n + 1, r.seq
        finally:
            recorder.close()
    else:
        # In parts of PART_ROWS readings, each written as it is made: a long recording needs no
        # more memory than a short one.
        parquet = output.suffix.lower() == ".parquet"
        writer: pq.ParquetWriter | pacsv.CSVWriter | None = None
        part: list[Reading] = []
        try:
            for r in rp.readings():
                part.append(r)
                gaps += 0 if last is None else max(r.seq - last - 1, 0)
                n, last = n + 1, r.seq
                if len(part) == PART_ROWS:
                    writer = _write_part(writer, _table(part), output, parquet)
                    part = []
            if part or writer is None:
                writer = _write_part(writer, _table(part), output, parquet)
        finally:
            if writer is not None:
                writer.close()
    return ReplayResult(n, output, rp.recording.truncated, gaps)


PART_ROWS = 50_000


def _write_part(
    writer: pq.ParquetWriter | pacsv.CSVWriter | None, table: pa.Table, output: Path, parquet: bool
) -> pq.ParquetWriter | pacsv.CSVWriter:
    if writer is None:
        writer = (
            pq.ParquetWriter(output, table.schema, use_dictionary=["reason"])
            if parquet
            else pacsv.CSVWriter(output, table.schema)
        )
    writer.write_table(table)
    return writer
