"""Shared test helpers: free ports, and service processes that are always cleaned up."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings

# CI runs the same examples every time; a local run explores new ones.
settings.register_profile("ci", derandomize=True)
if os.environ.get("CI"):
    settings.load_profile("ci")

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session", autouse=True)
def own_data_dir(tmp_path_factory) -> None:
    """No tare or calibration from the machine's user folder leaks into a test, nor out of one."""
    os.environ["DAQ_DATA_DIR"] = str(tmp_path_factory.mktemp("daq-data"))


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels() -> None:
    """Compile the estimator's kernels once, into numba's cache, before any service process needs them."""
    from estimators import Estimator, load_mechanism

    Estimator(load_mechanism("mm2_bench_ii")).estimate_batch(np.zeros((2, 8)))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def daq_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "daq_service.cli", *args]


class Processes:
    """Processes a test starts; all are ended when the test ends, whatever happened."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []

    def start(self, *args: str, **kw) -> subprocess.Popen:
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **kw.pop("env", {})}
        p = subprocess.Popen(
            daq_command(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, **kw
        )
        self.procs.append(p)
        return p

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(5)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()


@pytest.fixture
def procs() -> Iterator[Processes]:
    ps = Processes()
    try:
        yield ps
    finally:
        ps.close()


def get_json(url: str):
    """The JSON at url, or None while the service is not answering yet."""
    import httpx

    try:
        return httpx.get(url, timeout=2).json()
    except httpx.TransportError:
        return None


def zenoh_session_to(endpoint: str, proc: subprocess.Popen):
    """A zenoh session connected to a service's endpoint, once the service has a peer to offer."""
    import zenoh

    from daq_service.sinks.zenoh_sink import zenoh_config

    def try_open():
        assert proc.poll() is None, proc.stderr.read()
        s = zenoh.open(zenoh_config([], [endpoint]))
        if list(s.info.peers_zid()):
            return s
        s.close()
        return None

    return wait_until(try_open, timeout=30)


def read_for(driver, seconds: float, at_least: int = 0, timeout: float = 60.0) -> list:
    """The samples an open driver delivers in ``seconds``, and on until ``at_least`` of them (or
    ``timeout``): a count, not a rate, since the machine is shared."""
    samples, start = [], time.monotonic()
    while (time.monotonic() < start + seconds or len(samples) < at_least) and time.monotonic() < start + timeout:
        if (s := driver.read(0.2)) is not None:
            samples.append(s)
    return samples


def open_and_read(driver, seconds: float, at_least: int = 0) -> list:
    """Open the driver, read it for ``seconds`` (and on to ``at_least`` samples), close it whatever happens."""
    driver.open()
    try:
        return read_for(driver, seconds, at_least)
    finally:
        driver.close()


def wait_until(predicate, timeout: float, interval: float = 0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if value := predicate():
            return value
        time.sleep(interval)
    raise TimeoutError(f"condition not met within {timeout} s")
