"""One autoregressive stream per character (paper sec. 3.2, "Formulation").

A session accepts body frames on the character's own rig, in chunks of any
size. When ``commit`` frames are pending it asks the engine for one window:
the known body frames are the pending ones (at most L), the rest of the L-frame
window holds the last known frame, and the P-frame hand history is the last P
frames it emitted (the null history before it has emitted P: cold start). Of
the window it emits the first ``commit`` frames, converted back to local
rotations of the rig's hand joints, in order, exactly once each.

Streams at another frame rate are resampled to the model's 30 FPS on the way
in and the hands back to the stream's own frames on the way out.

State machine: OPEN -> (FLUSHING) -> CLOSED; errors name the state expected.
"""

from __future__ import annotations

import enum
import threading
import uuid
from dataclasses import dataclass
from typing import Callable

import numpy as np

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.bvh import BvhData, BvhError, BvhJoint, parse_bvh
from handprior_runtime.core.features import apply_hands, body_features, body_world_positions, normalize_body
from handprior_runtime.core.kinematics import Motion
from handprior_runtime.core.retarget import (
    PRESETS,
    RetargetError,
    RigMap,
    add_template_hands,
    build_retargeter,
    bvh_to_motion,
    detect_rig,
    to_source,
    to_template,
)
from handprior_runtime.core.skeleton import HAND_JOINTS, TEMPLATE

from handprior_runtime.core.constants import HISTORY_FRAMES, MODEL_FPS, WINDOW_FRAMES
from handprior_runtime.engine.errors import SessionError
from handprior_runtime.engine.options import SessionOptions

MAX_JOINTS = 512

_UP_AXES = {"bandai": np.array([0.0, 1.0, 0.0])}  # presets whose zero pose does not stand up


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


@dataclass
class Rig:
    """A character's rig made ready for streaming: its skeleton (with the
    template hand added where it had no fingers) and the retargeter."""

    data: BvhData  # the extended hierarchy (0 frames)
    source: BvhData  # the client's own hierarchy (what frames are sent in)
    retargeter: object
    hand_indices: list[int]  # rig joints carrying the output, in output order
    source_index: np.ndarray = None  # index in ``data`` of each joint of ``source`` (added joints interleave)

    def __post_init__(self) -> None:
        # Looked up on every pushed message: computed once here.
        self.source_index = np.array([self.data.names.index(n) for n in self.source.names])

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
    """Validate a client's rig and prepare it; raises SessionError('bad_rig')."""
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
    except (BvhError, RetargetError, ValueError, KeyError) as exc:
        raise SessionError("bad_rig", str(exc)) from None
    hand_indices = sorted(rt.mapping[j] for j in HAND_JOINTS if j in rt.mapping)
    return Rig(ext, empty, rt, hand_indices)


def _rig_hierarchy(spec: RigSpec) -> BvhData:
    if spec.hierarchy is not None:
        text = spec.hierarchy
        if "MOTION" not in text.upper():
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


class StreamSession:
    """See module docstring. Thread-safe: push/flush/close from any thread;
    the engine calls :meth:`window_done` from its own."""

    def __init__(self, rig: Rig, options: SessionOptions, body_stats: dict, submit: Callable[[WindowRequest], None],
                 on_frames: Callable[[HandFrames], None], counters: dict | None = None,
                 session_id: str | None = None, on_close: Callable[[str], None] | None = None) -> None:
        options.validate()
        self._body_stats = body_stats
        self.id = session_id or uuid.uuid4().hex[:12]
        self.rig = rig
        self.options = options
        self._stats = counters if counters is not None else {}
        self._submit = submit
        self._on_frames = on_frames
        self._on_close = on_close
        self._lock = threading.RLock()
        self.state = SessionState.OPEN
        self.next_frame = 0  # input frames accepted
        self._emitted_out = 0  # input frames answered
        # Source-rate input frames not yet answered (and the one before, for interpolation).
        self._src_rot = np.zeros((0, len(rig.data.joints), 3, 3))
        self._src_pos = np.zeros((0, len(rig.data.joints), 3))
        self._src_base = 0  # stream index of _src_rot[0]
        # Model-rate (30 FPS) frames: template motion, features, and hands once generated.
        self._tm_rot = np.zeros((0, len(TEMPLATE), 3, 3))
        self._tm_pos = np.zeros((0, len(TEMPLATE), 3))
        self._feat = np.zeros((0, 22, 12), dtype=np.float32)
        self._hands_local = np.zeros((0, len(HAND_JOINTS), 3, 3))
        self._m_base = 0  # model-frame index of the first kept row
        self._m_made = 0  # model frames created from input
        self._m_done = 0  # model frames with hands
        self._history: np.ndarray | None = None  # (<=P, 32, 6)
        self._prev_world: np.ndarray | None = None
        self._in_flight = False
        self._windows = 0
        self._flush = False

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
    def pending(self) -> int:
        return self.next_frame - self._emitted_out

    # --- input ---------------------------------------------------------------

    def push_quaternions(self, root_translation, rotations, first_frame: int | None = None) -> None:
        rotations = np.asarray(rotations, dtype=np.float64)
        root_translation = np.asarray(root_translation, dtype=np.float64)
        J = len(self.rig.source.joints)
        if rotations.ndim != 3 or rotations.shape[2] != 4:
            raise SessionError("bad_frame", f"rotations must have shape (frames, joints, 4) wxyz, got {rotations.shape}")
        if rotations.shape[1] != J:
            raise SessionError("wrong_joint_count", f"expected {J} joint rotations per frame (the rig's joints), got {rotations.shape[1]}")
        if root_translation.shape != (rotations.shape[0], 3):
            raise SessionError("bad_frame", f"root_translation must have shape ({rotations.shape[0]}, 3), got {root_translation.shape}")
        self._check_values(rotations, root_translation)
        norms = np.linalg.norm(rotations, axis=-1)
        if (norms < 1e-6).any():
            raise SessionError("bad_frame", "a rotation quaternion has zero length")
        R = rot.quat_to_matrix(rotations)
        pos = np.broadcast_to(self.rig.source.offsets, (rotations.shape[0], J, 3)).copy()
        for r in np.flatnonzero(self.rig.source.parents < 0):
            pos[:, r] = root_translation
        self._accept(R, pos, first_frame)

    def push_channels(self, values, first_frame: int | None = None) -> None:
        values = np.asarray(values, dtype=np.float64)
        C = self.rig.source.motion.shape[1]
        if values.ndim != 2:
            raise SessionError("bad_frame", f"channels must have shape (frames, {C}), got {values.shape}")
        if values.shape[1] != C:
            raise SessionError("wrong_joint_count", f"expected {C} channel values per frame (the rig's BVH channels), got {values.shape[1]}")
        self._check_values(values)
        src = self.rig.source
        m = bvh_to_motion(BvhData(src.joints, src.frame_time, values))
        self._accept(m.rotations, m.positions, first_frame)

    def _check_values(self, *arrays: np.ndarray) -> None:
        for a in arrays:
            if not np.isfinite(a).all():
                bad = np.argwhere(~np.isfinite(a))[0]
                raise SessionError("non_finite", f"non-finite value (NaN or inf) at frame {int(bad[0])} of this message")

    def _accept(self, R: np.ndarray, pos: np.ndarray, first_frame: int | None) -> None:
        with self._lock:
            if self.state is not SessionState.OPEN:
                raise SessionError("closed", f"session {self.id} is {self.state.value}; frames need an open session")
            if first_frame is not None and first_frame != self.next_frame:
                raise SessionError("out_of_order", f"expected frame {self.next_frame} next, got {first_frame}")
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
            Px = np.broadcast_to(self.rig.data.offsets, (T, J_ext, 3)).copy()
            idx = self.rig.source_index
            Rx[:, idx] = R
            Px[:, idx] = pos
            self._src_rot = np.concatenate([self._src_rot, Rx])
            self._src_pos = np.concatenate([self._src_pos, Px])
            self.next_frame += T
            self._stats["frames_in"] = self._stats.get("frames_in", 0) + T
            self._maybe_submit()

    def flush(self) -> None:
        with self._lock:
            if self.state is SessionState.CLOSED:
                raise SessionError("closed", f"session {self.id} is closed")
            self._flush = True
            self._maybe_submit()

    def close(self) -> None:
        """Drop whatever is pending and leave the engine (closing twice is harmless)."""
        with self._lock:
            self.state = SessionState.CLOSED
        if self._on_close is not None:
            self._on_close(self.id)

    # --- resampling to the model rate ---------------------------------------

    def _model_time_to_src(self, k: np.ndarray) -> np.ndarray:
        return k / MODEL_FPS * self.options.fps

    def _model_frames_available(self) -> int:
        """Model frames the source frames so far allow: model frame k sits at
        source position k*fps/30 and is interpolated from the two source frames
        around it, so every one at or before the newest source frame can be made."""
        if self.next_frame == 0:
            return 0
        return int(np.floor((self.next_frame - 1) * MODEL_FPS / self.options.fps + 1e-9)) + 1

    def _make_model_frames(self) -> None:
        last_src = self.next_frame - 1
        ks = np.arange(self._m_made, self._model_frames_available())
        if len(ks) == 0:
            return
        u = self._model_time_to_src(ks.astype(np.float64))
        i0 = np.clip(np.floor(u + 1e-9).astype(int), 0, last_src)
        i1 = np.minimum(i0 + 1, last_src)
        w = np.clip(u - i0, 0.0, 1.0)
        a, b = i0 - self._src_base, i1 - self._src_base
        q0, q1 = rot.matrix_to_quat(self._src_rot[a]), rot.matrix_to_quat(self._src_rot[b])
        wq = np.broadcast_to(w[:, None], q0.shape[:-1])
        R = rot.quat_to_matrix(rot.quat_slerp(q0, q1, wq))
        P = self._src_pos[a] * (1 - w[:, None, None]) + self._src_pos[b] * w[:, None, None]
        src = Motion(self.rig.retargeter.source, R, P, MODEL_FPS)
        tm = to_template(src, self.rig.retargeter)
        feats = body_features(tm, previous=self._prev_world)
        self._prev_world = body_world_positions(tm)[-1]
        self._tm_rot = np.concatenate([self._tm_rot, tm.rotations])
        self._tm_pos = np.concatenate([self._tm_pos, tm.positions])
        self._feat = np.concatenate([self._feat, feats])
        self._m_made = int(ks[-1]) + 1

    # --- windows ----------------------------------------------------------------

    def _maybe_submit(self) -> None:
        if self._in_flight or self.state is SessionState.CLOSED:
            return
        # Frames are converted to the template only when a window is due: one
        # batched conversion per window instead of one per pushed message.
        due = self._model_frames_available() - self._m_done
        if due > 0 and (due >= self.options.commit or self._flush):
            self._make_model_frames()
        waiting = self._m_made - self._m_done
        if waiting <= 0 or (waiting < self.options.commit and not self._flush):
            return
        emit = min(self.options.commit, waiting)
        start = self._m_done - self._m_base
        known = self._feat[start : start + min(waiting, WINDOW_FRAMES)]
        body = np.concatenate([known, np.repeat(known[-1:], WINDOW_FRAMES - len(known), axis=0)])
        body = normalize_body(body, self._body_stats).astype(np.float32)
        history = self._history if self._history is not None and len(self._history) == HISTORY_FRAMES else None
        self._in_flight = True
        req = WindowRequest(self.options, body, history, emit, self._windows, self.window_done)
        self._windows += 1
        self._submit(req)

    def window_done(self, request: WindowRequest, hands: np.ndarray) -> None:
        """Engine callback: ``hands`` (L, 32, 6) hand state of the window."""
        with self._lock:
            self._in_flight = False
            if self.state is SessionState.CLOSED:
                return
            emit = request.emit
            x = ease_in(hands[:emit], self._history, self.options.blend)
            self._history = x[-HISTORY_FRAMES:] if self._history is None else np.concatenate([self._history, x])[-HISTORY_FRAMES:]
            start = self._m_done - self._m_base
            tm = Motion(TEMPLATE, self._tm_rot[start : start + emit], self._tm_pos[start : start + emit], MODEL_FPS)
            local = apply_hands(tm, x).rotations[:, TEMPLATE.indices(HAND_JOINTS)]
            self._hands_local = np.concatenate([self._hands_local, local])
            self._m_done += emit
            self._emit_output()
            if self._flush and self.pending == 0:
                self._flush = False  # a flush ends with the stream drained; later frames stream as usual
            self._trim()
            self._maybe_submit()

    def _emit_output(self) -> None:
        """Answer every source frame whose bracketing model frames have hands."""
        done = self._m_done
        final = self._flush and done >= self._m_made
        # Source frame i sits at model time u = i*30/fps and needs hands at
        # floor(u) and floor(u)+1: answerable while u <= done - 1.
        hi = self.next_frame if final else min(self.next_frame, int(np.floor((done - 1) * self.options.fps / MODEL_FPS + 1e-9)) + 1)
        frames = np.arange(self._emitted_out, hi)
        if len(frames) == 0:
            return
        u = frames * MODEL_FPS / self.options.fps
        k0 = np.clip(np.floor(u + 1e-9).astype(int), 0, done - 1)
        k1 = np.minimum(k0 + 1, done - 1)
        w = np.clip(u - k0, 0.0, 1.0)
        a, b = k0 - self._m_base, k1 - self._m_base
        q0, q1 = rot.matrix_to_quat(self._hands_local[a]), rot.matrix_to_quat(self._hands_local[b])
        hand_R = rot.quat_to_matrix(rot.quat_slerp(q0, q1, np.broadcast_to(w[:, None], q0.shape[:-1])))
        s = frames - self._src_base
        src = Motion(self.rig.retargeter.source, self._src_rot[s], self._src_pos[s], self.options.fps)
        tm = to_template(src, self.rig.retargeter)
        tm.rotations[:, TEMPLATE.indices(HAND_JOINTS)] = hand_R
        out = to_source(tm, src, self.rig.retargeter, HAND_JOINTS)
        quats = rot.matrix_to_quat(out.rotations[:, self.rig.hand_indices]).astype(np.float32)
        self._emitted_out = int(hi)
        self._stats["frames_out"] = self._stats.get("frames_out", 0) + len(frames)
        self._on_frames(HandFrames(self.id, int(frames[0]), quats))

    def _trim(self) -> None:
        # Keep one source frame before the next unanswered one (interpolation)
        # and the model frames still needed for output.
        keep_src = max(self._emitted_out - 1, self._src_base)
        cut = keep_src - self._src_base
        if cut > 256:
            self._src_rot, self._src_pos = self._src_rot[cut:], self._src_pos[cut:]
            self._src_base = keep_src
        need_m = int(np.floor(self._emitted_out * MODEL_FPS / self.options.fps)) - 1
        cut_m = min(need_m, self._m_done) - self._m_base
        if cut_m > 256:
            self._tm_rot, self._tm_pos, self._feat = self._tm_rot[cut_m:], self._tm_pos[cut_m:], self._feat[cut_m:]
            self._hands_local = self._hands_local[cut_m:]
            self._m_base += cut_m

    @property
    def idle(self) -> bool:
        """Nothing in flight and nothing left to emit (for flush waits)."""
        with self._lock:
            return not self._in_flight and self.pending == 0
