"""Values between frames: the one interpolation of poses in time.

A pose at a fractional frame position t lies between frames floor(t) and
floor(t) + 1: rotations are slerped (the shorter arc), positions lerped. Used to
resample clips (``retarget.resample``) and, in a streaming session, to bring
input frames to the model's 30 FPS and the generated hands back to the input's
own frames.
"""

from __future__ import annotations

import numpy as np

from handprior_runtime.core import rotations as rot

# A position this close below a whole frame is that frame: t = k * fps_a / fps_b
# carries float error, and must not fall to the frame before with weight ~1.
_SNAP = 1e-9


def bracket(t: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame positions ``t`` (T,) of a sequence of ``count`` frames -> (i0, i1, w):
    the frames before and after each position and the weight of the later one,
    value(t) = (1 - w) x[i0] + w x[i1]. Positions outside [0, count - 1] hold the
    first or last frame."""
    if count < 1:
        raise ValueError("interpolation needs at least one frame")
    t = np.asarray(t, dtype=np.float64)
    i0 = np.clip(np.floor(t + _SNAP).astype(int), 0, count - 1)
    i1 = np.minimum(i0 + 1, count - 1)
    w = np.clip(t - i0, 0.0, 1.0)
    return i0, i1, w


def interpolate(t: np.ndarray, count: int, rotations: np.ndarray | None = None, positions: np.ndarray | None = None,
                first: int = 0) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Poses at frame positions ``t`` (T,) of a sequence of ``count`` frames.

    ``rotations`` (N, ..., 3, 3) are slerped and ``positions`` (N, ..., 3) lerped
    (either may be None); their row 0 is frame ``first`` of the sequence (a
    buffer that dropped its oldest frames). Returns (T, ...) arrays or None."""
    i0, i1, w = bracket(t, count)
    a, b = i0 - first, i1 - first
    R = P = None
    if rotations is not None:
        # Positions on a frame (all of them when the rates match) take its rotations
        # as they are; only those between two frames are slerped (the quaternion
        # round trip was most of a stream's per-frame conversion time).
        R = rotations[a]
        between = (w > 0) & (a != b)
        if between.any():
            q0, q1 = rot.matrix_to_quat(rotations[a[between]]), rot.matrix_to_quat(rotations[b[between]])
            R[between] = rot.quat_to_matrix(rot.quat_slerp(q0, q1, w[between].reshape(-1, *([1] * (q0.ndim - 2)))))
    if positions is not None:
        wp = w.reshape(-1, *([1] * (positions.ndim - 1)))
        P = positions[a] * (1 - wp) + positions[b] * wp
    return R, P
