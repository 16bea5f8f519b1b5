"""The actuated mode over REST (the token's commands): a tare is refused while the motors are away
from home (there the springs' zero would count the windings twice), and taken at home, where the
bench then reads nothing hung as zero and a load as it is (the simulator's)."""

from __future__ import annotations

import httpx
import numpy as np
import pytest

from ..conftest import wait_until
from ..gravity.service import start_service

pytestmark = pytest.mark.hil
TOKEN = "rest-motors"


def test_a_tare_is_refused_away_from_home_and_taken_there(procs, tmp_path):
    _, url = start_service(procs, tmp_path, TOKEN, "--mechanism", "mm2_bench_ii_motors")
    api = httpx.Client(base_url=f"{url}/api/v1", headers={"Authorization": f"Bearer {TOKEN}"}, timeout=60)

    def command(name: str, body: dict) -> dict:
        r = api.post(f"/actuation/{name}", json=body)
        assert r.status_code == 200, r.text
        return r.json()

    def idle() -> bool:
        s = api.get("/actuation").json()
        return not s["is_busy"] and s["mode"] == "hold"

    def at_home() -> bool:  # a command is taken at the loop's next sample: wait for its effect, not for idle
        s = api.get("/actuation").json()
        return idle() and float(np.max(np.abs(s["motors"]["position"]))) < 1e-3

    command("state_command", {"command": "enable"})
    command("state_command", {"command": "home"})
    wait_until(lambda: api.get("/actuation").json()["is_homed"] and at_home(), 30)
    home = np.array(api.get("/sim/truth").json()["tip"])
    goal = home + np.array([2e-3, 0.0, 0.0])
    command("move_cp", {"position": goal.tolist()})
    wait_until(lambda: idle() and np.linalg.norm(np.array(api.get("/sim/truth").json()["tip"]) - goal) < 10e-6, 30)
    r = api.post("/tare", json={})
    assert r.status_code == 409 and "the motors are away from home" in r.json()["detail"], r.text
    assert "send state_command home" in r.json()["detail"]
    command("state_command", {"command": "home"})
    wait_until(at_home, 30)
    r = api.post("/tare", json={})
    assert r.status_code == 200, r.text

    def mean_force(n: int = 30) -> np.ndarray:
        return np.mean([api.get("/readings/latest").json()["force"] for _ in range(n)], axis=0)

    assert np.all(np.abs(mean_force()) < 5e-3)  # N: nothing hung reads nothing
    api.post("/sim/load", json={"force": [0.0, 0.0, -0.5]})
    wait_until(lambda: abs(mean_force(10)[2] + 0.5) < 5e-3, 30)  # and the load as it is
