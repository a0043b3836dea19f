"""The checks of incoming body frames: one function, one wording, for the
websocket server (which refuses a bad message before queueing it) and the
session (which guards every other caller). A refused message is refused whole:
nothing of it is accepted.
"""

from __future__ import annotations

import numpy as np

from handprior_runtime.engine.errors import SessionError

FORMS = ("quaternions", "channels")


def check_frames(form: str, arrays: tuple[np.ndarray, ...], num_joints: int, num_channels: int,
                 first_index: int = 0) -> int:
    """Raise ``SessionError`` for the first fault of one message's frames; return
    its frame count. ``form`` 'quaternions': ``arrays`` = (root (T, 3), rotations
    (T, J, 4) w, x, y, z in the rig's joint order); 'channels': (values (T, C),) in
    the rig's BVH channel order. ``first_index`` is the stream index of the
    message's first frame, named in the messages."""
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
    for a in arrays:
        finite = np.isfinite(a)
        if not finite.all():
            bad = int(np.argwhere(~finite)[0][0])
            raise SessionError("non_finite", f"non-finite value (NaN or inf) in frame {bad} of the message (frame "
                                             f"{first_index + bad} of the stream); nothing was accepted")
    if form == "quaternions":
        short = np.linalg.norm(arrays[1], axis=-1) < 1e-6
        if short.any():
            t, j = (int(v) for v in np.argwhere(short)[0])
            raise SessionError("bad_frame", f"the rotation quaternion of joint {j} in frame {t} of the message has "
                                            "zero length; nothing was accepted")
    return int(arrays[0].shape[0])


def check_order(expected: int, first: int | None) -> None:
    """A message that names its first frame must start where the stream stands."""
    if first is not None and first != expected:
        raise SessionError("out_of_order", f"expected frame {expected} next, the message starts at {first}; "
                                           "frames must be sent in order, once each (nothing was accepted)")
