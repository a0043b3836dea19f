"""In-the-wild inputs: another rig as BVH, the upper body only (eval/wild.py)."""

from __future__ import annotations

import numpy as np
import pytest

from handprior_runtime.core.bvh import parse_bvh
from handprior_runtime.core.features import body_features
from handprior_runtime.core.retarget import bvh_to_motion, build_retargeter, detect_rig, resample, to_template
from handprior_runtime.core.skeleton import BODY_JOINTS, LOWER_BODY_JOINTS, TEMPLATE
from handprior_runtime.eval.wild import to_mixamo_bvh, upper_body_only

from ..rigs import smooth_template_motion


pytestmark = pytest.mark.usefixtures("one_thread")


def test_mixamo_bvh_is_another_rig_carrying_the_same_body(template_clips):
    _, clips = template_clips
    c = clips[0]
    data = parse_bvh(to_mixamo_bvh(c.motion, fps=24.0))
    assert data.fps == pytest.approx(24.0) and detect_rig(data.names).name == "mixamo"
    assert "mixamorig:HeadTop_End" in data.names and not any("Thumb" in n for n in data.names)
    src = bvh_to_motion(data)
    back = resample(to_template(src, build_retargeter(src, detect_rig(data.names))), 30.0)
    T = min(back.num_frames, c.num_frames)
    assert T >= c.num_frames - 2
    # Through a 24 FPS resample: positions agree to a few mm.
    np.testing.assert_allclose(body_features(back)[:T, :, :3], c.body[:T, :, :3], atol=1.0)


def test_upper_body_only_holds_the_legs():
    m = smooth_template_motion(10, seed=1)
    u = upper_body_only(m)
    legs = TEMPLATE.indices(LOWER_BODY_JOINTS)
    np.testing.assert_allclose(u.rotations[:, legs], np.broadcast_to(np.eye(3), (10, len(legs), 3, 3)))
    arms = TEMPLATE.indices(BODY_JOINTS[:14])
    np.testing.assert_allclose(u.rotations[:, arms], m.rotations[:, arms])
