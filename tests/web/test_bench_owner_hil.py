"""The bench has one owner: its zeros kept and rolled back, averages as jobs, the simulated load
under the controller, and two devices of one design on one data directory kept apart."""

from __future__ import annotations

import json
import time

import httpx
import numpy as np
import pytest

from daq_service.bench.controller import BenchController, Conflict
from daq_service.pipeline import Pipeline, wait_for_samples
from drivers.sim import SimDriver
from estimators import Estimator, load_mechanism

from ..conftest import daq_command, wait_until
from .test_bench_api_hil import AUTH, TOKEN, Bench

pytestmark = pytest.mark.hil
MECH = load_mechanism("mm2_bench_ii")


def test_the_default_service_holds_the_bench_unloaded_and_says_so(procs, tmp_path):
    from ..conftest import free_port

    port = free_port()
    proc = procs.start(
        "run",
        "--api-port",
        str(port),
        "--no-zenoh",
        "--quiet",
        "--duration",
        "60",
        "--data-dir",
        str(tmp_path),
        "--token",
        TOKEN,
    )
    base = f"http://127.0.0.1:{port}/api/v1"
    wait_until(lambda: _answers(base, proc), timeout=40)
    load = httpx.get(base + "/sim/load", timeout=5).json()
    assert load == {"force": None, "hung": [0.0, 0.0, 0.0], "schedule": "none"}
    r = httpx.post(base + "/tare", json={"samples": 200}, headers=AUTH, timeout=30)
    assert r.status_code == 200, r.text
    proc.terminate()
    err = proc.communicate(timeout=10)[1]
    assert "simulator: nothing hung at P" in err and "sim-load" in err


def _answers(base, proc):
    assert proc.poll() is None, proc.stderr.read()
    try:
        return httpx.get(base + "/readings/latest", timeout=2).status_code == 200
    except httpx.TransportError:
        return False


def test_sim_load_from_the_command_line_and_a_tare_history_rolled_back(procs, tmp_path):
    import subprocess

    bench = Bench(procs, tmp_path)
    url = f"http://127.0.0.1:{bench.port}"

    def cli(*args):
        return subprocess.run(
            daq_command(*args, "--url", url, "--token", TOKEN), capture_output=True, text=True, check=False, timeout=60
        )

    first = json.loads(cli("tare", "--samples", "200").stdout)
    assert first["source"] == "measured"
    out = cli("sim-load", "0", "0", "-1.5")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["hung"] == [0.0, 0.0, -1.5]
    refused = cli("tare", "--samples", "200")
    assert refused.returncode == 2 and "[0.0, 0.0, -1.5] N hung at P" in refused.stderr
    assert cli("sim-load", "0", "0", "0").returncode == 0
    second = json.loads(cli("tare", "--samples", "200").stdout)
    assert second["taken_at"] != first["taken_at"]
    history = json.loads(cli("tare", "history").stdout)
    assert [t["taken_at"] for t in history] == [first["taken_at"]]
    back = json.loads(cli("tare", "rollback").stdout)
    assert back["taken_at"] == first["taken_at"] and back["offsets_m"] == first["offsets_m"]
    model = json.loads(cli("tare", "rollback").stdout)
    assert model["source"] == "model"
    again = cli("tare", "rollback")
    assert again.returncode == 2 and "nothing to roll back" in again.stderr
    bad = cli("sim-load", "1")
    assert bad.returncode == 2 and "FX FY [FZ]" in bad.stderr
    bench.stop()


def test_a_long_average_is_a_job_with_progress_and_a_conflict_meanwhile(procs, tmp_path):
    bench = Bench(procs, tmp_path)
    r = httpx.post(bench.base + "/tare", json={"samples": 4000}, headers=AUTH, timeout=5)
    assert r.status_code == 202, r.text
    job = r.json()
    assert r.headers["location"] == job["url"] == f"/api/v1/jobs/{job['id']}" and job["total"] == 4000
    base = bench.base.removesuffix("/api/v1")
    # While it runs the bench is held: a simulated load and another tare are refused, naming it.
    assert wait_until(lambda: httpx.get(base + job["url"], timeout=5).json()["done"] > 0, timeout=30)
    load = httpx.post(bench.base + "/sim/load", json={"force": [0, 0, -1]}, headers=AUTH, timeout=5)
    assert load.status_code == 409 and "a tare (4000 samples) holds it" in load.json()["detail"]
    other = httpx.post(bench.base + "/tare", json={"samples": 4000}, headers=AUTH, timeout=5)
    assert other.status_code == 409 and "a tare (4000 samples)" in other.json()["detail"]
    seen = []
    while (j := httpx.get(base + job["url"], timeout=5).json())["state"] == "running":
        seen.append(j["done"])
        time.sleep(0.1)
    assert j["state"] == "done" and j["status"] == 200 and j["result"]["samples"] == 4000
    assert seen == sorted(seen) and len(set(seen)) > 1  # progress, in order
    assert bench.get("/tare")["taken_at"] == j["result"]["taken_at"]
    missing = httpx.get(base + "/api/v1/jobs/nope", timeout=5)
    assert missing.status_code == 404
    # What can be refused before any sample is refused at once; a refusal found while averaging is the
    # job's outcome: failed, 409, the reason, and the zero in use kept.
    bench.load([0, 0, -1])
    refused = httpx.post(bench.base + "/tare", json={"samples": 4000}, headers=AUTH, timeout=5)
    assert refused.status_code == 409 and "hung at P" in refused.json()["detail"]
    bench.load([0, 0, 0])
    moving = httpx.post(bench.base + "/tare", json={"samples": 4000, "max_spread_m": 1e-9}, headers=AUTH, timeout=5)
    assert moving.status_code == 202, moving.text
    failed = wait_until(
        lambda: (j := httpx.get(base + moving.json()["url"], timeout=5).json())["state"] != "running" and j, timeout=60
    )
    assert failed["state"] == "failed" and failed["status"] == 409 and "the reading moves" in failed["error"]
    assert bench.get("/tare")["taken_at"] == j["result"]["taken_at"]
    bench.stop()


def test_two_devices_of_one_design_keep_their_own_zero_on_one_data_directory(procs, tmp_path):
    a = Bench(procs, tmp_path, "--device-id", "left")
    b = Bench(procs, tmp_path, "--device-id", "right")
    ta = a.post("/tare", {"samples": 200})
    # The same device id twice on one folder would overwrite each other's zero: the second is refused.
    twin = procs.start(
        "run",
        "--no-api",
        "--no-zenoh",
        "--quiet",
        "--duration",
        "30",
        "--data-dir",
        str(tmp_path),
        "--device-id",
        "left",
    )
    assert twin.wait(60) == 2
    assert f"is in use by pid {a.proc.pid} with device id 'left'" in twin.stderr.read()
    a.stop()
    assert b.get("/tare")["source"] == "model"
    b.load([0.0, 0.0, -0.5])
    tb = b.post("/tare", {"samples": 200, "allow_loaded": True})
    b.stop()
    assert np.max(np.abs(np.subtract(ta["offsets_m"], tb["offsets_m"]))) > 1e-5  # 0.5 N of stretch, not noise
    assert (tmp_path / "left" / MECH.name / "tare.json").exists()
    assert (tmp_path / "right" / MECH.name / "tare.json").exists()
    again = Bench(procs, tmp_path, "--device-id", "left")
    assert again.get("/tare")["offsets_m"] == ta["offsets_m"]
    again.stop()


def test_a_tare_on_hardware_far_from_the_zero_in_use_is_refused_unless_asked(tmp_path):
    """No simulator control: the bench is loaded behind the controller's back, as weights hung by
    hand would be; the new zero reads far from the one in use and is refused."""
    driver = SimDriver(MECH, 1000.0, "none")
    pipe = Pipeline(driver, Estimator(MECH))
    bench = BenchController(tmp_path, "hw", pipe)  # sim=None: hardware
    pipe.start()
    try:
        assert wait_for_samples(pipe, 200, 20)
        first = bench.take_tare(300)
        driver.bench.set_load(np.array([0.3, 0.0, -1.0]))
        assert wait_for_samples(pipe, pipe.counters.samples + 200, 20)
        with pytest.raises(Conflict, match=r"looks loaded") as refused:
            bench.take_tare(300)
        assert bench.tare is first and "allow_loaded" in str(refused.value)
        moved = bench.take_tare(300, allow_loaded=True)
        assert bench.tare is moved and bench.tare_history == [first]
        # Back to unloaded: the zero near the first one is accepted again, once the model's is rolled back to.
        driver.bench.set_load(np.zeros(3))
        assert wait_for_samples(pipe, pipe.counters.samples + 200, 20)
        assert bench.rollback_tare() == first
        bench.take_tare(300)
    finally:
        pipe.stop()


def test_a_file_that_breaks_its_schema_is_named_and_the_last_good_version_used(tmp_path):
    folder = tmp_path / "bench" / MECH.name
    pipe = Pipeline(SimDriver(MECH, 1000.0, "none"), Estimator(MECH))
    bench = BenchController(tmp_path, "bench", pipe)
    cal = bench.new_session()
    bench._save_calibration(cal)
    bench._save_calibration(cal)  # a second write: the first is kept as .prev
    good = json.loads((folder / "calibrations" / f"{cal.id}.json").read_text())
    broken = {**good, "points": [{"applied_force": "two newtons"}]}
    (folder / "calibrations" / f"{cal.id}.json").write_text(json.dumps(broken))
    (folder / "calibrations" / "active.json").write_text('{"applied": "not a list"}')
    # Strict: a count written as a string is refused, not read as the number it spells.
    tare = {
        "offsets_m": [0.001] * 8,
        "cables": list(MECH.cable_names),
        "taken_at": "2026-01-01T00:00:00+00:00",
        "samples": "500",
        "spread_m": [0.0] * 8,
        "source": "measured",
    }
    (folder / "tare.json").write_text(json.dumps(tare))
    bench.close()
    again = BenchController(tmp_path, "bench", Pipeline(SimDriver(MECH, 1000.0, "none"), Estimator(MECH)))
    named = [w for w in again.warnings if f"{cal.id}.json" in w]
    assert named and "key 'points.0" in named[0] and "trying the last good version" in named[0]
    assert again.session(cal.id).points == []  # the good version, whole
    assert any("active.json" in w and "key 'applied'" in w for w in again.warnings)
    assert any("tare.json" in w and "key 'samples'" in w for w in again.warnings)
    assert again.tare.source == "model"
    again.close()


def test_a_calibration_of_the_wrong_shape_is_refused_at_start_not_a_fault_per_sample(tmp_path):
    folder = tmp_path / "bench" / MECH.name / "calibrations"
    folder.mkdir(parents=True)
    fit = {
        "kind": "matrix",
        "matrix": [[1.0, 0.0], [0.0, 1.0]],
        "bias": [0.0, 0.0, 0.0],
        "vf": None,
        "vd": None,
        "residual_rms_n": [0.0] * 3,
        "residual_max_n": [0.0] * 3,
        "fit_residual_rms_n": [0.0] * 3,
    }
    cal = {
        "id": "c0ffee",
        "mechanism": MECH.name,
        "software_version": "x",
        "created_at": "",
        "points": [],
        "fit": fit,
        "applied_at": "2026-01-01T00:00:00+00:00",
    }
    (folder / "c0ffee.json").write_text(json.dumps(cal))
    (folder / "active.json").write_text(json.dumps({"applied": ["c0ffee"]}))
    pipe = Pipeline(SimDriver(MECH, 1000.0, "none"), Estimator(MECH))
    bench = BenchController(tmp_path, "bench", pipe)
    assert any("c0ffee.json" in w and "key 'fit.matrix': shape 2x2, not 3x3" in w for w in bench.warnings)
    assert pipe.correction is None and bench.active() is None
    pipe.start()
    try:
        assert wait_for_samples(pipe, 200, 20)
        assert pipe.counters.loop_errors == 0
    finally:
        pipe.stop()
        bench.close()


def test_nan_and_infinity_in_a_body_are_a_422_naming_the_field(procs, tmp_path):
    """JSON's parser takes NaN and Infinity; the 422 once crashed echoing them back (a plain-text 500)."""
    bench = Bench(procs, tmp_path)
    headers = {**AUTH, "Content-Type": "application/json"}
    for path, body, field in (
        ("/sim/load", b'{"force": [NaN, 0, 0]}', ["body", "force", 0]),
        ("/tare", b'{"max_spread_m": Infinity}', ["body", "max_spread_m"]),
        ("/calibration/sessions/x/points", b'{"applied_force": [0, -Infinity, 0]}', ["body", "applied_force", 1]),
    ):
        r = httpx.post(bench.base + path, content=body, headers=headers, timeout=10)
        assert r.status_code == 422 and r.headers["content-type"] == "application/json", (path, r.text)
        detail = r.json()["detail"][0]
        assert detail["loc"] == field and detail["input"] in ("NaN", "-Infinity", "Infinity"), (path, detail)
    assert bench.get("/health")["operating_state"] == "ENABLED"
    bench.stop()
