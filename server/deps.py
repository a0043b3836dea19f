"""FastAPI dependencies: the engine, the settings, the metrics, the API key."""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, HTTPException
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer
from starlette.requests import HTTPConnection

from handprior_runtime.engine.core import Engine

from .metrics import Metrics
from .settings import Settings


def get_settings(conn: HTTPConnection) -> Settings:
    return conn.app.state.settings


def get_metrics(conn: HTTPConnection) -> Metrics:
    return conn.app.state.metrics


def get_engine(conn: HTTPConnection) -> Engine:
    engine = getattr(conn.app.state, "engine", None)
    if engine is None or not engine.running or getattr(engine, "error", None) is not None:
        raise HTTPException(503, detail={"error": "not_ready", "message": "the model is not loaded or its "
                                                                           "scheduler is not running"})
    return engine


EngineDep = Annotated[Engine, Depends(get_engine)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]

_bearer = HTTPBearer(auto_error=False, description="Authorization: Bearer <HANDPRIOR_API_KEY>")
_header = APIKeyHeader(name="X-API-Key", auto_error=False, description="X-API-Key: <HANDPRIOR_API_KEY>")


def key_matches(expected: str, given: str | None) -> bool:
    return given is not None and hmac.compare_digest(expected.encode(), given.encode())


def presented_key(conn: HTTPConnection, query: bool = False) -> str | None:
    """The key a request or websocket handshake carries (header, or ``?api_key=``)."""
    auth = conn.headers.get("authorization")
    if auth:
        scheme, _, value = auth.partition(" ")
        if scheme.lower() == "bearer" and value.strip():
            return value.strip()
    key = conn.headers.get("x-api-key")
    if key:
        return key
    if query:
        return conn.query_params.get("api_key")
    return None


async def require_api_key(
    conn: HTTPConnection,
    bearer: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    header: Annotated[str | None, Depends(_header)],
) -> None:
    """Only installed on the protected routes when HANDPRIOR_API_KEY is set."""
    expected = conn.app.state.settings.key
    if expected is None:
        return
    given = bearer.credentials if bearer is not None else header
    if not key_matches(expected, given):
        conn.app.state.metrics.error("unauthorized")
        raise HTTPException(401, detail={"error": "unauthorized", "message": "a valid API key is required: "
                                         "'Authorization: Bearer KEY' or 'X-API-Key: KEY'"},
                            headers={"WWW-Authenticate": "Bearer"})
