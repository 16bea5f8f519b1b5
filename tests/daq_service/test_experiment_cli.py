from __future__ import annotations

import json
import subprocess

import pyarrow.parquet as pq
import pytest

from ..conftest import daq_command

pytestmark = pytest.mark.hil


def test_bench_i_on_the_simulator_within_one_percent(tmp_path):
    p = subprocess.run(daq_command("experiment", "--protocol", "bench_i", "--sim", "--data-dir", str(tmp_path),
                                   "--notes", "CI run"), capture_output=True, text=True, timeout=300, check=False)
    assert p.returncode == 0, p.stderr
    assert "[#####] step 5/5" in p.stderr
    folder = next((tmp_path / "runs").iterdir())
    table = pq.read_table(folder / "table.parquet").to_pydict()
    assert table["mf_n"] == [6.46, 7.48, 8.49, 9.85, 10.94]
    assert all(e < 1.0 for e in table["force_error_pct"])
    assert all(e < 1e-5 for e in table["displacement_error_m"])
    assert (folder / "table.csv").read_text().startswith('"step"')
    assert (folder / "plot.png").stat().st_size > 10_000
    meta = json.loads((folder / "metadata.json").read_text())
    assert meta["mechanism"] == "mm2_bench_i" and meta["notes"] == "CI run" and meta["software_version"]
    assert meta["tare"]["source"] == "measured" and "token" not in meta["configuration"]


def test_an_unknown_protocol_is_a_clear_error(tmp_path):
    p = subprocess.run(daq_command("experiment", "--protocol", "bench_iii", "--sim", "--data-dir", str(tmp_path)),
                       capture_output=True, text=True, timeout=60, check=False)
    assert p.returncode == 2 and "no packaged protocol 'bench_iii'; known: bench_i, bench_ii" in p.stderr


def test_a_kill_in_the_middle_of_an_experiment_keeps_the_steps_measured(tmp_path):
    import os
    import signal
    import time

    from daq_service.store import read_json

    p = subprocess.Popen(daq_command("experiment", "--protocol", "bench_ii", "--sim", "--data-dir", str(tmp_path)),
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        rows = None
        while time.monotonic() < deadline:
            found = list((tmp_path / "runs").glob("*/rows.json")) if (tmp_path / "runs").exists() else []
            if found:
                doc, _ = read_json(found[0])
                if doc and len(doc["rows"]) >= 3:
                    rows = found[0]
                    break
            time.sleep(0.05)
        assert rows is not None, "no step recorded in time"
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
    doc, warning = read_json(rows)
    assert warning == "" and doc["state"] == "running" and 3 <= len(doc["rows"]) < 7
    assert all(r["force_error_pct"] < 1.0 for r in doc["rows"])  # what was measured is whole and kept
