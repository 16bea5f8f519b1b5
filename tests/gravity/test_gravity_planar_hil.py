"""Gravity on a planar mechanism over REST: three numbers everywhere, the in-plane part felt."""

from __future__ import annotations

import httpx
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ..conftest import wait_until
from .service import start_service

pytestmark = pytest.mark.hil
TOKEN = "planar-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
G = 9.80665


def test_a_planar_bench_tilted_in_its_plane_reads_zero_and_out_of_plane_is_carried(procs, tmp_path):
    _, url = start_service(procs, tmp_path, TOKEN, "--mechanism", "mm2_bench_i")
    base = f"{url}/api/v1"
    got = httpx.get(f"{base}/gravity", timeout=10)
    assert got.status_code == 200, got.text
    assert got.json()["mechanism_gravity"] == [0.0, -G, 0.0] and got.json()["tare_gravity"] == [0.0, -G, 0.0]
    assert httpx.post(f"{base}/tare", json={"samples": 500}, headers=AUTH, timeout=30).status_code == 200

    def mean_force(g):
        def fresh():
            r = httpx.get(f"{base}/readings/latest", timeout=5).json()
            return r if r["valid"] and np.allclose(r["gravity"], g, atol=1e-9) else None

        return np.mean([wait_until(fresh, 10)["force"] for _ in range(50)], axis=0)

    # The file's upright is B turned +90 about x; then 30 degrees in the plane (about the world's y).
    turned = Rotation.from_euler("xy", [90, 30], degrees=True)
    put = httpx.put(f"{base}/gravity", json={"rotation": turned.as_quat().tolist()}, headers=AUTH, timeout=10)
    assert put.status_code == 200, put.text
    g = turned.inv().apply([0, 0, -G])
    assert abs(g[2]) < 1e-9 and np.allclose(put.json()["gravity"], g, atol=1e-9)
    force = mean_force(g)
    assert np.linalg.norm(force[:2]) < 0.02, force  # A's 0.98 N weight turned 30 degrees, compensated

    # Out of the plane: its part along z is carried by the plane's guide; what is left is in the plane.
    leaning = Rotation.from_euler("xy", [60, 0], degrees=True)
    put = httpx.put(f"{base}/gravity", json={"rotation": leaning.as_quat().tolist()}, headers=AUTH, timeout=10)
    assert put.status_code == 200, put.text
    in_plane = leaning.inv().apply([0, 0, -G]) * [1, 1, 0]
    wait_until(
        lambda: np.allclose(httpx.get(f"{base}/gravity", timeout=5).json()["estimated_under"], in_plane, atol=1e-9), 10
    )
    force = mean_force(in_plane)
    assert np.linalg.norm(force[:2]) < 0.02, force
