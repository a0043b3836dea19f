"""A helper of the engine tests: one real BVH clip streamed through an engine."""

from __future__ import annotations

import numpy as np

from handprior_runtime.engine.core import Engine
from handprior_runtime.engine.session import RigSpec, SessionOptions


def stream_hands(engine: Engine, bvh_text: str, frames: int = 60) -> np.ndarray:
    """The first ``frames`` frames of a Bandai-rig clip streamed (commit 15, DDIM 3, seed 2)
    through ``engine`` -> its hands, (frames, 32, 4) quaternions."""
    from handprior_runtime.core.bvh import parse_bvh

    got = []
    s = engine.open_session(RigSpec(preset="bandai", hierarchy=bvh_text.split("MOTION")[0]),
                            SessionOptions(commit=15, steps=3, seed=2, sampler="ddim"), got.append)
    s.push_channels(parse_bvh(bvh_text).motion[:frames])
    s.flush()
    engine.run_until_idle()
    return np.concatenate([f.rotations for f in got])
