"""The evaluation's test clips: the body features a data build stored, rebuilt
into template motion that streams through the real runtime path.

:func:`motion_from_features` inverts :func:`features.body_features` (the rebuilt
clip's features match the stored ones); :func:`select_clips` picks and cuts the
clips an evaluation runs on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.constants import MODEL_FPS
from handprior_runtime.core.kinematics import Motion
from handprior_runtime.core.skeleton import BODY_JOINTS, TEMPLATE
from handprior_runtime.eval.baselines import Clip

BODY_INDEX = np.array(TEMPLATE.indices(BODY_JOINTS))


def motion_from_features(body: np.ndarray, fps: float = MODEL_FPS) -> tuple[Motion, np.ndarray, np.ndarray]:
    """A template clip whose :func:`features.body_features` are ``body`` (T, 22, 12).

    The features are facing-frame (heading and ground position removed), so the
    world trajectory is rebuilt: frame t's joints one frame earlier are, in
    frame t's facing coordinates, ``pos_t - vel_t / fps``; a 2D rigid fit
    (yaw + ground translation, Procrustes over the 22 joints) to ``pos_{t-1}``
    gives the heading change and step of every frame. The first frame faces +Z
    at the origin. Hand joints hold the rest pose (they are no input).
    Returns (motion, facing rotations (T, 3, 3), facing origins (T, 3)).
    """
    b = np.asarray(body, dtype=np.float64)
    T = len(b)
    pos, vel = b[..., 0:3], b[..., 3:6]
    local = rot.r6d_to_matrix(b[..., 6:12])
    if T == 0:
        raise ValueError("motion_from_features needs at least one frame")
    # Per frame t >= 1: fit q = Rot(a) p + d in the ground plane (x, z).
    P = pos[:-1][..., [0, 2]]  # (T-1, 22, 2) joints of frame t-1 in frame t-1's coordinates
    Q = (pos[1:] - vel[1:] / fps)[..., [0, 2]]  # the same joints in frame t's coordinates
    pm, qm = P.mean(1, keepdims=True), Q.mean(1, keepdims=True)
    H = np.einsum("tji,tjk->tik", P - pm, Q - qm)
    a = np.arctan2(H[:, 0, 1] - H[:, 1, 0], H[:, 0, 0] + H[:, 1, 1])
    c, s = np.cos(a), np.sin(a)
    rot2 = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (T-1, 2, 2)
    d = qm[:, 0] - np.einsum("tij,tj->ti", rot2, pm[:, 0])
    # Frame t's heading is frame t-1's turned by a (all rotations about +Y).
    yaw = np.concatenate([[0.0], np.cumsum(a)])
    cy, sy = np.cos(yaw), np.sin(yaw)
    face = np.zeros((T, 3, 3))
    face[:, 0, 0], face[:, 0, 2], face[:, 1, 1], face[:, 2, 0], face[:, 2, 2] = cy, sy, 1.0, -sy, cy
    d3 = np.zeros((T, 3))
    d3[1:, 0], d3[1:, 2] = d[:, 0], d[:, 1]
    origin = -np.cumsum(np.einsum("tij,tj->ti", face, d3), axis=0)
    m = Motion.rest(TEMPLATE, T, fps)
    m.rotations[:, BODY_INDEX] = local
    m.rotations[:, 0] = face @ local[:, 0]
    m.positions[:, 0] = origin + np.einsum("tij,tj->ti", face, pos[:, 0])
    return m, face, origin


@dataclass
class EvalClip:
    name: str
    body: np.ndarray  # (T, 22, 12) raw body state
    hands: np.ndarray  # (T, 32, 6) ground truth
    motion: Motion  # template body (hands at rest), body_features(motion) == body
    face: np.ndarray  # (T, 3, 3) facing rotations of the rebuilt trajectory
    origin: np.ndarray  # (T, 3)
    mirrored: bool = False

    @property
    def num_frames(self) -> int:
        return len(self.body)


def select_clips(clips: list[Clip], limit: int | None, max_frames: int | None, min_frames: int = 4) -> list[EvalClip]:
    """Up to ``limit`` clips spread evenly over the name-sorted list, each cut to ``max_frames``."""
    clips = sorted((c for c in clips if c.num_frames >= min_frames), key=lambda c: c.name)
    if limit is not None and len(clips) > limit:
        idx = np.unique(np.round(np.linspace(0, len(clips) - 1, limit)).astype(int))
        clips = [clips[i] for i in idx]
    out = []
    for c in clips:
        T = c.num_frames if max_frames is None else min(c.num_frames, max_frames)
        body = np.array(c.body[:T], dtype=np.float32)
        m, face, origin = motion_from_features(body)
        out.append(EvalClip(c.name, body, np.array(c.hands[:T], dtype=np.float32), m, face, origin, c.mirrored))
    return out
