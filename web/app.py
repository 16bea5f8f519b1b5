"""The app and its lifespan: the hardware belongs to the app's lifetime, not to module import."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

from daq_service import __version__
from daq_service.service import Service
from daq_service.settings import Settings
from estimators.mechanism import load_mechanism
from web.errors import api_fallback, internal_error, validation_error
from web.limits import BodyLimit
from web.routes import actuation, calibration, experiments, gravity, health, jobs, readings, sim, stream, tare

STATIC = Path(__file__).parent / "static"
SWAGGER_UI = "/vendor/swagger-ui"  # swagger-ui-dist, vendored in static/ (see static/vendor/README.md)


def add_docs(app: FastAPI) -> None:
    """``/docs`` from the vendored Swagger UI, not a CDN: it renders offline. (ReDoc is off.)"""

    @app.get("/docs", include_in_schema=False)
    def docs() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=f"{app.title} - Swagger UI",
            swagger_js_url=f"{SWAGGER_UI}/swagger-ui-bundle.js",
            swagger_css_url=f"{SWAGGER_UI}/swagger-ui.css",
            swagger_favicon_url=f"{SWAGGER_UI}/favicon-32x32.png",
            swagger_ui_parameters={"validatorUrl": None},  # no badge fetched from validator.swagger.io
        )


# The request fields that are a vector in the mechanism's own dimension: (x, y) planar, (x, y, z) spatial.
VECTOR_FIELDS = {
    "PointRequest": ("applied_force", "measured_displacement"),
    "LoadRequest": ("force",),
    "ConfirmRequest": ("measured_displacement",),
}


def vectors_in_openapi(app: FastAPI, dim: int) -> None:
    """The OpenAPI says what the running mechanism takes (the models allow 2 or 3 numbers, for
    either kind): 3 on a spatial one, 2 or a third that is 0 on a planar one; so that a client, or
    a fuzzer, reading it sends what is accepted."""
    plain = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = plain()
            for model, fields in VECTOR_FIELDS.items():
                props = schema["components"]["schemas"][model]["properties"]
                for name in fields:
                    for node in [props[name], *props[name].get("anyOf", [])]:
                        if node.get("type") != "array":
                            continue
                        if dim == 3:
                            node["minItems"] = node["maxItems"] = 3
                        else:  # (x, y), or (x, y, 0)
                            node["prefixItems"] = [node["items"], node["items"], {"type": "number", "const": 0}]
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]  # FastAPI's documented way to shape the schema


def create_app(settings: Settings, service: Service | None = None) -> FastAPI:
    """An app that starts ``service`` (built from ``settings`` when not given) and stops it at exit."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        svc = service or Service(settings)
        svc.start()
        app.state.service = svc
        try:
            yield
        finally:
            svc.stop()

    app = FastAPI(
        title="MIRI cable-driven sensing DAQ",
        version=__version__,
        lifespan=lifespan,
        docs_url=None,  # served by add_docs, from the vendored files
        redoc_url=None,
    )
    app.add_exception_handler(RequestValidationError, validation_error)
    app.add_exception_handler(Exception, internal_error)
    app.add_middleware(BodyLimit, max_bytes=settings.api.max_body_bytes)
    if settings.api.cors_origins:  # closed unless configured: no CORS header at all
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.api.cors_origins,
            allow_methods=["GET", "POST"],
            allow_headers=["Authorization", "Content-Type"],
        )
    app.include_router(health.router, prefix="/api/v1")
    app.include_router(readings.router, prefix="/api/v1")
    app.include_router(tare.router, prefix="/api/v1")
    app.include_router(gravity.router, prefix="/api/v1")
    app.include_router(calibration.router, prefix="/api/v1")
    app.include_router(sim.router, prefix="/api/v1")
    app.include_router(actuation.router, prefix="/api/v1")
    app.include_router(experiments.router, prefix="/api/v1")
    app.include_router(jobs.router, prefix="/api/v1")
    app.include_router(stream.router, prefix="/api/v1")
    app.include_router(api_fallback("/api"))  # after every endpoint, before the dashboard
    add_docs(app)
    dim = service.mechanism.dim if service is not None else load_mechanism(settings.mechanism).dim
    vectors_in_openapi(app, dim)
    app.mount("/", StaticFiles(directory=STATIC, html=True), name="dashboard")  # after the API: it takes the rest
    return app
