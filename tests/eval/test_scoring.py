"""Scoring one method's hands against the ground truth (eval/scoring.py)."""

from __future__ import annotations

import numpy as np
import pytest

from handprior_runtime.core.features import apply_hands
from handprior_runtime.eval import baselines as BL
from handprior_runtime.eval.scoring import score, score_ground_truth, world_hand_positions
from handprior_runtime.eval.wild import world_from_motion


pytestmark = pytest.mark.usefixtures("one_thread")


def test_world_hand_positions_match_forward_kinematics(template_clips):
    _, clips = template_clips
    c = clips[0]
    m = apply_hands(c.motion, c.hands)
    np.testing.assert_allclose(world_hand_positions(c.hands, c), world_from_motion(m), atol=1e-3)


def test_score_of_the_ground_truth_is_perfect(template_clips):
    d, clips = template_clips
    from handprior_runtime.eval.motion_embedding import MotionAE, clip_windows, embed_windows

    ae = MotionAE().eval()
    gt_emb = embed_windows(ae, np.concatenate([clip_windows(c.hands) for c in clips]))
    gt = [c.hands for c in clips]
    res = score([gt, gt], clips, ae, gt_emb)
    assert res["mpjpe_cm"] == pytest.approx(0.0, abs=1e-4) and res["root_err_deg"] == pytest.approx(0.0, abs=1e-2)
    assert res["fid"] == pytest.approx(0.0, abs=1e-6) and res["diversity"] == 0.0
    ref = score_ground_truth(clips, ae, gt_emb, np.concatenate([clip_windows(c.hands) for c in clips]))
    assert res["jerk"] == pytest.approx(ref["jerk"]) and ref["fid"] == pytest.approx(0.0, abs=1e-6)
    rest = [BL.RestPose().predict(c.body) for c in clips]
    worse = score([rest], clips, ae, gt_emb)
    assert worse["mpjpe_cm"] > 1.0 and worse["root_err_deg"] > 5.0 and worse["fid"] > 0.0


def test_score_flags_non_finite_output(template_clips):
    _, clips = template_clips
    from handprior_runtime.eval.motion_embedding import MotionAE

    bad = [c.hands.copy() for c in clips]
    bad[0][3, 2, 1] = np.nan
    res = score([bad], clips, MotionAE().eval(), np.zeros((4, 64)))
    assert res["finite"] is False and np.isnan(res["mpjpe_cm"])
