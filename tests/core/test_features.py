"""Body/hand state, the wrist equation, mirroring."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.features import (
    apply_hands,
    body_features,
    body_stats,
    hand_state,
    hands_to_local,
    mirror_motion,
    normalize_body,
)
from handprior_runtime.core.kinematics import Motion
from handprior_runtime.core.skeleton import BODY_JOINTS, HAND_JOINTS, TEMPLATE

from ..rigs import smooth_template_motion


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 10_000))
def test_mirroring_twice_is_the_identity(seed):
    m = smooth_template_motion(20, seed=seed)
    mm = mirror_motion(mirror_motion(m))
    np.testing.assert_allclose(mm.rotations, m.rotations, atol=1e-12)
    np.testing.assert_allclose(mm.positions, m.positions, atol=1e-12)


def test_mirror_reflects_world_positions_and_swaps_sides():
    m = smooth_template_motion(15, seed=2)
    _, p = m.fk()
    _, pm = mirror_motion(m).fk()
    li, ri = TEMPLATE.index("left_index3"), TEMPLATE.index("right_index3")
    np.testing.assert_allclose(pm[:, li], p[:, ri] * [-1, 1, 1], atol=1e-9)


def test_hand_state_and_wrist_equation_invert_each_other():
    m = smooth_template_motion(30, seed=4)
    x = hand_state(m)
    assert x.shape == (30, 32, 6)
    local = hands_to_local(x, m)
    np.testing.assert_allclose(local, m.rotations[:, TEMPLATE.indices(HAND_JOINTS)], atol=1e-5)
    np.testing.assert_allclose(apply_hands(m, x).rotations, m.rotations, atol=1e-5)


def test_features_do_not_depend_on_where_the_character_faces():
    m = smooth_template_motion(25, seed=5)
    turned = Motion(m.skeleton, m.rotations.copy(), m.positions.copy(), m.fps)
    yaw = rot.euler_to_matrix(np.array([0.0, 1.2, 0.0]), "XYZ")
    turned.rotations[:, 0] = yaw @ m.rotations[:, 0]
    turned.positions[:, 0] = m.positions[:, 0] @ yaw.T + [100.0, 0.0, -50.0]
    np.testing.assert_allclose(body_features(turned), body_features(m), atol=1e-3)
    np.testing.assert_allclose(hand_state(turned), hand_state(m), atol=1e-5)


def test_body_state_layout_and_stats():
    m = smooth_template_motion(40, seed=6)
    b = body_features(m)
    assert b.shape == (40, len(BODY_JOINTS), 12)
    wrist = BODY_JOINTS.index("left_wrist")
    np.testing.assert_allclose(b[:, wrist, 6:], np.tile([1, 0, 0, 0, 1, 0], (40, 1)))  # target, not input
    s = body_stats(b)
    z = normalize_body(b, s)
    assert np.abs(z[..., :6].mean(axis=0)).max() < 1e-3
    np.testing.assert_array_equal(z[..., 6:], b[..., 6:])  # rotations stay raw
