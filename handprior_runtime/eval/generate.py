"""Hands for the evaluation's clips from the real runtime: one engine session per
clip and seed, all opened at once so the engine batches their windows, exactly
as the service streams them (the rig round trip included)."""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.constants import HISTORY_FRAMES, MODEL_FPS
from handprior_runtime.core.features import hand_state
from handprior_runtime.core.kinematics import Motion
from handprior_runtime.core.retarget import to_source, to_template
from handprior_runtime.core.skeleton import BODY_JOINTS, TEMPLATE
from handprior_runtime.engine.options import SessionOptions
from handprior_runtime.engine import session as session_module
from handprior_runtime.engine.session import RigSpec, build_rig
from handprior_runtime.eval.clips import EvalClip
from handprior_runtime.eval.settings import EvalSettings
from handprior_runtime.model.checkpoint import LoadedModel


def template_rig_spec() -> RigSpec:
    """The template's 22 body joints as a client rig (no fingers: the session adds the template hand)."""
    joints = []
    for j, n in enumerate(BODY_JOINTS):
        p = TEMPLATE.parents[j]
        joints.append({"name": n, "parent": TEMPLATE.names[p] if p >= 0 else None, "offset": TEMPLATE.offsets[j].tolist()})
    return RigSpec(joint_map={n: n for n in BODY_JOINTS}, joints=joints)


@dataclass
class RigInput:
    on_rig: Motion  # the clip on the session's (extended) rig skeleton
    root: np.ndarray  # (T, 3)
    quats: np.ndarray  # (T, 22, 4) local rotations of the rig's own joints


def rig_input(motion: Motion, rig) -> RigInput:
    skel = rig.retargeter.source
    T = motion.num_frames
    on_rig = to_source(motion, Motion.rest(skel, T, motion.fps), rig.retargeter, BODY_JOINTS)
    src = rig.source_index
    root = on_rig.positions[:, src[0]]
    return RigInput(on_rig, root, rot.matrix_to_quat(on_rig.rotations[:, src]))


def rig_quats_to_hands(quats: np.ndarray, rig, on_rig: Motion) -> np.ndarray:
    """A session's output (T, H, 4) local quaternions of ``rig.hand_indices`` ->
    the template hand state (T, 32, 6), through the rig's own retargeter."""
    R = on_rig.rotations.copy()
    R[:, rig.hand_indices] = rot.quat_to_matrix(np.asarray(quats, dtype=np.float64))
    tm = to_template(Motion(rig.retargeter.source, R, on_rig.positions, on_rig.fps), rig.retargeter)
    return hand_state(tm)


def generate(engine, clips: list[EvalClip], seeds: list[int], options: SessionOptions,
             controls=None) -> tuple[list[list[np.ndarray]], float]:
    """Hands for every (seed, clip) through engine sessions: all sessions of a
    chunk are opened and fed at once, then the engine runs them together, each with
    ``controls`` (engine/controls.py; None: the prior alone).
    Returns (hands[seed][clip] (T, 32, 6), wall seconds of the streaming)."""
    spec = template_rig_spec()
    rig = build_rig(spec)
    inputs = [rig_input(c.motion, rig) for c in clips]
    jobs = [(si, ci) for si in range(len(seeds)) for ci in range(len(clips))]
    out: list[list[np.ndarray | None]] = [[None] * len(clips) for _ in seeds]
    per_chunk = max(1, engine.config.max_sessions - len(engine.sessions))
    wall = 0.0
    for a in range(0, len(jobs), per_chunk):
        chunk = jobs[a : a + per_chunk]
        t0 = time.perf_counter()
        open_ = []
        for si, ci in chunk:
            got: list = []
            T = clips[ci].num_frames
            opts = replace(options, seed=int(seeds[si]), fps=MODEL_FPS, max_pending=max(options.max_pending, T + 1))
            s = engine.open_session(spec, opts, got.append, controls=controls)
            s.push_quaternions(inputs[ci].root, inputs[ci].quats)
            s.flush()
            open_.append((si, ci, s, got))
        engine.run_until_idle()
        wall += time.perf_counter() - t0
        for si, ci, s, got in open_:
            q = np.concatenate([f.rotations for f in got])
            if len(q) != clips[ci].num_frames:
                raise RuntimeError(f"session for {clips[ci].name} returned {len(q)} of {clips[ci].num_frames} frames")
            out[si][ci] = rig_quats_to_hands(q, s.rig, inputs[ci].on_rig)
            engine.close_session(s.id)
    return out, wall  # type: ignore[return-value]


def make_engine(loaded: LoadedModel, settings: EvalSettings, max_sessions: int = 512):
    from handprior_runtime.engine.core import Engine, EngineConfig

    cfg = EngineConfig(device=settings.device, backend="torch", max_wait_ms=0.0, max_batch=256,
                       threads=settings.threads, max_sessions=max_sessions, student=settings.student,
                       precision=settings.precision)
    return Engine(loaded, cfg)


def mixed_history(mine: np.ndarray | None, captured: np.ndarray, entries: list[int]) -> np.ndarray:
    """The (P, 32, 6) history a window gets in :func:`generate_with_history`: the
    session's own, with hand-state ``entries`` taken from ``captured``; all of it
    captured where the session has no full history yet."""
    if mine is None or len(mine) != len(captured):
        return captured.astype(np.float32)
    out = mine.copy()
    out[:, entries] = captured[:, entries]
    return out


def generate_with_history(engine, clips: list[EvalClip], seeds: list[int], options: SessionOptions,
                          captured: list[np.ndarray], entries: list[int]) -> list[list[np.ndarray]]:
    """:func:`generate`, a diagnostic's variant: before every window, ``entries`` of the
    session's history (the P frames it emitted last) are replaced by the same frames of
    ``captured[clip]``, which tells a stream's rollout apart from what the model does
    given the capture. Hooks the session class while it runs, and unhooks it."""
    by_session: dict[str, np.ndarray] = {}
    order = iter([h for _ in seeds for h in captured])  # generate() opens the sessions seed by seed, clip by clip
    real_open, real_submit = engine.open_session, session_module.StreamSession._maybe_submit

    def open_session(*args, **kwargs):
        s = real_open(*args, **kwargs)
        by_session[s.id] = next(order)
        return s

    def submit(self) -> None:  # the session's history, then the window as usual
        hands, done = by_session.get(self.id), self.timeline.done
        if hands is not None and done >= HISTORY_FRAMES:
            self._history = mixed_history(self._history, hands[done - HISTORY_FRAMES : done], entries)
        real_submit(self)

    engine.open_session = open_session
    if entries:
        session_module.StreamSession._maybe_submit = submit
    try:
        preds, _ = generate(engine, clips, seeds, options)
    finally:
        engine.open_session = real_open
        session_module.StreamSession._maybe_submit = real_submit
    return preds
