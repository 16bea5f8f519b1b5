"""The dashboard's motors card in Debian's Chromium, on the simulated bench II with motors: the
drives' state and angles shown, Enable and Home, a move of P sent from the page (move_cp) and
reached where the simulator's truth says, Disable."""

from __future__ import annotations

import httpx
import numpy as np
import pytest

from ..conftest import wait_until
from ..web.test_dashboard_browser import TOKEN, dashboard, start_service, text

pytestmark = pytest.mark.hil
NONE = "\u2013"  # what a field shows while it has no value (an en dash)


def test_the_motors_card_enables_homes_moves_p_and_disables(procs, tmp_path):
    base = start_service(procs, tmp_path, "--mechanism", "mm2_bench_ii_motors")
    with dashboard(base, viewport={"width": 1400, "height": 1600}) as (page, errors):
        wait_until(lambda: page.get_by_test_id("motors").is_visible(), timeout=30)
        wait_until(lambda: text(page, "act-state") == "DISABLED", timeout=10)
        assert "the simulator's motors" in text(page, "act-drives")
        assert page.get_by_test_id("motors-table").locator("tbody tr").count() == 8
        page.get_by_test_id("act-enable").click()  # no token yet: refused, said so
        wait_until(lambda: "refused: 401" in text(page, "act-status"), timeout=10)
        page.get_by_test_id("token").fill(TOKEN)
        page.get_by_test_id("act-enable").click()
        wait_until(lambda: text(page, "act-state") == "ENABLED", timeout=10)
        page.get_by_test_id("act-home").click()
        wait_until(lambda: text(page, "act-homed") == "homed", timeout=20)
        start = np.array(httpx.get(f"{base}/api/v1/sim/truth", timeout=5).json()["tip"])
        page.get_by_test_id("move-x").fill("1,0")  # a decimal comma, as many keyboards write it
        page.get_by_test_id("move-go").click()
        wait_until(lambda: "move_cp to" in text(page, "act-status"), timeout=10)
        assert text(page, "act-goal") != NONE  # home's goal: P at the motors' zero

        def shown_goal() -> np.ndarray:
            return np.array([float(v) for v in text(page, "act-goal").split(",")]) * 1e-3

        # The goal moves along the line to its end, 1 mm from home's (the simulator's P there).
        wait_until(lambda: abs(shown_goal()[0] - start[0] - 1e-3) < 1e-6 and text(page, "act-busy") == "idle", 30)
        goal = shown_goal()
        np.testing.assert_allclose(goal, start + np.array([1e-3, 0, 0]), atol=1e-6)
        tip = np.array(httpx.get(f"{base}/api/v1/sim/truth", timeout=5).json()["tip"])
        assert np.linalg.norm(tip - goal) < 10e-6, (tip, goal)
        page.get_by_test_id("move-x").fill("30")  # far outside bench II's workspace
        page.get_by_test_id("move-go").click()
        wait_until(lambda: "outside the workspace" in text(page, "act-status"), timeout=10)
        page.get_by_test_id("act-disable").click()
        wait_until(lambda: text(page, "act-state") == "DISABLED", timeout=10)
        # The two refusals asked for above are the browser's "failed to load" (401, 409); nothing else.
        said = "Failed to load resource: the server responded with a status of"
        assert sorted(errors) == [f"{said} 401 (Unauthorized)", f"{said} 409 (Conflict)"], errors
