"""Self-supervised hand attributes (paper 3.6, "Attribute-Driven Control").

Each attribute maps hand states to a scalar per hand, computed from the motion
itself, so every clip is labelled without annotation. The same functions label
the adapter's training windows and MEASURE controllability of generated hands.

- fist tightness: the paper's a = mean over frames and fingers of
  d_{n,f} = ||y_tip(f) - y_base(f)||, the fingertip-to-proximal-joint distance
  through FK. To compare fingers of different lengths and hands of different
  sizes, each d is divided by that finger's straight (rest-pose) length, and
  the raw tightness is 1 - that ratio (0: straight fingers, larger: curled).
- finger spread: the mean angle (degrees) between the proximal segments of
  adjacent fingers (index-middle, middle-ring, ring-pinky).

Raw values are mapped to [0, 1] by an :class:`AttributeCalibration`, linear
between the 1st and 99th percentiles of the training windows, so ``fist=0.8``
means four fifths of the way from the data's most open hands to its tightest
fists; the K levels are K equal-width bins of that value.

Hand states are (..., 32, 6) or (..., 192) r6d (``skeleton.HAND_JOINTS`` order).
Finger geometry does not depend on where the wrist is, so FK runs from a wrist
at the origin and needs no body.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from handprior_runtime.core import skeleton as sk
from handprior_runtime.model.losses import hand_joint_positions

ATTRIBUTES = ("fist", "spread")
SIDES = sk.SIDES  # ("left", "right")
DEFAULT_LEVELS = 5
PERCENTILE_LOW, PERCENTILE_HIGH = 1.0, 99.0  # the calibration's 0 and 1 (robust to outliers)

# Positions within the 21 per-hand FK joints (losses.hand_joint_positions order:
# wrist, thumb1..3, index1..3, middle1..3, ring1..3, pinky1..3, 5 tips).
_BASE = np.array([1 + 3 * f for f in range(5)])  # proximal joint of each finger
_SECOND = _BASE + 1  # the joint after it: the proximal segment is _BASE -> _SECOND
_TIP = np.arange(16, 21)


def _finger_lengths() -> np.ndarray:
    """(5,) straight length (cm) of each finger from its proximal joint to its tip."""
    off = sk.TEMPLATE.offsets
    out = []
    for finger in sk.FINGERS:
        segs = [off[sk.TEMPLATE.index(sk.finger_joint_name("left", finger, s))] for s in (2, 3, 4)]
        out.append(np.linalg.norm(np.sum(segs, axis=0)))
    return np.asarray(out)


_STRAIGHT = _finger_lengths()


def _as_tensor(hands) -> tuple[torch.Tensor, bool]:
    was_numpy = not isinstance(hands, torch.Tensor)
    x = torch.from_numpy(np.array(hands, dtype=np.float32)) if was_numpy else hands  # a copy: memmaps are read-only
    if x.shape[-1] != 6:
        x = x.reshape(*x.shape[:-1], len(sk.HAND_JOINTS), 6)
    return x.float(), was_numpy


def hand_positions(hands) -> torch.Tensor:
    """(..., 32, 6) hand states -> (..., 2, 21, 3) joint positions (cm), wrists at the origin."""
    x, _ = _as_tensor(hands)
    return hand_joint_positions(x, torch.zeros(*x.shape[:-2], 2, 3, dtype=x.dtype, device=x.device))


def fingertip_distances(hands) -> torch.Tensor:
    """(..., 32, 6) -> (..., 2, 5) d_{n,f}: fingertip to proximal joint (cm), per hand and finger."""
    pos = hand_positions(hands)
    tip, base = pos[..., _TIP, :], pos[..., _BASE, :]
    return (tip - base).norm(dim=-1)


def fist_raw(hands) -> torch.Tensor:
    """(..., 32, 6) -> (..., 2) per-frame raw fist tightness: 1 - mean_f d_f / straight_f."""
    d = fingertip_distances(hands)
    ratio = d / torch.as_tensor(_STRAIGHT, dtype=d.dtype, device=d.device)
    return 1.0 - ratio.mean(-1)


def spread_raw(hands) -> torch.Tensor:
    """(..., 32, 6) -> (..., 2) per-frame mean angle (deg) between adjacent fingers' proximal segments."""
    pos = hand_positions(hands)
    seg = pos[..., _SECOND[1:], :] - pos[..., _BASE[1:], :]  # index..pinky (..., 2, 4, 3)
    seg = seg / seg.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    cos = (seg[..., :-1, :] * seg[..., 1:, :]).sum(-1).clamp(-1.0, 1.0)
    return torch.rad2deg(torch.arccos(cos)).mean(-1)


_RAW = {"fist": fist_raw, "spread": spread_raw}


def raw_attribute(name: str, hands) -> torch.Tensor:
    """(..., 32, 6) -> (..., 2) per-frame raw value of attribute ``name`` per hand (left, right)."""
    if name not in _RAW:
        raise KeyError(f"unknown attribute {name!r}; known: {', '.join(ATTRIBUTES)}")
    return _RAW[name](hands)


def window_attribute(name: str, hands) -> torch.Tensor:
    """(..., T, 32, 6) window(s) -> (..., 2): the raw attribute averaged over the window's frames (paper)."""
    return raw_attribute(name, hands).mean(-2)


@dataclass(frozen=True)
class AttributeCalibration:
    """Raw value -> [0, 1], linear between the training windows' 1st and 99th percentiles.

    Linear in the raw value (not its CDF), so equal steps of the level are equal
    steps of the geometry: 0 the most open hands of the data, 1 its tightest fists,
    0.8 four fifths of the way (most windows hold open or relaxed hands, so a CDF
    would crowd the open poses, indistinguishable in shape, into most of [0, 1]).
    """

    name: str
    low: float  # raw value mapped to 0
    high: float  # raw value mapped to 1

    def __post_init__(self) -> None:
        if self.name not in ATTRIBUTES:
            raise ValueError(f"unknown attribute {self.name!r}; known: {', '.join(ATTRIBUTES)}")
        if not (math.isfinite(self.low) and math.isfinite(self.high) and self.high > self.low):
            raise ValueError(f"calibration of {self.name!r}: need finite low < high, got {self.low}, {self.high}")

    @classmethod
    def fit(cls, name: str, raw_values) -> "AttributeCalibration":
        v = np.asarray(raw_values, dtype=np.float64).reshape(-1)
        v = v[np.isfinite(v)]
        if v.size < 2:
            raise ValueError(f"calibration of {name!r} needs at least 2 finite values, got {v.size}")
        lo, hi = np.percentile(v, [PERCENTILE_LOW, PERCENTILE_HIGH])
        if hi <= lo:
            raise ValueError(f"calibration of {name!r}: the values do not vary ({lo})")
        return cls(name, float(lo), float(hi))

    def __call__(self, raw):
        """Calibrated value in [0, 1] (numpy in, numpy out; torch in, torch out)."""
        if isinstance(raw, torch.Tensor):
            return ((raw - self.low) / (self.high - self.low)).clamp(0.0, 1.0)
        return np.clip((np.asarray(raw, dtype=np.float64) - self.low) / (self.high - self.low), 0.0, 1.0)

    def to_dict(self) -> dict:
        return {"name": self.name, "low": self.low, "high": self.high}

    @classmethod
    def from_dict(cls, d: dict) -> "AttributeCalibration":
        return cls(str(d["name"]), float(d["low"]), float(d["high"]))


def level_of(value, levels: int):
    """Calibrated value(s) in [0, 1] -> level index in [0, levels) (equal-width bins)."""
    if isinstance(value, torch.Tensor):
        return (value * levels).floor().clamp(0, levels - 1).long()
    return np.clip(np.floor(np.asarray(value) * levels), 0, levels - 1).astype(np.int64)


def level_centre(level, levels: int):
    """Level index -> the calibrated value at its bin's centre."""
    return (level + 0.5) / levels


def soft_level_encoding(value, levels: int) -> np.ndarray:
    """Calibrated value(s) (...,) in [0, 1] -> (..., levels): the one-hot of the paper at
    level centres, linearly interpolated between the two nearest centres elsewhere
    (so a request like fist=0.8 lies between the trained levels)."""
    v = np.clip(np.asarray(value, dtype=np.float64), 0.0, 1.0)
    pos = np.clip(v * levels - 0.5, 0.0, levels - 1)
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, levels - 1)
    w = pos - lo
    out = np.zeros(v.shape + (levels,), dtype=np.float32)
    np.put_along_axis(out, lo[..., None], (1.0 - w)[..., None], axis=-1)
    np.put_along_axis(out, hi[..., None], np.take_along_axis(out, hi[..., None], -1) + w[..., None], axis=-1)
    return out
