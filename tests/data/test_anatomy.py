"""Hand anatomy: limits on any rotation, the pose parameterisation, the pose library."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from handprior_runtime.data import anatomy as ha
from handprior_runtime.core import rotations as rot
from handprior_runtime.core.skeleton import hand_rot_joints, hand_tip_joints

SIDES = ("left", "right")
M = np.diag([-1.0, 1.0, 1.0])
NAMES = list(hand_rot_joints("left")) + list(hand_tip_joints("left"))  # hand_joint_positions order


def _pos(side, R16, name):
    return ha.hand_joint_positions(side, R16)[..., NAMES.index(f"left_{name}"), :]


def _random_rotations(shape, seed=0):
    q = np.random.default_rng(seed).normal(size=shape + (4,))
    return rot.quat_to_matrix(q)


@pytest.mark.parametrize("side", SIDES)
def test_random_rotations_clamped_are_within_limits(side):
    R = _random_rotations((3000, 16))
    assert not ha.within_limits(side, R, 0.0).all()
    C = ha.clamp_to_limits(side, R)
    assert C.shape == R.shape
    assert ha.within_limits(side, C, 1e-6).all()
    assert ha.limit_violation(side, C).max() < 1e-6
    # clamping is a projection: clamping again changes nothing
    np.testing.assert_allclose(ha.clamp_to_limits(side, C), C, atol=1e-9)
    # rotations are still rotations
    np.testing.assert_allclose(C @ np.swapaxes(C, -1, -2), np.broadcast_to(np.eye(3), C.shape), atol=1e-9)


def test_a_hand_state_keeps_its_wrists_and_inside_fingers_and_has_the_rest_projected():
    rng = np.random.default_rng(3)
    lim = ha.LIMITS_DEG[1:]
    inside = {s: ha.hand_rotations(s, rng.uniform(lim[..., 0] + 1, lim[..., 1] - 1, size=(2, 20, 15, 3))) for s in SIDES}
    x = np.empty((2, 20, 32, 6), np.float32)
    x[..., [0, 16], :] = rng.normal(size=(2, 20, 2, 6))  # wrists: raw model output, not local rotations
    x[..., 1:16, :] = rot.matrix_to_r6d(inside["left"])
    x[..., 17:32, :] = rot.matrix_to_r6d(inside["right"])
    broken = x.copy()
    bent_back = ha.hand_rotations("left", np.array([[-4.0, 0.0, 0.0]] * 15))  # every left joint past its flexion range
    broken[1, 5, 1:16] = rot.matrix_to_r6d(bent_back)
    broken[0, 7, 17 + 4] = rot.matrix_to_r6d(_random_rotations((1,), seed=9))[0]  # one right joint anywhere

    y = ha.clamp_finger_state(broken)
    assert y.shape == broken.shape and y.dtype == broken.dtype
    changed = (y != broken).any(axis=-1)
    assert changed[1, 5, 1:16].sum() >= 4 and changed[0, 7, 21]  # the thumb CMC/MCP range starts below -4
    changed[1, 5, 1:16] = changed[0, 7, 21] = False
    assert not changed.any()  # wrists and joints inside are kept bit for bit
    for side, fingers in zip(SIDES, (slice(1, 16), slice(17, 32))):
        R = rot.r6d_to_matrix(y[..., fingers, :].astype(np.float64))
        assert ha.limit_violation(side, R).max() < 1e-3
    np.testing.assert_array_equal(ha.clamp_finger_state(y), y)  # a projection: once is enough


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0, allow_nan=False), min_size=4, max_size=4), st.sampled_from(SIDES),
       st.integers(0, 15))
def test_clamp_any_single_joint(q, side, joint):
    q = np.asarray(q) + np.array([1e-3, 0, 0, 0])
    R = np.broadcast_to(np.eye(3), (16, 3, 3)).copy()
    R[joint] = rot.quat_to_matrix(q)
    assert ha.within_limits(side, ha.clamp_to_limits(side, R), 1e-6).all()


@pytest.mark.parametrize("side", SIDES)
def test_rotations_inside_the_limits_are_not_changed(side):
    rng = np.random.default_rng(1)
    lim = ha.LIMITS_DEG
    ang = rng.uniform(lim[..., 0] + 0.5, lim[..., 1] - 0.5, size=(500, 16, 3))
    R = ha.hand_rotations(side, ang)
    assert ha.within_limits(side, R, 0.0).all()
    np.testing.assert_allclose(ha.clamp_to_limits(side, R), R, atol=1e-9)
    np.testing.assert_allclose(ha.hand_angles(side, R), ang, atol=1e-7)


def test_limits_table_matches_the_brief():
    L = ha.JOINT_LIMITS
    assert L["index1"].flexion[1] == 90 and -20 <= L["index1"].flexion[0] <= -5
    assert L["middle2"].flexion == (0.0, 110.0) and L["ring3"].flexion == (0.0, 80.0)
    assert L["pinky1"].deviation == (-20.0, 20.0)
    assert L["wrist"].flexion == (-60.0, 70.0)  # extension 60, flexion 70
    assert L["wrist"].deviation == (-20.0, 35.0)  # radial 20, ulnar 35
    assert L["wrist"].twist == (-80.0, 80.0)
    assert ha.LIMITS_DEG.shape == (16, 3, 2)


@pytest.mark.parametrize("side", SIDES)
@pytest.mark.parametrize("name", sorted(ha.POSE_LIBRARY))
def test_every_library_pose_is_within_limits(side, name):
    R = ha.pose_rotations(side, name)
    assert R.shape == (16, 3, 3)
    assert ha.within_limits(side, R, 1e-6).all(), ha.limit_violation(side, R)


def test_library_has_the_required_poses_and_modifiers():
    required = {"relaxed", "fist", "loose_fist", "point", "open", "splayed", "flat", "cupped", "pinch", "claw",
                "thumbs_up", "ok", "peace"}
    assert required <= set(ha.POSE_LIBRARY)
    assert set(ha.HAND_STATE_MODIFIERS) == {"spread", "splayed", "flat", "relaxed", "stiff", "clenched", "curled",
                                             "cupped", "neutral"}
    for word, poses in ha.HAND_STATE_MODIFIERS.items():
        assert poses and all(p in ha.POSE_LIBRARY for p in poses), word
    assert set(ha.POSE_MODIFIER) == set(ha.POSE_LIBRARY)
    assert all(w in ha.HAND_STATE_MODIFIERS for w in ha.POSE_MODIFIER.values())
    assert ha.get_pose("V") is ha.POSE_LIBRARY["peace"]
    assert ha.get_pose("clenched") is ha.POSE_LIBRARY["fist"]
    assert ha.POSE_LIBRARY["fist"].tightness > ha.POSE_LIBRARY["relaxed"].tightness > ha.POSE_LIBRARY["splayed"].tightness


@pytest.mark.parametrize("side", SIDES)
def test_round_trip_params_angles_rotations(side):
    rng = np.random.default_rng(2)
    n = 400
    curl = rng.uniform(-0.17, 1.0, (n, 5))
    spread = rng.uniform(-1, 1, (n, 5))
    opp = rng.uniform(0, 1, n)
    hook = rng.uniform(-1, 1, (n, 5))
    R = ha.finger_local_rotations(side, curl, spread, opp, hook)
    assert R.shape == (n, 15, 3, 3)
    ang = ha.hand_angles(side, R)
    np.testing.assert_allclose(ang, ha.clamp_angles(ha.finger_angles(curl, spread, opp, hook)), atol=1e-7)
    np.testing.assert_allclose(ha.hand_rotations(side, ang), R, atol=1e-9)
    assert ha.within_limits(side, R, 1e-6).all()


def test_right_hand_is_the_mirror_of_the_left():
    rng = np.random.default_rng(3)
    args = (rng.uniform(0, 1, (50, 5)), rng.uniform(-1, 1, (50, 5)), rng.uniform(0, 1, 50))
    Rl = ha.finger_local_rotations("left", *args)
    Rr = ha.finger_local_rotations("right", *args)
    np.testing.assert_allclose(M @ Rl @ M, Rr, atol=1e-12)
    Rand = _random_rotations((200, 16), seed=4)
    np.testing.assert_allclose(ha.hand_angles("right", M @ Rand @ M), ha.hand_angles("left", Rand), atol=1e-7)
    for name in ("fist", "ok"):
        pl = ha.hand_joint_positions("left", ha.pose_rotations("left", name))
        pr = ha.hand_joint_positions("right", ha.pose_rotations("right", name))
        np.testing.assert_allclose(pl * [-1, 1, 1], pr, atol=1e-9)


def test_flexion_conventions_on_the_template_hand():
    eye = np.broadcast_to(np.eye(3), (16, 3, 3))
    flat_tip = _pos("left", eye, "index_tip")
    # long-finger flexion is a negative rotation about local Z: +X goes toward -Y (the palm side)
    R = ha.hand_rotations("left", np.array([[30.0, 0.0, 0.0]]))  # wrist only
    np.testing.assert_allclose(R[0], rot.euler_to_matrix(np.radians([0.0, 0.0, -30.0]), "XYZ"), atol=1e-12)
    fist = ha.pose_rotations("left", "fist")
    fist[0] = np.eye(3)
    assert _pos("left", fist, "index_tip")[1] < flat_tip[1] - 1.0
    assert np.linalg.norm(_pos("left", fist, "index_tip")) < 0.7 * np.linalg.norm(flat_tip)
    # DIP coupled to PIP (2/3)
    a = ha.finger_angles(np.full(5, 0.6), np.zeros(5), 0.0)
    np.testing.assert_allclose(a[4, 0] / a[3 + 1, 0], 1.0)  # index PIP
    np.testing.assert_allclose(a[5, 0], a[4, 0] * 2.0 / 3.0)
    # spread: index radial (+Z side), pinky ulnar (-Z side)
    sp = ha.finger_local_rotations("left", np.zeros(5), np.ones(5), 0.0)
    R16 = np.concatenate([np.eye(3)[None], sp])
    assert _pos("left", R16, "index_tip")[2] > flat_tip[2] + 1.0
    assert _pos("left", R16, "pinky_tip")[2] < _pos("left", eye, "pinky_tip")[2] - 1.0


def test_thumb_curls_across_the_palm_and_opposes():
    eye = np.broadcast_to(np.eye(3), (16, 3, 3)).copy()
    open_tip = _pos("left", eye, "thumb_tip")
    curl = np.zeros(5)
    curl[0] = 1.0
    R = np.concatenate([np.eye(3)[None], ha.finger_local_rotations("left", curl, np.zeros(5), 0.0)])
    tip = _pos("left", R, "thumb_tip")
    assert tip[1] < open_tip[1] - 2.0  # toward the palm side
    assert tip[2] < open_tip[2] - 2.0  # across, toward the little finger
    for name in ("pinch", "ok"):
        R = ha.pose_rotations("left", name)
        d = np.linalg.norm(_pos("left", R, "thumb_tip") - _pos("left", R, "index_tip"))
        assert d < 2.0, (name, d)
    # opposition brings the thumb tip toward the (half-curled) fingertips, palm side
    curl = np.array([0.2, 0.6, 0.6, 0.6, 0.6])

    def tips(opp):
        R = np.concatenate([np.eye(3)[None], ha.finger_local_rotations("left", curl, np.zeros(5), opp)])
        P = ha.hand_joint_positions("left", R)
        return P[NAMES.index("left_thumb_tip")], P[[NAMES.index(f"left_{f}_tip") for f in ("index", "middle", "ring", "pinky")]]

    t0, f0 = tips(0.0)
    t1, f1 = tips(1.0)
    assert np.linalg.norm(f1 - t1, axis=-1).mean() < np.linalg.norm(f0 - t0, axis=-1).mean() - 2.0
    assert t1[1] < t0[1] - 2.0


@pytest.mark.parametrize("side", SIDES)
def test_wrist_rotation_axes(side):
    s = 1.0 if side == "left" else -1.0
    finger = np.array([s, 0.0, 0.0])
    flex = ha.wrist_local_rotation(side, 40.0, 0.0, 0.0) @ finger
    assert flex[1] < -0.5  # palmar flexion: toward the palm (-Y)
    ulnar = ha.wrist_local_rotation(side, 0.0, 30.0, 0.0) @ finger
    assert ulnar[2] < -0.4  # ulnar deviation: toward the little finger (-Z)
    palm = ha.wrist_local_rotation(side, 0.0, 0.0, 45.0) @ np.array([0.0, -1.0, 0.0])
    assert palm[2] < -0.5  # pronation turns the palm from down toward backward
    # batched
    R = ha.wrist_local_rotation(side, np.zeros((4, 2)), np.zeros((4, 2)), np.linspace(-10, 10, 8).reshape(4, 2))
    assert R.shape == (4, 2, 3, 3)


def test_within_limits_shapes_and_bad_input():
    R = _random_rotations((7, 3, 16))
    assert ha.within_limits("left", R).shape == (7, 3, 16)
    assert ha.within_limits("left", R[..., 1:, :, :]).shape == (7, 3, 15)
    assert ha.clamp_to_limits("right", R[..., 1:, :, :]).shape == (7, 3, 15, 3, 3)
    with pytest.raises(ValueError):
        ha.within_limits("middle", R)
    with pytest.raises(ValueError):
        ha.hand_angles("left", R[..., :7, :, :])
