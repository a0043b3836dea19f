"""Baselines of the evaluation: rest / mean pose, NN retrieval, the regressor."""

from __future__ import annotations

import numpy as np
import pytest

from handprior_runtime.eval import baselines as BL
from handprior_runtime.eval import metrics as M
from handprior_runtime.core import rotations as rot
from handprior_runtime.data.dataset import load_stats

from .helpers import make_template_data_dir


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = make_template_data_dir(tmp_path_factory.mktemp("bl") / "data")
    return d, BL.load_clips(d, "train"), BL.load_clips(d, "test"), load_stats(d)


def _valid_hand_state(h: np.ndarray, T: int) -> None:
    assert h.shape == (T, 32, 6) and np.isfinite(h).all()
    np.testing.assert_allclose(M.orthonormalize(h), h, atol=1e-4)  # every entry a rotation's r6d


def test_load_clips(data):
    d, train, test, _ = data
    assert [c.split for c in train] == ["train"] * 4 and len(test) == 2
    assert train[1].body.shape == (127, 22, 12) and train[1].hands.shape == (127, 32, 6)
    with pytest.raises(FileNotFoundError, match="clips.json"):
        BL.load_clips(d / "nowhere")


def test_rest_pose_is_identity_in_the_forearm_frame(data):
    _, train, test, stats = data
    c = test[0]
    h = BL.RestPose().fit(train, stats).predict(np.asarray(c.body))
    _valid_hand_state(h, c.num_frames)
    np.testing.assert_allclose(M.wrist_local(h, c.body), np.broadcast_to(np.eye(3), (c.num_frames, 2, 3, 3)), atol=1e-5)
    np.testing.assert_allclose(h[:, 1:16], rot.identity_r6d((c.num_frames, 15)), atol=1e-6)


def test_chordal_mean():
    R = rot.axis_angle_to_matrix(np.array([[0, 0, 0.2], [0, 0, -0.2], [0, 0, 0.0]]))
    np.testing.assert_allclose(BL.chordal_mean(R), np.eye(3), atol=1e-9)
    one = rot.axis_angle_to_matrix(np.array([0.3, -0.2, 0.5]))
    np.testing.assert_allclose(BL.chordal_mean(np.stack([one] * 4)), one, atol=1e-9)


def test_mean_pose_recovers_a_constant_pose(data):
    _, train, test, stats = data
    rng = np.random.default_rng(0)
    pose = rot.matrix_to_r6d(rot.axis_angle_to_matrix(rng.normal(0, 0.3, (32, 3)))).astype(np.float32)
    const = [BL.Clip(c.name, np.asarray(c.body), M.from_local_state(np.broadcast_to(pose, (c.num_frames, 32, 6)), c.body),
                     "train") for c in train]
    mp = BL.MeanPose().fit(const, stats)
    np.testing.assert_allclose(mp.pose, pose, atol=1e-5)
    c = test[0]
    target = M.from_local_state(np.broadcast_to(pose, (c.num_frames, 32, 6)), c.body)
    h = mp.predict(np.asarray(c.body))
    assert M.root_error(h, target, c.body) < 1e-2 and M.mpjpe(h, target, c.body) < 1e-3


def test_nearest_neighbour_retrieves_a_training_clip_exactly(data):
    _, train, test, stats = data
    nn_ = BL.NearestNeighbour(segment=10, overlap=4, k=4).fit(train, stats)
    c = train[2]
    h = nn_.predict(np.asarray(c.body))
    _valid_hand_state(h, c.num_frames)
    # Every window of the clip is in the database, so each segment finds itself
    # and the cross-fades blend identical frames.
    assert M.mpjpe(h, c.hands, c.body) < 0.05
    assert M.root_error(h, c.hands, c.body) < 0.1
    rest = BL.RestPose().predict(np.asarray(c.body))
    assert M.mpjpe(rest, c.hands, c.body) > 1.0


@pytest.mark.parametrize("T", [3, 14, 37])
def test_nearest_neighbour_any_length(data, T):
    _, train, test, stats = data
    nn_ = BL.NearestNeighbour(segment=10, overlap=4, k=3).fit(train, stats)
    _valid_hand_state(nn_.predict(np.asarray(test[0].body[:T])), T)


def test_nearest_neighbour_cross_fade_is_continuous(data):
    """Stitched segments from different clips: no jump at the joins larger than
    the blend allows (compare with hard cuts, overlap 0)."""
    _, train, test, stats = data
    c = test[1]
    soft = BL.NearestNeighbour(segment=10, overlap=6, k=4).fit(train, stats).predict(np.asarray(c.body))
    hard = BL.NearestNeighbour(segment=10, overlap=0, k=4).fit(train, stats).predict(np.asarray(c.body))

    def max_join_step(h):
        loc = M.to_local_state(h, c.body)
        steps = np.abs(np.diff(loc, axis=0)).max(axis=(1, 2))
        return steps[9::10].max()  # frame 9 -> 10, 19 -> 20, ...

    assert max_join_step(soft) < max_join_step(hard)


def test_regressor_trains_caches_and_predicts(data, tmp_path):
    d, train, test, stats = data
    reg = BL.Body2HandsRegressor(steps=25, batch_size=8, window=32, cache_dir=tmp_path / "reg", data_dir=d)
    reg.fit(train, stats)
    assert reg.meta["source"] == "trained" and np.isfinite(reg.meta["loss"])
    c = test[0]
    h = reg.predict(np.asarray(c.body))
    _valid_hand_state(h, c.num_frames)
    again = BL.Body2HandsRegressor(steps=25, cache_dir=tmp_path / "reg", data_dir=d).fit(train, stats)
    assert again.meta["source"].startswith("cached")
    np.testing.assert_allclose(again.predict(np.asarray(c.body)), h, atol=1e-6)
    # More steps than cached: trained again.
    more = BL.Body2HandsRegressor(steps=26, batch_size=8, window=32, cache_dir=tmp_path / "reg", data_dir=d)
    assert more.fit(train, stats).meta["source"] == "trained"


def test_regressor_learns(data):
    """On the training clips the fitted net beats its own starting point (the mean pose)."""
    _, train, _, stats = data
    reg = BL.Body2HandsRegressor(steps=150, batch_size=8, window=48, lr=3e-3).fit(train, stats)
    mean = BL.MeanPose().fit(train, stats)
    c = train[0]
    assert M.mpjpe(reg.predict(np.asarray(c.body)), c.hands, c.body) < M.mpjpe(mean.predict(np.asarray(c.body)), c.hands, c.body)
