"""The dashboard in a real Chromium (Debian's, driven by Playwright; no browser download)."""

from __future__ import annotations

import os
import re
import shutil
import signal
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from urllib.parse import parse_qs, urlparse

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
def dashboard(base, path="/", **page_options):
    """The page in Debian's Chromium, with every console error and page error it raises collected,
    and every request beyond the service aborted (and collected as an error)."""
    from playwright.sync_api import sync_playwright

    errors: list[str] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
        try:
            page = browser.new_page(**page_options)
            page.on("console", lambda m: m.type == "error" and errors.append(m.text))
            page.on("pageerror", lambda e: errors.append(str(e)))
            # Nothing from outside (no CDN, no font service): every request the page makes is the
            # service's; one that is not never leaves the machine.
            page.on("request", lambda r: r.url.startswith(base + "/") or errors.append(f"request outside: {r.url}"))
            page.route(re.compile(rf"^(?!{re.escape(base)}/)"), lambda route: route.abort())
            page.goto(base + path)
            yield page, errors
        finally:
            browser.close()


def text(page, testid):
    return page.get_by_test_id(testid).inner_text()


def classes(locator) -> list[str]:
    return (locator.get_attribute("class") or "").split()


def number(page, testid):
    """The value a field shows, NaN while it shows none (a dash: an invalid or a stale reading, or no
    reading yet), so that a wait on it goes on waiting."""
    shown = text(page, testid)
    try:
        return float(shown)
    except ValueError:
        return float("nan")


def computed(locator, prop: str) -> str:
    return locator.evaluate(f"e => getComputedStyle(e).{prop}")


def hang(base: str, force: list[float]) -> None:
    r = httpx.post(
        f"{base}/api/v1/sim/load", json={"force": force}, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=10
    )
    assert r.status_code == 200, r.text


def screenshot_path(tmp_path: Path, suffix: str = "") -> Path:
    """``$DASHBOARD_SCREENSHOT`` (CI keeps .ci/artifacts/dashboard.png), or ``suffix`` beside it:
    dashboard-wide.png, dashboard-narrow.png..."""
    shot = Path(os.environ.get("DASHBOARD_SCREENSHOT", tmp_path / "dashboard.png"))
    if suffix:
        shot = shot.with_name(f"{shot.stem}-{suffix}{shot.suffix}")
    shot.parent.mkdir(parents=True, exist_ok=True)
    return shot


def test_the_dashboard_live_tare_and_calibration(service, tmp_path):
    with dashboard(service, viewport={"width": 1400, "height": 1000}) as (page, errors):
        wait_until(lambda: text(page, "state") == "ENABLED", timeout=20)
        assert page.get_by_test_id("motors").is_hidden()  # a sensing bench: no motors card
        assert "mm2_bench_ii" in text(page, "mechanism")

        # Springs 10 % stiffer than the file says: untared, the estimate is invalid; the tare
        # button brings the force to zero.
        wait_until(lambda: "INVALID" in text(page, "valid"), timeout=10)

        # Invalid readings are gaps (null) in the charts' series, not drawn as measurements nor in the
        # y range; the tensions, measured whatever the estimate, are drawn.
        def invalid_samples():
            return page.evaluate("""() => {
                const c = window.miriDashboard.charts.force, u = c.u;
                const bad = c.valid.map((v, i) => (v ? -1 : i)).filter((i) => i >= 0 && i < u.data[0].length);
                return { bad: bad.length, drawn: bad.filter((i) => u.data.slice(1).some((y) => y[i] !== null)).length,
                         tensions: window.miriDashboard.charts.tensions.u.data[1].filter((v) => v !== null).length };
            }""")

        samples = wait_until(lambda: (n := invalid_samples())["bad"] >= 5 and n, timeout=10)
        assert samples["drawn"] == 0 and samples["tensions"] > 0, samples
        # Invalid values are grey, not bold, with the reason beside them (and in their title).
        reason = text(page, "valid").removeprefix("INVALID: ")
        for testid in ("force-x", "force-magnitude", "torque", "tip"):
            el = page.get_by_test_id(testid)
            assert "invalid" in classes(el) and el.get_attribute("title") == reason, testid
        force_x = page.get_by_test_id("force-x")
        assert computed(force_x, "color") == "rgb(154, 161, 169)" and computed(force_x, "fontWeight") == "400"
        assert text(page, "quality").startswith(f"INVALID: {reason}")
        page.get_by_test_id("token").fill(TOKEN)
        page.get_by_test_id("tare").click()
        wait_until(lambda: "tared at" in text(page, "tare-result"), timeout=20)
        # Acknowledged in local time, not in microseconds, and the zero per cable is in the cable table.
        assert re.match(r"tared at \d\d:\d\d:\d\d over 500 samples \(spread ≤ [\d.]+ µm\)", text(page, "tare-result"))
        zeros = page.get_by_test_id("tensions").locator("td.z").all_inner_texts()
        assert len(zeros) == 8 and all(5 < float(z) < 15 for z in zeros), zeros  # mm of spring stretch
        wait_until(lambda: text(page, "valid") == "valid", timeout=5)
        assert abs(number(page, "force-x")) < 0.02 and abs(number(page, "force-z")) < 0.02
        assert "invalid" not in classes(force_x) and not force_x.get_attribute("title")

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

        assert page.get_by_test_id("cal-points").locator("tbody tr").count() == 5
        # The table with its points is whole in its box at 1000 px too (its "samples" column was cut).
        page.set_viewport_size({"width": 1000, "height": 1000})
        boxes = page.get_by_test_id("cal-points").locator("xpath=..")

        def whole():
            return boxes.evaluate("e => e.scrollWidth <= e.clientWidth + 1 && e.clientWidth < 700")

        try:
            wait_until(whole, timeout=5)
        except TimeoutError:
            raise AssertionError(boxes.evaluate("e => [e.scrollWidth, e.clientWidth]")) from None
        page.set_viewport_size({"width": 1400, "height": 1000})
        shot = screenshot_path(tmp_path)
        page.evaluate("scrollTo(0, 0)")  # the status bar is sticky: at the top of the picture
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


# (1000 px: where the calibration table's last column was once cut off in its scroll box.)
SIZES = {
    "wide": {"width": 1600, "height": 1000},
    "medium": {"width": 1000, "height": 900},
    "narrow": {"width": 390, "height": 844},
}

# What could go wrong at a window's size, measured on the page.
LAYOUT = """() => {
    const box = (e) => e.getBoundingClientRect();
    const values = [...document.querySelectorAll("#readout td span[id]")];
    const lineHeight = (e) => parseFloat(getComputedStyle(e).fontSize) * 1.6;
    return {
        overflow: document.documentElement.scrollWidth - innerWidth,
        wrapped: values.filter((e) => e.getClientRects().length !== 1 || box(e).height > lineHeight(e))
            .map((e) => e.id),
        clipped: values.filter((e) => e.parentElement.scrollWidth > e.parentElement.clientWidth).map((e) => e.id),
        charts: [...document.querySelectorAll(".chart canvas, .view canvas")].filter((c) => c.offsetParent)
            .map((c) => [c.closest("[data-testid]").dataset.testid, box(c).width, box(c).height, box(c).right]),
        scrolls: [...document.querySelectorAll(".scroll")].filter((e) => e.offsetParent)
            .map((e) => [e.querySelector("table").id || "cables", e.scrollWidth, e.clientWidth]),
        tables: [...document.querySelectorAll("table:not(.u-legend)")].map((t) =>
            [t.id || t.className, [...t.querySelectorAll("thead th")].map((th) => th.textContent.trim())]),
    };
}"""


def test_the_page_at_two_window_sizes(procs, tmp_path):
    """A bench load, the page at 1600 x 1000, 1000 x 900 and at a phone's 390 x 844: nothing wider than the
    window, no value wrapping or clipped, every chart drawn at a usable size, every table with
    its headers; a screenshot of each (dashboard-wide.png, dashboard-narrow.png)."""
    base = start_service(procs, tmp_path)
    hang(base, [2.0, 1.0, -9.0])
    for name, viewport in SIZES.items():
        with dashboard(base, viewport=viewport) as (page, errors):
            wait_until(lambda: text(page, "state") == "ENABLED" and number(page, "force-z") < -8.5, timeout=20)
            page.wait_for_timeout(1500)  # a second and a half of history on the charts
            layout = page.evaluate(LAYOUT)
            assert layout["overflow"] <= 0, (name, layout["overflow"])
            assert layout["wrapped"] == [] and layout["clipped"] == [], (name, layout)
            drawn = {c[0]: c for c in layout["charts"]}
            assert set(drawn) >= {"force-chart", "torque-chart", "tip-chart", "tensions-chart", "sketch", "sketch-top"}
            for testid, width, height, right in layout["charts"]:
                least = 240 if testid.startswith("sketch") else min(300, viewport["width"] - 60)
                assert width >= least and height >= 100, (name, testid, width, height)
                assert right <= viewport["width"], (name, testid, right)
            # Every table whole in its box: no column (the calibration's "samples") cut off to scroll to.
            assert len(layout["scrolls"]) >= 3, layout["scrolls"]
            for table, scroll_width, client_width in layout["scrolls"]:
                assert scroll_width <= client_width + 1, (name, table, scroll_width, client_width)
            for table, headers in layout["tables"]:
                assert headers and all(headers), (name, table, headers)
            cables = page.get_by_test_id("tensions").locator("tr")
            assert cables.count() == 8 and "upper_000" in cables.first.inner_text()
            page.screenshot(path=str(screenshot_path(tmp_path, name)), full_page=True)
            assert screenshot_path(tmp_path, name).stat().st_size > 20_000
            assert errors == []


def test_the_canvases_are_sharp_on_a_hidpi_screen(procs, tmp_path):
    """At devicePixelRatio 2 every canvas (uPlot's and the mechanism's) has two backing pixels per
    CSS pixel each way."""
    base = start_service(procs, tmp_path)
    with dashboard(base, viewport={"width": 1280, "height": 900}, device_scale_factor=2) as (page, errors):
        wait_until(lambda: text(page, "state") == "ENABLED", timeout=20)
        measure = """() => [...document.querySelectorAll("canvas")].filter((c) => c.offsetParent)
            .map((c) => [c.closest("[data-testid]").dataset.testid, c.width, c.height,
                         c.getBoundingClientRect().width, c.getBoundingClientRect().height])"""

        def sized():  # every canvas laid out and its backing store at 2x: then measured
            found = page.evaluate(measure)
            return len(found) >= 7 and all(abs(w - 2 * cw) <= 1 for _, w, _, cw, _ in found) and found

        try:
            canvases = wait_until(sized, timeout=15)
        except TimeoutError:
            canvases = page.evaluate(measure)
        assert page.evaluate("devicePixelRatio") == 2
        assert len(canvases) >= 7, canvases  # four time charts, the experiment's plot, two views
        for testid, width, height, css_width, css_height in canvases:
            assert css_width > 100 and abs(width - 2 * css_width) <= 1 and abs(height - 2 * css_height) <= 1, (
                testid,
                width,
                height,
                css_width,
                css_height,
            )
        assert errors == []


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
    static = ROOT / "web" / "static"
    missing = [u for u in links if not u.startswith("data:") and not (static / u).is_file()]
    assert missing == []  # the vendored libraries are there, in the tree (and so in the wheel)
    for script in ("app.js", "charts.js", "sketch.js"):  # no URL of a host in our code
        assert re.findall(r"(?:https?:)?//[A-Za-z0-9-]+\.[A-Za-z]", (static / script).read_text()) == [], script


def test_the_experiment_runner_on_the_page(procs, tmp_path):
    base = start_service(procs, tmp_path)
    with dashboard(base) as (page, errors):
        wait_until(lambda: text(page, "state") == "ENABLED", timeout=20)
        page.get_by_test_id("token").fill(TOKEN)
        page.get_by_test_id("exp-protocol").select_option("bench_ii")
        page.get_by_test_id("exp-start").click()
        # While it runs, the page says what it waits for (not a bare "running 0/7").
        hint = re.compile(r"step \d of 7: (taring|hanging|settling|averaging)")
        wait_until(lambda: hint.search(text(page, "exp-hint")), timeout=30)  # the run's own words
        assert re.search(r"step \d of 7", text(page, "exp-hint"))
        wait_until(lambda: "completed 7/7" in text(page, "exp-status"), timeout=120, interval=0.5)
        assert not page.get_by_test_id("exp-hint").is_visible()
        rows = page.get_by_test_id("exp-table").locator("tr")
        assert rows.count() == 8  # a header and seven steps
        errors_pct = [float(rows.nth(i).locator("td").nth(3).inner_text()) for i in range(1, 8)]
        assert max(errors_pct) < 1.0
        link = page.get_by_test_id("exp-csv")
        assert link.is_visible()
        csv = httpx.get(base + link.get_attribute("href"), timeout=10)
        assert csv.status_code == 200 and csv.text.startswith('"step"') and csv.text.count("\n") == 8
        # The plot is a chart with its legend (its axes and their numbers are drawn on the canvas).
        plot = page.get_by_test_id("exp-plot")
        assert "CF (N)" in plot.inner_text() and "error (%)" in plot.inner_text()
        assert plot.locator("canvas").bounding_box()["width"] > 200
        # ...and its points: the uPlot instance holds the seven steps' MF and CF.
        data = page.evaluate("window.miriDashboard.expPlot.u.data")
        assert len(data[0]) == 7 and sum(v is not None for v in data[2]) == 7, data
    assert errors == []


# Records, on the page's own clocks, when the state badge first reads FAULT: wall clock (ms, against
# this process's) and performance.now() (against the page's record of the first FAULT event's arrival).
WATCH_FAULT = """() => {
    const el = document.getElementById("state");
    window.faultShownAt = null;
    window.faultShownPerf = null;
    window.miriDashboard.firstFaultEventAt = null;
    window.faultWatch = window.faultWatch || new MutationObserver(() => {
        if (window.faultShownAt === null && el.textContent === "FAULT") {
            [window.faultShownAt, window.faultShownPerf] = [Date.now(), performance.now()];
        }
    });
    window.faultWatch.observe(el, { childList: true, characterData: true, subtree: true });
}"""


def fault_latency(page, dev, sig: int) -> tuple[float, float]:
    """Seconds from sending ``sig`` to the device to the page's badge reading FAULT (the page's
    wall clock against this process's: one machine), and the page's own share: from the first
    event saying FAULT arriving to the badge changing (both on the page's performance.now())."""
    page.evaluate(WATCH_FAULT)
    sent_at = time.time()
    dev.send_signal(sig)
    wait_until(lambda: text(page, "state") == "FAULT" and page.evaluate("window.faultShownPerf !== null"), timeout=15)
    shown_at, shown_perf, arrived = page.evaluate(
        "[window.faultShownAt, window.faultShownPerf, window.miriDashboard.firstFaultEventAt]"
    )
    assert arrived is not None, "the badge reads FAULT with no FAULT event recorded"
    return shown_at / 1000 - sent_at, (shown_perf - arrived) / 1000


def test_a_dead_device_turns_the_page_to_fault_and_its_values_stale(procs, tmp_path, capsys):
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
    streams: list[str] = []
    with dashboard(base) as (page, errors):
        page.on("request", lambda r: "/api/v1/stream" in r.url and streams.append(r.url))
        wait_until(lambda: text(page, "state") == "ENABLED" and text(page, "valid") == "valid", timeout=20)
        state = page.get_by_test_id("state")
        force = page.get_by_test_id("force-x")
        assert "ENABLED" in classes(state) and "stale" not in classes(force)
        assert not page.get_by_test_id("banner").is_visible()

        # FAULT within a second is the service's 0.5 s without a sample, then the next event; what
        # makes the page's part short: it asks for 10 events a second or more and renders the
        # state from every one (no timing asserted here: the machine is shared; the time is printed).
        page.reload()  # the stream's request, seen from the start
        wait_until(lambda: text(page, "state") == "ENABLED" and text(page, "valid") == "valid", timeout=20)
        assert streams and all(float(parse_qs(urlparse(u).query)["hz"][0]) >= 10 for u in streams), streams
        # A device that stops sending (SIGSTOP: the link open, no sample: the service's 0.5 s), then
        # sends again; then one that dies (SIGKILL: the link gone).
        stalled, stalled_page = fault_latency(page, dev, signal.SIGSTOP)
        dev.send_signal(signal.SIGCONT)
        wait_until(lambda: text(page, "state") == "ENABLED" and text(page, "valid") == "valid", timeout=30)
        killed, killed_page = fault_latency(page, dev, signal.SIGKILL)
        dev.wait(10)
        with capsys.disabled():
            print(
                f"\nthe page showed FAULT {stalled * 1000:.0f} ms after the device stopped sending, "
                f"{killed * 1000:.0f} ms after it was killed; the page's own share (FAULT event to "
                f"badge): {stalled_page * 1000:.0f} ms and {killed_page * 1000:.0f} ms"
            )
        # The page's share, measured in the page: the badge changes at the FAULT event, not at a later
        # redraw (1 s: generous, this is a render in the same task, whatever the machine's load).
        assert 0 <= stalled_page < 1.0 and 0 <= killed_page < 1.0, (stalled_page, killed_page)
        assert "FAULT" in classes(state)
        red = state.evaluate("e => getComputedStyle(e).backgroundColor")
        assert red == "rgb(211, 47, 47)", red
        wait_until(lambda: text(page, "valid").startswith("STALE ("), timeout=5)
        for testid in ("force-x", "force-y", "force-z", "force-magnitude", "torque", "tip", "tensions"):
            el = page.get_by_test_id(testid)
            assert "stale" in classes(el), testid
            assert "line-through" in el.evaluate("e => getComputedStyle(e).textDecorationLine"), testid
        assert page.get_by_test_id("banner").is_visible() and "STALE" in text(page, "banner")
        assert text(page, "quality").startswith("STALE: ")  # the reason, beside the values
        for chart in ("force-chart", "torque-chart", "tip-chart", "tensions-chart"):
            assert page.get_by_test_id(chart).locator(".overlay").inner_text().startswith("STALE"), chart
        # The age goes on counting: the page is fed while nothing arrives.
        age = float(text(page, "valid").split("(")[1].split(" s)")[0])
        wait_until(lambda: float(text(page, "valid").split("(")[1].split(" s)")[0]) > age, timeout=10)
        page.screenshot(path=str(screenshot_path(tmp_path, "fault")), full_page=True)
        assert errors == []

        # The service itself gone: the page says so rather than freezing on its last event.
        # (SIGKILL: a service that dies, not one that stops.)
        svc.kill()
        svc.wait(15)
        wait_until(lambda: text(page, "state") == "NO LINK", timeout=15)
        assert "FAULT" in classes(state) and "stale" in classes(force)


def test_a_refused_stream_shows_no_link_then_recovers(procs, tmp_path):
    """The service's 32 event streams all taken: the page's stream is refused (503), which closes an
    EventSource for good; the page says NO LINK with the reason and, once streams are freed, opens
    another and is back to ENABLED."""
    base = start_service(procs, tmp_path)
    stop, opened, failures = threading.Event(), [], []

    def hold():
        try:
            with httpx.Client(timeout=30) as client, client.stream("GET", f"{base}/api/v1/stream?hz=1") as r:
                opened.append(r.status_code)
                for _ in r.iter_bytes():
                    if stop.is_set():
                        break
        except Exception as e:  # noqa: BLE001 - said in the assertion below
            failures.append(repr(e))

    threads = [threading.Thread(target=hold, daemon=True) for _ in range(32)]
    try:
        for t in threads:
            t.start()
        wait_until(lambda: len(opened) + len(failures) == 32, timeout=30)
        assert opened == [200] * 32, (opened, failures)
        assert httpx.get(f"{base}/api/v1/stream?hz=1", timeout=5).status_code == 503
        with dashboard(base) as (page, errors):
            wait_until(lambda: text(page, "state") == "NO LINK", timeout=15)
            assert "FAULT" in classes(page.get_by_test_id("state"))
            wait_until(lambda: "503" in text(page, "banner"), timeout=15)  # with the reason
            assert "trying again" in text(page, "banner")
            stop.set()
            for t in threads:
                t.join(10)
            wait_until(lambda: text(page, "state") == "ENABLED", timeout=30)
            assert not page.get_by_test_id("banner").is_visible()
            opened_streams = page.evaluate("window.miriDashboard.streamsOpened")
            assert opened_streams >= 2
            # A hidden tab closes its stream and says it is paused (not NO LINK); shown, it opens another.
            hide = """(hidden) => {
                Object.defineProperty(document, "hidden", { configurable: true, get: () => hidden });
                document.dispatchEvent(new Event("visibilitychange"));
            }"""
            page.evaluate(hide, True)
            wait_until(lambda: text(page, "link") == "paused (tab hidden)", timeout=5)
            page.wait_for_timeout(2500)  # past the first-event and the link timeouts: still paused
            assert text(page, "link") == "paused (tab hidden)" and text(page, "state") != "NO LINK"
            page.evaluate(hide, False)
            wait_until(lambda: text(page, "state") == "ENABLED" and "/s" in text(page, "link"), timeout=15)
            assert page.evaluate("window.miriDashboard.streamsOpened") == opened_streams + 1
            # The refused stream's request logs a console error in Chromium (its 503): that one only.
            assert all("stream" in e or "503" in e for e in errors), errors
    finally:
        stop.set()


def _up(base):
    try:
        return httpx.get(f"{base}/api/v1/readings/latest", timeout=2).status_code == 200
    except httpx.TransportError:
        return False
