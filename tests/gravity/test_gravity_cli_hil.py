"""The bench tilted by hand and a mass calibration from the command line, against a running
service on the simulator; what is set survives a restart; bad input gets one line naming it."""

from __future__ import annotations

import json
import subprocess

import httpx
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ..conftest import daq_command, wait_until
from .service import start_service

pytestmark = pytest.mark.hil
TOKEN = "cli-token"
G = 9.80665


def start(procs, data_dir):
    return start_service(procs, data_dir, TOKEN, "--sim-mass-scale", "1.2")


def cli(url, *args, ok=True):
    done = subprocess.run(
        daq_command(*args, "--url", url, "--token", TOKEN), check=False, capture_output=True, text=True, timeout=120
    )
    assert (done.returncode == 0) == ok, done.stderr
    return json.loads(done.stdout) if ok and done.stdout.strip().startswith(("{", "[")) else done


def test_tilt_by_hand_and_calibrate_the_mass_from_the_cli(procs, tmp_path):
    proc, url = start(procs, tmp_path)
    session = cli(url, "calibrate", "new", "--mass", "--print-id").stdout.strip()
    # The model's zero assumes the very mass to be found: a measured zero first.
    refused = cli(url, "calibrate", "point", "--session", session, ok=False)
    assert "take a tare first" in refused.stderr
    cli(url, "tare")
    for euler in ("x", 90), ("y", 90), ("y", -90):
        q = Rotation.from_euler(*euler, degrees=True).as_quat()
        out = cli(url, "gravity", "--rotation", *map(str, q))
        assert out["origin"] == "set" and out["source"] == "driver"
        np.testing.assert_allclose(out["gravity"], Rotation.from_quat(q).inv().apply([0, 0, -G]), atol=1e-12)
        wait_until(lambda g=out["gravity"]: np.allclose(cli(url, "gravity")["estimated_under"], g, atol=1e-12), 20)
        point = cli(url, "calibrate", "point", "--session", session, "--samples", "1000")
        np.testing.assert_allclose(point["gravity"], out["gravity"], atol=1e-9)
    fit = cli(url, "calibrate", "fit", "--session", session)
    assert abs(fit["mass_kg"] - 0.024) < 0.01 * 0.024, fit
    cli(url, "calibrate", "apply", "--session", session)
    assert cli(url, "calibrate", "mass")["active"]["id"] == session
    assert "applied already" in cli(url, "calibrate", "apply", "--session", session, ok=False).stderr

    # A force session's point needs its load; a mass session's takes none.
    force_session = cli(url, "calibrate", "new", "--print-id").stdout.strip()
    refused = cli(url, "calibrate", "point", "--session", force_session, ok=False)
    assert "applied_force" in refused.stderr and "known load" in refused.stderr
    refused = cli(url, "calibrate", "point", "--session", session, "--force", "0", "0", "1", ok=False)
    assert "is a mass session: its points are unloaded poses, leave out applied_force" in refused.stderr

    # Bad input: one line, naming it.
    r = httpx.put(
        f"{url}/api/v1/gravity", json={"rotation": [0, 0, 0, 2]}, headers={"Authorization": f"Bearer {TOKEN}"}
    )
    assert r.status_code == 422 and "norm is 2" in r.text
    r = httpx.put(
        f"{url}/api/v1/gravity",
        json={"gravity": [0, 0, -9.8], "rotation": [0, 0, 0, 1]},
        headers={"Authorization": f"Bearer {TOKEN}"},
    )
    assert r.status_code == 422 and "give one of" in r.text
    r = httpx.put(
        f"{url}/api/v1/gravity", json={"gravity": [0, 0, -9800]}, headers={"Authorization": f"Bearer {TOKEN}"}
    )
    assert r.status_code == 422 and "give it in m/s^2" in r.text
    assert httpx.put(f"{url}/api/v1/gravity", json={"gravity": [0, 0, -9.8]}).status_code == 401

    # A restart keeps the tilt and A's calibrated body.
    tilted = cli(url, "gravity")["gravity"]
    proc.terminate()
    proc.wait(20)
    proc, url = start(procs, tmp_path)
    again = cli(url, "gravity")
    assert again["origin"] == "set" and np.allclose(again["gravity"], tilted)
    wait_until(lambda: np.allclose(cli(url, "gravity")["estimated_under"], tilted, atol=1e-12), 20)
    assert cli(url, "calibrate", "mass")["mass_kg"] == fit["mass_kg"]
    back = cli(url, "gravity", "--reset")
    assert back["origin"] == "file" and back["gravity"] == back["mechanism_gravity"]


def test_a_hold_without_orientations_is_one_line():
    done = subprocess.run(
        daq_command("run", "--sim-orientation-hold", "2", "--duration", "1", "--no-api", "--no-zenoh"),
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2
    assert "orientation_hold_s (--sim-orientation-hold) goes with orientations" in done.stderr.strip().splitlines()[-1]
