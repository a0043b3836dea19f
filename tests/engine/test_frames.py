"""One check of incoming frames for the server and the session."""

from __future__ import annotations

import numpy as np
import pytest

from handprior_runtime.engine.errors import SessionError
from handprior_runtime.engine.frames import check_frames, check_order


def _quats(T: int, J: int) -> tuple[np.ndarray, np.ndarray]:
    q = np.zeros((T, J, 4))
    q[..., 0] = 1.0
    return np.zeros((T, 3)), q


def test_good_frames_pass_and_count():
    assert check_frames("quaternions", _quats(4, 3), 3, 0) == 4
    assert check_frames("channels", (np.zeros((5, 12)),), 0, 12) == 5
    check_order(7, None)
    check_order(7, 7)


@pytest.mark.parametrize("form,arrays,code,words", [
    ("quaternions", _quats(2, 4), "wrong_joint_count", "expected 3 joint rotations"),
    ("quaternions", (np.zeros((3, 3)), _quats(2, 3)[1]), "bad_frame", "root must have shape (2, 3)"),
    ("quaternions", (np.zeros((2, 3)), np.ones((2, 3, 3))), "bad_frame", "(frames, joints, 4)"),
    ("quaternions", (np.zeros((2, 3)), np.zeros((2, 3, 4))), "bad_frame", "zero length"),
    ("channels", (np.zeros((2, 11)),), "wrong_joint_count", "expected 12 channel values"),
    ("channels", (np.zeros(12),), "bad_frame", "(frames, 12)"),
    ("channels", (np.where(np.arange(24).reshape(2, 12) == 13, np.nan, 0.0),), "non_finite", "frame 1 of the message (frame 11 of the stream)"),
])
def test_each_fault_has_its_code_and_says_what(form, arrays, code, words):
    with pytest.raises(SessionError) as err:
        check_frames(form, arrays, 3, 12, first_index=10)
    assert err.value.code == code and words in err.value.message, err.value.message


def test_out_of_order_names_the_expected_frame():
    with pytest.raises(SessionError) as err:
        check_order(10, 12)
    assert err.value.code == "out_of_order" and "expected frame 10 next" in err.value.message


def _bounds(cm_per_unit: float = 100.0):
    from handprior_runtime.engine.frames import FrameBounds

    layout = [("Hips", ["Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"]),
              ("Spine", ["Zrotation", "Xrotation", "Yrotation"])]
    return FrameBounds.for_rig(layout, cm_per_unit)


@pytest.mark.parametrize("column,value,words", [
    (0, 1e30, "channel 0 (Hips Xposition) is outside +-5000 rig units"),
    (2, -5001.0, "channel 2 (Hips Zposition)"),
    (7, 1e308, "channel 7 (Spine Xrotation) is outside +-3600 degrees"),
])
def test_absurd_channel_values_are_refused_naming_the_column(column, value, words):
    values = np.zeros((3, 9))
    values[2, column] = value
    with pytest.raises(SessionError) as err:
        check_frames("channels", (values,), 2, 9, first_index=4, bounds=_bounds())
    assert err.value.code == "bad_frame" and words in err.value.message, err.value.message
    assert "frame 2 of the message (frame 6 of the stream)" in err.value.message


def test_generous_physical_values_pass():
    values = np.zeros((2, 9))
    values[:, 0:3] = 4999.0  # metres: just under 5 km
    values[:, 3:] = -3599.0
    assert check_frames("channels", (values,), 2, 9, bounds=_bounds()) == 2


def test_root_bounds_follow_the_rig_units():
    root, q = _quats(2, 2)
    root[1, 1] = 1e39
    with pytest.raises(SessionError) as err:
        check_frames("quaternions", (root, q), 2, 9, bounds=_bounds())
    assert err.value.code == "bad_frame" and "root y in frame 1" in err.value.message
    root[1, 1] = 4e5  # 4 km in a centimetre rig passes, not in a metre one
    assert check_frames("quaternions", (root, q), 2, 9, bounds=_bounds(cm_per_unit=1.0)) == 2
    with pytest.raises(SessionError):
        check_frames("quaternions", (root, q), 2, 9, bounds=_bounds(cm_per_unit=100.0))


def test_huge_quaternions_and_booleans_are_refused():
    from handprior_runtime.engine.frames import frame_array

    root, q = _quats(1, 3)
    q[0, 1] = [1e200, 0, 0, 0]
    with pytest.raises(SessionError) as err:
        check_frames("quaternions", (root, q), 3, 0)
    assert err.value.code == "bad_frame" and "joint 1" in err.value.message and "unit length" in err.value.message
    with pytest.raises(SessionError) as err:
        frame_array([[True, False]], "channels")
    assert err.value.code == "bad_frame" and "booleans" in err.value.message
    with pytest.raises(SessionError):
        check_frames("channels", (np.ones((1, 12), dtype=bool),), 0, 12)
