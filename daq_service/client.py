"""The CLI's side of tare and calibration: requests to a running service's REST API."""

from __future__ import annotations

import json
import os
import urllib.error
import urllib.request


class ApiError(RuntimeError):
    pass


def call(url: str, method: str, path: str, token: str | None = None, body: dict | None = None,
         timeout: float = 120.0) -> dict | list:
    token = token or os.environ.get("DAQ_TOKEN")
    headers = {"Content-Type": "application/json"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url.rstrip("/") + path, data=data, method=method, headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=timeout) as resp:
            return json.loads(resp.read() or b"null")
    except urllib.error.HTTPError as exc:
        try:
            detail = json.loads(exc.read()).get("detail")
        except (ValueError, AttributeError):
            detail = exc.reason
        raise ApiError(f"{method} {path}: {exc.code} {detail}") from exc
    except urllib.error.URLError as exc:
        raise ApiError(f"no service at {url}: {exc.reason}") from exc
