"""Messages of the ``/v1/stream`` websocket, and their two encodings.

Every message is a map with a ``type`` field. A binary websocket frame holds one
msgpack-encoded map; a text frame holds the same map as JSON. ``docs/protocol.md``
documents each message; the pydantic models here are the executable form of that
page (the server validates client messages with them, and the tests validate every
server reply against the reply models).

Arrays (root translations, rotations, channel values) are nested lists of numbers
in both encodings. In msgpack they may instead be a ``bin`` of little-endian
float32 values in C order (see docs/protocol.md, "Binary arrays").
"""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal, Union

import msgpack
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, Strict, StrictFloat, TypeAdapter, ValidationError, create_model

from handprior_runtime.engine import options as O
from handprior_runtime.engine.controls import ControlRequest

PROTOCOL_VERSION = 1

# Error codes a reply may carry. Engine codes come from SessionError.code.
ERROR_CODES: dict[str, str] = {
    "malformed": "the message could not be decoded, or does not match its schema",
    "unknown_type": "the message's 'type' is not one this server knows",
    "not_open": "a session message arrived before any session was opened on this connection",
    "unknown_session": "the message names a session that is not open on this connection",
    "duplicate_session": "an 'open' asked for a session id already open on this connection",
    "too_many_sessions": "the server already holds its maximum number of sessions",
    "message_too_large": "the message is larger than the server's max_message_bytes",
    "bad_rig": "the rig could not be read or mapped onto the template skeleton",
    "bad_options": "an option is out of range (commit, steps, guidance, fps, ...)",
    "bad_frame": "a frames message is malformed (ragged arrays, wrong shapes, missing arrays)",
    "wrong_joint_count": "a frame lists a different number of joints or channels than the rig has",
    "non_finite": "a frame holds NaN or infinity",
    "non_finite_output": "the model's hands for some frames were not finite; they were held from the last good ones",
    "out_of_order": "first_frame is not the index the session expects next",
    "backpressure": "the session has too many frames in flight; the frames were refused",
    "closed": "the session is closed",
    "bad_control": "a control is invalid (unknown attribute, level outside [0, 1], empty or too long prompt, "
                   "control guidance out of range); nothing changed",
    "control_unavailable": "the control asked for is not served here (no adapter of that kind for this prior, text "
                           "without the text extra, the ONNX backend); nothing changed",
    "server_shutdown": "the server is shutting down and takes no new work",
    "internal": "an unexpected server fault (reported, the connection stays open)",
}

CLOSE_REASONS = ("client", "idle_timeout", "server_shutdown", "error")

# Websocket close codes the server sends (docs/protocol.md, 1. Connection).
CLOSE_NORMAL, CLOSE_GOING_AWAY, CLOSE_SLOW_READER, CLOSE_TRY_LATER = 1000, 1001, 1008, 1013


class ProtocolError(ValueError):
    """A client message that cannot be served; becomes an ``error`` reply."""

    def __init__(self, code: str, message: str, **extra: Any) -> None:
        super().__init__(message)
        self.code, self.message, self.extra = code, message, extra


# --- client -> server --------------------------------------------------------------

SessionId = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.:\-]+$")]
Bin = Annotated[bytes, Strict()]  # msgpack bin only; a JSON string is not accepted
Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
# Frame values: numbers only. A lax float would read true as 1.0, and the frame check
# could no longer refuse it.
Num = StrictFloat


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid")


class JointSpec(_Msg):
    name: str = Field(min_length=1, max_length=128)
    parent: str | None = Field(None, description="parent joint name; null for the root")
    offset: Vec3 = Field(description="offset from the parent, in the rig's units")


RigPreset = Literal["bandai", "mixamo", "smplx", "auto"]


class RigIn(_Msg):
    """The character's skeleton: a BVH HIERARCHY text or a joint list, plus how to map it."""

    preset: RigPreset | None = Field(
        None, description="joint-name preset; null or 'auto' detects it")
    joint_map: dict[str, str | list[str]] | None = Field(
        None, description="template joint -> rig joint name(s); overrides the preset")
    hierarchy: str | None = Field(None, description="BVH text: HIERARCHY section, optionally with MOTION")
    joints: list[JointSpec] | None = Field(None, description="alternative to hierarchy, parents first")


class _ControlFields(_Msg):
    """A session's controls (docs/protocol.md, "Controls"); the names, levels and prompt
    are the engine's to check, so every bad one is a typed ``bad_control``."""

    attributes: dict[str, Num] | None = Field(
        None, description="attribute -> level in [0, 1]: 'fist', 'spread' (both hands) or 'fist_left', "
                          "'spread_right', ... (one hand); hello.controls lists them")
    text: str | None = Field(None, description="a prompt naming the hands' behaviour (at most "
                                               "hello.controls.text.max_chars characters)")
    guidance: Num | None = Field(None, description="control guidance scale, separate from the body 'guidance' "
                                                   "(null: hello.controls.guidance.default: its "
                                                   "'text' entry with a prompt, else 'attribute')")

    def request(self) -> ControlRequest:
        return ControlRequest.from_fields(self.attributes, self.text, self.guidance)


class Controls(_ControlFields):
    """The controls of an 'open' or of a JSON completion; nothing given: none."""


def option_fields(*names: str, **defaults: Any) -> dict[str, Any]:
    """pydantic field definitions of the session options ``names``, derived from
    ``engine.options.SessionOptions``: its type, default (``defaults`` may override
    one, e.g. whole clips' commit) and description. The schema checks types only;
    ranges are ``SessionOptions.validate``'s, so a bad value is a ``bad_options``
    error naming the range, the same from every entry point."""
    return {n: (O.type_of(n), Field(defaults.get(n, O.default(n)), description=O.describe(n))) for n in names}


# The options a stream sets in its 'open' (max_pending is the server's, capped below).
STREAM_OPTIONS = ("fps", "commit", "steps", "sampler", "guidance", "history_weight", "eta", "seed", "blend")
_StreamOptions = create_model("_StreamOptions", __base__=_Msg, **option_fields(*STREAM_OPTIONS))


class OpenMsg(_StreamOptions):
    type: Literal["open"]
    session: SessionId | None = Field(None, description="client-chosen id; omitted: the server assigns one")
    rig: RigIn
    max_pending: int | None = Field(None, ge=1, description="lower the server's per-session frame limit")
    arrays: Literal["nested", "f32"] = Field(
        "nested", description="how 'hands' replies carry rotations: nested lists, or msgpack bin float32")
    controls: Controls | None = None

    def session_options(self, max_pending: int) -> O.SessionOptions:
        """The engine's options for this stream (not yet validated)."""
        return O.SessionOptions(**self.model_dump(include=set(STREAM_OPTIONS)), max_pending=max_pending)


class FramesMsg(_Msg):
    type: Literal["frames"]
    session: SessionId | None = None
    first_frame: int | None = Field(None, ge=0, description="index of the first frame; checked when given")
    root: list[list[Num]] | Bin | None = Field(None, description="(T, 3) root translation")
    rotations: list[list[list[Num]]] | Bin | None = Field(
        None, description="(T, J, 4) local quaternions w, x, y, z in the order of 'joints'")
    channels: list[list[Num]] | Bin | None = Field(
        None, description="(T, C) the rig's BVH channel values in the order of 'channels'")


class SetControlsMsg(_ControlFields):
    """Replaces the session's controls from its next window on; no attributes and no text: none."""

    type: Literal["set_controls"]
    session: SessionId | None = None


class FlushMsg(_Msg):
    type: Literal["flush"]
    session: SessionId | None = None


class CloseMsg(_Msg):
    type: Literal["close"]
    session: SessionId | None = None
    flush: bool = Field(True, description="emit pending frames before closing")


class PingMsg(_Msg):
    type: Literal["ping"]
    id: int | str | None = None


class HelloMsg(_Msg):
    type: Literal["hello"]


ClientMessage = Annotated[
    Union[OpenMsg, FramesMsg, SetControlsMsg, FlushMsg, CloseMsg, PingMsg, HelloMsg],
    Field(discriminator="type"),
]
CLIENT_TYPES = ("open", "frames", "set_controls", "flush", "close", "ping", "hello")
SESSION_TYPES = ("frames", "set_controls", "flush", "close")
_CLIENT = TypeAdapter(ClientMessage)


# --- server -> client (documentation and test oracles; the server builds dicts) ----------


class HandJoint(BaseModel):
    name: str
    parent: str
    offset: Vec3
    channels: list[str]
    end_site: Vec3 | None = None
    added: bool = Field(description="true when the joint is not in the rig and the client must add it")


class OpenedMsg(BaseModel):
    type: Literal["opened"]
    session: str
    joints: list[str] = Field(description="body joints, in the order 'rotations' must list them")
    channels: list[tuple[str, list[str]]] = Field(description="(joint, its BVH channels) for the channels form")
    num_channels: int
    hand_joints: list[HandJoint] = Field(description="joints each 'hands' frame covers, in order")
    options: dict[str, Any]
    max_pending: int
    controls_available: bool = Field(description="whether this server serves any control (hello.controls says which)")
    controls: dict[str, Any] | None = Field(None, description="the session's controls from window 0 (null: none)")


class ControlsSetMsg(BaseModel):
    type: Literal["controls_set"]
    session: str
    window: int = Field(description="the session's window index from which the new controls apply")
    first_frame: int = Field(description="the first input frame at or after that window's start (its hands "
                                         "ease in over 'blend' frames)")
    controls: dict[str, Any] | None = Field(description="the controls now set: attributes, text, guidance (null: none)")


class HandsMsg(BaseModel):
    type: Literal["hands"]
    session: str
    first_frame: int
    count: int
    rotations: list[list[list[float]]] | bytes = Field(description="(count, H, 4) wxyz local quaternions")


class FlushedMsg(BaseModel):
    type: Literal["flushed"]
    session: str
    next_frame: int


class ClosedMsg(BaseModel):
    type: Literal["closed"]
    session: str
    reason: Literal["client", "idle_timeout", "server_shutdown", "error"]
    frames_received: int
    frames_sent: int


class ErrorMsg(BaseModel):
    type: Literal["error"]
    code: str
    message: str
    session: str | None = None
    request: str | None = Field(None, description="type of the message that caused it")
    first_frame: int | None = None
    count: int | None = None
    expected_frame: int | None = None
    pending: int | None = None
    max_pending: int | None = None


class PongMsg(BaseModel):
    type: Literal["pong"]
    id: int | str | None = None
    server_time: float


class HelloReplyMsg(BaseModel):
    type: Literal["hello"]
    protocol: int
    server: str
    model: str
    limits: dict[str, Any]
    sessions: list[str]
    controls: dict[str, Any] = Field(description="which controls this server serves (engine control_adapters.describe)")


ServerMessage = Annotated[
    Union[OpenedMsg, HandsMsg, FlushedMsg, ClosedMsg, ErrorMsg, PongMsg, HelloReplyMsg, ControlsSetMsg],
    Field(discriminator="type"),
]
SERVER_MESSAGE = TypeAdapter(ServerMessage)


# --- codecs -----------------------------------------------------------------------------


def decode(data: bytes | str) -> dict[str, Any]:
    """A websocket frame -> a message map (not yet validated). Raises ProtocolError."""
    try:
        if isinstance(data, str):
            obj = json.loads(data)
        else:
            obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError,
            RecursionError) as exc:
        kind = "JSON" if isinstance(data, str) else "msgpack"
        raise ProtocolError("malformed", f"not a valid {kind} message: {type(exc).__name__}: {exc}".rstrip(": ")) from None
    if not isinstance(obj, dict):
        raise ProtocolError("malformed", f"a message must be a map with a 'type' field, got {type(obj).__name__}")
    return obj


def parse(obj: dict[str, Any]) -> BaseModel:
    """Validate a decoded map against the client message models. Raises ProtocolError."""
    kind = obj.get("type")
    if not isinstance(kind, str):
        raise ProtocolError("malformed", "a message must have a string 'type' field")
    if kind not in CLIENT_TYPES:
        raise ProtocolError("unknown_type", f"unknown message type {kind!r}; known: {', '.join(CLIENT_TYPES)}",
                            request=kind[:64])
    try:
        return _CLIENT.validate_python(obj)
    except ValidationError as exc:
        raise ProtocolError("malformed", f"invalid {kind!r} message: {describe_validation(exc)}",
                            request=kind) from None
    except RecursionError:
        raise ProtocolError("malformed", f"invalid {kind!r} message: nested too deeply", request=kind) from None


def describe_validation(exc: ValidationError, limit: int = 3) -> str:
    parts = []
    for err in exc.errors(include_url=False)[:limit]:
        loc = ".".join(str(p) for p in err["loc"] if not isinstance(p, str) or p not in _UNION_TAGS)
        parts.append(f"{loc or '(message)'}: {err['msg']}")
    more = exc.error_count() - limit
    return "; ".join(parts) + (f" (+{more} more)" if more > 0 else "")


_UNION_TAGS = set(CLIENT_TYPES) | {"list[list[float]]", "list[list[list[float]]]", "bytes"}


def _plain(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def encode(msg: dict[str, Any], binary: bool) -> bytes | str:
    """A message map -> a websocket payload: msgpack bytes, or JSON text."""
    if binary:
        return msgpack.packb(msg, use_bin_type=True, default=_plain)
    return json.dumps(msg, separators=(",", ":"), allow_nan=False, default=_json_default)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, (bytes, bytearray)):
        raise TypeError("binary arrays cannot be sent as JSON")
    return _plain(obj)


# --- arrays -----------------------------------------------------------------------------


def to_array(value: Any, what: str, ndim: int, last: int | None = None) -> np.ndarray:
    """A nested list or a float32 bin -> a float64 array of ``ndim`` dimensions.

    A bin is returned flat (1-D) for the caller to reshape. Ragged or non-numeric
    lists raise ProtocolError('bad_frame').
    """
    if isinstance(value, (bytes, bytearray)):
        if len(value) % 4:
            raise ProtocolError("bad_frame", f"{what}: a binary array must hold whole float32 values "
                                             f"({len(value)} bytes is not a multiple of 4)")
        return np.frombuffer(value, dtype="<f4").astype(np.float64)
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (ValueError, TypeError):
        raise ProtocolError("bad_frame", f"{what}: expected a {ndim}-D array of numbers with rows of equal "
                                         "length (ragged or non-numeric lists)") from None
    if arr.ndim != ndim or (last is not None and arr.shape[-1] != last):
        want = f"{ndim}-D" + (f" with last dimension {last}" if last is not None else "")
        raise ProtocolError("bad_frame", f"{what}: expected a {want} array, got shape {list(arr.shape)}")
    return arr


def frames_from_message(msg: FramesMsg, num_joints: int, num_channels: int) -> tuple[str, tuple[np.ndarray, ...]]:
    """('quaternions', (root (T,3), rotations (T,J,4))) or ('channels', (values (T,C),)).

    Only the structure is checked here (one form, rectangular arrays, matching T);
    joint counts, finiteness and order are the engine's to check.
    """
    has_q = msg.root is not None or msg.rotations is not None
    has_c = msg.channels is not None
    if has_q and has_c:
        raise ProtocolError("bad_frame", "give either root + rotations or channels, not both")
    if has_c:
        values = to_array(msg.channels, "channels", 2)
        if values.ndim == 1:
            if num_channels <= 0 or values.size % num_channels:
                raise ProtocolError("wrong_joint_count", f"channels: {values.size} values is not a whole number "
                                                         f"of frames of the rig's {num_channels} channels")
            values = values.reshape(-1, num_channels)
        if values.shape[0] == 0:
            raise ProtocolError("bad_frame", "channels: no frames")
        return "channels", (values,)
    if msg.root is None or msg.rotations is None:
        raise ProtocolError("bad_frame", "a frames message needs 'root' and 'rotations' (or 'channels')")
    root = to_array(msg.root, "root", 2, 3)
    if root.ndim == 1:
        if root.size % 3:
            raise ProtocolError("bad_frame", f"root: {root.size} values is not a whole number of (x, y, z)")
        root = root.reshape(-1, 3)
    T = root.shape[0]
    if T == 0:
        raise ProtocolError("bad_frame", "root: no frames")
    rots = to_array(msg.rotations, "rotations", 3, 4)
    if rots.ndim == 1:
        if rots.size % (4 * T):
            raise ProtocolError("wrong_joint_count", f"rotations: {rots.size} values is not {T} frames of "
                                                     "whole quaternions")
        rots = rots.reshape(T, -1, 4)
    if rots.shape[0] != T:
        raise ProtocolError("bad_frame", f"root has {T} frames but rotations has {rots.shape[0]}")
    return "quaternions", (root, rots)
