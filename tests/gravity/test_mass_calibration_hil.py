"""The issue's proof, on a running service over REST: the simulated A 20 % heavier than its file and
its centre of mass 1 mm off, turned through +-90 degrees about x and y with nothing hung.

Uncompensated, every pose reads the weight's error; after a mass calibration from three poses, every
pose reads |F| within 3 sigma of zero, where sigma is the mean's own (the readings' 1 sigma over
the square root of their count) beside the tare's (the zero is an average too, the same in every
pose) and the fit's (its mass's 1 sigma times the change of gravity: the stated model error),
and mass and centre of mass come back within 1 % and 0.1 mm. A known weight hung at a tilted pose
reads within 1 %.
"""

from __future__ import annotations

import time

import httpx
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from estimators.mechanism import load_mechanism

from ..conftest import wait_until
from .service import start_service

pytestmark = pytest.mark.hil
TOKEN = "mass-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
MASS_SCALE = 1.2
COM_OFFSET_MM = np.array([0.6, -0.6, 0.52])  # 0.99 mm
TARE_SAMPLES = 2000
POINT_SAMPLES = 2000
POSES = {
    "+90 x": Rotation.from_euler("x", 90, degrees=True),
    "-90 x": Rotation.from_euler("x", -90, degrees=True),
    "+90 y": Rotation.from_euler("y", 90, degrees=True),
    "-90 y": Rotation.from_euler("y", -90, degrees=True),
}
CALIBRATION_POSES = ("+90 x", "+90 y", "-90 y")
G = 9.80665


class Service:
    def __init__(self, procs, data_dir, *flags):
        self.proc, url = start_service(procs, data_dir, TOKEN, *flags)
        self.base = f"{url}/api/v1"

    def call(self, method, path, body=None, status=200):
        r = httpx.request(method, self.base + path, json=body, headers=AUTH, timeout=120)
        if r.status_code == 202:  # a long average: follow its job
            url = "http://127.0.0.1" + self.base.split("127.0.0.1")[1].split("/")[0] + r.json()["url"]
            done = wait_until(lambda: (j := httpx.get(url, timeout=30).json())["state"] != "running" and j, 120)
            assert done["state"] == "done" and done["status"] == status, done
            return done["result"]
        assert r.status_code == status, r.text
        return r.json()

    def turn(self, rotation: Rotation) -> np.ndarray:
        out = self.call("PUT", "/gravity", {"rotation": rotation.as_quat().tolist()})
        g = np.asarray(out["gravity"])
        np.testing.assert_allclose(g, rotation.inv().apply([0, 0, -G]), atol=1e-12)
        # Readings under the new pose only: wait for one estimated under it.
        wait_until(lambda: np.allclose(self.call("GET", "/readings/latest")["gravity"], g, atol=1e-9), 20)
        return g

    def mean_force(self, n=300):
        """Mean force over n fresh valid readings, the mean's 1 sigma (the readings' own / sqrt n), and theirs."""
        seen, forces, sigmas = set(), [], []
        while len(forces) < n:
            r = self.call("GET", "/readings/latest")
            if r["seq"] not in seen and r["valid"]:
                seen.add(r["seq"])
                forces.append(r["force"])
                sigmas.append(r["sigma_force"])
        sigma = np.mean(sigmas, axis=0)
        return np.mean(forces, axis=0), sigma / np.sqrt(len(forces)), sigma


def test_a_three_pose_mass_calibration_makes_every_pose_read_zero(procs, tmp_path):
    mech = load_mechanism("mm2_bench_ii")
    true_mass = mech.mass_kg * MASS_SCALE
    true_com_mm = mech.com * 1e3 + COM_OFFSET_MM
    bench = Service(
        procs, tmp_path, "--sim-mass-scale", str(MASS_SCALE), "--sim-com-offset-mm", *map(str, COM_OFFSET_MM)
    )
    bench.call("POST", "/tare", {"samples": TARE_SAMPLES})
    weight_error = (MASS_SCALE - 1) * mech.mass_kg * G

    # Uncompensated: each pose reads the weight's error, |(m - m_file) (g_k - g_0)| = 0.2 m g sqrt 2.
    before = {}
    for name, rotation in POSES.items():
        bench.turn(rotation)
        force, sigma_mean, _ = bench.mean_force()
        before[name] = force
        assert np.linalg.norm(force) > 0.8 * weight_error * np.sqrt(2), (name, force)
        assert np.all(np.abs(force) <= 1.2 * weight_error * np.sqrt(2) + 5 * sigma_mean)

    # The mass calibration: a point per pose, a fit, applied.
    session = bench.call("POST", "/calibration/sessions", {"kind": "mass"})
    assert session["kind"] == "mass"
    path = f"/calibration/sessions/{session['id']}"
    for name in CALIBRATION_POSES:  # three poses, as the issue asks; every pose is checked after
        bench.turn(POSES[name])
        point = bench.call("POST", path + "/points", {"samples": POINT_SAMPLES})
        assert point["samples"] >= 0.98 * POINT_SAMPLES
    fit = bench.call("POST", path + "/fit")
    mass_g, sigma_g = fit["mass_kg"] * 1e3, fit["sigma_mass_kg"] * 1e3
    com, sigma_com = np.round(fit["com_mm"], 4), np.round(fit["sigma_com_mm"], 4)
    print(f"\nmass {mass_g:.4f} g (true {true_mass * 1e3:.4f} g, sigma {sigma_g:.4f} g)")
    print(f"com {com} mm (true {np.round(true_com_mm, 4)}, sigma {sigma_com})")
    assert abs(fit["mass_kg"] - true_mass) < 0.01 * true_mass
    assert np.all(np.abs(np.asarray(fit["com_mm"]) - true_com_mm) < 0.1)
    assert fit["poses"] == len(CALIBRATION_POSES)
    bench.call("POST", path + "/apply")
    active = bench.call("GET", "/calibration/mass")
    assert active["active"]["id"] == session["id"] and active["mass_kg"] == fit["mass_kg"]

    # Compensated: |F| within 3 sigma of zero in every pose. Sigma per axis: the mean's noise, the
    # tare's (an average too, the same in every pose) and the fit's own, its mass's 1 sigma times the
    # change of gravity since the tare (the centre of mass's reaches the torque, not the force).
    g0 = np.array([0.0, 0.0, -G])
    for name, rotation in POSES.items():
        g = bench.turn(rotation)
        force, sigma_mean, sigma = bench.mean_force()
        per_axis = np.sqrt(sigma_mean**2 + sigma**2 / TARE_SAMPLES + (fit["sigma_mass_kg"] * (g - g0)) ** 2)
        allowed = 3 * float(np.linalg.norm(per_axis))
        print(f"{name}: before |F| {np.linalg.norm(before[name]):.4f} N, after {np.round(force, 5)} N")
        print(f"    |F| {np.linalg.norm(force) * 1e3:.3f} mN, 3 sigma {allowed * 1e3:.3f} mN")
        assert np.linalg.norm(force) < allowed, (name, force, per_axis)

    # A known weight hung at a tilted pose, along the world's -z: within 1 %.
    g = bench.turn(Rotation.from_euler("xy", [35, -50], degrees=True))
    load = 0.5 * g  # 0.5 kg
    bench.call("POST", "/sim/load", {"force": load.tolist()})
    time.sleep(0.2)
    force, _, _ = bench.mean_force()
    error = np.linalg.norm(force - load) / np.linalg.norm(load)
    print(f"0.5 kg at a tilted pose: {np.round(force, 4)} N for {np.round(load, 4)} N, {error:.2e} off")
    assert error < 0.01

    # Rolled back, the file's body again: the weight's error comes back.
    bench.call("POST", "/sim/load", {"force": None})
    back = bench.call("POST", "/calibration/mass/rollback")
    assert back["active"] is None and back["mass_kg"] == mech.mass_kg  # the body set, not the loop's last
    bench.turn(POSES["+90 x"])
    force, _, _ = bench.mean_force()
    np.testing.assert_allclose(force, before["+90 x"], atol=0.1 * weight_error)
