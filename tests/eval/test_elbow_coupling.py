"""benchmarks/elbow_coupling.py: the elbow's bend from joint positions (eval/hand_stats.py), a hand's
flexion from its state, and the slopes that compare them."""

from __future__ import annotations

import numpy as np
import pytest

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.skeleton import BODY_JOINTS

from ..benchmark_modules import load


@pytest.fixture(scope="module")
def ec():
    return load("elbow_coupling")


def test_the_elbow_bend_is_the_angle_between_upper_arm_and_forearm():
    from handprior_runtime.eval.hand_stats import elbow_bend_deg

    pos = np.zeros((3, 22, 3))
    s, e, w = (BODY_JOINTS.index(f"left_{n}") for n in ("shoulder", "elbow", "wrist"))
    pos[:, s], pos[:, e] = [0, 0, 0], [30, 0, 0]
    pos[0, w], pos[1, w], pos[2, w] = [55, 0, 0], [30, 25, 0], [30 - 25 / 2**0.5, 25 / 2**0.5, 0]
    np.testing.assert_allclose(elbow_bend_deg(pos, "left"), [0.0, 90.0, 135.0], atol=1e-6)
    # Any leading axes, as the benchmark's (windows, frames).
    np.testing.assert_allclose(elbow_bend_deg(pos[None], "left"), [[0.0, 90.0, 135.0]], atol=1e-6)


def test_a_hand_flexion_counts_its_own_fingers_only(ec):
    hands = np.tile(rot.matrix_to_r6d(np.eye(3))[None, None, None], (1, 2, 32, 1))
    bent = rot.matrix_to_r6d(rot.axis_angle_to_matrix(np.array([np.radians(10.0), 0.0, 0.0])))
    hands[0, 1, ec.FINGERS["right"]] = bent
    hands[0, :, 0] = bent  # the left wrist is not a finger
    np.testing.assert_allclose(ec.flexion(hands, "left"), [[0.0, 0.0]], atol=1e-6)
    np.testing.assert_allclose(ec.flexion(hands, "right"), [[0.0, 150.0]], atol=1e-4)


def test_the_slopes_between_and_within_windows_are_measured_apart(ec):
    rng = np.random.default_rng(0)
    level = rng.uniform(20, 120, size=(200, 1))
    sway = rng.normal(0, 10, size=(200, 45))
    bend = level + sway
    flex = 3.0 * level + 0.5 * sway  # 3 deg per deg across windows, 0.5 within one
    c = ec.coupling(bend, flex)
    assert c["between_slope"] == pytest.approx(3.0, abs=0.15)
    assert c["within_slope"] == pytest.approx(0.5, abs=1e-6)
    assert c["within_corr"] == pytest.approx(1.0, abs=1e-6)
