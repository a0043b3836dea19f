"""Evaluation metrics of the body-hand prior (paper section 4, "Metrics").

Every function works on the model's own representation, numpy in and out:

    hands    (..., T, 32, 6)   hand state (``features.hand_state``): the two wrists
                               as GLOBAL orientations in the per-frame facing frame,
                               the 30 finger joints local (r6d, HAND_JOINTS order)
    body_raw (..., T, 22, 12)  raw body state (``features.body_features``): facing-
                               frame positions (cm) and velocities, local r6d

Metrics and their units:

- :func:`fid` -- Frechet distance between Gaussian fits of two sets of
  embeddings (the learned hand-motion embedding of :mod:`motion_ae`).
- :func:`diversity` -- mean pairwise distance between the embeddings of samples
  generated for the *same* body with different seeds (0 for a deterministic
  method), averaged over bodies.
- :func:`mpjpe` -- cm, mean Euclidean error of the hand end effectors (per hand
  the wrist and the 5 fingertips), FK with the ground-truth wrist positions, so
  the wrists themselves contribute 0 and the error is that of the fingertips
  (the mean over the 12 end effectors = 10/12 of the fingertip-only error,
  which :func:`mpjpe` returns with ``tips_only=True``).
- :func:`root_error` -- degrees, geodesic angle between the predicted and the
  ground-truth wrist rotation *in its forearm's frame* (paper eq. 1:
  ``q_local = q_forearm^-1 q_wrist``).
- :func:`jerk` -- mean norm of the third finite difference of joint positions,
  in **cm / frame^3** at the data rate (30 FPS) unless ``fps`` is given (then
  cm / s^3 = per-frame value * fps^3). The evaluator applies it to the world
  positions of all 2 x 21 hand joints (wrist, finger joints, fingertips).
- :func:`hand_motion_variance` -- cm^2, temporal variance of the hand joints in
  their forearm's frame (wrist at the origin): 0 for hands frozen relative to the
  arm, whatever the body does.
- :func:`within_limits_fraction` -- share of (frame, joint) hand rotations inside
  the anatomical limits of :mod:`hand_anatomy`.
"""

from __future__ import annotations

import numpy as np
import torch

from handprior_runtime.data import anatomy as hand_anatomy
from handprior_runtime.core import rotations as rot
from handprior_runtime.model.losses import hand_joint_positions
from handprior_runtime.core.skeleton import BODY_JOINTS, HAND_JOINTS, HAND_WRISTS, SIDES, TEMPLATE

# Indices into the 21 joints per hand of losses.hand_joint_positions: the wrist
# and the 5 fingertips (the end effectors of the paper's MPJPE).
END_EFFECTORS = (0, 16, 17, 18, 19, 20)
FINGERTIPS = (16, 17, 18, 19, 20)
WRIST_STATE = HAND_WRISTS  # (0, 16)
_BODY_PARENTS = tuple(TEMPLATE.parents[: len(BODY_JOINTS)])
_ELBOWS = (BODY_JOINTS.index("left_elbow"), BODY_JOINTS.index("right_elbow"))
_WRIST_BODY = (BODY_JOINTS.index("left_wrist"), BODY_JOINTS.index("right_wrist"))
_SIDE_SLICES = (slice(0, 16), slice(16, 32))  # HAND_JOINTS: left wrist + 15, right wrist + 15

assert WRIST_STATE == (0, 16) and all(HAND_JOINTS[s.start].endswith("_wrist") for s in _SIDE_SLICES)


# --------------------------------------------------------------------------- rotations


def geodesic_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """(..., 3, 3) x (..., 3, 3) -> (...) angle of ``Ra^T Rb`` in degrees
    (atan2 of its sine and cosine parts: accurate for small angles too)."""
    Ra = np.asarray(Ra, dtype=np.float64)
    Rb = np.asarray(Rb, dtype=np.float64)
    D = np.swapaxes(Ra, -1, -2) @ Rb
    cos = (np.trace(D, axis1=-2, axis2=-1) - 1.0) / 2.0
    w = np.stack([D[..., 2, 1] - D[..., 1, 2], D[..., 0, 2] - D[..., 2, 0], D[..., 1, 0] - D[..., 0, 1]], -1)
    sin = np.linalg.norm(w, axis=-1) / 2.0
    return np.degrees(np.arctan2(sin, cos))


def orthonormalize(hands: np.ndarray) -> np.ndarray:
    """Any (..., 32, 6) -> the r6d of the nearest Gram-Schmidt rotation (valid hand state)."""
    return rot.matrix_to_r6d(rot.r6d_to_matrix(np.asarray(hands, dtype=np.float64))).astype(np.float32)


def body_global_rotations(body_raw: np.ndarray) -> np.ndarray:
    """(..., 22, 12) -> (..., 22, 3, 3) body-joint orientations in the facing frame
    (FK of the features' local rotations; the pelvis entry is already
    facing-relative). The wrists hold the identity placeholder of the features."""
    local = rot.r6d_to_matrix(np.asarray(body_raw, dtype=np.float64)[..., 6:12])
    out = [None] * len(_BODY_PARENTS)
    for j, p in enumerate(_BODY_PARENTS):
        out[j] = local[..., j, :, :] if p < 0 else out[p] @ local[..., j, :, :]
    return np.stack(out, axis=-3)


def forearm_rotations(body_raw: np.ndarray) -> np.ndarray:
    """(..., 22, 12) -> (..., 2, 3, 3): the (left, right) elbow orientations in the
    facing frame, the frames the wrists are local to."""
    g = body_global_rotations(body_raw)
    return g[..., list(_ELBOWS), :, :]


def wrist_positions(body_raw: np.ndarray) -> np.ndarray:
    """(..., 22, 12) -> (..., 2, 3) wrist positions (cm, facing frame)."""
    return np.asarray(body_raw)[..., list(_WRIST_BODY), 0:3]


def wrist_local(hands: np.ndarray, body_raw: np.ndarray) -> np.ndarray:
    """(..., 32, 6) hand state + (..., 22, 12) body -> (..., 2, 3, 3) wrist
    rotations in their forearm's frame (paper eq. 1)."""
    W = rot.r6d_to_matrix(np.asarray(hands, dtype=np.float64)[..., list(WRIST_STATE), :])
    F = forearm_rotations(body_raw)
    return rot.transpose(F) @ W


# The template's forearms lie along +X (left) and -X (right); the twist of either
# wrist about its forearm is taken about +X, so mirror-image arms have the same sign.
TWIST_AXIS = np.array([1.0, 0.0, 0.0])


def forearm_twist(wrists: np.ndarray) -> np.ndarray:
    """(..., 3, 3) wrist rotations in their forearm's frame (:func:`wrist_local`)
    -> (...,) signed twist about the forearm (deg; pronation one way, supination the other)."""
    return rot.twist_deg(wrists, TWIST_AXIS)


def to_local_state(hands: np.ndarray, body_raw: np.ndarray) -> np.ndarray:
    """Hand state with the wrists re-expressed in the forearm frame: (..., 32, 6),
    every entry local. Independent of the arm's pose, so it can be moved between
    bodies (retrieval, mean pose) and converted back with :func:`from_local_state`."""
    out = np.array(hands, dtype=np.float32, copy=True)
    out[..., list(WRIST_STATE), :] = rot.matrix_to_r6d(wrist_local(hands, body_raw))
    return out


def from_local_state(local: np.ndarray, body_raw: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_local_state` on the body ``body_raw``."""
    out = np.array(local, dtype=np.float32, copy=True)
    W = forearm_rotations(body_raw) @ rot.r6d_to_matrix(np.asarray(local, dtype=np.float64)[..., list(WRIST_STATE), :])
    out[..., list(WRIST_STATE), :] = rot.matrix_to_r6d(W)
    return out


# --------------------------------------------------------------------------- positions


def hand_positions(hands: np.ndarray, wrist_pos: np.ndarray) -> np.ndarray:
    """FK of both hands: (..., 32, 6) + (..., 2, 3) wrist positions -> (..., 2, 21, 3)
    cm in the same frame (``losses.hand_joint_positions`` order: wrist, 15 finger
    joints, 5 tips)."""
    with torch.no_grad():
        pos = hand_joint_positions(torch.as_tensor(np.asarray(hands, dtype=np.float64)),
                                   torch.as_tensor(np.asarray(wrist_pos, dtype=np.float64)))
    return pos.numpy()


def mpjpe(pred: np.ndarray, gt: np.ndarray, body_raw: np.ndarray, tips_only: bool = False) -> float:
    """cm, mean over frames and end effectors (wrist + 5 tips per hand, or the
    tips only) of the position error, both hands placed at the ground-truth
    wrist positions of ``body_raw``."""
    wp = wrist_positions(body_raw)
    sel = list(FINGERTIPS if tips_only else END_EFFECTORS)
    a = hand_positions(pred, wp)[..., sel, :]
    b = hand_positions(gt, wp)[..., sel, :]
    return float(np.linalg.norm(a - b, axis=-1).mean())


def root_error(pred: np.ndarray, gt: np.ndarray, body_raw: np.ndarray, gt_body_raw: np.ndarray | None = None) -> float:
    """Degrees, mean geodesic angle between predicted and ground-truth wrist
    rotations in the forearm frame (each relative to its own body's forearm;
    ``gt_body_raw`` defaults to ``body_raw``)."""
    a = wrist_local(pred, body_raw)
    b = wrist_local(gt, body_raw if gt_body_raw is None else gt_body_raw)
    return float(geodesic_deg(a, b).mean())


def jerk(positions: np.ndarray, fps: float | None = None) -> float:
    """Mean norm of the third finite difference along axis -3 of (..., T, J, 3)
    positions: cm / frame^3, or cm / s^3 when ``fps`` is given. 0 for any
    trajectory that is quadratic in time (constant velocity or acceleration)."""
    p = np.asarray(positions, dtype=np.float64)
    if p.shape[-3] < 4:
        raise ValueError(f"jerk needs at least 4 frames, got {p.shape[-3]}")
    d3 = np.diff(p, n=3, axis=-3)
    j = float(np.linalg.norm(d3, axis=-1).mean())
    return j * fps**3 if fps else j


def forearm_frame_positions(hands: np.ndarray, body_raw: np.ndarray) -> np.ndarray:
    """(..., 2, 21, 3) hand joints in their forearm's frame, the wrist at the origin."""
    local = to_local_state(hands, body_raw)
    return hand_positions(local, np.zeros(local.shape[:-2] + (2, 3)))


def hand_motion_variance(hands: np.ndarray, body_raw: np.ndarray) -> float:
    """cm^2: variance over the frames (axis -3 of (T, 32, 6)) of the hand joint
    positions in the forearm frame, summed over x/y/z, mean over joints. Frozen
    hands (a fixed pose relative to the arm) give 0."""
    pos = forearm_frame_positions(hands, body_raw)  # (T, 2, 21, 3)
    return float(pos.var(axis=0).sum(-1).mean())


def local_hand_rotations(hands: np.ndarray, body_raw: np.ndarray) -> np.ndarray:
    """(..., 32, 3, 3): wrist in the forearm frame, fingers local."""
    return rot.r6d_to_matrix(to_local_state(hands, body_raw).astype(np.float64))


def within_limits_fraction(hands: np.ndarray, body_raw: np.ndarray, tol_deg: float = 1.0) -> float:
    """Share of (frame, hand joint) rotations inside the anatomical limits of
    :func:`hand_anatomy.within_limits` (wrist relative to the forearm)."""
    R = local_hand_rotations(hands, body_raw)
    ok = [hand_anatomy.within_limits(side, R[..., sl, :, :], tol_deg) for side, sl in zip(SIDES, _SIDE_SLICES)]
    return float(np.concatenate([o.reshape(-1) for o in ok]).mean())


# --------------------------------------------------------------------------- distributions


def gaussian_stats(emb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    emb = np.asarray(emb, dtype=np.float64)
    if emb.ndim != 2 or emb.shape[0] < 2:
        raise ValueError(f"need (N >= 2, D) embeddings, got {emb.shape}")
    return emb.mean(0), np.cov(emb, rowvar=False)


def _sqrt_psd(S: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh((S + S.T) / 2.0)
    return (V * np.sqrt(np.clip(w, 0.0, None))) @ V.T


def frechet_distance(mu1, sigma1, mu2, sigma2) -> float:
    """||mu1 - mu2||^2 + Tr(S1 + S2 - 2 (S1 S2)^{1/2}) (Heusel et al. 2017).

    The trace of the matrix square root is taken as the sum of the square roots
    of the eigenvalues of the symmetric PSD ``S1^{1/2} S2 S1^{1/2}`` (the same
    spectrum as ``S1 S2``), which stays real and stable for the rank-deficient
    covariances of small sample sets."""
    mu1, mu2 = np.atleast_1d(mu1).astype(np.float64), np.atleast_1d(mu2).astype(np.float64)
    s1, s2 = np.atleast_2d(sigma1).astype(np.float64), np.atleast_2d(sigma2).astype(np.float64)
    diff = mu1 - mu2
    r1 = _sqrt_psd(s1)
    ev = np.linalg.eigvalsh(r1 @ s2 @ r1)
    tr_covmean = float(np.sqrt(np.clip(ev, 0.0, None)).sum())
    val = float(diff @ diff + np.trace(s1) + np.trace(s2) - 2.0 * tr_covmean)
    return max(val, 0.0)


def fid(emb_a: np.ndarray, emb_b: np.ndarray) -> float:
    """Frechet distance between the Gaussian fits of two (N, D) embedding sets."""
    return frechet_distance(*gaussian_stats(emb_a), *gaussian_stats(emb_b))


def diversity(emb: np.ndarray) -> float:
    """(S seeds, N bodies, D) -> mean over bodies of the mean pairwise L2
    distance between the S samples of that body. 0 for identical samples."""
    emb = np.asarray(emb, dtype=np.float64)
    if emb.ndim != 3:
        raise ValueError(f"need (seeds, bodies, D) embeddings, got {emb.shape}")
    S = emb.shape[0]
    if S < 2:
        return 0.0
    d = [np.linalg.norm(emb[i] - emb[j], axis=-1) for i in range(S) for j in range(i + 1, S)]
    return float(np.mean(d))
