"""Test rigs built in code: other studios' skeletons the project must accept."""

from __future__ import annotations

import numpy as np

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.example_rigs import mixamo_name, mixamo_rig  # noqa: F401  (re-exported for tests)
from handprior_runtime.core.kinematics import Motion
from handprior_runtime.core.skeleton import TEMPLATE


def smooth_template_motion(frames: int, seed: int = 0, amplitude: float = 0.5) -> Motion:
    """A template clip with smooth random rotations on every joint (hands too)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 2 * np.pi, frames)[:, None, None]
    phase = rng.uniform(0, 2 * np.pi, (1, len(TEMPLATE), 3))
    freq = rng.uniform(0.5, 2.0, (1, len(TEMPLATE), 3))
    aa = amplitude * np.sin(freq * t + phase)
    m = Motion.rest(TEMPLATE, frames)
    m.rotations[:] = rot.axis_angle_to_matrix(aa)
    m.positions[:, 0] = np.stack([30 * np.sin(t[:, 0, 0]), 95 + 3 * np.cos(2 * t[:, 0, 0]), 100 * t[:, 0, 0]], -1)
    return m
