"""The kinematic representation of paper section 3.1, on the template skeleton.

Body state b_n, per frame and body joint (22 joints, 12 numbers each):
    [position (3), velocity (3), local rotation r6d (6)]
Positions and velocities are expressed in the frame's *facing frame*: origin at
the pelvis' ground projection, rotated by the pelvis heading (yaw about +Y), so
the same movement facing north or east looks the same to the model. The
pelvis' "local" rotation is its orientation relative to that heading. Wrist
rotations are the target, so their r6d entries hold the identity. Positions and
velocities get normalised by dataset mean/std (:func:`normalize_body`);
rotations stay raw.

Hand state x_n (32 joints, r6d each, order ``skeleton.HAND_JOINTS``): the two
wrists as global orientations in the facing frame, fingers local. Back in the
hierarchy the wrist becomes local again by the paper's equation (1),
``q_wrist_local = (q_parent_global)^-1 q_wrist_global`` (:func:`hands_to_local`).
"""

from __future__ import annotations

import numpy as np
import torch

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.kinematics import Motion
from handprior_runtime.core.skeleton import (
    BODY_JOINTS,
    HAND_JOINTS,
    HAND_WRISTS,
    NUM_BODY_JOINTS,
    TEMPLATE,
    mirror_permutation,
)


_BODY_IDX = np.array(TEMPLATE.indices(BODY_JOINTS))
_HAND_IDX = np.array(TEMPLATE.indices(HAND_JOINTS))
_WRISTS = np.array(HAND_WRISTS)
_WRIST_PARENTS = np.array(TEMPLATE.indices(["left_elbow", "right_elbow"]))
_WRIST_BODY = np.array([BODY_JOINTS.index("left_wrist"), BODY_JOINTS.index("right_wrist")])
PELVIS = 0
_BASIS = np.array([PELVIS, *_WRIST_PARENTS])  # pelvis, left and right elbow: the hands' frames


def facing_rotation(pelvis_global: np.ndarray) -> np.ndarray:
    """(T, 3, 3) heading-only rotations (about +Y) from the pelvis orientations.
    The template faces +Z, so the heading is the pelvis' z axis on the ground."""
    fwd = pelvis_global[..., :, 2]
    yaw = np.arctan2(fwd[..., 0], fwd[..., 2])
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros(yaw.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 2], R[..., 1, 1], R[..., 2, 0], R[..., 2, 2] = c, s, 1.0, -s, c
    return R


def backward_velocity(pos: np.ndarray, fps: float, previous: np.ndarray | None = None) -> np.ndarray:
    """(T, J, 3) -> (T, J, 3) velocity from the previous frame only, so a stream
    can compute it frame by frame. ``previous`` is the frame before ``pos[0]``;
    without it the first frame's velocity is zero, so a stream's first frame
    gets the same features whatever size its first chunk has."""
    if previous is None:
        previous = pos[0] if len(pos) else np.zeros(pos.shape[1:])
    return np.diff(pos, axis=0, prepend=previous[None]) * fps


def body_features(motion: Motion, previous: np.ndarray | None = None) -> np.ndarray:
    """(T, 22, 12) raw body state (see module docstring). ``previous``: world
    positions (22, 3) of the body joints one frame before the clip, for streams."""
    return body_features_and_positions(motion, previous)[0]


def body_features_and_positions(motion: Motion, previous: np.ndarray | None = None
                                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`body_features`, the world positions (T, 22, 3) of the body joints (what
    ``previous`` wants) and the :func:`hand_basis`, from one forward kinematics (a
    stream needs all three for every window)."""
    g_rot, g_pos = motion.fk()
    face = facing_rotation(g_rot[:, PELVIS])
    face_t = rot.transpose(face)
    origin = g_pos[:, PELVIS] * np.array([1.0, 0.0, 1.0])
    pos = np.einsum("tij,tkj->tki", face_t, g_pos[:, _BODY_IDX] - origin[:, None])
    vel = np.einsum("tij,tkj->tki", face_t, backward_velocity(g_pos[:, _BODY_IDX], motion.fps, previous))
    local = motion.rotations[:, _BODY_IDX].copy()
    local[:, PELVIS] = face_t @ g_rot[:, PELVIS]
    local[:, _WRIST_BODY] = np.eye(3)
    feats = np.concatenate([pos, vel, rot.matrix_to_r6d(local)], axis=-1).astype(np.float32)
    return feats, g_pos[:, _BODY_IDX], g_rot[:, _BASIS]


def hand_state(motion: Motion) -> np.ndarray:
    """(T, 32, 6) hand state: wrists global in the facing frame, fingers local."""
    g_rot, _ = motion.fk()
    face_t = rot.transpose(facing_rotation(g_rot[:, PELVIS]))
    R = motion.rotations[:, _HAND_IDX].copy()
    R[:, _WRISTS] = face_t[:, None] @ g_rot[:, TEMPLATE.indices(["left_wrist", "right_wrist"])]
    return rot.matrix_to_r6d(R).astype(np.float32)


def hand_basis(motion: Motion) -> np.ndarray:
    """(T, 3, 3, 3) what :func:`hands_to_local` needs of the body: the global
    orientations of the pelvis and of the two elbows (the wrists' parents)."""
    return motion.fk()[0][:, _BASIS]


def hands_to_local(hands: np.ndarray, motion: Motion) -> np.ndarray:
    """(T, 32, 6) hand state -> (T, 32, 3, 3) template local rotations, the wrist
    re-expressed in its forearm's frame (paper eq. 1)."""
    return hands_to_local_in(hands, hand_basis(motion))


def hands_to_local_in(hands: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """:func:`hands_to_local` given the body's :func:`hand_basis` (T, 3, 3, 3)."""
    R = rot.r6d_to_matrix(hands.astype(np.float64))
    face = facing_rotation(basis[:, 0])
    wrist_global = face[:, None] @ R[:, _WRISTS]
    R[:, _WRISTS] = rot.transpose(basis[:, 1:]) @ wrist_global
    return R


def apply_hands(motion: Motion, hands: np.ndarray) -> Motion:
    """A copy of ``motion`` with its hand joints set from a (T, 32, 6) hand state."""
    rots = motion.rotations.copy()
    rots[:, _HAND_IDX] = hands_to_local(hands, motion)
    return Motion(motion.skeleton, rots, motion.positions, motion.fps)


def mirror_motion(motion: Motion) -> Motion:
    """Left-right mirror of a template clip (body and hands): reflect x and swap
    left/right joints. ``R -> M R M`` with ``M = diag(-1, 1, 1)``; applying it
    twice is the identity."""
    if motion.skeleton.names != TEMPLATE.names:
        raise ValueError("mirror_motion works on template clips; retarget first")
    perm = mirror_permutation(motion.skeleton)
    M = np.diag([-1.0, 1.0, 1.0])
    rots = M @ motion.rotations[:, perm] @ M
    pos = motion.positions[:, perm] * np.array([-1.0, 1.0, 1.0])
    return Motion(motion.skeleton, rots, pos, motion.fps)


# --- normalisation ------------------------------------------------------------


def body_stats(body: np.ndarray) -> dict[str, np.ndarray]:
    """Per joint and channel mean/std over frames; rotation channels stay raw
    (mean 0, std 1) to keep their geometry (paper sec. 3.1)."""
    flat = body.reshape(-1, NUM_BODY_JOINTS, 12).astype(np.float64)
    mean = flat.mean(axis=0)
    std = flat.std(axis=0)
    mean[:, 6:] = 0.0
    std[:, 6:] = 1.0
    # Channels that never move (e.g. pelvis height in a canonical frame) would
    # divide by ~0; a floor of 1 cm (or 1 cm/s) keeps them tame.
    std[:, :6] = np.maximum(std[:, :6], 1.0)
    return {"body_mean": mean.astype(np.float32), "body_std": std.astype(np.float32)}


NORMALISED_FEATURES = slice(0, 6)  # position and velocity; rotations stay raw


def normalize_body(body, stats: dict):
    """Normalise positions and velocities (features 0:6) of (..., 22, 12) body
    features with the dataset stats; rotations are left raw. numpy or torch."""
    mean = np.asarray(stats["body_mean"], dtype=np.float32)[:, NORMALISED_FEATURES]
    std = np.maximum(np.asarray(stats["body_std"], dtype=np.float32)[:, NORMALISED_FEATURES], 1e-6)
    if isinstance(body, torch.Tensor):
        mean_t = torch.as_tensor(mean, dtype=body.dtype, device=body.device)
        std_t = torch.as_tensor(std, dtype=body.dtype, device=body.device)
        return torch.cat([(body[..., :6] - mean_t) / std_t, body[..., 6:]], dim=-1)
    out = np.array(body, dtype=np.float32, copy=True)
    out[..., NORMALISED_FEATURES] = (out[..., NORMALISED_FEATURES] - mean) / std
    return out


def wrist_positions(body_raw: np.ndarray) -> np.ndarray:
    """(..., 22, 12) raw body state -> (..., 2, 3) wrist positions (cm, facing frame)."""
    return body_raw[..., _WRIST_BODY, 0:3]
