"""The REST API fuzzed by schemathesis against its own OpenAPI, on a running service (a real uvicorn
in another process, on the simulated bench at 5 kHz), with the token and without it.

Every operation gets schema-valid and schema-violating requests (schemathesis's coverage and fuzzing
phases), and every response is checked: no server error, a documented status, a body and headers
that match the schema, invalid input refused, valid input accepted. The examples are bounded
(``FUZZ_EXAMPLES`` per operation, 40 unless set) and derandomized in CI.
"""

from __future__ import annotations

import itertools
import os
from collections import Counter
from pathlib import Path

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.specs.openapi.checks import positive_data_acceptance

from daq_service.settings import Settings
from web.app import create_app

from ..conftest import Processes, free_port, get_json, wait_until

pytestmark = pytest.mark.hil

TOKEN = "fuzz-token-0123456789"
EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "40"))
SPEC = create_app(Settings()).openapi()
# The stream is an endless response: it has its own test below, not the fuzzer's.
schema = schemathesis.openapi.from_dict(SPEC).exclude(path="/api/v1/stream")
fuzz_settings = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck))
statuses: Counter = Counter()


@pytest.fixture(scope="module")
def server():
    procs, port = Processes(), free_port()
    try:
        proc = procs.start(
            "run",
            "--sim",
            "--rate",
            "5000",
            "--no-zenoh",
            "--api-port",
            str(port),
            "--token",
            TOKEN,
            "--schedule",
            "none",
            "--quiet",
        )
        base = f"http://127.0.0.1:{port}"
        wait_until(
            lambda: (
                proc.poll() is None and (get_json(f"{base}/api/v1/health") or {}).get("operating_state") == "ENABLED"
            ),
            timeout=60,
        )
        assert httpx.get(f"{base}/openapi.json").json() == SPEC  # the fuzzer reads what the service serves
        auth = {"Authorization": f"Bearer {TOKEN}"}
        session = httpx.post(f"{base}/api/v1/calibration/sessions", headers=auth).json()["id"]
        warm_up(base, auth, session)
        yield {
            "base": base,
            "proc": proc,
            "session": session,
            "ids": itertools.cycle([True, False]),
            "rss_start": rss_mib(proc.pid),
        }
    finally:
        procs.close()


def warm_up(base: str, auth: dict, session: str) -> None:
    """Each kind of request once, so that what the first of each builds (schemas, threads, their
    allocator arenas) is counted in the start, and what a fuzz adds is what the stores keep."""
    api = base + "/api/v1"
    for path in (
        "/openapi.json",
        "/api/v1/health",
        "/api/v1/readings/latest",
        "/api/v1/tare",
        "/api/v1/experiments",
        "/api/v1/sim/load",
        "/api/v1/nope",
    ):
        httpx.get(base + path, timeout=10)
    httpx.post(
        f"{api}/calibration/sessions/{session}/points",
        json={"applied_force": [0, 0, 0], "samples": 10},
        headers=auth,
        timeout=30,
    )
    httpx.post(f"{api}/calibration/sessions/{session}/fit", headers=auth, timeout=30)
    httpx.post(f"{api}/tare", json={"samples": 10}, headers=auth, timeout=30)
    job = httpx.post(f"{api}/tare", json={"samples": 10_000}, headers=auth, timeout=30).json()
    wait_until(lambda: get_json(base + job["url"])["state"] != "running", timeout=60)
    httpx.post(f"{api}/sim/load", json={"force": [0, 0, -1]}, headers=auth, timeout=30)
    httpx.post(f"{api}/sim/load", json={"force": [0, 0, 0]}, headers=auth, timeout=30)
    run = httpx.post(f"{api}/experiments", json={"protocol": "bench_ii"}, headers=auth, timeout=30).json()
    httpx.post(f"{api}/experiments/{run['id']}/cancel", headers=auth, timeout=30)
    httpx.post(f"{api}/tare", content=b"{", headers={**auth, "Content-Type": "application/json"}, timeout=30)
    with httpx.stream("GET", f"{api}/stream", timeout=10) as events:
        next(events.iter_lines())


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text(encoding="ascii").splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for {pid}")


def _with_real_ids(case, server) -> None:
    """Every other case names the real calibration session, so points, fit and apply get past 404."""
    if "session_id" in (case.path_parameters or {}) and next(server["ids"]):
        case.path_parameters["session_id"] = server["session"]


@schema.parametrize()
@fuzz_settings
def test_fuzz_without_token(case, server):
    _with_real_ids(case, server)
    response = case.call_and_validate(base_url=server["base"], timeout=30)
    statuses["no token", case.method, response.status_code] += 1
    if case.method == case.operation.method.upper() == "POST":  # nothing changes without the token
        assert response.status_code in (400, 401, 413, 422), (case.path, response.status_code, response.text)


def _excluded(case) -> list:
    """Two operations refuse with 422 what OpenAPI cannot say, and are held to every other check:
    PUT /api/v1/gravity, a quaternion that is not of unit length, a gravity under 0.1 or over 20
    m/s^2 (tests/gravity/test_gravity_cli_hil.py checks those answers); POST /api/v1/sim/load, a
    load the simulated bench has no balance under at its present gravity (a cable would go slack:
    found here at 75 N down, the gravity presumably turned by an earlier case; simulated_hw/test_physics.py
    checks NoBalance) or 2 numbers on a spatial mechanism (tests/web/test_bench_api_hil.py)."""
    if (case.method, case.path) in (("PUT", "/api/v1/gravity"), ("POST", "/api/v1/sim/load")):
        return [positive_data_acceptance]
    return []


@schema.parametrize()
@fuzz_settings
def test_fuzz_with_token(case, server):
    _with_real_ids(case, server)
    response = case.call_and_validate(
        base_url=server["base"],
        timeout=30,
        headers={"Authorization": f"Bearer {TOKEN}"},
        excluded_checks=_excluded(case),
    )
    statuses["token", case.method, response.status_code] += 1


def test_stream_refuses_rates_out_of_range(server):
    for hz in ("0", "61", "nan", "fast"):
        r = httpx.get(f"{server['base']}/api/v1/stream", params={"hz": hz}, timeout=5)
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "hz"], (hz, r.text)


def test_every_post_declares_and_answers_413_to_an_oversized_body(server):
    big = b'{"notes": "' + b"x" * 70_000 + b'"}'
    for path, ops in SPEC["paths"].items():
        if "post" in ops:
            assert "413" in ops["post"]["responses"], path
            url = server["base"] + path.replace("{session_id}", server["session"]).replace("{run_id}", "r").replace(
                "{index}", "0"
            )
            r = httpx.post(
                url,
                content=big,
                headers={"Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json"},
                timeout=10,
            )
            assert r.status_code == 413 and "larger than" in r.json()["detail"], (path, r.status_code)


def test_acquisition_went_on_through_the_fuzz(server):
    """After every fuzzed request: the process is up, ENABLED, still sampling, and no server error."""
    assert server["proc"].poll() is None
    first = get_json(f"{server['base']}/api/v1/health")
    wait_until(
        lambda: (
            get_json(f"{server['base']}/api/v1/health")["counters"]["samples"] > first["counters"]["samples"] + 2500
        ),
        timeout=10,
    )
    health = get_json(f"{server['base']}/api/v1/health")
    assert health["operating_state"] == "ENABLED" and health["counters"]["bad_frames"] == 0
    print("fuzzed requests by (token, method, status):", dict(sorted(statuses.items())))
    # Every store a client can fill (sessions, points, jobs, runs, streams) is bounded.
    rss = rss_mib(server["proc"].pid)
    print(
        f"service resident memory: {server['rss_start']:.0f} MiB at start, {rss:.0f} MiB after the fuzz "
        f"({(rss / server['rss_start'] - 1) * 100:+.1f} %)"
    )
    assert rss < 1.10 * server["rss_start"]
    assert sum(statuses.values()) > 200 and not any(status >= 500 for _, _, status in statuses)
    # Both sides were exercised: requests with the token got through (2xx), and none without it did.
    assert any(who == "token" and method == "POST" and status == 200 for who, method, status in statuses)
    assert not any(who == "no token" and method == "POST" and status < 300 for who, method, status in statuses)
