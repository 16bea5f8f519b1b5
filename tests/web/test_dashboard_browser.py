"""The dashboard in a real Chromium (Debian's, driven by Playwright; no browser download)."""

from __future__ import annotations

import os
import re
import shutil
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np
import pytest

from ..conftest import ROOT, free_port, wait_until

pytestmark = pytest.mark.hil
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
TOKEN = "browser-token"


def start_service(procs, tmp_path, *flags) -> str:
    """The service on the unloaded simulator, with the browser tests' token; its base URL once it answers."""
    port = free_port()
    procs.start(
        "run",
        "--sim",
        "--schedule",
        "none",
        "--api-port",
        str(port),
        "--no-zenoh",
        "--quiet",
        "--duration",
        "150",
        "--data-dir",
        str(tmp_path),
        "--token",
        TOKEN,
        *flags,
    )
    base = f"http://127.0.0.1:{port}"
    wait_until(lambda: _up(base), timeout=40)
    return base


@pytest.fixture
def service(procs, tmp_path):
    return start_service(procs, tmp_path, "--sim-stiffness-scale", "1.1", "--stiffness-uncertainty", "0.1")


@contextmanager
def dashboard(base, **page_options):
    """The page in Debian's Chromium, with every console error and page error it raises collected."""
    from playwright.sync_api import sync_playwright

    errors: list[str] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
        try:
            page = browser.new_page(**page_options)
            page.on("console", lambda m: m.type == "error" and errors.append(m.text))
            page.on("pageerror", lambda e: errors.append(str(e)))
            # Nothing from outside (no CDN, no font service): every request the page makes is the service's.
            page.on("request", lambda r: r.url.startswith(base + "/") or errors.append(f"request outside: {r.url}"))
            page.goto(base + "/")
            yield page, errors
        finally:
            browser.close()


def text(page, testid):
    return page.get_by_test_id(testid).inner_text()


def classes(locator) -> list[str]:
    return (locator.get_attribute("class") or "").split()


def number(page, testid):
    return float(text(page, testid))


def test_the_dashboard_live_tare_and_calibration(service, tmp_path):
    with dashboard(service, viewport={"width": 1400, "height": 1000}) as (page, errors):
        wait_until(lambda: text(page, "state") == "ENABLED", timeout=20)
        assert "mm2_bench_ii" in text(page, "mechanism")

        # Springs 10 % stiffer than the file says: untared, the estimate is invalid; the tare
        # button brings the force to zero.
        wait_until(lambda: "INVALID" in text(page, "valid"), timeout=10)
        page.get_by_test_id("token").fill(TOKEN)
        page.get_by_test_id("tare").click()
        wait_until(lambda: "tared at" in text(page, "tare-result"), timeout=20)
        wait_until(lambda: text(page, "valid") == "valid", timeout=5)
        assert abs(number(page, "force-x")) < 0.02 and abs(number(page, "force-z")) < 0.02

        # The values update: a load hung on the simulator shows up on the page, and lives.
        httpx.post(
            f"{service}/api/v1/sim/load",
            json={"force": [0, 0, -5]},
            headers={"Authorization": f"Bearer {TOKEN}"},
            timeout=10,
        )
        wait_until(lambda: number(page, "force-z") < -4.5, timeout=10)
        first = text(page, "force-x")
        wait_until(lambda: text(page, "force-x") != first, timeout=5)

        # The calibration wizard, on the simulator, to the end.
        page.get_by_test_id("cal-new").click()
        wait_until(lambda: "session" in text(page, "cal-status"), timeout=10)
        for f in ([0, 0, -3], [0, 0, -6], [2, 0, -5], [0, 2, -5], [-2, -2, -7]):  # dim + 2: a matrix
            for axis, v in zip("xyz", f, strict=True):
                page.get_by_test_id(f"cal-f{axis}").fill(str(v))
            n = page.get_by_test_id("cal-points").locator("tr").count()
            page.get_by_test_id("cal-point").click()
            try:
                wait_until(lambda n=n: page.get_by_test_id("cal-points").locator("tr").count() == n + 1, timeout=30)
            except TimeoutError:
                raise AssertionError(f"no point added: {text(page, 'cal-status')}") from None
        page.get_by_test_id("cal-fit").click()
        wait_until(lambda: "matrix: leave-one-out residuals" in text(page, "cal-residuals"), timeout=10)
        page.get_by_test_id("cal-apply").click()
        wait_until(lambda: "applied" in text(page, "cal-status"), timeout=10)
        active = httpx.get(f"{service}/api/v1/calibration", timeout=5).json()["active"]
        assert active and len(active["points"]) == 5
        # The wizard gave the bench back as it found it: the 5 N hung before it, none of its own.
        assert httpx.get(f"{service}/api/v1/sim/load", timeout=5).json()["force"] == [0.0, 0.0, -5.0]
        # And the calibration is worth applying: a load not among the points reads right, calibrated,
        # where the springs' 10 % error leaves the uncalibrated reading percent off.
        check = [1.5, -1.0, -4.0]
        hung = httpx.post(
            f"{service}/api/v1/sim/load",
            json={"force": check},
            headers={"Authorization": f"Bearer {TOKEN}"},
            timeout=10,
        )
        assert hung.status_code == 200 and hung.json()["hung"] == check, hung.text
        calibrated, raw = mean_force(service, 200)
        error = np.linalg.norm(calibrated - check) / np.linalg.norm(check)
        assert error < 0.01, (calibrated, check)
        assert np.linalg.norm(raw - check) / np.linalg.norm(check) > 3 * error
        assert "upper_000" in text(page, "tensions") and "samples" in text(page, "counters")

        shot = Path(os.environ.get("DASHBOARD_SCREENSHOT", tmp_path / "dashboard.png"))
        shot.parent.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(shot), full_page=True)
        assert shot.stat().st_size > 20_000
    assert errors == []


def mean_force(base: str, n: int, timeout: float = 60.0) -> tuple[np.ndarray, np.ndarray]:
    """The mean calibrated and uncalibrated force over n fresh valid readings of the load just hung:
    those whose sequence number comes after the first reading seen once the load was set (the
    simulator's balance changes at the device's next tick, so every later reading is of it)."""
    first = httpx.get(f"{base}/api/v1/readings/latest", timeout=5).json()["seq"] + 1
    readings: dict[int, dict] = {}  # by sequence number: each reading once

    def enough() -> bool:
        r = httpx.get(f"{base}/api/v1/readings/latest", timeout=5).json()
        if r["seq"] > first and r["valid"]:
            readings[r["seq"]] = r
        return len(readings) >= n

    wait_until(enough, timeout=timeout, interval=0.0)
    kept = list(readings.values())[:n]
    return np.mean([r["force"] for r in kept], axis=0), np.mean([r["force_uncalibrated"] for r in kept], axis=0)


def test_the_page_needs_nothing_from_outside():
    """Every src and href in the page is the service's own (relative): no CDN, so it works offline.
    (The browser tests also fail on any request the page makes beyond the service.)"""
    from html.parser import HTMLParser

    links: list[str] = []

    class Links(HTMLParser):
        def handle_starttag(self, tag, attrs):
            links.extend(v or "" for k, v in attrs if k in ("src", "href"))

    Links().feed((ROOT / "web" / "static" / "index.html").read_text())
    assert links, "the page links nothing: the parser is not reading it"
    # Relative, or an inline data: URL (the empty favicon): nothing names a host.
    outside = [u for u in links if not u.startswith("data:") and (u.startswith("//") or ":" in u.split("/")[0])]
    assert outside == []
    script = (ROOT / "web" / "static" / "app.js").read_text()
    assert re.findall(r"(?:https?:)?//[A-Za-z0-9-]+\.[A-Za-z]", script) == []  # no URL of a host in the code


def test_the_experiment_runner_on_the_page(procs, tmp_path):
    base = start_service(procs, tmp_path)
    with dashboard(base) as (page, errors):
        wait_until(lambda: text(page, "state") == "ENABLED", timeout=20)
        page.get_by_test_id("token").fill(TOKEN)
        page.get_by_test_id("exp-protocol").select_option("bench_ii")
        page.get_by_test_id("exp-start").click()
        wait_until(lambda: "completed 7/7" in text(page, "exp-status"), timeout=120, interval=0.5)
        rows = page.get_by_test_id("exp-table").locator("tr")
        assert rows.count() == 8  # a header and seven steps
        errors_pct = [float(rows.nth(i).locator("td").nth(3).inner_text()) for i in range(1, 8)]
        assert max(errors_pct) < 1.0
        link = page.get_by_test_id("exp-csv")
        assert link.is_visible()
        csv = httpx.get(base + link.get_attribute("href"), timeout=10)
        assert csv.status_code == 200 and csv.text.startswith('"step"') and csv.text.count("\n") == 8
    assert errors == []


def test_a_dead_device_turns_the_page_to_fault_and_its_values_stale(procs, tmp_path):
    """The bench over a serial link (a simulator process): killing the device makes the service
    FAULT; the page, fed every 1/30 s whatever happens, shows it and strikes the old values."""
    dev = procs.start("sim", "--serial-link", "--schedule", "none", "--rate", "500")
    line = dev.stdout.readline()
    assert line.startswith("serial device: "), line + dev.stderr.read()
    port = free_port()
    svc = procs.start(
        "run",
        "--serial",
        line.split(": ", 1)[1].strip(),
        "--api-port",
        str(port),
        "--no-zenoh",
        "--quiet",
        "--duration",
        "120",
        "--data-dir",
        str(tmp_path),
        "--token",
        TOKEN,
    )
    base = f"http://127.0.0.1:{port}"
    wait_until(lambda: _up(base), timeout=40)
    with dashboard(base) as (page, errors):
        wait_until(lambda: text(page, "state") == "ENABLED" and text(page, "valid") == "valid", timeout=20)
        state = page.get_by_test_id("state")
        force = page.get_by_test_id("force-x")
        assert "ENABLED" in classes(state) and "stale" not in classes(force)
        assert not page.get_by_test_id("banner").is_visible()

        dev.kill()
        dev.wait(10)
        wait_until(lambda: text(page, "state") == "FAULT", timeout=15)
        assert "FAULT" in classes(state)
        red = state.evaluate("e => getComputedStyle(e).backgroundColor")
        assert red == "rgb(211, 47, 47)", red
        wait_until(lambda: text(page, "valid").startswith("STALE ("), timeout=5)
        for testid in ("force-x", "force-y", "force-z", "force-magnitude", "torque", "tip", "tensions"):
            el = page.get_by_test_id(testid)
            assert "stale" in classes(el), testid
            assert "line-through" in el.evaluate("e => getComputedStyle(e).textDecorationLine"), testid
        assert page.get_by_test_id("banner").is_visible() and "STALE" in text(page, "banner")
        # The age goes on counting: the page is fed while nothing arrives.
        age = float(text(page, "valid").split("(")[1].split(" s)")[0])
        wait_until(lambda: float(text(page, "valid").split("(")[1].split(" s)")[0]) > age, timeout=10)
        assert errors == []

        # The service itself gone: the page says so rather than freezing on its last event.
        # (SIGKILL: a service that dies, not one that stops.)
        svc.kill()
        svc.wait(15)
        wait_until(lambda: text(page, "state") == "NO LINK", timeout=15)
        assert "FAULT" in classes(state) and "stale" in classes(force)


def _up(base):
    try:
        return httpx.get(f"{base}/api/v1/readings/latest", timeout=2).status_code == 200
    except httpx.TransportError:
        return False
