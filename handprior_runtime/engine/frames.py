"""The checks of incoming body frames: one function, one wording, for the
websocket server (which refuses a bad message before queueing it) and the
session (which guards every other caller). A refused message is refused whole:
nothing of it is accepted.

Beyond shape and finiteness, values must lie in a generous physical range
(:class:`FrameBounds`, built from the rig): finite but absurd numbers (a root at
1e39, an angle of 1e30 degrees) would otherwise reach the model and come back as
NaN hands.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from handprior_runtime.engine.errors import SessionError

FORMS = ("quaternions", "channels")

# Physical ranges, generous: far beyond any motion capture, far below what breaks
# the arithmetic. Positions: 5 km from the origin (converted to rig units with the
# rig's own scale); angles: ten full turns; quaternions are normalised, so only
# their length's order of magnitude is checked.
POSITION_LIMIT_CM = 5e5
ANGLE_LIMIT_DEG = 3600.0
QUAT_LENGTH_RANGE = (1e-6, 1e3)


@dataclass(frozen=True)
class FrameBounds:
    """The largest magnitude each value of one rig's frames may have."""

    channels: np.ndarray  # (C,) per BVH channel column
    labels: tuple[str, ...]  # (C,) 'Hips Xposition', to name a column
    position: float  # root translation (rig units), quaternion form

    @classmethod
    def for_rig(cls, channel_layout: list[tuple[str, list[str]]], cm_per_unit: float) -> "FrameBounds":
        """From the rig's (joint, channels) layout and its scale (template cm per rig unit)."""
        position = POSITION_LIMIT_CM / cm_per_unit
        labels = tuple(f"{joint} {c}" for joint, chans in channel_layout for c in chans)
        limits = np.array([position if c.lower().endswith("position") else ANGLE_LIMIT_DEG
                           for _, chans in channel_layout for c in chans], dtype=np.float64)
        return cls(limits, labels, float(position))

    def describe(self, column: int) -> str:
        unit = "degrees" if self.labels[column].lower().endswith("rotation") else "rig units"
        return f"channel {column} ({self.labels[column]}) is outside +-{self.channels[column]:g} {unit}"


def frame_array(value, what: str) -> np.ndarray:
    """``value`` as a float64 array; booleans are no body values (a ``True`` would
    silently read as 1)."""
    arr = np.asarray(value)
    if arr.dtype.kind == "b":
        raise SessionError("bad_frame", f"{what}: booleans are not numbers; send numbers")
    try:
        return arr.astype(np.float64, copy=False)
    except (TypeError, ValueError):
        raise SessionError("bad_frame", f"{what}: expected numbers") from None


def check_frames(form: str, arrays: tuple[np.ndarray, ...], num_joints: int, num_channels: int,
                 first_index: int = 0, bounds: FrameBounds | None = None) -> int:
    """Raise ``SessionError`` for the first fault of one message's frames; return
    its frame count. ``form`` 'quaternions': ``arrays`` = (root (T, 3), rotations
    (T, J, 4) w, x, y, z in the rig's joint order); 'channels': (values (T, C),) in
    the rig's BVH channel order. ``first_index`` is the stream index of the
    message's first frame, named in the messages; ``bounds`` (the rig's) adds the
    range checks."""
    if form == "quaternions":
        root, rotations = arrays
        if rotations.ndim != 3 or rotations.shape[2] != 4:
            raise SessionError("bad_frame", f"rotations must have shape (frames, joints, 4) w, x, y, z, "
                                            f"got {list(rotations.shape)}")
        if rotations.shape[1] != num_joints:
            raise SessionError("wrong_joint_count", f"expected {num_joints} joint rotations per frame (the rig's "
                                                    f"joints, in 'opened.joints' order), got {rotations.shape[1]}")
        if root.shape != (rotations.shape[0], 3):
            raise SessionError("bad_frame", f"root must have shape ({rotations.shape[0]}, 3), one translation per "
                                            f"frame of rotations, got {list(root.shape)}")
    elif form == "channels":
        (values,) = arrays
        if values.ndim != 2:
            raise SessionError("bad_frame", f"channels must have shape (frames, {num_channels}), "
                                            f"got {list(values.shape)}")
        if values.shape[1] != num_channels:
            raise SessionError("wrong_joint_count", f"expected {num_channels} channel values per frame (the rig's "
                                                    f"BVH channels), got {values.shape[1]}")
    else:
        raise ValueError(f"frame form must be one of {FORMS}, got {form!r}")
    where = _where(first_index)
    for a in arrays:
        if a.dtype.kind == "b":
            raise SessionError("bad_frame", "booleans are not numbers; send numbers")
        finite = np.isfinite(a)
        if not finite.all():
            bad = int(np.argwhere(~finite)[0][0])
            raise SessionError("non_finite", f"non-finite value (NaN or inf) in {where(bad)}; nothing was accepted")
    if form == "quaternions":
        lo, hi = QUAT_LENGTH_RANGE
        # The largest component first: the length of a huge quaternion would overflow.
        big = np.abs(arrays[1]).max(axis=-1) > hi
        if big.any():
            t, j = (int(v) for v in np.argwhere(big)[0])
            raise SessionError("bad_frame", f"the rotation quaternion of joint {j} in {where(t)} has a component "
                                            f"beyond {hi:g}; quaternions must be near unit length (the server "
                                            "normalises them); nothing was accepted")
        short = np.linalg.norm(arrays[1], axis=-1) < lo
        if short.any():
            t, j = (int(v) for v in np.argwhere(short)[0])
            raise SessionError("bad_frame", f"the rotation quaternion of joint {j} in {where(t)} has zero length; "
                                            "nothing was accepted")
    if bounds is not None:
        if form == "channels":
            over = np.abs(arrays[0]) > bounds.channels
            if over.any():
                t, c = (int(v) for v in np.argwhere(over)[0])
                raise SessionError("bad_frame", f"{bounds.describe(c)} in {where(t)} (got {arrays[0][t, c]:.6g}); "
                                                "nothing was accepted")
        else:
            over = np.abs(arrays[0]) > bounds.position
            if over.any():
                t, k = (int(v) for v in np.argwhere(over)[0])
                raise SessionError("bad_frame", f"root {'xyz'[k]} in {where(t)} is {arrays[0][t, k]:.6g}, outside "
                                                f"+-{bounds.position:g} rig units (5 km for this rig); nothing was "
                                                "accepted")
    return int(arrays[0].shape[0])


def _where(first_index: int):
    return lambda t: f"frame {t} of the message (frame {first_index + t} of the stream)"


def check_order(expected: int, first: int | None) -> None:
    """A message that names its first frame must start where the stream stands."""
    if first is not None and first != expected:
        raise SessionError("out_of_order", f"expected frame {expected} next, the message starts at {first}; "
                                           "frames must be sent in order, once each (nothing was accepted)")
