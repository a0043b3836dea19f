"""Rotation conversions: round trips, batched == unbatched, numpy == torch."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from handprior_runtime.core import rotations as rot

ORDERS = ["".join(p) for p in itertools.permutations("XYZ")]
quats = arrays(np.float64, (4,), elements=st.floats(-1, 1)).filter(lambda q: np.linalg.norm(q) > 0.1)
batches = arrays(np.float64, (7, 4), elements=st.floats(-1, 1)).filter(lambda q: (np.linalg.norm(q, axis=-1) > 0.1).all())


def _canon(q):
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


@given(quats)
def test_quat_matrix_round_trip(q):
    q = _canon(q)
    back = rot.matrix_to_quat(rot.quat_to_matrix(q))
    # q and -q are one rotation; with w == 0 both signs are canonical.
    assert min(np.abs(back - q).max(), np.abs(back + q).max()) < 1e-9


@given(batches)
def test_r6d_round_trip_and_batched_equals_unbatched(q):
    R = rot.quat_to_matrix(q)
    batched = rot.r6d_to_matrix(rot.matrix_to_r6d(R))
    np.testing.assert_allclose(batched, R, atol=1e-9)
    single = np.stack([rot.r6d_to_matrix(rot.matrix_to_r6d(R[i])) for i in range(len(R))])
    np.testing.assert_allclose(batched, single, atol=1e-12)


@given(arrays(np.float64, (6,), elements=st.floats(-5, 5)).filter(
    lambda v: np.linalg.norm(v[:3]) > 0.1 and np.linalg.norm(np.cross(v[:3], v[3:])) > 0.1))
def test_r6d_gram_schmidt_gives_a_rotation(v):
    R = rot.r6d_to_matrix(v)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)


@given(batches)
def test_axis_angle_round_trip(q):
    R = rot.quat_to_matrix(q)
    np.testing.assert_allclose(rot.axis_angle_to_matrix(rot.matrix_to_axis_angle(R)), R, atol=1e-8)


@pytest.mark.parametrize("order", ORDERS)
@settings(max_examples=30)
@given(angles=arrays(np.float64, (5, 3), elements=st.floats(-3.1, 3.1)))
def test_euler_matches_scipy_intrinsic_and_round_trips(order, angles):
    R = rot.euler_to_matrix(angles, order)
    np.testing.assert_allclose(R, Rotation.from_euler(order, angles).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(rot.euler_to_matrix(rot.matrix_to_euler(R, order), order), R, atol=1e-8)


@pytest.mark.parametrize("order", ORDERS)
def test_euler_gimbal_lock_round_trips(order):
    angles = np.array([[0.3, np.pi / 2, -0.7], [1.0, -np.pi / 2, 0.2]])
    R = rot.euler_to_matrix(angles, order)
    np.testing.assert_allclose(rot.euler_to_matrix(rot.matrix_to_euler(R, order), order), R, atol=1e-6)


def test_matrix_to_quat_near_half_turns_matches_torch_and_keeps_shape_and_dtype():
    """The numpy path picks the stable candidate per matrix as the torch one does:
    half turns about every axis and near them, the identity, and float32 windows."""
    axes = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, 1, 1], [1, 1, 1], [1, -2, 0.5]], float)
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    angles = np.array([np.pi, np.pi - 1e-7, np.pi - 1e-3, 1e-9, 0.0, 2.0])
    aa = (axes[:, None] * angles[None, :, None]).reshape(-1, 3)
    R = rot.axis_angle_to_matrix(aa)
    q = rot.matrix_to_quat(R)
    np.testing.assert_allclose(q, rot.matrix_to_quat(torch.tensor(R)).numpy(), atol=1e-9)
    np.testing.assert_allclose(rot.quat_to_matrix(q), R, atol=1e-9)
    assert (q[:, 0] >= 0).all()
    w = rot.matrix_to_quat(R.astype(np.float32).reshape(6, 7, 3, 3))
    assert w.dtype == np.float32 and w.shape == (6, 7, 4)


def test_torch_matches_numpy_and_is_differentiable():
    rng = np.random.default_rng(0)
    q = _canon(rng.normal(size=(20, 4)))
    R = rot.quat_to_matrix(q)
    Rt = rot.quat_to_matrix(torch.tensor(q))
    np.testing.assert_allclose(Rt.numpy(), R, atol=1e-12)
    np.testing.assert_allclose(rot.matrix_to_quat(Rt).numpy(), rot.matrix_to_quat(R), atol=1e-9)
    np.testing.assert_allclose(rot.matrix_to_euler(Rt, "ZXY").numpy(), rot.matrix_to_euler(R, "ZXY"), atol=1e-9)
    v = torch.tensor(rot.matrix_to_r6d(R), requires_grad=True)
    rot.r6d_to_matrix(v).sum().backward()
    assert torch.isfinite(v.grad).all()


def test_slerp_endpoints_and_midpoint():
    a = rot.axis_angle_to_quat(np.array([0.0, 0.0, 0.0]))
    b = rot.axis_angle_to_quat(np.array([0.0, 1.0, 0.0]))
    np.testing.assert_allclose(rot.quat_slerp(a, b, 0.0), a, atol=1e-12)
    np.testing.assert_allclose(rot.quat_slerp(a, b, 1.0), b, atol=1e-12)
    mid = rot.quat_to_axis_angle(rot.quat_slerp(a, b, 0.5))
    np.testing.assert_allclose(mid, [0.0, 0.5, 0.0], atol=1e-12)


@settings(max_examples=30)
@given(a=arrays(np.float64, (4, 3), elements=st.floats(-2, 2)), b=arrays(np.float64, (4, 3), elements=st.floats(-2, 2)))
def test_rotation_between_is_the_smallest_rotation_onto_b(a, b):
    from hypothesis import assume

    assume((np.linalg.norm(a, axis=-1) > 1e-3).all() and (np.linalg.norm(b, axis=-1) > 1e-3).all())
    an, bn = (v / np.linalg.norm(v, axis=-1, keepdims=True) for v in (a, b))
    assume(((an * bn).sum(-1) > -1 + 1e-6).all())  # opposite directions: the test below
    R = rot.rotation_between(a, b)
    np.testing.assert_allclose((R @ an[..., None])[..., 0], bn, atol=1e-9)
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    # the smallest: its angle is the angle between the directions, about their common normal
    angle = np.linalg.norm(rot.matrix_to_axis_angle(R), axis=-1)
    np.testing.assert_allclose(angle, np.arccos(np.clip((an * bn).sum(-1), -1, 1)), atol=1e-6)


def test_rotation_between_equal_and_opposite_directions():
    np.testing.assert_allclose(rot.rotation_between(np.array([0.0, 2.0, 0.0]), np.array([0.0, 1.0, 0.0])), np.eye(3))
    for a in ([1.0, 0.0, 0.0], [0.0, 0.0, 3.0], [0.6, 0.8, 0.0]):
        a = np.array(a)
        R = rot.rotation_between(a, -a)
        np.testing.assert_allclose(R @ (a / np.linalg.norm(a)), -a / np.linalg.norm(a), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(R), 1.0)
        np.testing.assert_allclose(np.linalg.norm(rot.matrix_to_axis_angle(R)), np.pi, atol=1e-6)
