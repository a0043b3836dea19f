"""benchmarks/twist_split.py: where a rig keeps the forearm's twist."""

from __future__ import annotations

import numpy as np

from handprior_runtime.core.bvh import format_bvh
from handprior_runtime.eval.metrics import forearm_twist
from tests.benchmark_modules import load
from tests.rigs import RIG_VARIANTS, smooth_template_motion, write_on_variant


def test_a_twist_bone_rig_reads_the_forearms_twist_and_the_hands(tmp_path):
    """Half of each forearm's twist in a twist bone, at 60 FPS: the forearm's
    twist and the hand's own read as the template clip's."""
    motion = smooth_template_motion(90, seed=4, amplitude=0.6)
    path = tmp_path / "twist_bones.bvh"
    path.write_text(format_bvh(write_on_variant(motion, RIG_VARIANTS[4]), precision=8))
    read = load("twist_split").twists(path, None)
    for side, (forearm, hand) in read.items():
        elbow, wrist = (motion.rotations[:, motion.skeleton.index(f"{side}_{j}")] for j in ("elbow", "wrist"))
        assert np.abs(forearm_twist(elbow)).mean() > 5.0  # a turning forearm, so the comparison means something
        np.testing.assert_allclose(forearm[:-1], forearm_twist(elbow)[:-1], atol=0.5)
        np.testing.assert_allclose(hand[:-1], forearm_twist(wrist)[:-1], atol=0.5)
