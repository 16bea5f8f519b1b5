from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from daq_service.store import read_json

from ..conftest import daq_command, wait_until

pytestmark = pytest.mark.hil


def test_bench_i_on_the_simulator_within_one_percent(tmp_path):
    p = subprocess.run(
        daq_command("experiment", "--protocol", "bench_i", "--sim", "--data-dir", str(tmp_path), "--notes", "CI run"),
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert p.returncode == 0, p.stderr
    assert "[#####] step 5/5" in p.stderr
    folder = next((tmp_path / "bench" / "mm2_bench_i" / "runs").iterdir())  # DATA_DIR/<device>/<mechanism>/runs
    table = pq.read_table(folder / "table.parquet").to_pydict()
    assert table["mf_norm_n"] == [6.46, 7.48, 8.49, 9.85, 10.94]
    assert table["mf_y_n"] == [-6.46, -7.48, -8.49, -9.85, -10.94] and table["mf_x_n"] == table["mf_z_n"] == [0.0] * 5
    assert all(e < 1.0 for e in table["force_err_pct"]) and table["force_err_pct_note"] == [""] * 5
    assert all(e < 1e-5 for e in table["disp_err_norm_m"])
    assert (folder / "table.csv").read_text().startswith('"step"')
    assert (folder / "plot.png").stat().st_size > 10_000
    meta = json.loads((folder / "metadata.json").read_text())
    # The table's vectors are the rows' (metadata.json, REST): per axis, MF the load hung.
    for r, i in zip(meta["rows"], range(5), strict=True):
        for k, a in enumerate("xyz"):
            assert table[f"cf_{a}_n"][i] == r["cf_n"][k] and table[f"md_{a}_m"][i] == r["md_m"][k]
            assert table[f"cd_{a}_m"][i] == r["cd_m"][k] and table[f"mf_{a}_n"][i] == r["mf_n"][k]
    assert meta["mechanism"] == "mm2_bench_i" and meta["notes"] == "CI run" and meta["software_version"]
    assert meta["tare"]["source"] == "measured" and "token" not in meta["configuration"]
    assert meta["state"] == "completed" and meta["error"] == "" and len(meta["rows"]) == 5 and meta["finished_at"]
    assert not (folder / "rows.json").exists()  # metadata.json has the rows
    # The run's recording: every sample from its start to its end, its own tare at the seq it took
    # effect, and a replay of it to the recorded forces.
    from daq_service.recording.replay import replay_recording
    from tests.recording.helpers import NS, forces, linear_messages, raw_seqs

    seqs = raw_seqs(folder / "run.mcap")
    assert len(seqs) > 1000 and seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    msgs, tail = linear_messages(folder / "run.mcap")
    assert tail == "", "finished, with its summary"
    tares = [json.loads(m.data) for _, c, m in msgs if c.topic == f"{NS}/context/tare"]
    assert [t["source"] for t in tares] == ["model", "measured"]  # a fresh data folder: the model's, then the run's
    assert tares[-1]["offsets_m"] == meta["tare"]["offsets_m"] and seqs[0] < tares[-1]["seq"] <= seqs[-1]
    replay_recording(folder / "run.mcap", tmp_path / "replayed.csv")
    with open(tmp_path / "replayed.csv") as f:
        replayed = {int(r["seq"]): [float(r[k]) for k in ("fx", "fy", "fz")] for r in csv.DictReader(f)}
    recorded = forces(folder / "run.mcap")
    assert set(replayed) == set(recorded) == set(seqs)
    # A run's recording begins mid-stream: its first samples were solved live from a warm start the
    # file does not hold (to 1e-6 N); from the run's tare on, which resets it, the same to 1e-9 N.
    err = {s: max(abs(a - b) for a, b in zip(replayed[s], recorded[s], strict=True)) for s in seqs}
    assert max(err.values()) < 1e-6
    assert max(e for s, e in err.items() if s >= tares[-1]["seq"]) < 1e-9


def test_a_zero_load_step_has_no_error_percentage_and_is_plotted(tmp_path):
    """A protocol with a zero load among its steps: the table says why it has no error % (rather
    than 3e10 %), and the plot is drawn, readable, at its size."""
    from PIL import Image

    from daq_service.bench.experiments import PLOT_DPI, PLOT_SIZE_IN

    protocol = tmp_path / "with_zero.toml"
    protocol.write_text(
        'name = "with_zero"\nmechanism = "mm2_bench_ii"\n'
        "[[step]]\nforce = [0.0, 0.0, -2.0]\n[[step]]\nforce = [0.0, 0.0, 0.0]\n[[step]]\nforce = [1.0, 0.0, -3.0]\n"
    )
    p = _experiment(protocol, tmp_path)
    assert p.returncode == 0, p.stderr
    folder = next(_runs(tmp_path).iterdir())
    with (folder / "table.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["mf_norm_n"] for r in rows] == ["2", "0", "3.1622776601683795"]
    assert rows[1]["force_err_pct"] == "" and "no load" in rows[1]["force_err_pct_note"]
    assert float(rows[1]["force_err_norm_n"]) < 0.01  # the error is still there, in N
    assert all(float(rows[i]["force_err_pct"]) < 1.0 for i in (0, 2))
    with Image.open(folder / "plot.png") as im:
        assert im.format == "PNG"
        assert im.size == (round(PLOT_SIZE_IN[0] * PLOT_DPI), round(PLOT_SIZE_IN[1] * PLOT_DPI))
    # metadata.json (what REST serves) has null there too, and the terminal's table a dash.
    meta, _ = read_json(folder / "metadata.json")
    assert [r["force_error_pct"] is None for r in meta["rows"]] == [False, True, False]
    zero_line = next(line.split() for line in p.stdout.splitlines() if line.split()[:1] == ["2"])
    assert zero_line[3] == "-", p.stdout


def test_a_short_force_on_a_spatial_bench_is_refused_when_the_protocol_loads(tmp_path):
    """`force = [0, 0]` for bench II was padded to (0, 0, 0), and the run reported 3e10 %."""
    protocol = tmp_path / "short.toml"
    protocol.write_text('name = "short"\nmechanism = "mm2_bench_ii"\n[[step]]\nforce = [0.0, -2.0]\n')
    p = _experiment(protocol, tmp_path)
    assert p.returncode == 2, p.stderr
    line = p.stderr.strip().splitlines()[-1]
    assert line.startswith(f"daq-service: error: {protocol}: key 'step[0].force'") and "give 3 numbers" in line
    assert not _runs(tmp_path).exists()  # nothing was run


def test_an_unknown_protocol_is_a_clear_error(tmp_path):
    p = subprocess.run(
        daq_command("experiment", "--protocol", "bench_iii", "--sim", "--data-dir", str(tmp_path)),
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert p.returncode == 2 and "no packaged protocol 'bench_iii'; known: bench_i, bench_ii" in p.stderr


def _experiment(protocol: Path, data_dir: Path) -> subprocess.CompletedProcess:
    """``daq-service experiment`` of a protocol file on the simulator, to its end."""
    return subprocess.run(
        daq_command("experiment", "--protocol", str(protocol), "--sim", "--data-dir", str(data_dir)),
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )


def _runs(data_dir: Path) -> Path:
    return data_dir / "bench" / "mm2_bench_ii" / "runs"


def _wait_for_steps(data_dir: Path, proc: subprocess.Popen, steps: int) -> Path:
    """The run's folder once its metadata.json holds ``steps`` steps."""

    def found():
        assert proc.poll() is None, proc.stderr.read()
        for meta in _runs(data_dir).glob("*/metadata.json") if _runs(data_dir).exists() else ():
            doc, _ = read_json(meta)
            if doc and len(doc["rows"]) >= steps:
                return meta.parent
        return None

    return wait_until(found, timeout=120)


def test_a_kill_in_the_middle_of_an_experiment_keeps_the_steps_measured(tmp_path):
    from daq_service.service import Service
    from daq_service.settings import load_settings

    p = subprocess.Popen(
        daq_command("experiment", "--protocol", "bench_ii", "--sim", "--data-dir", str(tmp_path)),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        folder = _wait_for_steps(tmp_path, p, 3)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
    doc, warning = read_json(folder / "metadata.json")
    assert warning == "" and doc["state"] == "running" and 3 <= len(doc["rows"]) < 7
    assert all(r["force_error_pct"] < 1.0 for r in doc["rows"])  # what was measured is whole and kept
    # The table is written before metadata.json: it holds every step that holds, and at most the next.
    with open(folder / "table.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    assert len(doc["rows"]) <= len(table) <= len(doc["rows"]) + 1
    assert [float(t["cf_x_n"]) for t in table[: len(doc["rows"])]] == [r["cf_n"][0] for r in doc["rows"]]
    # Read back, a run whose process is gone is not "running": it was interrupted.
    listed = Service(load_settings(None, data_dir=tmp_path, zenoh={"enabled": False})).bench.experiments.list()
    assert [(r.id, r.state, r.steps_done) for r in listed] == [(doc["id"], "interrupted", len(doc["rows"]))]
    assert f"pid {p.pid}" in listed[0].error


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_ctrl_c_or_sigterm_ends_the_run_interrupted_with_its_steps_saved(tmp_path, sig, code):
    p = subprocess.Popen(
        daq_command("experiment", "--protocol", "bench_ii", "--sim", "--data-dir", str(tmp_path)),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        folder = _wait_for_steps(tmp_path, p, 1)
        p.send_signal(sig)
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == code, err
    said = [line for line in err.splitlines() if line.startswith("daq-service: experiment")]
    assert len(said) == 1 and "interrupted" in said[0] and str(folder) in said[0], err
    meta = json.loads((folder / "metadata.json").read_text())
    assert meta["state"] == "interrupted" and signal.Signals(sig).name in meta["error"] and meta["finished_at"]
    assert 1 <= len(meta["rows"]) < 7
    table = pq.read_table(folder / "table.parquet").to_pydict()
    assert table["step"] == [r["step"] for r in meta["rows"]]
    assert len((folder / "table.csv").read_text().strip().splitlines()) == 1 + len(meta["rows"])
    assert (folder / "plot.png").stat().st_size > 10_000
    assert len([line for line in out.splitlines() if line[:4].strip().isdigit()]) == len(meta["rows"])


def test_a_run_waiting_for_the_operator_at_the_terminal_ends_at_ctrl_c(procs, tmp_path):
    """On hardware (the simulator behind a serial link) the terminal asks for each weight: two
    answers typed at once are two answers, and a Ctrl-C while it waits for the third ends the run."""
    dev = procs.start("sim", "--serial-link", "--schedule", "none")
    path = dev.stdout.readline().split(": ", 1)[1].strip()
    p = subprocess.Popen(
        daq_command("experiment", "--protocol", "bench_ii", "--serial", path, "--data-dir", str(tmp_path)),
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        p.stdin.write("\n1.5 0 -1\n")  # the weights are off; step 1 hung, with its MD in mm
        p.stdin.flush()
        folder = _wait_for_steps(tmp_path, p, 1)
        p.send_signal(signal.SIGINT)  # while step 2 waits for its weight, which will never come
        p.wait(60)
        err = p.stderr.read()
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err
    meta = json.loads((folder / "metadata.json").read_text())
    assert meta["state"] == "interrupted" and meta["operator"] == "terminal" and "step 2" in meta["error"]
    assert len(meta["rows"]) == 1 and meta["rows"][0]["md_m"] == pytest.approx([1.5e-3, 0.0, -1e-3])


def test_a_run_that_does_not_settle_fails_and_says_why(tmp_path):
    protocol = tmp_path / "never_still.toml"
    protocol.write_text(
        'name = "never_still"\nmechanism = "mm2_bench_ii"\nsettle_spread_n = 1e-9\n'
        "settle_timeout_s = 1.0\n[[step]]\nforce = [0.0, 0.0, -3.0]\n"
    )
    p = _experiment(protocol, tmp_path)
    assert p.returncode == 1, p.stderr
    assert "failed after 0 of 1 steps: step 1 (3.00 N): the reading did not settle within 1 s" in p.stderr
    folder = next(_runs(tmp_path).iterdir())
    meta = json.loads((folder / "metadata.json").read_text())
    assert meta["state"] == "failed" and "did not settle within 1 s" in meta["error"] and meta["rows"] == []
    assert meta["tare"]["source"] == "measured"  # the run's own tare, taken before the step
    assert not (folder / "table.csv").exists()  # no step done: no table
