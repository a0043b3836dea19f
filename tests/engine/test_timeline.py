"""A stream's two clocks, against the definitions counted out frame by frame."""

from __future__ import annotations

import numpy as np
import pytest

from handprior_runtime.core.constants import MODEL_FPS
from handprior_runtime.engine.timeline import FrameRows, Timeline


@pytest.mark.parametrize("fps", [24.0, 30.0, 50.0, 60.0, 29.97])
def test_makeable_and_answerable_follow_their_definitions(fps):
    for received in range(0, 40):
        for done in range(0, 40):
            tl = Timeline(fps, received=received, done=done)
            # Model frame k sits at input position k * fps / 30: makeable once an input frame is at or after it.
            assert tl.makeable() == sum(1 for k in range(200) if received and k * fps / MODEL_FPS <= received - 1 + 1e-9)
            # Input frame i needs hands at model frames around i * 30 / fps: answerable once they are done.
            want = sum(1 for i in range(received) if done and i * MODEL_FPS / fps <= done - 1 + 1e-9)
            assert tl.answerable() == want
            assert tl.answerable(final=True) == received


def test_frame_rows_share_a_numbering_and_drop_old_rows_in_chunks():
    rows = FrameRows(a=np.zeros((0, 2)), b=np.zeros((0,)))
    rows.append(a=np.arange(600.0).reshape(300, 2), b=np.arange(100.0))
    rows.drop_before(200)  # fewer than a chunk: kept
    assert rows.base == 0
    rows.drop_before(260, chunk=256)
    assert rows.base == 260 and len(rows["a"]) == 40 and len(rows["b"]) == 0
    np.testing.assert_array_equal(rows.at("a", np.array([260, 299]))[:, 0], [520.0, 598.0])
    np.testing.assert_array_equal(rows.span("a", 261, 263)[:, 1], [523.0, 525.0])
