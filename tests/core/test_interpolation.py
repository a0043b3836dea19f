"""The one interpolation of poses between frames."""

from __future__ import annotations

import numpy as np
import pytest

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.interpolation import bracket, interpolate


def _turns(angles: np.ndarray) -> np.ndarray:
    """(T,) angles about +Z -> (T, 1, 3, 3) rotations."""
    return rot.axis_angle_to_matrix(angles[:, None, None] * np.array([0.0, 0.0, 1.0]))


def test_bracket_weights_clamps_and_snaps():
    i0, i1, w = bracket(np.array([-1.0, 0.0, 0.25, 2.0 - 1e-12, 2.5, 3.0, 9.0]), 4)
    np.testing.assert_array_equal(i0, [0, 0, 0, 2, 2, 3, 3])
    np.testing.assert_array_equal(i1, [1, 1, 1, 3, 3, 3, 3])
    np.testing.assert_allclose(w, [0.0, 0.0, 0.25, 0.0, 0.5, 0.0, 1.0], atol=1e-9)  # past the end: i0 == i1
    with pytest.raises(ValueError):
        bracket(np.zeros(1), 0)


def test_rotations_slerp_and_positions_lerp():
    angles = np.array([0.0, 0.8, 2.0])
    R = _turns(angles)
    pos = np.arange(9.0).reshape(3, 1, 3)
    t = np.array([0.0, 0.5, 1.25, 2.0])
    R_t, P_t = interpolate(t, 3, R, pos)
    want = np.interp(t, [0, 1, 2], angles)  # a slerp about one axis moves the angle linearly
    np.testing.assert_allclose(R_t, _turns(want), atol=1e-9)
    np.testing.assert_allclose(P_t[:, 0], [[0, 1, 2], [1.5, 2.5, 3.5], [3.75, 4.75, 5.75], [6, 7, 8]])


def test_the_shorter_arc_and_a_buffer_offset():
    R = _turns(np.array([3.0, -3.0]))  # 6 rad apart one way, 2 pi - 6 the other
    R_t, _ = interpolate(np.array([10.5]), 12, R, first=10)  # rows hold frames 10 and 11
    np.testing.assert_allclose(R_t, _turns(np.array([np.pi])), atol=1e-9)
