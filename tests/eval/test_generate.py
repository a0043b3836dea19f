"""The evaluation's generation path: engine sessions over the clips (eval/generate.py)."""

from __future__ import annotations

import numpy as np
import torch

import pytest

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.features import apply_hands, normalize_body
from handprior_runtime.core.retarget import to_source
from handprior_runtime.core.skeleton import HAND_JOINTS
from handprior_runtime.data.anatomy import clamp_finger_state, limit_violation
from handprior_runtime.engine import samplers
from handprior_runtime.engine.core import _window_seed
from handprior_runtime.engine.options import SessionOptions
from handprior_runtime.engine.session import build_rig
from handprior_runtime.eval import metrics as M
from handprior_runtime.eval.generate import generate, rig_input, rig_quats_to_hands, template_rig_spec
from handprior_runtime.model.network import Condition


pytestmark = pytest.mark.usefixtures("one_thread")


def test_rig_round_trip_of_hand_quaternions(template_clips):
    _, clips = template_clips
    c = clips[0]
    rig = build_rig(template_rig_spec())
    inp = rig_input(c.motion, rig)
    full = apply_hands(c.motion, c.hands)
    with_hands = to_source(full, inp.on_rig, rig.retargeter, list(HAND_JOINTS))
    quats = rot.matrix_to_quat(with_hands.rotations[:, rig.hand_indices])
    np.testing.assert_allclose(rig_quats_to_hands(quats, rig, inp.on_rig), c.hands, atol=1e-4)


def test_generation_is_the_model_through_engine_sessions(engine, template_clips):
    """What the evaluator scores is exactly the prior's sample for the window
    (first window: cold start, commit 45), reached through sessions, its
    fingers projected into their ranges."""
    _, clips = template_clips
    opts = SessionOptions(commit=45, steps=4, guidance=1.5)
    preds, wall = generate(engine, clips, [3, 4], opts)
    assert wall > 0 and len(preds) == 2 and [p.shape for p in preds[0]] == [(c.num_frames, 32, 6) for c in clips]
    c, p = clips[0], preds[0][0]
    loaded = engine.loaded
    model = loaded.model
    # (features.normalize_body: what sessions apply, with the checkpoint's stats)
    body = torch.from_numpy(normalize_body(c.body[:45], loaded.stats)).float()[None]
    with torch.no_grad():
        cond = model.encode_condition(body, torch.zeros(1, 10, 192), keep_history=torch.tensor([False]))
        both = Condition.cat([cond, model.null_condition(1)])
        gen = torch.Generator().manual_seed(_window_seed(3, 0))
        x = torch.randn((1, 45, 192), generator=gen)
        x0 = samplers.sample(samplers.guided(lambda xt, t: model.denoise(xt, t, both), 1.5), x,
                             SessionOptions(sampler="ddim", steps=4, guidance=1.5), generator=gen)
    direct = clamp_finger_state(M.orthonormalize(x0[0].reshape(45, 32, 6).numpy()))  # as sessions emit it
    assert M.root_error(direct, p[:45], c.body[:45]) < 0.05
    np.testing.assert_allclose(direct, p[:45], atol=1e-3)
    assert np.abs(preds[1][0] - p).max() > 1e-3  # another seed, another sample


def test_generation_with_short_commit_covers_every_frame(engine, template_clips):
    _, clips = template_clips
    preds, _ = generate(engine, clips, [0], SessionOptions(commit=5, steps=2))
    assert all(p.shape == (c.num_frames, 32, 6) and np.isfinite(p).all() for p, c in zip(preds[0], clips))
    assert not engine.sessions  # all closed


def test_generated_fingers_stay_inside_their_joint_ranges(engine, template_clips):
    """The tiny model's random weights bend fingers anywhere; what a session emits
    (and feeds back as history) is projected onto the joint limits."""
    _, clips = template_clips
    hands, _ = generate(engine, clips, [0, 1], SessionOptions())
    for per_clip in hands:
        for h, clip in zip(per_clip, clips):
            R = M.local_hand_rotations(h, clip.body)
            for side, fingers in zip(("left", "right"), (slice(1, 16), slice(17, 32))):
                assert limit_violation(side, R[:, fingers]).max() < 0.05  # float32 state, rig round trip
