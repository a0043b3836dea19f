"""Batch completion of whole clips (`handprior complete`, REST /v1/complete).

The clip streams through one session, exactly as a live character would, so
batch and streaming produce the same hands for the same seed and commit. The
output is the input's own skeleton: body channels copied verbatim, hand joints
(wrists and fingers) written, finger joints added under the wrists where the
rig had none.
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.bvh import BvhData, format_bvh, parse_bvh
from handprior_runtime.engine.options import SessionOptions
from handprior_runtime.engine.session import HandFrames, RigSpec


def read_rig_map(path: str | Path) -> dict:
    """A user's JSON joint map, read on the user's own machine (the CLI) only:
    a server never opens paths its clients name."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: cannot read the rig map: {exc}") from None


def write_hands(clip: BvhData, ext: BvhData, hand_indices: list[int], quats: np.ndarray) -> BvhData:
    """The extended rig ``ext`` with the clip's channels verbatim and the hand
    joints' rotation channels set from (T, H, 4) local quaternions."""
    T = clip.num_frames
    out = np.zeros((T, sum(len(j.channels) for j in ext.joints)))
    slices = ext.channel_slices()
    src_slices = clip.channel_slices()
    for j, joint in enumerate(clip.joints):
        out[:, slices[ext.names.index(joint.name)]] = clip.motion[:, src_slices[j]]
    R = rot.quat_to_matrix(quats.astype(np.float64))
    for k, j in enumerate(hand_indices):
        joint = ext.joints[j]
        order = "".join(c[0] for c in joint.channels if c.endswith("rotation"))
        deg = np.degrees(rot.matrix_to_euler(R[:, k], order))
        cols = [slices[j].start + i for i, c in enumerate(joint.channels) if c.endswith("rotation")]
        out[:, cols] = deg
    for j, joint in enumerate(ext.joints):
        if joint.name not in clip.names:  # added joints with position channels hold their offset
            for i, c in enumerate(joint.channels):
                if c.endswith("position"):
                    out[:, slices[j].start + i] = joint.offset["XYZ".index(c[0])]
    return BvhData(ext.joints, clip.frame_time, out)


def complete_bvh_text(engine, text: str, rig: str | None, options: SessionOptions, progress: bool | None = None,
                      path: str = "<upload>", joint_map: dict | None = None, controls=None) -> str:
    """``rig``: a preset name or 'auto'; ``joint_map``: a template -> rig joint map instead;
    ``controls``: the clip's controls (engine/controls.py ControlRequest), None for none."""
    clip = parse_bvh(text, path)
    if clip.num_frames == 0:
        raise ValueError(f"{path}: the clip has no frames")
    options = replace(options, fps=clip.fps, max_pending=max(options.max_pending, clip.num_frames))
    chunks: list[HandFrames] = []
    bar = tqdm(total=clip.num_frames, desc="complete", unit="frame", disable=not progress, leave=False)

    def on_frames(f: HandFrames) -> None:
        chunks.append(f)
        bar.update(len(f.rotations))

    spec = RigSpec(joint_map=joint_map, hierarchy=text) if joint_map is not None else RigSpec(preset=rig or "auto", hierarchy=text)
    session = engine.open_session(spec, options, on_frames, controls=controls)
    try:
        session.push_channels(clip.motion)
        session.flush()
        if engine.running:
            while not session.idle:
                if engine.error is not None:
                    raise RuntimeError(f"the engine stopped: {engine.error}")
                time.sleep(0.002)
        else:
            engine.run_until_idle()
    finally:
        bar.close()
        engine.close_session(session.id)
    quats = np.concatenate([c.rotations for c in chunks])
    assert len(quats) == clip.num_frames, "one output per input frame"
    out = write_hands(clip, session.rig.data, session.rig.hand_indices, quats)
    return format_bvh(out)


def complete_file(engine, src: str | Path, dst: str | Path, rig: str | None, options: SessionOptions,
                  progress: bool = True, rig_map: str | Path | None = None, controls=None) -> int:
    text = Path(src).read_text(encoding="utf-8-sig", errors="strict")
    joint_map = read_rig_map(rig_map) if rig_map else None
    result = complete_bvh_text(engine, text, rig, options, progress=progress, path=str(src), joint_map=joint_map,
                               controls=controls)
    Path(dst).write_text(result)
    return parse_bvh(result).num_frames
