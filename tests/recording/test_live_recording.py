"""One 30 s recording at 1 kHz on the simulator (bench II's loads), read back and replayed."""

from __future__ import annotations

import json
import subprocess
import tomllib
from pathlib import Path

import numpy as np
import pyarrow.csv as pacsv
import pytest
from mcap.reader import make_reader

import daq_service
from estimators.mechanism import load_mechanism, parse_mechanism
from simulated_hw.schedule import make_schedule
from tests.conftest import daq_command
from tests.recording.helpers import NS, decoded, forces, raw_seqs, stopped_samples

SECONDS = 30
RATE = 1000


@pytest.fixture(scope="module")
def live(tmp_path_factory) -> tuple[Path, int, str]:
    folder = tmp_path_factory.mktemp("live")
    path = folder / "live.mcap"
    out = subprocess.run(
        daq_command(
            "run", "--rate", str(RATE), "--duration", str(SECONDS), "--schedule", "bench_ii",
            "--no-api", "--no-zenoh", "--quiet", "--record", str(path), "--data-dir", str(folder / "data"),
        ),
        check=False, capture_output=True, text=True, timeout=SECONDS + 120,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    return path, stopped_samples(out.stderr), out.stderr


def test_every_sample_recorded_consecutively(live) -> None:
    """The raw channel holds every sample the service counted, seqs consecutive from its first."""
    path, n, stderr = live
    seqs = raw_seqs(path)
    assert n >= SECONDS * RATE * 0.9  # the simulator paces at its rate: about 30,000 (a count, not a rate)
    assert len(seqs) == n, stderr
    assert seqs == list(range(seqs[0], seqs[0] + n))
    assert f"recorded: {n} samples" in stderr and "0 dropped by the recorder" in stderr


def test_every_reading_on_the_ros2_channels(live) -> None:
    """Each sample's WrenchStamped, PoseStamped and JointState, decoded with mcap_ros2, by its seq."""
    path, n, _ = live
    seqs = raw_seqs(path)
    for topic in ("measured_cf", "measured_cp", "measured_js"):
        assert sorted(decoded(path, f"{NS}/{topic}")) == seqs, topic
    js = decoded(path, f"{NS}/measured_js")[seqs[100]]
    assert list(js.name) == list(load_mechanism("mm2_bench_ii").cable_names)
    assert decoded(path, f"{NS}/operating_state")  # at least the start's ENABLED
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()  # a clean stop: finished, with its summary
        assert reader.get_header().profile == "ros2"
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count >= 4 * n  # raw, measured_cf, _cp, _js per sample


def test_forces_follow_the_simulated_loads(live) -> None:
    """Recorded valid wrenches against the simulator's schedule at each sample's device time."""
    path, _, _ = live
    mech = load_mechanism("mm2_bench_ii")
    schedule = make_schedule("bench_ii", mech.planar)
    raw = {s: None for s in raw_seqs(path)}
    cf = decoded(path, f"{NS}/measured_cf")
    errors = []
    for seq in raw:
        w = cf[seq]
        if w.header.stamp.sec == 0:  # invalid: CRTK's zero stamp
            continue
        truth = schedule.force_at(seq / RATE)
        errors.append(np.linalg.norm(np.array([w.wrench.force.x, w.wrench.force.y, w.wrench.force.z]) - truth))
    assert len(errors) > 0.9 * len(raw)
    assert max(np.linalg.norm(s.force) for s in schedule.steps) > 1.0  # loads that change
    assert np.median(errors) < 0.05


def test_context_in_metadata_and_attachments(live) -> None:
    path, _, _ = live
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        att = {a.name: a for a in reader.iter_attachments()}
    assert meta["miri_daq"]["software_version"] == daq_service.__version__
    assert meta["miri_daq"]["mechanism"] == "mm2_bench_ii"
    assert set(att) == {"mechanism.toml", "settings.json", "tare.json", "calibration.json"}
    mech = parse_mechanism(tomllib.loads(att["mechanism.toml"].data.decode()))
    assert mech.cable_names == load_mechanism("mm2_bench_ii").cable_names
    settings = json.loads(att["settings.json"].data)
    assert "token" not in settings and settings["rate_hz"] == RATE and settings["driver"]["schedule"] == "bench_ii"
    tare = json.loads(att["tare.json"].data)
    assert tare["source"] == "model" and len(tare["offsets_m"]) == mech.n_cables
    assert json.loads(att["calibration.json"].data) == {"fit": None}
    with open(path, "rb") as f:
        schemas = {s.name: s for s in make_reader(f).get_summary().schemas.values()}
    raw_schema = json.loads(schemas["miri_daq/RawSample"].data)
    assert schemas["miri_daq/RawSample"].encoding == "jsonschema" and "values_m" in raw_schema["required"]
    assert schemas["geometry_msgs/msg/WrenchStamped"].encoding == "ros2msg"


def _replay(src: Path, dst: Path, *extra: str) -> str:
    out = subprocess.run(
        daq_command("replay", str(src), "--output", str(dst), *extra),
        check=False,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    return out.stderr


def test_replay_matches_live_to_a_nanonewton(live, tmp_path) -> None:
    path, n, _ = live
    said = _replay(path, tmp_path / "out.csv")
    assert f"{n} samples" in said
    table = pacsv.read_csv(tmp_path / "out.csv")
    seqs = table["seq"].to_numpy()
    assert list(seqs) == raw_seqs(path)
    replayed = np.column_stack([table[c].to_numpy() for c in ("fx", "fy", "fz")])
    recorded = forces(path)
    live_f = np.array([recorded[s] for s in seqs])
    np.testing.assert_allclose(replayed, live_f, rtol=0, atol=1e-9, equal_nan=True)
    assert np.abs(live_f).max() > 1.0  # loads, not a bench at rest


def test_replay_with_another_model_differs(live, tmp_path) -> None:
    path, _, _ = live
    _replay(path, tmp_path / "paper.parquet", "--model", "paper")
    import pyarrow.parquet as pq

    table = pq.read_table(tmp_path / "paper.parquet")
    seqs = table["seq"].to_numpy()
    paper = np.column_stack([table[c].to_numpy() for c in ("fx", "fy", "fz")])
    recorded = forces(path)
    exact = np.array([recorded[s] for s in seqs])
    both = np.isfinite(paper).all(axis=1) & np.isfinite(exact).all(axis=1)
    assert both.sum() > 0.5 * len(seqs)
    assert np.abs(paper[both] - exact[both]).max() > 1e-3


def test_replay_to_mcap_has_the_same_ros2_channels(live, tmp_path) -> None:
    path, _, _ = live
    _replay(path, tmp_path / "again.mcap")
    again, recorded = forces(tmp_path / "again.mcap"), forces(path)
    assert sorted(again) == sorted(recorded)
    diff = max(np.nanmax(np.abs(again[s] - recorded[s])) if np.isfinite(recorded[s]).all() else 0.0 for s in again)
    assert diff <= 1e-9
