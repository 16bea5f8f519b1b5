"""A service on the unloaded simulator for the gravity tests, started as a user would."""

from __future__ import annotations

import httpx

from ..conftest import free_port, wait_until


def start_service(procs, data_dir, token: str, *flags: str):
    """``daq-service run --sim`` with the API on a free port; (its process, its base URL) once it answers."""
    port = free_port()
    proc = procs.start(
        "run", "--sim", "--schedule", "none", "--api-port", str(port), "--no-zenoh", "--quiet",
        "--data-dir", str(data_dir), "--token", token, *flags,
    )  # fmt: skip
    url = f"http://127.0.0.1:{port}"

    def ready():
        try:
            return httpx.get(f"{url}/api/v1/readings/latest", timeout=2).status_code == 200
        except httpx.TransportError:
            assert proc.poll() is None, proc.stderr.read()
            return False

    wait_until(ready, 60)
    return proc, url
