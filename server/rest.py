"""REST endpoints: whole-clip completion, health, readiness, metrics, models."""

from __future__ import annotations

import asyncio
import contextlib
import re
import threading
import time
from dataclasses import replace
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Query, Request
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model

from handprior_runtime.core.bvh import BvhError, format_bvh, parse_bvh
from handprior_runtime.core.retarget import RetargetError
from handprior_runtime.engine.complete import write_hands
from handprior_runtime.engine.controls import ControlRequest, parse_attribute_flags
from handprior_runtime.engine import options as O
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
CLIP_OPTIONS = ("steps", "guidance", "history_weight", "seed", "sampler", "commit", "eta", "blend")
_CLIP_FIELDS = P.option_fields(*CLIP_OPTIONS, commit=BATCH_COMMIT)


class _Forbid(BaseModel):
    model_config = ConfigDict(extra="forbid")


CompleteOptions = create_model("CompleteOptions", __base__=_Forbid, __doc__="Options of a JSON completion request.",
                               **_CLIP_FIELDS)
# The query string of a BVH completion: the same options, the rig preset, and the controls
# in the CLI's form (`handprior complete --attribute fist=0.8 --text ... --control-guidance 2`).
CompleteQuery = create_model(
    "CompleteQuery", __doc__="Options of a BVH completion request (query string).", **_CLIP_FIELDS,
    rig=(P.RigPreset, Field("auto", description="joint-name preset; 'auto' detects it")),
    attribute=(list[str] | None, Field(None, description="an attribute control NAME=LEVEL, level in [0, 1], "
                                                          "repeatable: ?attribute=fist=0.8&attribute=spread=0.2")),
    text=(str | None, Field(None, description="a text control: a prompt naming the hands' behaviour")),
    control_guidance=(float | None, Field(None, description="guidance scale of the controls (default: "
                                                             "/v1/models controls.guidance.default: 'text' with a prompt, else "
                                                             "'attribute')")))


def query_controls(query: BaseModel) -> ControlRequest | None:
    """A BVH request's controls from its query string (``bad_control`` if malformed)."""
    request = ControlRequest(parse_attribute_flags(query.attribute or ()) or None, query.text, query.control_guidance)
    return None if request.empty and request.guidance is None else request


def clip_options(given: BaseModel, fps: float = DEFAULTS.fps, max_pending: int = DEFAULTS.max_pending) -> SessionOptions:
    """The engine's options for one request (not yet validated)."""
    return SessionOptions(**given.model_dump(include=set(CLIP_OPTIONS)), fps=fps, max_pending=max_pending)


class CompleteJsonRequest(create_model("_ClipRate", __base__=_Forbid, **P.option_fields("fps"))):
    """A clip as arrays: the rig, then per frame root translation + quaternions, or BVH channel values."""

    rig: P.RigIn
    root: list[list[P.Num]] | None = Field(None, description="(T, 3) root translation")
    rotations: list[list[list[P.Num]]] | None = Field(
        None, description="(T, J, 4) local quaternions w, x, y, z of the rig's joints, in hierarchy order")
    channels: list[list[P.Num]] | None = Field(None, description="(T, C) the rig's BVH channel values")
    options: CompleteOptions = Field(default_factory=CompleteOptions)
    controls: P.Controls | None = Field(None, description="the clip's controls (attributes, text, guidance); "
                                                          "null: none")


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
    controls: dict[str, Any] | None = Field(None, description="the controls served: per kind whether it is "
                                                              "available (and why not), attribute names and ranges, "
                                                              "the prompt limit, the control guidance")
    compiled: dict[str, str] | None = Field(None, description="per model (prior, student), which compiled denoiser "
                                                              "runs now: none, aot or torch (compile 'auto' "
                                                              "switches to aot once its background build is done)")
    precision: str | None = Field(None, description="what the denoisers compute in: float32, bfloat16 or float16")


class ModelList(BaseModel):
    models: list[ModelInfo]


def error_response(status: int, code: str, message: str, headers: dict | None = None) -> JSONResponse:
    return JSONResponse({"error": code, "message": message}, status_code=status, headers=headers)


_ERR = {"model": ErrorResponse}
_BVH_TYPES = ("text/plain", "application/octet-stream", "application/x-bvh", "chemical/x-bvh", "text/x-bvh")
_FRAMES_RE = re.compile(r"^\s*Frames\s*:\s*(\d+)", re.IGNORECASE | re.MULTILINE)

router = APIRouter()
public = APIRouter()  # no API key: liveness and readiness probes, the options' defaults


@public.get("/healthz", response_model=Health, summary="Liveness: the process is up")
async def healthz() -> dict:
    return {"status": "ok"}


@public.get("/v1/options", summary="Each session option's default, range and meaning",
            description="From engine/options.py, the one source of the defaults (streams and whole clips "
                        "share them, except commit: whole clips default to `clip_commit`). Public: the "
                        "viewer fills its form from it before any key is typed.")
async def options(settings: SettingsDep) -> dict:
    return {"options": O.option_schema(P.STREAM_OPTIONS, max_steps=settings.max_steps), "clip_commit": BATCH_COMMIT}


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
    compiled = getattr(engine, "compiled", None)
    return {"models": [dict(engine.model_info, **({"compiled": compiled()} if compiled else {}))]}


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
        "Controls (see `/v1/models` for what is served): `?attribute=fist=0.8&attribute=spread=0.2`, "
        "`?text=...`, `?control_guidance=2` for BVH; the `controls` field (`attributes`, `text`, `guidance`) for "
        "JSON. A bad control is 422 `bad_control`, one not served here 422 `control_unavailable`.\n\n"
        "Limits: the body may hold at most `max_request_bytes` (413 `request_too_large`) and the clip at most "
        "`max_clip_frames` frames (413 `clip_too_long`), and must arrive within `body_timeout_s` (408). At most "
        "`max_concurrent_completions` run at once and `max_queued_completions` more wait; beyond, 503 `busy` with "
        "`Retry-After`. A completion whose client disconnects is cancelled. Unreadable BVH, an unknown rig, bad "
        "options or frame values out of range: 422."
    ),
    response_class=PlainTextResponse,
    responses={
        200: {"content": {"text/plain": {"schema": {"type": "string"}},
                          "application/json": {"schema": {"$ref": "#/components/schemas/CompleteJsonResponse"}}},
              "description": "the completed clip: BVH text, or JSON for a JSON request"},
        401: _ERR, 408: _ERR, 413: _ERR, 415: _ERR, 422: _ERR,
        503: {"model": ErrorResponse, "description": "not ready, or busy: too many completions running and waiting "
                                                     "(a Retry-After header says when to retry)"},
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
    lane: CompletionLane = request.app.state.completions
    if not lane.enter():  # refused before its body is read: waiting bodies stay bounded
        m.completions.labels(outcome="busy").inc()
        m.error("busy")
        return error_response(503, "busy", f"{settings.max_concurrent_completions} completions are running and "
                                           f"{settings.max_queued_completions} waiting (the limits); retry later",
                              headers={"Retry-After": str(RETRY_AFTER_S)})
    try:
        return await _complete(request, engine, settings, m, query, is_json, lane)
    finally:
        lane.leave()


async def _complete(request: Request, engine, settings, m, query, is_json: bool, lane: "CompletionLane") -> Response:
    try:
        body = await asyncio.wait_for(_read_limited(request, settings.max_request_bytes), settings.body_timeout_s)
    except asyncio.TimeoutError:
        m.error("request_timeout")
        return error_response(408, "request_timeout", f"the request body did not arrive within "
                                                      f"body_timeout_s={settings.body_timeout_s:g} s")
    if body is None:
        m.error("request_too_large")
        return error_response(413, "request_too_large",
                              f"the request body exceeds max_request_bytes={settings.max_request_bytes}")
    if is_json:
        return await _complete_json(request, body, engine, settings, m, lane)
    try:
        text = body.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        m.error("bad_bvh")
        return error_response(422, "bad_bvh", f"the body is not UTF-8 text: {exc.reason} at byte {exc.start}")
    del body
    frames = _FRAMES_RE.search(text)
    if frames is not None and int(frames.group(1)) > settings.max_clip_frames:
        m.error("clip_too_long")
        return error_response(413, "clip_too_long", f"the clip has {frames.group(1)} frames; at most "
                                                    f"{settings.max_clip_frames} are accepted")
    options = clip_options(query)
    try:
        options.validate(max_steps=settings.max_steps)
        controls = query_controls(query)
        out = await lane.run(request, lambda cancel: _complete_text(engine, text, query.rig, options,
                                                                    settings.max_clip_frames, cancel, controls))
    except _ClientGone:
        return _gone(m)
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


RETRY_AFTER_S = 2


class _TooLong(ValueError):
    pass


class _ClientGone(Exception):
    """The client disconnected: its completion was cancelled."""


class CompletionLane:
    """REST completions: ``running`` at once and at most ``waiting`` more holding
    their bodies in memory for a turn (beyond, :meth:`enter` refuses). A
    completion whose client disconnects is cancelled, waiting or running: its
    session leaves the engine at once."""

    POLL_S = 0.2  # how often a running completion looks for its client

    def __init__(self, running: int, waiting: int) -> None:
        self.turns = asyncio.Semaphore(running)
        self.limit = running + waiting
        self.inside = 0

    def enter(self) -> bool:
        if self.inside >= self.limit:
            return False
        self.inside += 1
        return True

    def leave(self) -> None:
        self.inside -= 1

    async def run(self, request: Request, work):
        """``work(cancel)`` on a thread once a turn is free; raises _ClientGone (after
        setting ``cancel`` and letting the work stop) if the client disconnects."""
        cancel = threading.Event()
        started = False

        async def turn():
            nonlocal started
            async with self.turns:
                started = True
                return await asyncio.to_thread(work, cancel)

        task = asyncio.ensure_future(turn())
        try:
            while True:
                await asyncio.wait({task}, timeout=self.POLL_S)  # its (done, pending) sets, unbound: they hold the task
                if task.done():
                    return task.result()
                if await request.is_disconnected():
                    raise _ClientGone()
        except BaseException:
            cancel.set()
            if not started:
                task.cancel()  # still waiting for a turn: nothing runs yet
            with contextlib.suppress(BaseException):
                await task  # a running one stops within one poll of its session
            raise
        finally:
            # The raised exception's traceback holds this frame, and the task holds an
            # exception whose traceback holds the work's frames (its session, the whole
            # clip): a cycle while this frame holds the task, freed only by a full GC
            # pass, which a busy server runs rarely. Abandoned completions piled up.
            del task


def _gone(m) -> Response:
    m.completions.labels(outcome="cancelled").inc()
    return error_response(499, "client_closed_request", "the client disconnected; the completion was cancelled")


def _complete_text(engine, text: str, rig: str, options: SessionOptions, max_frames: int,
                   cancel: threading.Event, controls: ControlRequest | None = None) -> str:
    """The completed BVH of a clip, as `handprior complete` writes it (the clip streams
    through one session; see engine.complete), stopping early once ``cancel`` is set."""
    clip = parse_bvh(text, "<upload>")  # cheap next to inference; rejects bad input before a session opens
    if clip.num_frames > max_frames:
        raise _TooLong(f"the clip has {clip.num_frames} frames; at most {max_frames} are accepted")
    if clip.num_frames == 0:
        raise ValueError("<upload>: the clip has no frames")
    options = replace(options, fps=clip.fps, max_pending=max(options.max_pending, clip.num_frames))
    session, quats = _stream_clip(engine, RigSpec(preset=rig, hierarchy=text), options, "channels",
                                  (clip.motion,), cancel, controls)
    return format_bvh(write_hands(clip, session.rig.data, session.rig.hand_indices, quats))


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


async def _complete_json(request: Request, body: bytes, engine, settings, m, lane: CompletionLane) -> Response:
    try:
        # Off the loop: a long clip is a few hundred thousand floats to validate.
        req = await asyncio.to_thread(CompleteJsonRequest.model_validate_json, body)
    except ValidationError as exc:
        m.error("invalid_request")
        return JSONResponse({"error": "invalid_request", "message": P.describe_validation(exc),
                             "detail": _jsonable_errors(exc)}, status_code=422)
    del body
    T = len(req.channels) if req.channels is not None else len(req.root or [])
    if T > settings.max_clip_frames:
        m.error("clip_too_long")
        return error_response(413, "clip_too_long", f"the clip has {T} frames; at most "
                                                    f"{settings.max_clip_frames} are accepted")
    try:
        # Validated already (the same array types): constructed, not copied again.
        msg = P.FramesMsg.model_construct(type="frames", root=req.root, rotations=req.rotations, channels=req.channels)
        form, arrays = P.frames_from_message(msg, 0, 0)
        del msg  # it holds the validated lists (a Python float per value): only the arrays are kept
        # The whole clip is pushed at once: it must fit under the pending limit.
        options = clip_options(req.options, fps=req.fps, max_pending=max(DEFAULTS.max_pending, T))
        options.validate(max_steps=settings.max_steps)
        spec = RigSpec(preset=req.rig.preset, joint_map=req.rig.joint_map, hierarchy=req.rig.hierarchy,
                       joints=None if req.rig.joints is None else [j.model_dump() for j in req.rig.joints])
        controls = None if req.controls is None else req.controls.request()
        del req
        hand_joints, quats = await lane.run(request, lambda cancel: _complete_arrays(engine, spec, options, form,
                                                                                     arrays, cancel, controls))
    except _ClientGone:
        return _gone(m)
    except P.ProtocolError as exc:
        m.error(exc.code)
        return error_response(422, exc.code, exc.message)
    except SessionError as exc:
        m.completions.labels(outcome="rejected").inc()
        m.error(exc.code)
        return error_response(422, exc.code, exc.message)
    m.completions.labels(outcome="ok").inc()
    return await asyncio.to_thread(  # rendered off the loop, as the body was parsed
        lambda: JSONResponse({"hand_joints": hand_joints, "frames": int(quats.shape[0]), "rotations": quats.tolist()}))


def _jsonable_errors(exc: ValidationError) -> list[dict]:
    out = []
    for e in exc.errors(include_url=False, include_context=False)[:20]:
        out.append({"loc": [str(p) for p in e["loc"]], "msg": e["msg"], "type": e["type"]})
    return out


def _complete_arrays(engine, spec: RigSpec, options: SessionOptions, form: str, arrays,
                     cancel: threading.Event, controls: ControlRequest | None = None) -> tuple[list, np.ndarray]:
    session, quats = _stream_clip(engine, spec, options, form, arrays, cancel, controls)
    body = set(session.joint_names)
    hand_joints = [dict(h, added=h["name"] not in body) for h in session.hand_joints]
    return hand_joints, quats.astype(np.float64)


def _stream_clip(engine, spec: RigSpec, options: SessionOptions, form: str, arrays,
                 cancel: threading.Event, controls: ControlRequest | None = None) -> tuple[Any, np.ndarray]:
    """Push a whole clip through one session (with ``controls``, resolved here: off the
    loop) and wait for every hand frame; the session closes (leaving the engine's
    batch) when done, failed or cancelled."""
    if cancel.is_set():
        raise _ClientGone()
    chunks: list[np.ndarray] = []
    done = threading.Event()
    total = int(arrays[0].shape[0])
    got = 0

    def on_frames(f) -> None:
        nonlocal got
        chunks.append(f.rotations)
        got += len(f.rotations)
        if got >= total:
            done.set()

    session = engine.open_session(spec, options, on_frames, controls=controls)
    try:
        if form == "quaternions":
            session.push_quaternions(*arrays)
        else:
            session.push_channels(*arrays)
        session.flush()
        deadline = time.monotonic() + max(60.0, total * 0.5)
        while not done.wait(0.05):
            if cancel.is_set():
                raise _ClientGone()
            if getattr(engine, "error", None) is not None or not engine.running:
                raise SessionError("closed", "the engine stopped while completing the clip")
            if time.monotonic() > deadline:
                raise SessionError("closed", "the completion timed out")
    finally:
        engine.close_session(session.id)
    quats = np.concatenate(chunks)
    if not np.isfinite(quats).all():  # the session holds non-finite windows; never answer one anyway
        raise RuntimeError("non-finite hands reached the REST endpoint")
    return session, quats
