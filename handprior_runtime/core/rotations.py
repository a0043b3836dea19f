"""Rotation conversions, batched, for numpy arrays and torch tensors alike.

Glossary and conventions (used everywhere in handprior):

- ``R``: rotation matrix, shape ``(..., 3, 3)``. Column-vector convention:
  a point in a joint's frame maps to its parent's frame as ``v_parent = R @ v``,
  so global rotations compose as ``R_global[j] = R_global[parent] @ R_local[j]``.
- ``q``: unit quaternion, shape ``(..., 4)``, **w first** (w, x, y, z), Hamilton
  product. ``q`` and ``-q`` are the same rotation; functions that return
  quaternions pick ``w >= 0``.
- ``aa``: axis-angle, shape ``(..., 3)``: unit axis times the angle in radians.
- ``r6d``: the continuous 6D representation of Zhou et al. (CVPR 2019), shape
  ``(..., 6)``: the **first two columns** of ``R`` concatenated,
  ``[R[:,0], R[:,1]]``. Gram-Schmidt maps any 6-vector back to a rotation.
- Euler angles: shape ``(..., 3)``, radians, intrinsic rotations in the order
  written, as in BVH files: order ``"ZXY"`` means ``R = Rz(a0) @ Rx(a1) @ Ry(a2)``.
  All 6 Tait-Bryan orders are supported.

Every function accepts numpy arrays or torch tensors and returns the same kind;
torch versions are differentiable. Only leading batch dimensions vary.
"""

from __future__ import annotations

import importlib
import sys
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

if TYPE_CHECKING:
    import torch
else:
    class _LazyTorch:
        """torch, imported on first use: a tensor can only reach these functions
        once its caller imported torch, so numpy-only users (the Python client,
        BVH tools) never pay for, or need, a torch install."""

        def __getattr__(self, name: str) -> Any:
            return getattr(importlib.import_module("torch"), name)

    torch = _LazyTorch()

Array = TypeVar("Array", np.ndarray, "torch.Tensor")

_AXIS_INDEX = {"X": 0, "Y": 1, "Z": 2}
_EPS = 1e-8


def _is_torch(x: object) -> bool:
    loaded = sys.modules.get("torch")
    return loaded is not None and isinstance(x, loaded.Tensor)


def _stack(parts: list, axis: int, like: Array) -> Array:
    if _is_torch(like):
        return torch.stack(parts, dim=axis)
    return np.stack(parts, axis=axis)


def _sqrt(x: Array) -> Array:
    return torch.sqrt(x) if _is_torch(x) else np.sqrt(x)


def _atan2(y: Array, x: Array) -> Array:
    return torch.atan2(y, x) if _is_torch(y) else np.arctan2(y, x)


def _norm(x: Array, keepdim: bool = True) -> Array:
    if _is_torch(x):
        return torch.linalg.norm(x, dim=-1, keepdim=keepdim)
    return np.linalg.norm(x, axis=-1, keepdims=keepdim)


def _clip(x: Array, lo: float, hi: float) -> Array:
    return torch.clamp(x, lo, hi) if _is_torch(x) else np.clip(x, lo, hi)


def _where(c, a, b):
    return torch.where(c, a, b) if _is_torch(a) else np.where(c, a, b)


def _eye_like(x: Array, batch_shape: tuple) -> Array:
    if _is_torch(x):
        return torch.eye(3, dtype=x.dtype, device=x.device).expand(*batch_shape, 3, 3).clone()
    return np.broadcast_to(np.eye(3, dtype=x.dtype), (*batch_shape, 3, 3)).copy()


def transpose(R: Array) -> Array:
    """Inverse of a rotation matrix, ``(..., 3, 3)``."""
    return R.transpose(-1, -2) if _is_torch(R) else np.swapaxes(R, -1, -2)


def identity(batch_shape: tuple = (), dtype=np.float64) -> np.ndarray:
    """Identity matrices of shape ``(*batch_shape, 3, 3)`` (numpy)."""
    return np.broadcast_to(np.eye(3, dtype=dtype), (*batch_shape, 3, 3)).copy()


# --- quaternions -----------------------------------------------------------


def quat_multiply(a: Array, b: Array) -> Array:
    """Hamilton product ``a * b`` of (w, x, y, z) quaternions."""
    aw, ax, ay, az = (a[..., i] for i in range(4))
    bw, bx, by, bz = (b[..., i] for i in range(4))
    return _stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
        a,
    )


def quat_conjugate(q: Array) -> Array:
    sign = q.new_tensor([1.0, -1.0, -1.0, -1.0]) if _is_torch(q) else np.array([1.0, -1.0, -1.0, -1.0])
    return q * sign


def quat_normalize(q: Array) -> Array:
    return q / _clip(_norm(q), _EPS, np.inf)


def quat_to_matrix(q: Array) -> Array:
    """(..., 4) wxyz -> (..., 3, 3). Normalises first, so any non-zero q works."""
    q = quat_normalize(q)
    w, x, y, z = (q[..., i] for i in range(4))
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]
    flat = _stack(rows, -1, q)
    return flat.reshape(*flat.shape[:-1], 3, 3)


def _quat_candidates() -> tuple[np.ndarray, np.ndarray]:
    """The four candidate quaternions of :func:`matrix_to_quat` (each times twice its
    square-root denominator) as one affine map of the 9 matrix entries: (9, 16) and
    (16,), candidate k in row k of the 4 x 4. Entry (k, k) is candidate k's denominator."""
    A, b = np.zeros((3, 3, 4, 4)), np.zeros((4, 4))
    for k, signs in enumerate(((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1))):
        b[k, k] = 1.0
        for d in range(3):
            A[d, d, k, k] = signs[d]
    # w with x, y, z: the antisymmetric parts m21 - m12, m02 - m20, m10 - m01.
    for slot, (i, j) in ((1, (2, 1)), (2, (0, 2)), (3, (1, 0))):
        for k, c in ((0, slot), (slot, 0)):
            A[i, j, k, c] += 1.0
            A[j, i, k, c] -= 1.0
    # x, y, z with each other: the symmetric parts m01 + m10, m02 + m20, m12 + m21.
    for (a, c), (i, j) in (((1, 2), (0, 1)), ((1, 3), (0, 2)), ((2, 3), (1, 2))):
        for k, slot in ((a, c), (c, a)):
            A[i, j, k, slot] += 1.0
            A[j, i, k, slot] += 1.0
    return A.reshape(9, 16), b.reshape(16)


_QUAT_A, _QUAT_B = _quat_candidates()


def _matrix_to_quat_np(R: np.ndarray) -> np.ndarray:
    """numpy :func:`matrix_to_quat` in a few array calls (the engine converts every
    window's hands; the stacked candidates cost 10x the arithmetic)."""
    m = R.reshape(-1, 9)
    cand = (m @ _QUAT_A.astype(m.dtype, copy=False) + _QUAT_B.astype(m.dtype, copy=False)).reshape(-1, 4, 4)
    n = np.arange(len(m))
    best = np.argmax(cand[:, [0, 1, 2, 3], [0, 1, 2, 3]], axis=-1)
    q = cand[n, best] / (2.0 * np.sqrt(np.maximum(cand[n, best, best], _EPS)))[:, None]
    q = np.where(q[:, :1] < 0, -q, q)
    q /= np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), _EPS)
    return q.reshape(R.shape[:-2] + (4,))


def matrix_to_quat(R: Array) -> Array:
    """(..., 3, 3) -> (..., 4) wxyz with w >= 0.

    Uses the numerically stable branch per element (the largest of the four
    candidate denominators), so it is exact near 180-degree rotations too.
    """
    if not _is_torch(R):
        return _matrix_to_quat_np(np.asarray(R))
    m = R
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # Four candidates, each stable where its leading component is large.
    cand = [
        _stack([1 + m00 + m11 + m22, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1, m),
        _stack([m[..., 2, 1] - m[..., 1, 2], 1 + m00 - m11 - m22, m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1, m),
        _stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 - m00 + m11 - m22, m[..., 1, 2] + m[..., 2, 1]], -1, m),
        _stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 - m00 - m11 + m22], -1, m),
    ]
    diag = _stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1, m)
    if _is_torch(m):
        best = torch.argmax(diag, dim=-1)
        allc = torch.stack(cand, dim=-2)  # (..., 4, 4)
        q = torch.gather(allc, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
        q = q / torch.sqrt(torch.clamp(torch.gather(diag, -1, best[..., None]), min=_EPS))
        q = q * 0.5
        q = torch.where(q[..., :1] < 0, -q, q)
    else:
        best = np.argmax(diag, axis=-1)
        allc = np.stack(cand, axis=-2)
        q = np.take_along_axis(allc, best[..., None, None], axis=-2)[..., 0, :]
        q = q / np.sqrt(np.maximum(np.take_along_axis(diag, best[..., None], axis=-1), _EPS)) * 0.5
        q = np.where(q[..., :1] < 0, -q, q)
    return quat_normalize(q)


def quat_slerp(q0: Array, q1: Array, t: Array | float) -> Array:
    """Spherical interpolation along the shorter arc; ``t`` broadcasts against ``(...)``."""
    dot = (q0 * q1).sum(-1, keepdims=True) if not _is_torch(q0) else (q0 * q1).sum(-1, keepdim=True)
    q1 = _where(dot < 0, -q1, q1)
    dot = abs(dot) if not _is_torch(dot) else dot.abs()
    dot = _clip(dot, -1.0, 1.0)
    if not _is_torch(q0):
        t = np.asarray(t, dtype=q0.dtype)
        if t.ndim == q0.ndim - 1:
            t = t[..., None]
        theta = np.arccos(dot)
        sin_t = np.sin(theta)
        small = sin_t < 1e-6
        w0 = np.where(small, 1 - t, np.sin((1 - t) * theta) / np.where(small, 1.0, sin_t))
        w1 = np.where(small, t, np.sin(t * theta) / np.where(small, 1.0, sin_t))
    else:
        t = torch.as_tensor(t, dtype=q0.dtype, device=q0.device)
        if t.ndim == q0.ndim - 1:
            t = t[..., None]
        theta = torch.arccos(dot)
        sin_t = torch.sin(theta)
        small = sin_t < 1e-6
        safe = torch.where(small, torch.ones_like(sin_t), sin_t)
        w0 = torch.where(small, 1 - t, torch.sin((1 - t) * theta) / safe)
        w1 = torch.where(small, t, torch.sin(t * theta) / safe)
    return quat_normalize(w0 * q0 + w1 * q1)


# --- axis-angle ------------------------------------------------------------


def axis_angle_to_quat(aa: Array) -> Array:
    angle = _norm(aa)
    half = angle * 0.5
    if _is_torch(aa):
        small = angle < 1e-8
        # sin(x/2)/x -> 1/2 as x -> 0; the series keeps the gradient finite.
        k = torch.where(small, 0.5 - angle**2 / 48, torch.sin(half) / torch.where(small, torch.ones_like(angle), angle))
        return torch.cat([torch.cos(half), aa * k], dim=-1)
    small = angle < 1e-8
    k = np.where(small, 0.5 - angle**2 / 48, np.sin(half) / np.where(small, 1.0, angle))
    return np.concatenate([np.cos(half), aa * k], axis=-1)


def quat_to_axis_angle(q: Array) -> Array:
    q = quat_normalize(q)
    q = _where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = _norm(v)
    angle = 2 * _atan2(s, q[..., :1])
    small = s < 1e-8
    if _is_torch(q):
        k = torch.where(small, 2.0 + angle * 0, angle / torch.where(small, torch.ones_like(s), s))
    else:
        k = np.where(small, 2.0, angle / np.where(small, 1.0, s))
    return v * k


def axis_angle_to_matrix(aa: Array) -> Array:
    return quat_to_matrix(axis_angle_to_quat(aa))


def matrix_to_axis_angle(R: Array) -> Array:
    return quat_to_axis_angle(matrix_to_quat(R))


# --- 6D --------------------------------------------------------------------


def matrix_to_r6d(R: Array) -> Array:
    """(..., 3, 3) -> (..., 6): first two columns."""
    if _is_torch(R):
        return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def r6d_to_matrix(r6d: Array) -> Array:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt (Zhou et al. 2019, eq. in sec. 4)."""
    a1, a2 = r6d[..., :3], r6d[..., 3:6]
    b1 = a1 / _clip(_norm(a1), _EPS, np.inf)
    dot = (b1 * a2).sum(-1, keepdim=True) if _is_torch(b1) else (b1 * a2).sum(-1, keepdims=True)
    b2 = a2 - dot * b1
    b2 = b2 / _clip(_norm(b2), _EPS, np.inf)
    b3 = torch.cross(b1, b2, dim=-1) if _is_torch(b1) else np.cross(b1, b2)
    return _stack([b1, b2, b3], -1, b1)


def identity_r6d(batch_shape: tuple = (), dtype=np.float32) -> np.ndarray:
    return np.broadcast_to(np.array([1, 0, 0, 0, 1, 0], dtype=dtype), (*batch_shape, 6)).copy()


# --- Euler -----------------------------------------------------------------


def _axis_matrix(axis: str, angle: Array) -> Array:
    c = torch.cos(angle) if _is_torch(angle) else np.cos(angle)
    s = torch.sin(angle) if _is_torch(angle) else np.sin(angle)
    one = torch.ones_like(angle) if _is_torch(angle) else np.ones_like(angle)
    zero = torch.zeros_like(angle) if _is_torch(angle) else np.zeros_like(angle)
    if axis == "X":
        rows = [one, zero, zero, zero, c, -s, zero, s, c]
    elif axis == "Y":
        rows = [c, zero, s, zero, one, zero, -s, zero, c]
    else:
        rows = [c, -s, zero, s, c, zero, zero, zero, one]
    flat = _stack(rows, -1, angle)
    return flat.reshape(*flat.shape[:-1], 3, 3)


def _euler_to_matrix_np(angles: np.ndarray, order: str) -> np.ndarray:
    """numpy :func:`euler_to_matrix`: the three axis matrices filled in one array (a
    streamed frame decodes ~20 joints; nine stacked rows per axis cost more than the
    rotation itself)."""
    c, s = np.cos(angles), np.sin(angles)
    M = np.zeros(angles.shape[:-1] + (3, 3, 3), dtype=np.result_type(angles, np.float32))
    for k, axis in enumerate(order):
        i = _AXIS_INDEX[axis]
        j, l = (i + 1) % 3, (i + 2) % 3
        M[..., k, i, i] = 1.0
        M[..., k, j, j] = M[..., k, l, l] = c[..., k]
        M[..., k, j, l] = -s[..., k]
        M[..., k, l, j] = s[..., k]
    return M[..., 0, :, :] @ M[..., 1, :, :] @ M[..., 2, :, :]


def _check_order(order: str) -> str:
    order = order.upper()
    if len(order) != 3 or set(order) != {"X", "Y", "Z"}:
        raise ValueError(f"Euler order must be a permutation of 'XYZ', got {order!r}")
    return order


def euler_to_matrix(angles: Array, order: str) -> Array:
    """(..., 3) radians, intrinsic ``order`` (BVH channel order) -> (..., 3, 3)."""
    order = _check_order(order)
    if not _is_torch(angles):
        return _euler_to_matrix_np(np.asarray(angles), order)
    R = _axis_matrix(order[0], angles[..., 0])
    R = R @ _axis_matrix(order[1], angles[..., 1])
    return R @ _axis_matrix(order[2], angles[..., 2])


def matrix_to_euler(R: Array, order: str) -> Array:
    """(..., 3, 3) -> (..., 3) radians such that ``euler_to_matrix(result, order) == R``.

    For ``R = R_i(a) R_j(b) R_k(c)`` with axis indices (i, j, k) and parity
    sign s (+1 for a cyclic order such as XYZ): ``R[i,k] = s sin(b)`` (b from
    atan2 with ``cos(b) = |(R[i,i], R[i,j])|``),
    ``a = atan2(-s R[j,k], R[k,k])``, ``c = atan2(-s R[i,j], R[i,i])``.
    At gimbal lock (cos b below 1e-8) ``c`` is set to 0 and ``a`` absorbs the rest.
    """
    order = _check_order(order)
    i, j, k = (_AXIS_INDEX[a] for a in order)
    s = 1.0 if (i, j, k) in {(0, 1, 2), (1, 2, 0), (2, 0, 1)} else -1.0
    sin_b = _clip(s * R[..., i, k], -1.0, 1.0)
    # b from atan2 of its sine and cosine (|cos b| = the norm of R[i,i], R[i,j]), not
    # from asin: asin loses half the digits near b = +-90 deg (a round-trip error of
    # 7e-6 at |cos b| = 7e-6), atan2 keeps them.
    cos_b = (R[..., i, i] ** 2 + R[..., i, j] ** 2) ** 0.5
    b = _atan2(sin_b, cos_b)
    a = _atan2(-s * R[..., j, k], R[..., k, k])
    c = _atan2(-s * R[..., i, j], R[..., i, i])
    # Gimbal lock: R[j,k], R[k,k], R[i,j], R[i,i] all vanish; recover a from the
    # remaining block with c = 0.
    # (Told by cos b: a and c keep ~1e-16 / cos b of precision, so below 1e-8 the
    # lock's formula is the better one; |sin b| near 1 cannot tell 1e-8 from 4e-5.)
    lock = cos_b < 1e-8
    a_lock = _atan2(s * R[..., k, j], R[..., j, j])
    a = _where(lock, a_lock, a)
    c = _where(lock, c * 0, c)
    return _stack([a, b, c], -1, R)


def euler_to_quat(angles: Array, order: str) -> Array:
    return matrix_to_quat(euler_to_matrix(angles, order))


def quat_to_euler(q: Array, order: str) -> Array:
    return matrix_to_euler(quat_to_matrix(q), order)


# --- small helpers used by kinematics and features -------------------------


def twist_deg(R: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (...,) signed angle (deg) of each rotation's twist about the
    unit ``axis`` (swing-twist decomposition: R = swing @ twist)."""
    q = matrix_to_quat(np.asarray(R, dtype=np.float64))  # wxyz, w >= 0
    return np.degrees(2.0 * np.arctan2(q[..., 1:] @ np.asarray(axis, dtype=np.float64), q[..., 0]))


def swing_deg(R: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (...,) angle (deg) by which each rotation moves the unit ``axis``."""
    a = np.asarray(axis, dtype=np.float64)
    return np.degrees(np.arccos(np.clip((np.asarray(R, dtype=np.float64) @ a) @ a, -1.0, 1.0)))


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """np.cross for (..., 3), without its per-call axis handling (a hot path)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation matrix taking direction ``a`` onto direction ``b`` (numpy, (...,3)).

    Closed form, no trigonometry: with unit a, b, v = a x b and c = a . b,
    R = c I + [v]x + v v^T / (1 + c); opposite directions (c = -1) turn 180 degrees
    about an axis perpendicular to a."""
    a = a / np.maximum(np.sqrt((a * a).sum(-1, keepdims=True)), _EPS)
    b = b / np.maximum(np.sqrt((b * b).sum(-1, keepdims=True)), _EPS)
    v = _cross(a, b)
    c = (a * b).sum(-1)
    opposite = c < -1.0 + 1e-9
    R = v[..., :, None] * v[..., None, :] / np.maximum(1.0 + c, 1e-12)[..., None, None]
    R[..., 0, 0] += c
    R[..., 1, 1] += c
    R[..., 2, 2] += c
    R[..., 0, 1] -= v[..., 2]
    R[..., 0, 2] += v[..., 1]
    R[..., 1, 0] += v[..., 2]
    R[..., 1, 2] -= v[..., 0]
    R[..., 2, 0] -= v[..., 1]
    R[..., 2, 1] += v[..., 0]
    if np.any(opposite):
        n = _cross(a, np.where(np.abs(a[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]))
        n = n / np.maximum(np.sqrt((n * n).sum(-1, keepdims=True)), _EPS)
        half_turn = 2.0 * n[..., :, None] * n[..., None, :] - np.eye(3)
        R = np.where(opposite[..., None, None], half_turn, R)
    return R


def frame_from_two_vectors(primary: np.ndarray, secondary: np.ndarray, primary_axis: int, secondary_axis: int) -> np.ndarray:
    """Rotation whose column ``primary_axis`` points along ``primary`` and whose
    column ``secondary_axis`` lies in the plane of ``primary`` and ``secondary``."""
    p = primary / np.maximum(np.linalg.norm(primary, axis=-1, keepdims=True), _EPS)
    sec = secondary - (secondary * p).sum(-1, keepdims=True) * p
    sec = sec / np.maximum(np.linalg.norm(sec, axis=-1, keepdims=True), _EPS)
    third = 3 - primary_axis - secondary_axis
    cols: list = [None, None, None]
    cols[primary_axis] = p
    cols[secondary_axis] = sec
    # Right-handed: e_third = e_a x e_b for (a, b, third) cyclic.
    if (primary_axis, secondary_axis, third) in {(0, 1, 2), (1, 2, 0), (2, 0, 1)}:
        cols[third] = np.cross(p, sec)
    else:
        cols[third] = np.cross(sec, p)
    return np.stack(cols, axis=-1)
