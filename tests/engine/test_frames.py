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
