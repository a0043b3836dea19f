"""The easing of a window into the emitted motion (engine/session.py ease_in)."""

from __future__ import annotations

import numpy as np

from handprior_runtime.engine.session import ease_in


def _history(value: float, slope: float) -> np.ndarray:
    return np.stack([np.full((32, 6), value + slope * k) for k in range(10)])


def test_a_window_starts_where_the_motion_was_going_and_ends_as_generated():
    hist = _history(0.0, 0.01)  # moving: the next frame is expected at 0.10
    window = np.full((15, 32, 6), 1.0)
    out = ease_in(window, hist, 8)
    np.testing.assert_allclose(out[0], 0.10)  # continuous at the join
    np.testing.assert_allclose(out[8:], 1.0)  # the window itself after the easing
    assert np.all(np.diff(out[:9, 0, 0]) > 0)  # and smoothly in between


def test_a_one_frame_window_still_moves_towards_the_model():
    """Commit 1: every frame is a join; the stream must follow the model, not only its past."""
    hist = _history(0.0, 0.0)
    x = hist
    for _ in range(12):
        frame = ease_in(np.full((1, 32, 6), 1.0), x, 8)
        x = np.concatenate([x, frame])[-10:]
    assert x[-1, 0, 0] > 0.9


def test_no_history_or_no_easing_keeps_the_window():
    window = np.random.default_rng(0).normal(size=(5, 32, 6))
    np.testing.assert_array_equal(ease_in(window, None, 8), window)
    np.testing.assert_array_equal(ease_in(window, _history(0.0, 0.1), 0), window)
