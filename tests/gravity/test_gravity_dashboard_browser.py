"""The dashboard's gravity card in Debian's Chromium: gravity in B live (numbers and the violet g in
the views), the bench tilted by hand, and the mass calibration wizard to the end."""

from __future__ import annotations

import httpx
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ..conftest import wait_until
from ..web.test_dashboard_browser import TOKEN, dashboard, number, start_service, text

pytestmark = pytest.mark.hil
G = 9.80665


def shown_gravity(page):
    return np.array([number(page, f"grav-{a}") for a in "xyz"])


def test_gravity_live_tilt_by_hand_and_the_mass_wizard(procs, tmp_path):
    base = start_service(procs, tmp_path, "--sim-mass-scale", "1.2")
    with dashboard(base, viewport={"width": 1400, "height": 1400}) as (page, errors):
        wait_until(lambda: text(page, "state") == "ENABLED", timeout=20)
        wait_until(lambda: np.allclose(shown_gravity(page), [0, 0, -G], atol=1e-3), timeout=10)
        assert "the simulator" in text(page, "grav-source")
        page.get_by_test_id("token").fill(TOKEN)
        page.get_by_test_id("tare").click()
        wait_until(lambda: "tared at" in text(page, "tare-result"), timeout=20)

        page.get_by_test_id("mass-new").click()
        wait_until(lambda: "mass session" in text(page, "mass-status"), timeout=10)
        for x, y in ((90, 0), (0, 90), (0, -90)):
            page.get_by_test_id("tilt-x").fill(str(x))
            page.get_by_test_id("tilt-y").fill(str(y))
            page.get_by_test_id("tilt-set").click()
            expected = Rotation.from_euler("xy", [x, y], degrees=True).inv().apply([0, 0, -G])
            wait_until(lambda e=expected: np.allclose(shown_gravity(page), e, atol=2e-3), timeout=10)
            wait_until(lambda: abs(number(page, "grav-turned") - 90.0) < 0.1, timeout=10)
            assert "tilted by hand" in text(page, "grav-source")
            # The views draw gravity's direction: the top view (x right, y up) sees x and y as they are.
            arrow = page.evaluate("() => window.miriDashboard.views[1].gravityArrow")
            unit = expected / G
            assert abs(arrow["dx"] - unit[0]) < 0.01 and abs(arrow["dy"] - unit[1]) < 0.01, (arrow, unit)
            n = page.get_by_test_id("mass-points").locator("tbody tr").count()
            page.get_by_test_id("mass-point").click()
            try:
                wait_until(lambda n=n: page.get_by_test_id("mass-points").locator("tbody tr").count() == n + 1, 30)
            except TimeoutError:
                raise AssertionError(f"no mass point: {text(page, 'mass-status')}") from None
        page.get_by_test_id("mass-fit").click()
        wait_until(lambda: "mass" in text(page, "mass-result"), timeout=20)
        line = text(page, "mass-result")
        mass_g = float(line.split("mass ")[1].split(" ±")[0])
        assert abs(mass_g - 24.0) < 0.24, line  # the simulated A: 1.2 x 20 g
        page.get_by_test_id("mass-apply").click()
        wait_until(lambda: "calibration m" in text(page, "mass-status"), timeout=10)
        active = httpx.get(f"{base}/api/v1/calibration/mass", timeout=5).json()
        assert abs(active["mass_kg"] * 1e3 - mass_g) < 1e-3
        page.get_by_test_id("tilt-reset").click()
        wait_until(lambda: np.allclose(shown_gravity(page), [0, 0, -G], atol=1e-3), timeout=10)
        page.get_by_test_id("mass-rollback").click()
        wait_until(lambda: "the mechanism file's" in text(page, "mass-status"), timeout=10)
        assert not errors, errors
