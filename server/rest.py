"""REST endpoints: whole-clip completion, health, readiness, metrics, models."""

from __future__ import annotations

import asyncio
import re
import threading
import time
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Query, Request
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model

from handprior_runtime.core.bvh import BvhError, parse_bvh
from handprior_runtime.core.retarget import RetargetError
from handprior_runtime.engine.options import BATCH_COMMIT, DEFAULTS, SessionOptions
from handprior_runtime.engine.session import RigSpec, SessionError

from . import protocol as P
from .deps import EngineDep, MetricsDep, SettingsDep
from .metrics import CONTENT_TYPE_LATEST


class ErrorResponse(BaseModel):
    error: str = Field(description="machine-readable kind")
    message: str = Field(description="what was wrong, for people")
    detail: list[dict[str, Any]] | None = Field(None, description="validation errors, where there are several")


# The options a whole-clip request sets (fps is the clip's own); whole clips commit whole windows.
CLIP_OPTIONS = ("steps", "guidance", "seed", "sampler", "commit", "eta", "blend")
_CLIP_FIELDS = P.option_fields(*CLIP_OPTIONS, commit=BATCH_COMMIT)


class _Forbid(BaseModel):
    model_config = ConfigDict(extra="forbid")


CompleteOptions = create_model("CompleteOptions", __base__=_Forbid, __doc__="Options of a JSON completion request.",
                               **_CLIP_FIELDS)
# The query string of a BVH completion: the same options, and the rig preset.
CompleteQuery = create_model(
    "CompleteQuery", __doc__="Options of a BVH completion request (query string).", **_CLIP_FIELDS,
    rig=(P.RigPreset, Field("auto", description="joint-name preset; 'auto' detects it")))


def clip_options(given: BaseModel, fps: float = DEFAULTS.fps, max_pending: int = DEFAULTS.max_pending) -> SessionOptions:
    """The engine's options for one request (not yet validated)."""
    return SessionOptions(**given.model_dump(include=set(CLIP_OPTIONS)), fps=fps, max_pending=max_pending)


class CompleteJsonRequest(create_model("_ClipRate", __base__=_Forbid, **P.option_fields("fps"))):
    """A clip as arrays: the rig, then per frame root translation + quaternions, or BVH channel values."""

    rig: P.RigIn
    root: list[list[float]] | None = Field(None, description="(T, 3) root translation")
    rotations: list[list[list[float]]] | None = Field(
        None, description="(T, J, 4) local quaternions w, x, y, z of the rig's joints, in hierarchy order")
    channels: list[list[float]] | None = Field(None, description="(T, C) the rig's BVH channel values")
    options: CompleteOptions = Field(default_factory=CompleteOptions)


class CompleteJsonResponse(BaseModel):
    hand_joints: list[P.HandJoint] = Field(description="the joints 'rotations' covers, in order")
    frames: int
    rotations: list[list[list[float]]] = Field(description="(frames, H, 4) local quaternions w, x, y, z")


class Health(BaseModel):
    status: Literal["ok"]


class Readiness(BaseModel):
    ready: bool
    model_loaded: bool
    scheduler_running: bool
    error: str | None = None


class ModelInfo(BaseModel):
    model_config = ConfigDict(extra="allow")
    name: str
    config: dict[str, Any]
    parameters: int
    licence: str | None = None
    attribution: str | None = None
    checksum: str | None = None
    backend: str | None = None
    device: str | None = None


class ModelList(BaseModel):
    models: list[ModelInfo]


def error_response(status: int, code: str, message: str, headers: dict | None = None) -> JSONResponse:
    return JSONResponse({"error": code, "message": message}, status_code=status, headers=headers)


_ERR = {"model": ErrorResponse}
_BVH_TYPES = ("text/plain", "application/octet-stream", "application/x-bvh", "chemical/x-bvh", "text/x-bvh")
_FRAMES_RE = re.compile(r"^\s*Frames\s*:\s*(\d+)", re.IGNORECASE | re.MULTILINE)

router = APIRouter()
public = APIRouter()  # no API key: liveness and readiness probes


@public.get("/healthz", response_model=Health, summary="Liveness: the process is up")
async def healthz() -> dict:
    return {"status": "ok"}


@public.get("/readyz", response_model=Readiness, summary="Readiness: model loaded and scheduler running",
            responses={503: {"model": Readiness, "description": "not ready"}})
async def readyz(request: Request) -> Any:
    engine = getattr(request.app.state, "engine", None)
    err = getattr(engine, "error", None)
    body = {"ready": False, "model_loaded": engine is not None,
            "scheduler_running": bool(engine is not None and engine.running),
            "error": None if err is None else f"{type(err).__name__}: {err}"}
    body["ready"] = body["model_loaded"] and body["scheduler_running"] and err is None \
        and not request.app.state.hub.draining
    return JSONResponse(body, status_code=200 if body["ready"] else 503)


@router.get("/metrics", summary="Prometheus metrics", response_class=Response,
            responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}},
                             "description": "Prometheus text exposition format"}, 401: _ERR})
async def metrics(request: Request, m: MetricsDep) -> Response:
    m.poll(getattr(request.app.state, "engine", None))
    return Response(m.render(), media_type=CONTENT_TYPE_LATEST)


@router.get("/v1/models", response_model=ModelList, summary="The loaded model, its config and licence",
            responses={401: _ERR, 503: _ERR})
async def models(engine: EngineDep) -> dict:
    return {"models": [engine.model_info]}


_COMPLETE_BODY = {
    "required": True,
    "content": {
        "text/plain": {"schema": {"type": "string", "description": "a BVH clip (HIERARCHY and MOTION)"}},
        "application/json": {"schema": {"$ref": "#/components/schemas/CompleteJsonRequest"}},
    },
}


@router.post(
    "/v1/complete",
    summary="Complete the hands of a whole clip",
    description=(
        "Send a BVH clip as the body (`Content-Type: text/plain`, also `application/octet-stream` or "
        "`application/x-bvh`) and get the completed BVH back: the clip's own skeleton, body channels "
        "unchanged, wrist and finger joints written (finger joints added under the wrists where the rig had "
        "none). Options come from the query string.\n\n"
        "Or send `application/json` (CompleteJsonRequest: the rig plus per-frame arrays) and get the hand "
        "joints' local quaternions back as JSON (CompleteJsonResponse); options then come from its "
        "`options` field and the query string is ignored.\n\n"
        "Limits: the body may hold at most `max_request_bytes` (413 `request_too_large`) and the clip at most "
        "`max_clip_frames` frames (413 `clip_too_long`). Unreadable BVH, an unknown rig or bad options: 422."
    ),
    response_class=PlainTextResponse,
    responses={
        200: {"content": {"text/plain": {"schema": {"type": "string"}},
                          "application/json": {"schema": {"$ref": "#/components/schemas/CompleteJsonResponse"}}},
              "description": "the completed clip: BVH text, or JSON for a JSON request"},
        401: _ERR, 413: _ERR, 415: _ERR, 422: _ERR, 503: _ERR,
    },
    openapi_extra={"requestBody": _COMPLETE_BODY},
)
async def complete(
    request: Request,
    engine: EngineDep,
    settings: SettingsDep,
    m: MetricsDep,
    query: Annotated[CompleteQuery, Query()],
) -> Response:
    ctype = request.headers.get("content-type", "text/plain").split(";")[0].strip().lower()
    is_json = ctype == "application/json" or ctype.endswith("+json")
    if not is_json and ctype not in _BVH_TYPES:
        m.error("unsupported_media_type")
        return error_response(415, "unsupported_media_type",
                              f"Content-Type {ctype!r} is not accepted: send BVH as text/plain or a "
                              "CompleteJsonRequest as application/json")
    body = await _read_limited(request, settings.max_request_bytes)
    if body is None:
        m.error("request_too_large")
        return error_response(413, "request_too_large",
                              f"the request body exceeds max_request_bytes={settings.max_request_bytes}")
    sem: asyncio.Semaphore = request.app.state.completions
    if is_json:
        return await _complete_json(body, engine, settings, m, sem)
    try:
        text = body.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        m.error("bad_bvh")
        return error_response(422, "bad_bvh", f"the body is not UTF-8 text: {exc.reason} at byte {exc.start}")
    frames = _FRAMES_RE.search(text)
    if frames is not None and int(frames.group(1)) > settings.max_clip_frames:
        m.error("clip_too_long")
        return error_response(413, "clip_too_long", f"the clip has {frames.group(1)} frames; at most "
                                                    f"{settings.max_clip_frames} are accepted")
    options = clip_options(query)
    try:
        options.validate(max_steps=settings.max_steps)
        async with sem:
            out = await asyncio.to_thread(_complete_text, engine, text, query.rig, options, settings.max_clip_frames)
    except SessionError as exc:
        m.completions.labels(outcome="rejected").inc()
        m.error(exc.code)
        return error_response(422, exc.code, exc.message)
    except _TooLong as exc:
        m.error("clip_too_long")
        return error_response(413, "clip_too_long", str(exc))
    except (BvhError, ValueError) as exc:
        m.completions.labels(outcome="rejected").inc()
        kind = "bad_rig" if isinstance(exc, RetargetError) else "bad_bvh"
        m.error(kind)
        return error_response(422, kind, str(exc))
    m.completions.labels(outcome="ok").inc()
    return PlainTextResponse(out, media_type="text/plain")


class _TooLong(ValueError):
    pass


def _complete_text(engine, text: str, rig: str, options: SessionOptions, max_frames: int) -> str:
    clip = parse_bvh(text, "<upload>")  # cheap next to inference; rejects bad input before a session opens
    if clip.num_frames > max_frames:
        raise _TooLong(f"the clip has {clip.num_frames} frames; at most {max_frames} are accepted")
    return engine.complete_clip(text, rig, options)


async def _read_limited(request: Request, limit: int) -> bytes | None:
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        return None
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            return None
        chunks.append(chunk)
    return b"".join(chunks)


async def _complete_json(body: bytes, engine, settings, m, sem: asyncio.Semaphore) -> Response:
    try:
        req = CompleteJsonRequest.model_validate_json(body)
    except ValidationError as exc:
        m.error("invalid_request")
        return JSONResponse({"error": "invalid_request", "message": P.describe_validation(exc),
                             "detail": _jsonable_errors(exc)}, status_code=422)
    T = len(req.channels) if req.channels is not None else len(req.root or [])
    if T > settings.max_clip_frames:
        m.error("clip_too_long")
        return error_response(413, "clip_too_long", f"the clip has {T} frames; at most "
                                                    f"{settings.max_clip_frames} are accepted")
    try:
        msg = P.FramesMsg(type="frames", root=req.root, rotations=req.rotations, channels=req.channels)
        form, arrays = P.frames_from_message(msg, 0, 0)
        # The whole clip is pushed at once: it must fit under the pending limit.
        options = clip_options(req.options, fps=req.fps, max_pending=max(DEFAULTS.max_pending, T))
        options.validate(max_steps=settings.max_steps)
        spec = RigSpec(preset=req.rig.preset, joint_map=req.rig.joint_map, hierarchy=req.rig.hierarchy,
                       joints=None if req.rig.joints is None else [j.model_dump() for j in req.rig.joints])
        async with sem:
            hand_joints, quats = await asyncio.to_thread(_complete_arrays, engine, spec, options, form, arrays)
    except P.ProtocolError as exc:
        m.error(exc.code)
        return error_response(422, exc.code, exc.message)
    except SessionError as exc:
        m.completions.labels(outcome="rejected").inc()
        m.error(exc.code)
        return error_response(422, exc.code, exc.message)
    m.completions.labels(outcome="ok").inc()
    return JSONResponse({"hand_joints": hand_joints, "frames": int(quats.shape[0]), "rotations": quats.tolist()})


def _jsonable_errors(exc: ValidationError) -> list[dict]:
    out = []
    for e in exc.errors(include_url=False, include_context=False)[:20]:
        out.append({"loc": [str(p) for p in e["loc"]], "msg": e["msg"], "type": e["type"]})
    return out


def _complete_arrays(engine, spec: RigSpec, options: SessionOptions, form: str, arrays) -> tuple[list, np.ndarray]:
    chunks: list = []
    done = threading.Event()
    total = int(arrays[0].shape[0])

    def on_frames(f) -> None:
        chunks.append(f.rotations)
        if sum(len(c) for c in chunks) >= total:
            done.set()

    session = engine.open_session(spec, options, on_frames)
    try:
        if form == "quaternions":
            session.push_quaternions(*arrays)
        else:
            session.push_channels(*arrays)
        session.flush()
        deadline = time.monotonic() + max(60.0, total * 0.5)
        while not done.wait(0.05):
            if getattr(engine, "error", None) is not None or not engine.running:
                raise SessionError("closed", "the engine stopped while completing the clip")
            if time.monotonic() > deadline:
                raise SessionError("closed", "the completion timed out")
    finally:
        engine.close_session(session.id)
    body = set(session.joint_names)
    hand_joints = [dict(h, added=h["name"] not in body) for h in session.hand_joints]
    return hand_joints, np.concatenate(chunks).astype(np.float64)
