"""HTTP hardening: strict request bodies, a cap on their size, and the exposure warning."""

from __future__ import annotations

import json
from typing import Annotated, Any

from pydantic import BaseModel, BeforeValidator, ConfigDict
from starlette.types import ASGIApp, Message, Receive, Scope, Send

LOOPBACK = ("127.0.0.1", "localhost", "::1")


class StrictBody(BaseModel):
    """A request body: numbers are numbers (no ``true`` for 1.0, no ``"5"``), finite, and an unknown field
    (a misspelt ``sample`` for ``samples``) gets 422 naming it instead of being ignored."""

    model_config = ConfigDict(strict=True, allow_inf_nan=False, extra="forbid")


def _whole(value: Any) -> Any:
    return int(value) if isinstance(value, float) and value.is_integer() else value


Count = Annotated[int, BeforeValidator(_whole)]
"""A count in a strict body: JSON Schema's integer, so 500.0 is 500, and 500.5 or ``true`` is refused."""


class BodyLimit:
    """ASGI middleware: a request body over ``max_bytes`` gets 413, whether it declares its length
    or streams it in chunks; the endpoint never sees it."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_bytes:
            return await self._refuse(send)
        # Read the whole body first (it is small, or it is refused), then hand it on.
        body, more = b"", True
        while more:
            message = await receive()
            if message["type"] != "http.request":
                return await self.app(scope, _replay([message]), send)
            body += message.get("body", b"")
            more = message.get("more_body", False)
            if len(body) > self.max_bytes:
                return await self._refuse(send)
        await self.app(scope, _replay([{"type": "http.request", "body": body, "more_body": False}], receive), send)

    async def _refuse(self, send: Send) -> None:
        body = json.dumps({"detail": f"request body larger than {self.max_bytes} bytes"}).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())],
            }
        )
        await send({"type": "http.response.body", "body": body})


def _replay(messages: list[Message], then: Receive | None = None) -> Receive:
    queue = list(messages)

    async def receive() -> Message:
        if queue:
            return queue.pop(0)
        if then is not None:
            return await then()
        return {"type": "http.disconnect"}

    return receive


def exposure_warning(host: str) -> str | None:
    """A loud warning when the API listens beyond this machine."""
    if host in LOOPBACK:
        return None
    bar = "!" * 78
    return (
        f"{bar}\nWARNING: the REST API listens on {host}, beyond this machine. Reads are open to anyone who can\n"
        "reach it; mutating endpoints need the token. Put it behind a firewall or a TLS proxy on a\n"
        f"hospital network, and prefer --api-host 127.0.0.1.\n{bar}"
    )
