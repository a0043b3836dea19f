"""The representation's fixed numbers, each written once (paper sections 3.1-3.4).

Torch-free (numpy only, through the skeleton), so data code, the service and the
Python client can read them without loading the network module. The model's
``PriorConfig`` takes its defaults from here; a trained checkpoint stores its own
copy in its config.
"""

from __future__ import annotations

from handprior_runtime.core.skeleton import HAND_JOINTS, NUM_BODY_JOINTS

# --- time -------------------------------------------------------------------------

# The prior runs at 30 FPS (paper sec. 4): every clip and every stream is resampled
# to it on the way in, and the hands back to the input's own rate on the way out.
MODEL_FPS = 30.0

# P: hand history frames, the last P generated (or ground-truth) hand frames that
# condition a window (paper sec. 3.2); 1/3 s at MODEL_FPS.
HISTORY_FRAMES = 10

# L: window frames, the frames predicted per window and the body frames the window
# sees (paper sec. 3.2); 1.5 s at MODEL_FPS.
WINDOW_FRAMES = 45

# The paper's letters for the two, as the network and data code write them.
P = HISTORY_FRAMES
L = WINDOW_FRAMES

# The diffusion schedule the prior is trained with: 50 cosine steps (paper sec. 3.4).
# Samplers respace it to fewer steps; they can never take more than this.
DIFFUSION_STEPS = 50

# --- sizes ------------------------------------------------------------------------

ROT6D = 6  # a rotation as the first two columns of its matrix (Zhou et al.), the model's rotation format

# Body state per frame and body joint (22 joints, skeleton.BODY_JOINTS):
# position (3) + velocity (3) in the facing frame, local rotation (6D).
BODY_FEAT_DIM = 3 + 3 + ROT6D  # 12

# Hand state per frame: the 32 hand joints (2 wrists + 30 finger joints,
# skeleton.HAND_JOINTS), one 6D rotation each, flattened.
HAND_STATE_JOINTS = len(HAND_JOINTS)  # 32
HAND_DIM = HAND_STATE_JOINTS * ROT6D  # 192

__all__ = [
    "MODEL_FPS", "HISTORY_FRAMES", "WINDOW_FRAMES", "P", "L", "DIFFUSION_STEPS", "ROT6D", "BODY_FEAT_DIM",
    "HAND_STATE_JOINTS", "HAND_DIM", "NUM_BODY_JOINTS",
]
