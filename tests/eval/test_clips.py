"""Test clips rebuilt from stored body features (eval/clips.py)."""

from __future__ import annotations

import numpy as np
import pytest

from handprior_runtime.core.features import apply_hands, body_features, hand_state
from handprior_runtime.core.skeleton import TEMPLATE
from handprior_runtime.eval import baselines as BL
from handprior_runtime.eval.clips import motion_from_features, select_clips

from ..rigs import smooth_template_motion


pytestmark = pytest.mark.usefixtures("one_thread")


def test_motion_from_features_reproduces_the_features():
    m = smooth_template_motion(80, seed=4)  # walks and turns
    body = body_features(m)
    rebuilt, face, origin = motion_from_features(body)
    np.testing.assert_allclose(body_features(rebuilt), body, atol=2e-3)
    assert rebuilt.skeleton.names == TEMPLATE.names and face.shape == (80, 3, 3) and origin.shape == (80, 3)
    # The GT hand state applies to the rebuilt body unchanged (it is facing-frame relative).
    hands = hand_state(m)
    np.testing.assert_allclose(hand_state(apply_hands(rebuilt, hands)), hands, atol=1e-4)


def test_motion_from_features_on_built_data(built_data):
    for c in BL.load_clips(built_data)[:2]:
        rebuilt, _, _ = motion_from_features(np.asarray(c.body))
        np.testing.assert_allclose(body_features(rebuilt), c.body, atol=2e-3)


def test_select_clips_spreads_and_cuts(template_clips):
    d, _ = template_clips
    clips = BL.load_clips(d)
    sel = select_clips(clips, 2, 50)
    assert [c.name for c in sel] == ["clip00", "clip03"] and all(c.num_frames == 50 for c in sel)
