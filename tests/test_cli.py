"""Bad input on the command line: a clear message and a non-zero exit."""

from __future__ import annotations

import subprocess

import pytest

from .conftest import daq_command, free_port


def run(*args, timeout=60):
    return subprocess.run(daq_command(*args), check=False, capture_output=True, text=True, timeout=timeout)


def test_unknown_flag():
    p = run("run", "--no-such-flag")
    assert p.returncode == 2 and "unrecognized arguments: --no-such-flag" in p.stderr


def test_broken_mechanism_file(tmp_path):
    bad = tmp_path / "broken.toml"
    bad.write_text('name = "x"\nmodel = "MM2"\nplanar = false\n')
    p = run("run", "--mechanism", str(bad), "--no-api", "--no-zenoh", "--duration", "1")
    assert p.returncode == 2
    assert f"{bad}: key 'mass_kg': missing" in p.stderr and "Traceback" not in p.stderr


@pytest.mark.hil
def test_missing_serial_device():
    p = run("run", "--serial", "/dev/ttyNOPE9", "--api-port", str(free_port()), "--no-zenoh", "--duration", "1")
    assert p.returncode == 2
    assert "serial device '/dev/ttyNOPE9' cannot be opened" in p.stderr and "Traceback" not in p.stderr


@pytest.mark.hil
def test_missing_serial_device_with_zenoh_on_ends_at_once(tmp_path):
    """Zenoh's session threads once kept the process up after the error, holding its port."""
    listen = f"tcp/127.0.0.1:{free_port()}"
    args = ("run", "--serial", "/dev/ttyNOPE9", "--api-port", str(free_port()), "--zenoh-listen", listen)
    p = run(*args, "--data-dir", str(tmp_path), "--duration", "1")
    assert p.returncode == 2
    assert "serial device '/dev/ttyNOPE9' cannot be opened" in p.stderr and "Traceback" not in p.stderr
    assert "stopped:" not in p.stderr  # no summary of a run that never started
    # Nothing was left holding the device's folder or the zenoh port: the same start again ends the same way.
    again = run(*args, "--data-dir", str(tmp_path), "--duration", "1")
    assert again.returncode == 2 and "in use" not in again.stderr


def test_bad_setting_in_config_file(tmp_path):
    cfg = tmp_path / "daq.toml"
    cfg.write_text("rate_hz = -5\n[api]\nport = 8001\nbogus = 1\n")
    p = run("run", "--config", str(cfg), "--no-zenoh", "--duration", "1")
    assert p.returncode == 2
    assert "setting 'rate_hz'" in p.stderr and "setting 'api.bogus'" in p.stderr


def test_mechanisms_lists_the_packaged_files():
    p = run("mechanisms")
    assert p.returncode == 0 and "mm2_bench_ii" in p.stdout and "8 cables" in p.stdout


def test_estimate_cli_round_trip(tmp_path):
    import numpy as np
    import pyarrow.csv as pacsv

    from estimators import load_mechanism
    from simulated_hw import BenchPhysics

    mech = load_mechanism("mm2_bench_ii")
    physics = BenchPhysics(mech)
    loads = np.array([[0, 0, -3.25], [1.0, 2.0, -6.0], [0, 0, 0]])
    rows = [(physics.balance(f).spring_stretch - physics.unloaded.spring_stretch) * 1e3 for f in loads]
    src = tmp_path / "in.csv"
    src.write_text(
        ",".join(["t", *mech.cable_names])
        + "\n"
        + "\n".join(",".join([str(i), *(repr(float(x)) for x in r)]) for i, r in enumerate(rows))
        + "\n"
    )
    out = tmp_path / "out.csv"
    p = run("estimate", "--mechanism", "mm2_bench_ii", "--input", str(src), "--output", str(out))
    assert p.returncode == 0, p.stderr
    t = pacsv.read_csv(out).to_pydict()
    for col in ("t", "fx", "fy", "fz", "mx", "my", "mz", "tip_dx", "tip_dy", "tip_dz", "valid", "sigma_fz"):
        assert col in t
    np.testing.assert_allclose(np.column_stack([t["fx"], t["fy"], t["fz"]]), loads, atol=1e-6)
    assert t["valid"] == [True, True, True]

    (tmp_path / "bad.csv").write_text("t,upper_000\n0,1.0\n")
    p = run("estimate", "--mechanism", "mm2_bench_ii", "--input", str(tmp_path / "bad.csv"), "--output", str(out))
    assert p.returncode == 2 and "missing cable column(s) upper_090" in p.stderr
