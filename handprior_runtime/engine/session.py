"""One autoregressive stream per character (paper sec. 3.2, "Formulation").

A session accepts body frames on the character's own rig, in chunks of any
size. When ``commit`` frames are pending it asks the engine for one window:
the known body frames are the pending ones (at most L), the rest of the L-frame
window holds the last known frame, and the P-frame hand history is the last P
frames it emitted (the null history before it has emitted P: cold start). Of
the window it emits the first ``commit`` frames, converted back to local
rotations of the rig's hand joints (each finger projected into its joint range),
in order, exactly once each.

Streams at another frame rate are resampled to the model's 30 FPS on the way
in and the hands back to the stream's own frames on the way out.

State machine: OPEN -> (FLUSHING) -> CLOSED; errors name the state expected.
"""

from __future__ import annotations

import enum
import hashlib
import json
import re
import threading
import uuid
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.bvh import BvhData, BvhError, BvhJoint, parse_bvh
from handprior_runtime.core.features import (
    body_features_and_positions,
    hand_state,
    hands_to_local_in,
    normalize_body,
)
from handprior_runtime.core.kinematics import Motion
from handprior_runtime.core.retarget import (
    PRESETS,
    RetargetError,
    RigMap,
    add_template_hands,
    build_retargeter,
    ChannelDecoder,
    bvh_to_motion,
    detect_rig,
    to_source,
    to_template,
)
from handprior_runtime.core.skeleton import HAND_JOINTS, TEMPLATE
from handprior_runtime.data.anatomy import clamp_finger_state

from handprior_runtime.core.constants import BODY_FEAT_DIM, HISTORY_FRAMES, MODEL_FPS, NUM_BODY_JOINTS, WINDOW_FRAMES
from handprior_runtime.core.interpolation import interpolate
from handprior_runtime.engine.controls import CONTROL_SWITCH_HISTORY_WEIGHT, ControlsAck, SessionControls
from handprior_runtime.engine.errors import SessionError
from handprior_runtime.engine.frames import FrameBounds, check_frames, check_order, frame_array
from handprior_runtime.engine.options import SessionOptions
from handprior_runtime.engine.timeline import FrameRows, Timeline

MAX_JOINTS = 512
# The HIERARCHY text is capped like the joints form: parsing and preparing a rig
# costs about 0.1 ms per joint, and a rig is built while its client waits.
MAX_HIERARCHY_CHARS = 1 << 20
# A human-sized rig in any plausible unit (0.1 mm .. 10 m per unit is 0.01 .. 1000
# template cm): far outside, the numbers are not a character's.
RIG_SCALE_RANGE = (1e-4, 1e6)
_MOTION_KEYWORD = re.compile(r"\bMOTION\b", re.IGNORECASE)
_JOINT_KEYWORD = re.compile(r"\b(?:ROOT|JOINT)\b", re.IGNORECASE)
_HAND_IDX = TEMPLATE.indices(HAND_JOINTS)  # the hand joints' rows in a template pose

_UP_AXES = {"bandai": np.array([0.0, 1.0, 0.0])}  # presets whose zero pose does not stand up


def _described(controls: SessionControls | None) -> dict | None:
    """Controls as compared (their vectors follow from what they describe)."""
    return None if controls is None else controls.describe()


class SessionState(enum.Enum):
    OPEN = "open"
    FLUSHING = "flushing"
    CLOSED = "closed"


@dataclass(frozen=True)
class RigSpec:
    preset: str | None = None  # "bandai" | "mixamo" | "smplx" | "auto" (None = auto)
    joint_map: dict | None = None  # template joint -> rig joint name(s)
    hierarchy: str | None = None  # BVH text: HIERARCHY (optionally MOTION, used to find the up axis)
    joints: list[dict] | None = None  # or [{"name", "parent", "offset"}] in parent-first order


@dataclass
class HandFrames:
    session_id: str
    first_frame: int  # index of rotations[0] in the stream
    rotations: np.ndarray  # (T, H, 4) float32 wxyz local quaternions of the session's hand joints
    # (first frame, count) of frames whose hands were held from the last good ones because
    # the model's output was not finite (see StreamSession.window_done); usually empty.
    held: list[tuple[int, int]] = field(default_factory=list)


@dataclass
class Rig:
    """A character's rig made ready for streaming: its skeleton (with the
    template hand added where it had no fingers) and the retargeter."""

    data: BvhData  # the extended hierarchy (0 frames)
    source: BvhData  # the client's own hierarchy (what frames are sent in)
    retargeter: object
    hand_indices: list[int]  # rig joints carrying the output, in output order
    source_index: np.ndarray = None  # index in ``data`` of each joint of ``source`` (added joints interleave)
    data_offsets: np.ndarray = None  # (J_data, 3) ``data.offsets`` (a BvhData property builds it per call)
    source_offsets: np.ndarray = None  # (J_source, 3)

    def __post_init__(self) -> None:
        # Looked up on every pushed message: computed once here.
        self.source_index = np.array([self.data.names.index(n) for n in self.source.names])
        self.data_offsets = self.data.offsets
        self.source_offsets = self.source.offsets

    @property
    def hand_joints(self) -> list[dict]:
        out = []
        for j in self.hand_indices:
            jt = self.data.joints[j]
            out.append({
                "name": jt.name,
                "parent": self.data.joints[jt.parent].name if jt.parent >= 0 else None,
                "offset": [float(v) for v in jt.offset],
                "channels": [c for c in jt.channels if c.endswith("rotation")],
                "end_site": None if jt.end_site is None else [float(v) for v in jt.end_site],
            })
        return out


def build_rig(spec: RigSpec) -> Rig:
    """Validate a client's rig and prepare it; raises SessionError('bad_rig').
    Rigs of up to RIG_CACHE_JOINTS joints are kept (the last RIG_CACHE_SIZE): a
    character that reconnects, or many sessions of one rig, cost one build (about
    10 ms of Python, GIL held, for a 53-joint rig). A Rig is never modified after
    it is built, so sessions share it."""
    key = _rig_key(spec)
    with _RIG_LOCK:
        rig = _RIG_CACHE.get(key)
        if rig is not None:
            _RIG_CACHE.move_to_end(key)
            return rig
    rig = _build_rig(spec)
    if len(rig.data.joints) <= RIG_CACHE_JOINTS:
        with _RIG_LOCK:
            _RIG_CACHE[key] = rig
            while len(_RIG_CACHE) > RIG_CACHE_SIZE:
                _RIG_CACHE.popitem(last=False)
    return rig


RIG_CACHE_SIZE, RIG_CACHE_JOINTS = 64, 160
_RIG_CACHE: OrderedDict[bytes, Rig] = OrderedDict()
_RIG_LOCK = threading.Lock()


def _rig_key(spec: RigSpec) -> bytes:
    text = json.dumps([spec.preset, spec.joint_map, spec.hierarchy, spec.joints], sort_keys=True, default=repr)
    return hashlib.blake2b(text.encode("utf-8", "surrogatepass"), digest_size=16).digest()


def _build_rig(spec: RigSpec) -> Rig:
    try:
        data = _rig_hierarchy(spec)
        if spec.joint_map is not None:
            rig_map = RigMap.from_mapping(spec.joint_map)
        elif spec.preset in (None, "auto"):
            rig_map = detect_rig(data.names)
        elif spec.preset in PRESETS:
            rig_map = PRESETS[spec.preset]
        else:
            raise RetargetError(f"unknown rig preset {spec.preset!r}; use one of {', '.join(PRESETS)} or 'auto'")
        src = bvh_to_motion(data)
        if data.num_frames == 0:
            src = Motion(src.skeleton, rot.identity((1, len(src.skeleton))), src.skeleton.offsets[None].copy(), src.fps)
        rt = build_retargeter(src, rig_map, up_axis=_UP_AXES.get(rig_map.name) if data.num_frames == 0 else None)
        empty = BvhData([BvhJoint(j.name, j.parent, j.offset, j.channels, j.end_site) for j in data.joints],
                        data.frame_time, np.zeros((0, data.motion.shape[1])))
        ext, rt = add_template_hands(empty, rt)
        lo, hi = RIG_SCALE_RANGE
        if not lo <= rt.scale <= hi:
            raise RetargetError(f"the rig's limbs are {1 / rt.scale:.3g} template cm long per unit of its own: "
                                "no unit makes that a human-sized character")
    except (BvhError, RetargetError, ValueError, KeyError) as exc:
        raise SessionError("bad_rig", str(exc)) from None
    hand_indices = sorted(rt.mapping[j] for j in HAND_JOINTS if j in rt.mapping)
    return Rig(ext, empty, rt, hand_indices)


def _rig_hierarchy(spec: RigSpec) -> BvhData:
    if spec.hierarchy is not None:
        text = spec.hierarchy
        motion = _MOTION_KEYWORD.search(text)
        head = text if motion is None else text[: motion.start()]
        # Counted before parsing, so an oversized rig is refused at once.
        if len(head) > MAX_HIERARCHY_CHARS:
            raise RetargetError(f"the rig's HIERARCHY text has {len(head)} characters; at most "
                                f"{MAX_HIERARCHY_CHARS} are supported")
        joints = len(_JOINT_KEYWORD.findall(head))
        if joints > MAX_JOINTS:
            raise RetargetError(f"the rig has {joints} joints; at most {MAX_JOINTS} are supported")
        if motion is None:
            text = text.rstrip() + "\nMOTION\nFrames: 0\nFrame Time: 0.0333333\n"
        return parse_bvh(text, "rig hierarchy")
    if not spec.joints:
        raise RetargetError("the rig needs a 'hierarchy' (BVH text) or a 'joints' list")
    if len(spec.joints) > MAX_JOINTS:
        raise RetargetError(f"the rig has {len(spec.joints)} joints; at most {MAX_JOINTS} are supported")
    names: list[str] = []
    joints = []
    for k, j in enumerate(spec.joints):
        try:
            name, parent, offset = str(j["name"]), j.get("parent"), np.asarray(j["offset"], dtype=np.float64)
        except (KeyError, TypeError, ValueError):
            raise RetargetError(f"joint {k}: needs 'name', 'parent' and a 3-number 'offset'") from None
        if offset.shape != (3,) or not np.isfinite(offset).all():
            raise RetargetError(f"joint {name!r}: offset must be 3 finite numbers")
        if parent is not None and parent not in names:
            raise RetargetError(f"joint {name!r}: parent {parent!r} must be listed before it")
        chans = ("Xposition", "Yposition", "Zposition") if parent is None else ()
        joints.append(BvhJoint(name, names.index(parent) if parent is not None else -1, offset,
                               chans + ("Zrotation", "Xrotation", "Yrotation"), None))
        names.append(name)
    return BvhData(joints, 1 / 30, np.zeros((0, sum(len(j.channels) for j in joints))))


def ease_in(x: np.ndarray, history: np.ndarray | None, frames: int) -> np.ndarray:
    """Hide the seam where a new window meets the emitted motion (CAMDM-style
    inertialization in the 6D hand state). The previous motion, continued at
    its last velocity, says where frame 0 should be; the window's offset from
    that is added back and decays to zero over ``frames`` frames with a
    raised-cosine, so position and velocity stay continuous across the join.
    (T, 32, 6) -> (T, 32, 6); the window itself is kept after ``frames``."""
    if history is None or len(history) < 2 or frames == 0:
        return x
    expected = 2 * history[-1] - history[-2]
    n = min(frames, len(x))
    if len(x) == 1:
        # A one-frame window (commit 1) is all join: with the easing's weight 1 there
        # the stream would only ever continue the past, never the model (measured:
        # MPJPE 10-12 cm against 5 at commit 2). Half of each: the model leads within
        # a few frames, and the motion stays continuous.
        w = np.array([0.5])
    else:
        w = 0.5 * (1 + np.cos(np.pi * np.arange(n) / frames))  # 1 at the join -> 0
    out = x.copy()
    out[:n] += w[:, None, None] * (expected - x[0])[None]
    return out


@dataclass
class WindowRequest:
    """One window for the engine to generate (its tensors are built by the runner)."""

    options: SessionOptions  # sampler, steps, guidance, eta and seed of the window
    body: np.ndarray  # (L, 22, 12) normalised body features, future held
    history: np.ndarray | None  # (P, 32, 6) or None for a cold start
    emit: int  # frames of the window to keep
    index: int  # the session's window counter (seeds the noise)
    on_done: Callable[["WindowRequest", np.ndarray], None]  # called with the (L, 32, 6) hand state
    session: str = ""  # the session's id: its windows leave the engine when it closes
    group: str | None = None  # who asked (a connection): the scheduler shares the batch fairly among groups
    controls: SessionControls | None = None  # the session's controls when it was submitted (None: the prior alone)


class StreamSession:
    """See module docstring. Thread-safe: push/flush/close from any thread;
    the engine calls :meth:`window_done` from its own."""

    def __init__(self, rig: Rig, options: SessionOptions, body_stats: dict, submit: Callable[[WindowRequest], None],
                 on_frames: Callable[[HandFrames], None], counters: dict | None = None,
                 session_id: str | None = None, on_close: Callable[[str], None] | None = None,
                 group: str | None = None, controls: SessionControls | None = None) -> None:
        options.validate()
        self._body_stats = body_stats
        self.id = session_id or uuid.uuid4().hex[:12]
        self.rig = rig
        self.options = options
        self._stats = counters if counters is not None else {}
        self._submit = submit
        self._on_frames = on_frames
        self._on_close = on_close
        self.group = group
        self.frame_bounds = FrameBounds.for_rig(self.channel_layout, rig.retargeter.scale)
        self._decoder = ChannelDecoder(rig.source)  # channel rows -> local rotations, laid out once
        self._lock = threading.RLock()
        self.state = SessionState.OPEN
        self.timeline = Timeline(options.fps)
        J = len(rig.data.joints)
        # Input frames (the extended rig's local rotations and positions) not yet answered.
        self._input = FrameRows(rot=np.zeros((0, J, 3, 3)), pos=np.zeros((0, J, 3)))
        # Model (30 FPS) frames: template pose, body features, and hands (local) once generated.
        self._model = FrameRows(rot=np.zeros((0, len(TEMPLATE), 3, 3)), pos=np.zeros((0, len(TEMPLATE), 3)),
                                feat=np.zeros((0, NUM_BODY_JOINTS, BODY_FEAT_DIM), dtype=np.float32),
                                basis=np.zeros((0, 3, 3, 3)),  # features.hand_basis: the hands' body frames
                                hands=np.zeros((0, len(HAND_JOINTS), 3, 3)))
        self._history: np.ndarray | None = None  # (<=P, 32, 6) hand state last emitted
        self._prev_world: np.ndarray | None = None  # body joint positions of the last model frame (velocities)
        self._in_flight = False
        self._windows = 0
        self._flush = False
        self._held: list[tuple[int, int]] = []  # input frames held since the last answer (HandFrames.held)
        self._last_quats: np.ndarray | None = None  # (H, 4) the last hands answered
        self.controls = controls  # what the next window is submitted with (engine/controls.py)
        self._window_controls = _described(controls)  # what the last window was submitted with
        self._next_start = 0  # first model frame of the next window (where new controls apply)

    # --- properties the server reads ---------------------------------------

    @property
    def joint_names(self) -> list[str]:
        return list(self.rig.source.names)

    @property
    def hand_joints(self) -> list[dict]:
        return self.rig.hand_joints

    @property
    def channel_layout(self) -> list[tuple[str, list[str]]]:
        return [(j.name, list(j.channels)) for j in self.rig.source.joints]

    @property
    def num_channels(self) -> int:
        return self.rig.source.motion.shape[1]

    @property
    def next_frame(self) -> int:
        """Input frames accepted: the index the next frame gets."""
        return self.timeline.received

    @property
    def pending(self) -> int:
        return self.timeline.pending

    # --- input ---------------------------------------------------------------

    def push_quaternions(self, root_translation, rotations, first_frame: int | None = None) -> None:
        rotations = frame_array(rotations, "rotations")
        root_translation = frame_array(root_translation, "root")
        J = len(self.rig.source.joints)
        check_frames("quaternions", (root_translation, rotations), J, self.num_channels, first_index=self.next_frame,
                     bounds=self.frame_bounds)
        R = rot.quat_to_matrix(rotations)
        pos = np.broadcast_to(self.rig.source_offsets, (rotations.shape[0], J, 3)).copy()
        for r in np.flatnonzero(self.rig.source.parents < 0):
            pos[:, r] = root_translation
        self._accept(R, pos, first_frame)

    def push_channels(self, values, first_frame: int | None = None) -> None:
        values = frame_array(values, "channels")
        check_frames("channels", (values,), len(self.rig.source.joints), self.num_channels, first_index=self.next_frame,
                     bounds=self.frame_bounds)
        R, pos = self._decoder.decode(values)
        self._accept(R, pos, first_frame)

    def _accept(self, R: np.ndarray, pos: np.ndarray, first_frame: int | None) -> None:
        with self._lock:
            if self.state is not SessionState.OPEN:
                raise SessionError("closed", f"session {self.id} is {self.state.value}; frames need an open session")
            check_order(self.timeline.received, first_frame)
            T = R.shape[0]
            if T == 0:
                return
            if self.pending + T > self.options.max_pending:
                raise SessionError(
                    "backpressure",
                    f"{self.pending} frames are still pending and {T} more would pass the limit of "
                    f"{self.options.max_pending}; none of these {T} frames were accepted, resend them later",
                )
            # Everything validated: from here the frames are accepted.
            J_ext = len(self.rig.data.joints)
            Rx = np.broadcast_to(np.eye(3), (T, J_ext, 3, 3)).copy()
            Px = np.broadcast_to(self.rig.data_offsets, (T, J_ext, 3)).copy()
            idx = self.rig.source_index
            Rx[:, idx] = R
            Px[:, idx] = pos
            self._input.append(rot=Rx, pos=Px)
            self.timeline.received += T
            self._stats["frames_in"] = self._stats.get("frames_in", 0) + T
            self._maybe_submit()

    def flush(self) -> None:
        with self._lock:
            if self.state is SessionState.CLOSED:
                raise SessionError("closed", f"session {self.id} is closed")
            self._flush = True
            self._maybe_submit()

    def set_controls(self, controls: SessionControls | None) -> ControlsAck:
        """New controls (resolved by the engine; None: none) for the next window and every
        later one; a window in flight keeps its own."""
        with self._lock:
            if self.state is SessionState.CLOSED:
                raise SessionError("closed", f"session {self.id} is closed")
            self.controls = controls
            first = int(np.ceil(self.timeline.input_time(self._next_start) - 1e-9))
            return ControlsAck(self._windows, first, controls)

    def close(self) -> None:
        """Drop whatever is pending and leave the engine (closing twice is harmless)."""
        with self._lock:
            self.state = SessionState.CLOSED
            # Nothing reads the frame buffers once closed: freed now, not when the
            # last reference (a callback, a window in flight) lets go of the session.
            self._input.clear()
            self._model.clear()
            self._history = None
        if self._on_close is not None:
            self._on_close(self.id)

    # --- resampling to the model rate ---------------------------------------

    def _make_model_frames(self) -> None:
        """Template poses and body features of the model frames the next window can
        see (at most L past the last with hands): a whole clip pushed at once is
        converted window by window, so its memory stays that of one window."""
        tl = self.timeline
        ks = np.arange(tl.made, min(tl.makeable(), tl.done + WINDOW_FRAMES))
        if len(ks) == 0:
            return
        R, P = interpolate(tl.input_time(ks), tl.received, self._input["rot"], self._input["pos"],
                           first=self._input.base)
        tm = to_template(Motion(self.rig.retargeter.source, R, P, MODEL_FPS), self.rig.retargeter)
        feats, world, basis = body_features_and_positions(tm, previous=self._prev_world)
        self._prev_world = world[-1]
        self._model.append(rot=tm.rotations, pos=tm.positions, feat=feats, basis=basis)
        tl.made = int(ks[-1]) + 1

    # --- windows ----------------------------------------------------------------

    def _maybe_submit(self) -> None:
        if self._in_flight or self.state is SessionState.CLOSED:
            return
        tl, commit = self.timeline, self.options.commit
        # Frames are converted to the template only when a window is due: one
        # batched conversion per window instead of one per pushed message.
        due = tl.makeable() - tl.done
        if due > 0 and (due >= commit or self._flush):
            self._make_model_frames()
        waiting = tl.waiting
        if waiting <= 0 and self._flush:
            # Every model frame has hands: the input frames after the last one
            # are answered now, with its hands held (no window would do it).
            self._emit_output()
            if self.pending == 0:
                self._flush = False
            return
        if waiting <= 0 or (waiting < commit and not self._flush):
            return
        emit = min(commit, waiting)
        known = self._model.span("feat", tl.done, tl.done + min(waiting, WINDOW_FRAMES))
        body = np.concatenate([known, np.repeat(known[-1:], WINDOW_FRAMES - len(known), axis=0)])
        body = normalize_body(body, self._body_stats).astype(np.float32)
        history = self._history if self._history is not None and len(self._history) == HISTORY_FRAMES else None
        self._in_flight = True
        options = self.options
        described = _described(self.controls)
        if described != self._window_controls and history is not None:  # controls.CONTROL_SWITCH_HISTORY_WEIGHT
            options = replace(options, history_weight=min(options.history_weight, CONTROL_SWITCH_HISTORY_WEIGHT))
        self._window_controls = described
        req = WindowRequest(options, body, history, emit, self._windows, self.window_done, session=self.id,
                            group=self.group, controls=self.controls)
        self._windows += 1
        self._next_start = tl.done + emit
        self._submit(req)

    def window_done(self, request: WindowRequest, hands: np.ndarray) -> None:
        """Engine callback: ``hands`` (L, 32, 6) hand state of the window."""
        with self._lock:
            self._in_flight = False
            if self.state is SessionState.CLOSED:
                return
            tl, emit = self.timeline, request.emit
            m = self._model
            tm = Motion(TEMPLATE, m.span("rot", tl.done, tl.done + emit), m.span("pos", tl.done, tl.done + emit), MODEL_FPS)
            x = ease_in(hands[:emit], self._history, self.options.blend)
            if np.isfinite(x).all():
                x = clamp_finger_state(x)  # emitted and fed back as history: no finger bent past its range
                self._history = x[-HISTORY_FRAMES:] if self._history is None else np.concatenate([self._history, x])[-HISTORY_FRAMES:]
            else:
                # A non-finite window must not reach the client, nor the history (every later
                # window would inherit it): its frames hold the last good hands, and the next
                # window starts cold, so the session recovers on its next good frames.
                x = self._held_hands(tm, emit)
                self._history = None
                self._hold_frames(tl.done, tl.done + emit)
                self._stats["windows_replaced"] = self._stats.get("windows_replaced", 0) + 1
            m.append(hands=hands_to_local_in(x, m.span("basis", tl.done, tl.done + emit)))
            tl.done += emit
            self._emit_output()
            if self._flush and self.pending == 0:
                self._flush = False  # a flush ends with the stream drained; later frames stream as usual
            self._trim()
            self._maybe_submit()

    def _held_hands(self, tm: Motion, emit: int) -> np.ndarray:
        """(emit, 32, 6) stand-in hands: the last emitted hand state held, or before
        any, the body's own (the template's rest fingers on the rig's wrists)."""
        if self._history is not None:
            return np.repeat(self._history[-1:], emit, axis=0)
        return hand_state(tm)

    def _hold_frames(self, model_start: int, model_stop: int) -> None:
        """Note the input frames answered from model frames [start, stop) as held."""
        tl = self.timeline
        first, stop = (int(np.ceil(tl.input_time(k) - 1e-9)) for k in (model_start, model_stop))
        if stop > first:
            self._held.append((first, stop - first))

    def _finite_answers(self, frames: np.ndarray, quats: np.ndarray) -> np.ndarray:
        """``quats`` with any non-finite frame replaced by the last answered hands
        (identity rotations before any), noted as held: nothing non-finite leaves."""
        bad = ~np.isfinite(quats).all(axis=(1, 2))
        if bad.any():
            last = self._last_quats
            if last is None:
                last = np.zeros(quats.shape[1:], np.float32)
                last[:, 0] = 1.0
            quats[bad] = last
            for t in np.flatnonzero(bad):
                self._held.append((int(frames[t]), 1))
        self._last_quats = quats[-1].copy()
        return quats

    def _emit_output(self) -> None:
        """Answer every input frame whose bracketing model frames have hands."""
        tl = self.timeline
        # Final: a flush, and every model frame the input allows has hands (made
        # alone can lag: frames are converted only when a window is due).
        hi = tl.answerable(final=self._flush and tl.done >= tl.makeable())
        frames = np.arange(tl.answered, hi)
        if len(frames) == 0:
            return
        u = tl.model_time(frames)
        tm = self._template_at(frames, u)
        tm.rotations[:, _HAND_IDX], _ = interpolate(u, tl.done, self._model["hands"], first=self._model.base)
        src = self._input_motion(frames)
        out = to_source(tm, src, self.rig.retargeter, HAND_JOINTS)
        quats = self._finite_answers(frames, rot.matrix_to_quat(out.rotations[:, self.rig.hand_indices]).astype(np.float32))
        tl.answered = int(hi)
        self._stats["frames_out"] = self._stats.get("frames_out", 0) + len(frames)
        held, self._held = self._held, []
        self._on_frames(HandFrames(self.id, int(frames[0]), quats, held))

    def _input_motion(self, frames: np.ndarray) -> Motion:
        return Motion(self.rig.retargeter.source, self._input.at("rot", frames), self._input.at("pos", frames),
                      self.options.fps)

    def _template_at(self, frames: np.ndarray, u: np.ndarray) -> Motion:
        """Template poses of input ``frames`` (at model times ``u``): the rows
        :meth:`_make_model_frames` made where an input frame is a model frame (all
        of them at 30 FPS), converted from the input only in between, so the hands
        sit on the body's own pose at every rate."""
        k = np.rint(u).astype(int)
        made = (np.abs(u - k) < 1e-9) & (k < self.timeline.made)
        R = np.empty((len(frames), len(TEMPLATE), 3, 3))
        P = np.empty((len(frames), len(TEMPLATE), 3))
        R[made], P[made] = self._model.at("rot", k[made]), self._model.at("pos", k[made])
        if not made.all():
            between = to_template(self._input_motion(frames[~made]), self.rig.retargeter)
            R[~made], P[~made] = between.rotations, between.positions
        return Motion(TEMPLATE, R, P, self.options.fps)

    def _trim(self) -> None:
        self._input.drop_before(self.timeline.oldest_input_frame_needed())
        self._model.drop_before(self.timeline.oldest_model_frame_needed())

    @property
    def idle(self) -> bool:
        """Nothing in flight and nothing left to emit (for flush waits)."""
        with self._lock:
            return not self._in_flight and self.pending == 0
