"""The clip the integration tests hand to real clients (Blender, the browser): a
real Bandai-Namco capture when the shared data is here, otherwise a generated
Mixamo-rig clip so the test still runs the whole path."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..conftest import SHARED_DATA

REAL_CLIP = SHARED_DATA / "dataset-1" / "data" / "dataset-1_bow_active_001.bvh"


def body_clip(tmp: Path, frames: int, degrees: float) -> Path:
    """REAL_CLIP, or a ``frames``-frame Mixamo clip (no fingers) whose joints swing
    by ``degrees``, written into ``tmp``."""
    if REAL_CLIP.exists():
        return REAL_CLIP
    from handprior_runtime.core.bvh import BvhData, format_bvh
    from handprior_runtime.core.example_rigs import mixamo_rig

    rig = mixamo_rig(fingers=False)
    t = np.linspace(0, 2 * np.pi, frames)[:, None]
    motion = np.zeros((frames, rig.motion.shape[1]))
    motion[:, 1] = 1.0  # hips height, metres
    motion[:, 3:] = degrees * np.sin(t + np.arange(motion.shape[1] - 3)[None] * 0.7)
    path = tmp / "generated.bvh"
    path.write_text(format_bvh(BvhData(rig.joints, 1 / 30, motion)))
    return path
