"""Anatomy of the template hand: joint limits, a pose parameterisation, named poses.

Everything here is written for the LEFT hand of :data:`skeleton.TEMPLATE`
(fingers along +X, palm down = -Y, thumb forward = +Z, identity local rotations
in the flat T-pose hand). The right hand is its mirror image: with
``M = diag(-1, 1, 1)`` a right-hand local rotation ``R`` is judged as the left
rotation ``M R M`` (which flips rotations about Y and Z and keeps those about X).

Anatomical angles
-----------------
Each of the 16 hand joints (wrist, then thumb1..3, index1..3, middle1..3,
ring1..3, pinky1..3, the order of ``skeleton.hand_rot_joints``) has a fixed
*anatomical frame* ``A`` (columns: x along the bone, y dorsal, z = x cross y)
expressed in the joint's local frame. A local rotation is decomposed as

    R_left = A @ Rz(-flexion) @ Ry(deviation) @ Rx(twist) @ A^T       (degrees)

i.e. intrinsic Z-Y-X Euler angles in the anatomical frame. Flexion is the first
angle, so it may span more than 90 degrees (PIP 110) without a singularity; the
middle angle (deviation, always limited well below 90) is where the Euler
singularity would be, so any rotation decomposes stably and a rotation that
is inside the limits has exactly one decomposition inside them.

- Fingers and wrist: ``A = I``. Flexion toward the palm is a negative rotation
  about local Z (it takes +X toward -Y). Deviation is the rotation about local
  Y, positive **ulnar** (toward the little finger, -Z); for the MCP joints this
  is the spread (abduction/adduction). Twist is about the bone (+X).
  For the wrist, twist is forearm pronation/supination (positive = pronation:
  the palm turns from down toward backward), flexion positive = palmar flexion
  (negative = extension) and deviation positive = ulnar.
- Thumb: ``A`` is built from the template's thumb offsets so that x runs along
  the thumb segment. CMC (thumb1) flexion swings the metacarpal across the palm
  toward the index (negative = radial abduction, out in the palm plane), CMC
  deviation negative = palmar abduction (the thumb leaves the palm plane toward
  the palm side), CMC twist positive = pronation (the pad turns to face the
  fingers, part of opposition). MCP (thumb2) and IP (thumb3) flexion curl the
  thumb across and under the palm.

All limits are in degrees (table :data:`JOINT_LIMITS`). Functions are numpy and
batched over any leading dimensions.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.kinematics import forward_kinematics
from handprior_runtime.core.skeleton import (
    FINGERS,
    HAND_WRISTS,
    SIDES,
    TEMPLATE,
    Skeleton,
    hand_rot_joints,
    hand_subtree,
    hand_tip_joints,
)

HAND_JOINT_NAMES: tuple[str, ...] = tuple(n[len("left_"):] for n in hand_rot_joints("left"))  # 16
NUM_HAND_JOINTS = len(HAND_JOINT_NAMES)  # 16: wrist + 15 finger joints
ANGLE_NAMES = ("flexion", "deviation", "twist")

_M = np.diag([-1.0, 1.0, 1.0])


@dataclass(frozen=True)
class JointLimit:
    """Range (lo, hi) in degrees of each anatomical angle (see module docstring)."""

    flexion: tuple[float, float]
    deviation: tuple[float, float]
    twist: tuple[float, float]

    def as_array(self) -> np.ndarray:
        return np.array([self.flexion, self.deviation, self.twist], dtype=np.float64)


# Left hand. Flexion positive toward the palm; deviation positive ulnar for the
# wrist and fingers (the MCP spread is +-20 about the parallel-finger rest),
# small passive laxity at the hinge joints (PIP/DIP/IP) so a learned model's
# near-hinge output is not rejected on numerical noise alone.
_FINGER_MCP = JointLimit(flexion=(-15.0, 90.0), deviation=(-20.0, 20.0), twist=(-10.0, 10.0))
_FINGER_PIP = JointLimit(flexion=(0.0, 110.0), deviation=(-5.0, 5.0), twist=(-5.0, 5.0))
_FINGER_DIP = JointLimit(flexion=(0.0, 80.0), deviation=(-5.0, 5.0), twist=(-5.0, 5.0))

JOINT_LIMITS: dict[str, JointLimit] = {
    # wrist relative to the forearm: flexion 70 / extension 60, ulnar 35 /
    # radial 20, pronation/supination (forearm twist carried by the wrist) +-80.
    "wrist": JointLimit(flexion=(-60.0, 70.0), deviation=(-20.0, 35.0), twist=(-80.0, 80.0)),
    # thumb CMC: flexion across the palm 50 / radial abduction 25; palmar
    # abduction 65 (negative deviation) / 10 back; pronation 50 / supination 15.
    "thumb1": JointLimit(flexion=(-25.0, 50.0), deviation=(-65.0, 10.0), twist=(-15.0, 50.0)),
    "thumb2": JointLimit(flexion=(-10.0, 65.0), deviation=(-10.0, 10.0), twist=(-10.0, 10.0)),
    "thumb3": JointLimit(flexion=(-20.0, 85.0), deviation=(-5.0, 5.0), twist=(-5.0, 5.0)),
    **{f"{f}1": _FINGER_MCP for f in FINGERS[1:]},
    **{f"{f}2": _FINGER_PIP for f in FINGERS[1:]},
    **{f"{f}3": _FINGER_DIP for f in FINGERS[1:]},
}

LIMITS_DEG: np.ndarray = np.stack([JOINT_LIMITS[n].as_array() for n in HAND_JOINT_NAMES])  # (16, 3, 2)


# --- anatomical frames ---------------------------------------------------------


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _frame(x: np.ndarray, flex_to: np.ndarray) -> np.ndarray:
    """Columns (x, y, z): x along the bone, flexion (Rz(-a)) takes x toward ``flex_to``."""
    x = _unit(x)
    w = flex_to - np.dot(flex_to, x) * x
    y = -_unit(w)
    return np.stack([x, y, np.cross(x, y)], axis=-1)


def _thumb_frames() -> np.ndarray:
    off = {n: TEMPLATE.offsets[TEMPLATE.index(f"left_{n}")] for n in ("thumb2", "thumb3", "thumb_tip")}
    palm_n = np.array([0.0, -1.0, 0.0])  # palmar direction
    # CMC: the metacarpal swings in the palm plane toward the index (+X, -Z).
    x1 = _unit(off["thumb2"])
    in_plane = _unit(np.cross(palm_n, x1))  # perpendicular to x1 in the palm plane
    if in_plane[2] > 0:
        in_plane = -in_plane
    a1 = _frame(x1, in_plane)
    # MCP / IP: the segments curl across and under the palm (palmar and ulnar).
    frames = [a1]
    for key in ("thumb3", "thumb_tip"):
        x = _unit(off[key])
        across = _unit(np.cross(palm_n, x))
        if across[2] > 0:
            across = -across
        frames.append(_frame(x, 0.55 * across + 0.835 * palm_n))
    return np.stack(frames)


ANATOMICAL_FRAMES: np.ndarray = np.concatenate(
    [np.eye(3)[None], _thumb_frames(), np.broadcast_to(np.eye(3), (12, 3, 3))]
)  # (16, 3, 3), left hand


# --- angle <-> rotation ------------------------------------------------------


def _check_side(side: str) -> str:
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    return side


def _joint_slice(n: int) -> slice:
    if n == NUM_HAND_JOINTS:
        return slice(0, NUM_HAND_JOINTS)
    if n == NUM_HAND_JOINTS - 1:
        return slice(1, NUM_HAND_JOINTS)
    if n == 1:
        return slice(0, 1)
    raise ValueError(f"expected 16 hand joints (wrist + fingers), 15 fingers or 1 wrist, got {n}")


def hand_angles(side: str, local_rots: np.ndarray) -> np.ndarray:
    """Anatomical angles in degrees, ``(..., N, 3, 3) -> (..., N, 3)`` as
    (flexion, deviation, twist); N = 16 (wrist + fingers) or 15 (fingers)."""
    _check_side(side)
    R = np.asarray(local_rots, dtype=np.float64)
    sl = _joint_slice(R.shape[-3])
    if side == "right":
        R = _M @ R @ _M
    A = ANATOMICAL_FRAMES[sl]
    B = np.swapaxes(A, -1, -2) @ R @ A
    e = np.degrees(rot.matrix_to_euler(B, "ZYX"))
    return np.stack([-e[..., 0], e[..., 1], e[..., 2]], axis=-1)


def _zyx(ez: np.ndarray, ey: np.ndarray, ex: np.ndarray) -> np.ndarray:
    """Rz(ez) @ Ry(ey) @ Rx(ex) (radians), written out."""
    cz, sz, cy, sy, cx, sx = np.cos(ez), np.sin(ez), np.cos(ey), np.sin(ey), np.cos(ex), np.sin(ex)
    R = np.empty(ez.shape + (3, 3))
    R[..., 0, 0] = cz * cy
    R[..., 0, 1] = cz * sy * sx - sz * cx
    R[..., 0, 2] = cz * sy * cx + sz * sx
    R[..., 1, 0] = sz * cy
    R[..., 1, 1] = sz * sy * sx + cz * cx
    R[..., 1, 2] = sz * sy * cx - cz * sx
    R[..., 2, 0] = -sy
    R[..., 2, 1] = cy * sx
    R[..., 2, 2] = cy * cx
    return R


_THUMB_ROWS = np.array([1, 2, 3])  # joints whose anatomical frame is not the identity


def hand_rotations(side: str, angles: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hand_angles`: ``(..., N, 3)`` degrees -> ``(..., N, 3, 3)``."""
    _check_side(side)
    ang = np.radians(np.asarray(angles, dtype=np.float64))
    sl = _joint_slice(ang.shape[-2])
    R = _zyx(-ang[..., 0], ang[..., 1], ang[..., 2])
    rows = _THUMB_ROWS[(_THUMB_ROWS >= sl.start) & (_THUMB_ROWS < sl.stop)]
    if len(rows):
        A = ANATOMICAL_FRAMES[rows]
        k = rows - sl.start
        R[..., k, :, :] = A @ R[..., k, :, :] @ np.swapaxes(A, -1, -2)
    if side == "right":
        R[..., :, 1:3, 0] *= -1.0  # M R M with M = diag(-1, 1, 1)
        R[..., :, 0, 1:3] *= -1.0
    return R


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + 180.0) % 360.0 - 180.0


def _clamp_circular(a: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    inside = (a >= lo) & (a <= hi)
    d_lo = np.abs(_wrap(a - lo))
    d_hi = np.abs(_wrap(a - hi))
    return np.where(inside, a, np.where(d_lo <= d_hi, lo, hi))


def limit_violation(side: str, local_rots: np.ndarray) -> np.ndarray:
    """Degrees by which each joint's worst anatomical angle leaves its range,
    ``(..., N, 3, 3) -> (..., N)`` (0 inside the limits)."""
    ang = hand_angles(side, local_rots)
    lim = LIMITS_DEG[_joint_slice(ang.shape[-2])]
    lo, hi = lim[..., 0], lim[..., 1]
    inside = (ang >= lo) & (ang <= hi)
    dist = np.minimum(np.abs(_wrap(ang - lo)), np.abs(_wrap(ang - hi)))
    return np.where(inside, 0.0, dist).max(axis=-1)


def within_limits(side: str, local_rots: np.ndarray, tol_deg: float = 1.0) -> np.ndarray:
    """Boolean ``(..., N)``: is each joint inside its anatomical range (with
    ``tol_deg`` slack)? Works on any rotations. N = 16 or 15 as in :func:`hand_angles`."""
    return limit_violation(side, local_rots) <= tol_deg


def clamp_to_limits(side: str, local_rots: np.ndarray, margin_deg: float = 0.0) -> np.ndarray:
    """Project each joint into its range by clamping its anatomical angles
    (each to the nearer bound on the circle), ``(..., N, 3, 3) -> same``.
    ``margin_deg`` > 0 clamps that far inside the bounds."""
    ang = hand_angles(side, local_rots)
    lim = LIMITS_DEG[_joint_slice(ang.shape[-2])]
    lo, hi = lim[..., 0] + margin_deg, lim[..., 1] - margin_deg
    return hand_rotations(side, _clamp_circular(ang, lo, hi))


def clamp_angles(angles: np.ndarray, margin_deg: float = 0.0) -> np.ndarray:
    """Clamp ``(..., N, 3)`` anatomical angles (degrees) into the limits."""
    lim = LIMITS_DEG[_joint_slice(angles.shape[-2])]
    return np.clip(angles, lim[..., 0] + margin_deg, lim[..., 1] - margin_deg)


def clamp_finger_state(x: np.ndarray) -> np.ndarray:
    """A ``(..., 32, 6)`` hand state (order ``skeleton.HAND_JOINTS``) with each
    finger joint that leaves its range projected onto it (:func:`clamp_to_limits`).
    Joints inside their range and the wrists (not local rotations in the state)
    are kept bit for bit.

    Why: the model's fingers are a sample, and an open hand's hinges come out bent
    backwards by a few degrees (measured on a wild Mixamo clip: PIP/DIP at up to
    -3.9 deg, in 8-42% of the frames, where no hand can bend), which a renderer
    shows as a broken finger."""
    out = np.array(x, copy=True)
    lim = LIMITS_DEG[_joint_slice(NUM_HAND_JOINTS - 1)]
    flat = out.reshape(-1, *out.shape[-2:])  # a view: (frames, 32, 6)
    for side, wrist in zip(SIDES, HAND_WRISTS):
        fingers = slice(wrist + 1, wrist + NUM_HAND_JOINTS)
        ang = hand_angles(side, rot.r6d_to_matrix(flat[:, fingers].astype(np.float64)))
        inside = _clamp_circular(ang, lim[..., 0], lim[..., 1])
        # 1e-3 deg: a joint on its bound (a state clamped before, in float32) stays as it is.
        bad = (np.abs(inside - ang) > 1e-3).any(axis=-1)  # (frames, 15)
        frames = np.flatnonzero(bad.any(axis=-1))
        if len(frames):
            fixed = rot.matrix_to_r6d(hand_rotations(side, inside[frames])).astype(out.dtype)
            rows = flat[frames, fingers]
            rows[bad[frames]] = fixed[bad[frames]]
            flat[frames, fingers] = rows
    return out


# --- the pose parameterisation ----------------------------------------------

CURL_MIN = -0.17  # negative curl hyperextends the MCP only (-15 degrees)
# Curl 1 bends each finger to its anatomical limit (MCP 88, PIP 105 degrees); no
# captured hand gets there. The closed hands of the real-fingers clips (Baseball's
# held left fist; Gangnam's closed hands) bend MCP 58-74, PIP 78-84, DIP 53-66
# degrees, 61-65 mean joint angle: the curl of those joints, averaged, is 0.78.
# ``handprior data build --fist-curl 0.78`` has the synthetic generator's poses
# curl no further than that; by default (FIST_CURL), and in the bundled model's
# data, they reach curl 1 (README, "How tight a synthetic fist is").
CAPTURED_FIST_CURL = 0.78
FIST_CURL = 1.0
RELAXED_CURL = 0.3  # about the library's relaxed pose (mean curl 0.35)


def check_fist_curl(fist_curl: float) -> float:
    """``fist_curl`` if a pose may be held that tight: above a relaxed hand, at
    most the joints' limits; else a ValueError that says so."""
    if not RELAXED_CURL < fist_curl <= FIST_CURL:
        raise ValueError(f"fist curl must be in ({RELAXED_CURL}, {FIST_CURL:g}], got {fist_curl}")
    return fist_curl


_MCP_FULL, _PIP_FULL, DIP_PIP_RATIO = 88.0, 105.0, 2.0 / 3.0
# Captured relaxed fingers bend the PIP 1.1-1.5 times the MCP (real-fingers
# clips, arms hanging, wrists slow: MCP 24-40, PIP 27-61 degrees), more than a
# linear curl gives (105 / 88 = 1.2): PIP follows curl ** PIP_CURL_POWER.
PIP_CURL_POWER = 0.8
# MCP spread (degrees, ulnar positive) per unit spread for index..pinky: away
# from the middle finger; the middle finger's own spread leans ulnar (V sign).
_SPREAD_DEG = np.array([-20.0, 10.0, 13.0, 20.0])
# Flexed fingers converge toward the thenar eminence (ulnar positive).
_CONVERGE_DEG = np.array([4.0, 0.0, -4.0, -8.0])


def _as(x, shape_tail: tuple[int, ...], name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.shape[len(a.shape) - len(shape_tail):] != shape_tail:
        raise ValueError(f"{name}: expected trailing shape {shape_tail}, got {a.shape}")
    return a


def finger_angles(curl, spread, thumb_opp, hook=None) -> np.ndarray:
    """Anatomical angles (..., 15, 3) in degrees of the 15 finger joints.

    curl (..., 5): 0 open .. 1 fully curled, per finger (thumb, index, middle,
        ring, pinky); below 0 (down to -0.17) hyperextends the MCP. For the long
        fingers MCP = 88 c, PIP = 105 c, DIP = 2/3 PIP. For the thumb, curl
        bends CMC, MCP and IP across the palm.
    spread (..., 5): -1 (squeezed together) .. 1 (splayed, 20 degrees at the
        index and pinky MCP); thumb spread is radial abduction in the palm plane.
        Spread fades as the finger curls (collateral ligaments).
    thumb_opp (...): 0 .. 1 thumb opposition (palmar abduction + pronation at
        the CMC, some MCP flexion): 1 brings the thumb pad toward the fingertips.
    hook (..., 5), optional, -1 .. 1: moves flexion from the MCP to the PIP/DIP
        (> 0, a claw) or the other way (< 0, a flat "table-top" grip).
    """
    curl = np.clip(_as(curl, (5,), "curl"), CURL_MIN, 1.0)
    spread = np.clip(_as(spread, (5,), "spread"), -1.0, 1.0)
    opp = np.clip(np.asarray(thumb_opp, dtype=np.float64), 0.0, 1.0)
    hook = np.zeros_like(curl) if hook is None else np.clip(_as(hook, (5,), "hook"), -1.0, 1.0)
    batch = np.broadcast_shapes(curl.shape[:-1], spread.shape[:-1], opp.shape, hook.shape[:-1])
    curl, spread, hook = (np.broadcast_to(a, batch + (5,)) for a in (curl, spread, hook))
    opp = np.broadcast_to(opp, batch)
    out = np.zeros(batch + (15, 3))

    # Long fingers.
    c, s, h = curl[..., 1:], spread[..., 1:], hook[..., 1:]
    cpos = np.clip(c, 0.0, 1.0)
    mcp = _MCP_FULL * np.clip(c - 0.6 * h, CURL_MIN, 1.0)
    pip = _PIP_FULL * np.clip(c + 0.35 * h, 0.0, 1.0) ** PIP_CURL_POWER
    dip = DIP_PIP_RATIO * pip
    dev = _SPREAD_DEG * s * (1.0 - 0.7 * cpos) + _CONVERGE_DEG * cpos
    j = np.arange(4) * 3 + 3  # index of each MCP in the 15
    out[..., j, 0] = mcp
    out[..., j, 1] = dev
    out[..., j + 1, 0] = pip
    out[..., j + 2, 0] = dip

    # Thumb: CMC, MCP, IP.
    c0 = curl[..., 0]
    s0 = spread[..., 0]
    c0p = np.clip(c0, 0.0, 1.0)
    out[..., 0, 0] = 28.0 * c0p + 12.0 * opp - 22.0 * s0
    out[..., 0, 1] = -(50.0 * opp + 12.0 * c0p) + 6.0 * np.clip(-s0, 0.0, 1.0)
    out[..., 0, 2] = 40.0 * opp + 8.0 * c0p
    out[..., 1, 0] = 50.0 * np.clip(c0, -0.2, 1.0) + 12.0 * opp
    # The thumb's IP stays straight in a relaxed hand (captured: -12..2 degrees,
    # arms hanging) and bends only as the hand closes (51 in a captured grip).
    ip_c = np.clip(c0, -0.25, 1.0)
    out[..., 2, 0] = 90.0 * ip_c * np.abs(ip_c) - 8.0 + 8.0 * opp - 8.0 * np.clip(s0, 0.0, 1.0)
    return out


def finger_local_rotations(side: str, curl, spread, thumb_opp, hook=None) -> np.ndarray:
    """(..., 15, 3, 3) local rotations of thumb1..3, index1..3, ..., pinky1..3
    (``skeleton.hand_rot_joints`` order without the wrist). See :func:`finger_angles`."""
    return hand_rotations(side, clamp_angles(finger_angles(curl, spread, thumb_opp, hook)))


def wrist_local_rotation(side: str, flex, deviation, twist) -> np.ndarray:
    """(..., 3, 3) wrist rotation relative to the forearm (elbow) frame, from
    flexion (+ palmar, - extension), deviation (+ ulnar, - radial) and twist
    (+ pronation, - supination) in degrees, each broadcast over leading dims."""
    f, d, t = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (flex, deviation, twist)))
    ang = np.stack([f, d, t], axis=-1)[..., None, :]
    return hand_rotations(side, ang)[..., 0, :, :]


def hand_local_rotations(side: str, wrist, curl, spread, thumb_opp, hook=None) -> np.ndarray:
    """(..., 16, 3, 3): wrist (..., 3) = (flex, deviation, twist) degrees, then fingers."""
    wrist = _as(wrist, (3,), "wrist")
    fa = clamp_angles(finger_angles(curl, spread, thumb_opp, hook))
    w = clamp_angles(np.broadcast_to(wrist, fa.shape[:-2] + (3,))[..., None, :])
    return hand_rotations(side, np.concatenate([w, fa], axis=-2))


def hand_joint_positions(side: str, local_rots: np.ndarray, skeleton: Skeleton = TEMPLATE) -> np.ndarray:
    """Positions (..., 21, 3) of the wrist, the 15 finger joints and the 5 tips
    in the forearm (elbow) frame, the wrist at the origin, from (..., 16, 3, 3)."""
    members, local_parent = hand_subtree(_check_side(side), skeleton)
    names = [skeleton.names[m] for m in members]
    order = list(hand_rot_joints(side)) + list(hand_tip_joints(side))
    R = np.asarray(local_rots, dtype=np.float64)
    batch = R.shape[:-3]
    lr = np.broadcast_to(np.eye(3), batch + (len(members), 3, 3)).copy()
    for k, n in enumerate(hand_rot_joints(side)):
        lr[..., names.index(n), :, :] = R[..., k, :, :]
    lp = np.broadcast_to(skeleton.offsets[members], batch + (len(members), 3)).copy()
    lp[..., 0, :] = 0.0
    _, pos = forward_kinematics(local_parent, lr, lp)
    return pos[..., [names.index(n) for n in order], :]


# --- the named pose library -----------------------------------------------


@dataclass(frozen=True)
class HandPose:
    """A hand shape as pose parameters (see :func:`finger_angles`) plus a wrist
    bias (flexion, deviation, twist; degrees) and ``give``: per finger 0..1, how
    much the finger yields to tension and inertia (0: held, e.g. a pointing
    index; 1: fully compliant, relaxed)."""

    curl: tuple[float, float, float, float, float]
    spread: tuple[float, float, float, float, float]
    thumb_opp: float
    hook: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    wrist: tuple[float, float, float] = (0.0, 0.0, 0.0)
    give: tuple[float, float, float, float, float] = (1.0, 1.0, 1.0, 1.0, 1.0)
    description: str = field(default="", compare=False)

    @property
    def tightness(self) -> float:
        """Mean curl over the five fingers, clipped to 0..1."""
        return float(np.clip(np.asarray(self.curl), 0.0, 1.0).mean())

    def finger_angles(self) -> np.ndarray:
        return finger_angles(self.curl, self.spread, self.thumb_opp, self.hook)

    def local_rotations(self, side: str) -> np.ndarray:
        """(16, 3, 3): wrist bias then fingers."""
        return hand_local_rotations(side, self.wrist, self.curl, self.spread, self.thumb_opp, self.hook)

    def vector(self) -> np.ndarray:
        """Flat parameter vector: curl 5, spread 5, opp 1, hook 5, wrist 3, give 5 (24)."""
        return np.concatenate([self.curl, self.spread, [self.thumb_opp], self.hook, self.wrist, self.give]).astype(np.float64)


POSE_VECTOR_SLICES = {
    "curl": slice(0, 5), "spread": slice(5, 10), "thumb_opp": slice(10, 11),
    "hook": slice(11, 16), "wrist": slice(16, 19), "give": slice(19, 24),
}

POSE_LIBRARY: dict[str, HandPose] = {
    "relaxed": HandPose(
        curl=(0.25, 0.28, 0.34, 0.4, 0.47), spread=(0.15, 0.15, 0.05, 0.12, 0.25), thumb_opp=0.25,
        wrist=(10.0, 5.0, 0.0), description="natural rest: fingers gently curled, cascading toward the pinky"),
    "neutral": HandPose(
        curl=(0.18, 0.18, 0.22, 0.27, 0.32), spread=(0.1, 0.1, 0.0, 0.1, 0.15), thumb_opp=0.2,
        wrist=(4.0, 3.0, 0.0), description="neutral: a little straighter than relaxed"),
    "fist": HandPose(
        curl=(0.75, 1.0, 1.0, 1.0, 1.0), spread=(0.0, 0.0, 0.0, 0.0, 0.0), thumb_opp=0.3,
        give=(0.2, 0.1, 0.1, 0.1, 0.1), description="tight fist, thumb wrapped over the index and middle"),
    "loose_fist": HandPose(
        curl=(0.5, 0.62, 0.7, 0.76, 0.82), spread=(0.0, 0.0, 0.0, 0.0, 0.05), thumb_opp=0.3,
        give=(0.6, 0.6, 0.6, 0.6, 0.6), description="loosely curled fingers"),
    "point": HandPose(
        curl=(0.65, -0.03, 0.95, 1.0, 1.0), spread=(0.0, 0.1, 0.0, 0.0, 0.0), thumb_opp=0.45,
        give=(0.3, 0.05, 0.2, 0.2, 0.2), description="index extended, the others curled, thumb over the middle"),
    "open": HandPose(
        curl=(0.05, 0.05, 0.06, 0.08, 0.1), spread=(0.4, 0.5, 0.0, 0.5, 0.55), thumb_opp=0.05,
        give=(0.5, 0.4, 0.4, 0.4, 0.5), description="open hand, fingers moderately spread"),
    "splayed": HandPose(
        curl=(-0.05, -0.08, -0.08, -0.06, -0.05), spread=(1.0, 1.0, 0.0, 1.0, 1.0), thumb_opp=0.0,
        wrist=(-8.0, 0.0, 0.0), give=(0.3, 0.25, 0.25, 0.25, 0.3), description="fingers stretched wide apart"),
    "flat": HandPose(
        curl=(0.0, 0.0, 0.0, 0.0, 0.02), spread=(-0.2, -0.3, 0.0, -0.3, -0.3), thumb_opp=0.0,
        give=(0.3, 0.25, 0.25, 0.25, 0.3), description="flat hand, fingers straight and together"),
    "stiff": HandPose(
        curl=(-0.05, -0.12, -0.12, -0.1, -0.08), spread=(0.1, 0.2, 0.0, 0.2, 0.2), thumb_opp=0.0,
        wrist=(-10.0, 0.0, 0.0), give=(0.1, 0.1, 0.1, 0.1, 0.1), description="tense, straight, slightly hyperextended"),
    "cupped": HandPose(
        curl=(0.22, 0.27, 0.28, 0.3, 0.33), spread=(-0.1, -0.15, 0.0, -0.15, -0.1), thumb_opp=0.5,
        hook=(0.0, -0.35, -0.35, -0.35, -0.35), give=(0.5, 0.5, 0.5, 0.5, 0.5), description="cupped palm"),
    "pinch": HandPose(
        curl=(0.25, 0.62, 0.55, 0.58, 0.62), spread=(0.0, 0.1, 0.0, 0.1, 0.2), thumb_opp=0.6,
        give=(0.15, 0.15, 0.5, 0.5, 0.5), description="thumb and index tips touching"),
    "claw": HandPose(
        curl=(0.45, 0.55, 0.55, 0.55, 0.55), spread=(0.5, 0.6, 0.0, 0.6, 0.7), thumb_opp=0.35,
        hook=(0.0, 0.9, 0.9, 0.9, 0.9), give=(0.2, 0.2, 0.2, 0.2, 0.2), description="MCPs straight, PIP/DIP hooked"),
    "thumbs_up": HandPose(
        curl=(-0.15, 1.0, 1.0, 1.0, 1.0), spread=(0.35, 0.0, 0.0, 0.0, 0.0), thumb_opp=0.0,
        give=(0.05, 0.1, 0.1, 0.1, 0.1), description="fist with the thumb extended"),
    "ok": HandPose(
        curl=(0.25, 0.62, 0.08, 0.1, 0.12), spread=(0.0, 0.1, 0.3, 0.6, 0.8), thumb_opp=0.6,
        give=(0.1, 0.1, 0.3, 0.3, 0.3), description="thumb and index form a ring, the others extended"),
    "peace": HandPose(
        curl=(0.6, -0.03, -0.03, 1.0, 1.0), spread=(0.0, 0.9, 0.9, 0.0, 0.0), thumb_opp=0.55,
        give=(0.2, 0.05, 0.05, 0.2, 0.2), description="V sign: index and middle extended and apart"),
}

# The paper's hand-state vocabulary -> the library poses that realise it (the
# first is the canonical one), and each library pose -> its closest word.
HAND_STATE_MODIFIERS: dict[str, tuple[str, ...]] = {
    "spread": ("open", "ok"),
    "splayed": ("splayed", "claw"),
    "flat": ("flat",),
    "relaxed": ("relaxed",),
    "stiff": ("stiff",),
    "clenched": ("fist", "thumbs_up", "point"),
    "curled": ("loose_fist", "claw", "pinch"),
    "cupped": ("cupped", "pinch"),
    "neutral": ("neutral", "relaxed"),
}

POSE_MODIFIER: dict[str, str] = {
    "relaxed": "relaxed", "neutral": "neutral", "fist": "clenched", "loose_fist": "curled",
    "point": "clenched", "open": "spread", "splayed": "splayed", "flat": "flat", "stiff": "stiff",
    "cupped": "cupped", "pinch": "curled", "claw": "curled", "thumbs_up": "clenched", "ok": "spread",
    "peace": "spread",
}
POSE_ALIASES = {"V": "peace", "v": "peace", "peace_sign": "peace", "thumb_up": "thumbs_up", "okay": "ok"}


def get_pose(name: str) -> HandPose:
    """A library pose by name (aliases: 'V' -> 'peace', ...) or hand-state word."""
    key = POSE_ALIASES.get(name, name)
    if key in POSE_LIBRARY:
        return POSE_LIBRARY[key]
    if key in HAND_STATE_MODIFIERS:
        return POSE_LIBRARY[HAND_STATE_MODIFIERS[key][0]]
    raise KeyError(f"unknown hand pose {name!r}; known: {', '.join(POSE_LIBRARY)}")


def pose_rotations(side: str, name: str) -> np.ndarray:
    """(16, 3, 3) local rotations of a library pose (wrist bias included)."""
    return get_pose(name).local_rotations(side)
