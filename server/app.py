"""The FastAPI application: ``create_app(settings)``.

The engine is built in the app's lifespan (so importing the app is cheap, and a
failed model load fails the start, not the first request) and stopped there:
every open session is flushed (its pending hand frames are delivered) and closed
with reason ``server_shutdown`` before the engine's scheduler stops.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
from typing import Any, Callable

from fastapi import Depends, FastAPI
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.staticfiles import StaticFiles

from handprior_runtime import __version__

from . import memory, rest, stream, viewer
from .deps import require_api_key
from .metrics import Metrics
from .settings import Settings

log = logging.getLogger("handprior.server")

EngineFactory = Callable[[Settings], Any]


def build_engine(settings: Settings) -> Any:
    """The engine the settings describe (bundled model unless ``settings.model``)."""
    from handprior_runtime.engine.core import EngineConfig, load_engine

    config = EngineConfig(device=settings.device, backend=settings.backend, max_batch=settings.max_batch,
                          max_wait_ms=settings.max_wait_ms, threads=settings.threads,
                          max_sessions=max(256, settings.max_sessions + 16), adapters=settings.adapters,
                          student=settings.student, compile=settings.compile, precision=settings.precision)
    return load_engine(settings.model, config)


def create_app(settings: Settings | None = None, engine_factory: EngineFactory | None = None) -> FastAPI:
    """The service. ``engine_factory(settings)`` builds the engine in the lifespan
    (default :func:`build_engine`); it must return an engine not yet started."""
    settings = settings or Settings()
    factory = engine_factory or build_engine
    metrics = Metrics()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        hub: stream.Hub = app.state.hub
        engine = await asyncio.to_thread(factory, settings)
        # The model, torch and the app are ~280k objects that live as long as the
        # process; a full GC pass over them took 120-250 ms, a stall of the event loop
        # and of the engine that /healthz and every stream saw (issue 11: 141-179 ms).
        # Frozen, later passes scan only what the requests make.
        gc.collect()
        gc.freeze()
        engine.start()
        app.state.engine = engine
        app.state.completions = rest.CompletionLane(settings.max_concurrent_completions,
                                                    settings.max_queued_completions)
        hub.start(engine)
        poller = asyncio.create_task(_poll_metrics(app))
        info = engine.model_info
        log.info("handprior ready: model %s (%s on %s)", info.get("name"), info.get("backend"), info.get("device"))
        try:
            yield
        finally:
            await hub.drain("server_shutdown")
            poller.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await poller
            await asyncio.to_thread(engine.shutdown, True)
            hub.close()
            gc.unfreeze()  # an app built again in this process (tests) freezes afresh

    protected = [Depends(require_api_key)] if settings.key is not None else []
    app = FastAPI(
        title="handprior",
        version=__version__,
        description=(
            "Hand motion completion for full-body motion: a streaming websocket (`/v1/stream`, see "
            "docs/protocol.md) and whole-clip REST completion."
            + (" All endpoints except /healthz, /readyz and the schema need the API key." if protected else "")
        ),
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.metrics = metrics
    app.state.engine = None
    app.state.hub = stream.Hub(settings, metrics)

    app.include_router(rest.public)
    app.include_router(rest.router, dependencies=protected)
    app.include_router(stream.router)  # checks the key itself (headers or ?api_key=)
    # The browser viewer: static files, public (it asks for the key to call the API).
    app.mount("/viewer", StaticFiles(directory=viewer.STATIC_DIR, html=True), name="viewer")

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request, exc: StarletteHTTPException) -> JSONResponse:
        if isinstance(exc.detail, dict) and "error" in exc.detail:
            body = exc.detail
        else:
            body = {"error": _slug(exc.status_code), "message": str(exc.detail)}
        return JSONResponse(body, status_code=exc.status_code, headers=getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _internal_error(request, exc: Exception) -> JSONResponse:
        # A bug: logged by the server with its traceback; the client gets JSON like every other error.
        metrics.error("internal")
        return JSONResponse({"error": "internal", "message": "internal server error (logged)"}, status_code=500)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request, exc: RequestValidationError) -> JSONResponse:
        errors = jsonable_encoder(exc.errors())
        first = errors[0] if errors else {}
        where = ".".join(str(p) for p in first.get("loc", ()))
        metrics.error("invalid_request")
        return JSONResponse({"error": "invalid_request", "message": f"{where}: {first.get('msg', 'invalid')}",
                             "detail": [{"loc": [str(p) for p in e.get("loc", ())], "msg": str(e.get("msg")),
                                         "type": str(e.get("type"))} for e in errors[:20]]},
                            status_code=422)

    def openapi() -> dict:
        if app.openapi_schema:
            return app.openapi_schema
        schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        comps = schema.setdefault("components", {}).setdefault("schemas", {})
        # Models referenced only from openapi_extra (the two request bodies of /v1/complete).
        for model in (rest.CompleteJsonRequest, rest.CompleteJsonResponse, rest.ErrorResponse):
            js = model.model_json_schema(ref_template="#/components/schemas/{model}")
            for name, sub in js.pop("$defs", {}).items():
                comps.setdefault(name, sub)
            comps[model.__name__] = js
        # FastAPI's default 422 schema is replaced by ErrorResponse on every route.
        for path in schema.get("paths", {}).values():
            for op in path.values():
                resp = op.get("responses", {}).get("422")
                if resp is not None:
                    resp["content"] = {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorResponse"}}}
        for unused in ("HTTPValidationError", "ValidationError"):
            comps.pop(unused, None)
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app


def _slug(status: int) -> str:
    return {401: "unauthorized", 404: "not_found", 405: "method_not_allowed", 408: "request_timeout",
            413: "request_too_large",
            415: "unsupported_media_type", 422: "invalid_request", 503: "not_ready"}.get(status, f"http_{status}")


async def _poll_metrics(app: FastAPI, period: float = 1.0) -> None:
    while True:
        await asyncio.sleep(period)
        try:
            app.state.metrics.poll(app.state.engine)
        except Exception:  # metrics must never take the server down
            log.exception("polling engine stats")
        memory.release()  # what bursts of work freed goes back to the system
