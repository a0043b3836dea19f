"""Evaluation metrics on cases with a known answer, and the FID autoencoder."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from handprior_runtime.eval import metrics as M
from handprior_runtime.eval import motion_embedding as AE
from handprior_runtime.core import rotations as rot
from handprior_runtime.data.dataset import make_synthetic_dataset
from handprior_runtime.core.features import body_features, hand_state

from ..rigs import smooth_template_motion


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def clip():
    m = smooth_template_motion(40, seed=2)
    return body_features(m), hand_state(m)


def _rotate_wrists(hands, R):
    """Right-multiply both wrists' global rotations by R (a rotation in the wrist frame)."""
    out = hands.copy()
    W = rot.r6d_to_matrix(hands[:, [0, 16]].astype(np.float64)) @ R
    out[:, [0, 16]] = rot.matrix_to_r6d(W)
    return out


# --------------------------------------------------------------------------- rotations


def test_geodesic_known_angle():
    R = rot.axis_angle_to_matrix(np.array([[0.0, 0.0, np.radians(37.0)], [np.radians(90.0), 0, 0]]))
    np.testing.assert_allclose(M.geodesic_deg(np.eye(3), R), [37.0, 90.0], atol=1e-6)
    np.testing.assert_allclose(M.geodesic_deg(R, R), 0.0, atol=1e-5)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-3.0, 3.0), min_size=6, max_size=6))
def test_geodesic_is_symmetric_and_bounded(v):
    a, b = rot.axis_angle_to_matrix(np.array(v[:3])), rot.axis_angle_to_matrix(np.array(v[3:]))
    d = M.geodesic_deg(a, b)
    assert 0.0 <= d <= 180.0 + 1e-9
    assert d == pytest.approx(M.geodesic_deg(b, a), abs=1e-6)


def test_local_state_round_trip(clip):
    body, hands = clip
    back = M.from_local_state(M.to_local_state(hands, body), body)
    np.testing.assert_allclose(back, hands, atol=1e-5)


# --------------------------------------------------------------------------- root error


def test_root_error_zero_for_identical(clip):
    body, hands = clip
    assert M.root_error(hands, hands, body) == pytest.approx(0.0, abs=1e-3)


@pytest.mark.parametrize("deg", [5.0, 30.0, 120.0])
def test_root_error_of_a_known_wrist_offset(clip, deg):
    body, hands = clip
    pred = _rotate_wrists(hands, rot.axis_angle_to_matrix(np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
                                                           * np.radians(deg)))
    assert M.root_error(pred, hands, body) == pytest.approx(deg, abs=1e-3)


def test_root_error_is_relative_to_each_forearm(clip):
    """The same wrist-in-forearm rotation on two bodies whose arms differ is no error."""
    body, hands = clip
    other = body_features(smooth_template_motion(40, seed=9))
    local = M.to_local_state(hands, body)
    on_other = M.from_local_state(local, other)
    assert M.root_error(on_other, hands, other, gt_body_raw=body) == pytest.approx(0.0, abs=1e-3)
    assert M.root_error(on_other, hands, body) > 5.0  # global wrists differ: judged against the wrong forearm


# --------------------------------------------------------------------------- MPJPE


def test_mpjpe_zero_for_identical(clip):
    body, hands = clip
    assert M.mpjpe(hands, hands, body) == pytest.approx(0.0, abs=1e-6)


def test_mpjpe_of_a_known_wrist_rotation(clip):
    """Rotating the wrist by theta about an axis through it moves each fingertip
    on a circle of radius r (its distance from the axis): error 2 r sin(theta / 2);
    the wrists themselves add 0."""
    body, hands = clip
    theta = np.radians(40.0)
    pred = _rotate_wrists(hands, rot.axis_angle_to_matrix(np.array([0.0, 0.0, theta])))  # about the wrist's z
    pos = M.hand_positions(hands, M.wrist_positions(body))  # (T, 2, 21, 3)
    W = rot.r6d_to_matrix(hands[:, [0, 16]].astype(np.float64))  # (T, 2, 3, 3) wrist frames
    v = np.einsum("tsji,tskj->tski", W, pos[..., list(M.FINGERTIPS), :] - pos[..., :1, :])  # tips in the wrist frame
    r = np.linalg.norm(v[..., :2], axis=-1)
    expected_tips = float((2 * r * np.sin(theta / 2)).mean())
    assert M.mpjpe(pred, hands, body, tips_only=True) == pytest.approx(expected_tips, rel=1e-4)
    assert M.mpjpe(pred, hands, body) == pytest.approx(expected_tips * 10 / 12, rel=1e-4)


# --------------------------------------------------------------------------- jerk


def test_jerk_zero_for_constant_velocity_and_acceleration():
    t = np.arange(30, dtype=np.float64)[:, None, None]
    v, a = np.array([1.0, -2.0, 0.5]), np.array([0.3, 0.1, -0.2])
    p0 = np.random.default_rng(0).normal(size=(1, 7, 3))
    assert M.jerk(p0 + v * t) == pytest.approx(0.0, abs=1e-9)
    assert M.jerk(p0 + v * t + 0.5 * a * t**2) == pytest.approx(0.0, abs=1e-9)


def test_jerk_of_a_cubic_and_its_units():
    t = np.arange(20, dtype=np.float64)[:, None, None]
    p = np.zeros((20, 3, 3))
    p[..., 1] = t[..., 0] ** 3  # third difference of t^3 is 6 (per frame^3)
    assert M.jerk(p) == pytest.approx(6.0)
    assert M.jerk(p, fps=30.0) == pytest.approx(6.0 * 30.0**3)
    with pytest.raises(ValueError):
        M.jerk(p[:3])


# --------------------------------------------------------------------------- variance, limits


def test_hand_motion_variance_zero_for_hands_frozen_on_a_moving_arm(clip):
    body, hands = clip
    frozen_local = np.broadcast_to(M.to_local_state(hands[:1], body[:1]), hands.shape)
    frozen = M.from_local_state(frozen_local, body)  # global wrists follow the (moving) forearms
    assert M.hand_motion_variance(frozen, body) == pytest.approx(0.0, abs=1e-6)
    assert M.hand_motion_variance(hands, body) > 1.0


def test_within_limits_fraction():
    body = body_features(smooth_template_motion(10, seed=1))
    rest = M.from_local_state(rot.identity_r6d((10, 32)), body)
    assert M.within_limits_fraction(rest, body) == 1.0
    bent = M.to_local_state(rest, body)
    bent[:, 5] = rot.matrix_to_r6d(rot.axis_angle_to_matrix(np.array([0.0, 0.0, np.radians(120.0)])))  # index1 hyperextended
    frac = M.within_limits_fraction(M.from_local_state(bent, body), body)
    assert frac == pytest.approx(1.0 - 1.0 / 32.0)


# --------------------------------------------------------------------------- FID, diversity


def test_frechet_distance_closed_form():
    mu1, mu2 = np.array([0.0, 1.0, 2.0]), np.array([1.0, 1.0, 0.0])
    a, b = np.array([1.0, 4.0, 9.0]), np.array([4.0, 4.0, 1.0])
    expected = float(((mu1 - mu2) ** 2).sum() + ((np.sqrt(a) - np.sqrt(b)) ** 2).sum())
    assert M.frechet_distance(mu1, np.diag(a), mu2, np.diag(b)) == pytest.approx(expected, rel=1e-9)


def test_fid_identical_sets_and_a_known_shift():
    x = np.random.default_rng(0).normal(size=(4000, 8))
    assert M.fid(x, x) == pytest.approx(0.0, abs=1e-6)
    shift = np.array([0.5, -0.5, 0, 0, 0, 0, 1.0, 0])
    assert M.fid(x, x + shift) == pytest.approx(float(shift @ shift), rel=1e-6)  # same covariance
    y = np.random.default_rng(1).normal(size=(4000, 8)) * 2.0  # std 1 -> 2: trace term 8 * (2 - 1)^2
    assert M.fid(x, y) == pytest.approx(8.0, rel=0.1)


def test_fid_handles_rank_deficient_sets():
    x = np.random.default_rng(0).normal(size=(5, 16))  # 5 samples in 16 dims
    assert M.fid(x, x) == pytest.approx(0.0, abs=1e-6)
    assert np.isfinite(M.fid(x, x + 1.0))


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000))
def test_frechet_distance_is_symmetric_and_non_negative(seed):
    rng = np.random.default_rng(seed)
    A, B = rng.normal(size=(4, 4)), rng.normal(size=(4, 4))
    s1, s2 = A @ A.T, B @ B.T
    m1, m2 = rng.normal(size=4), rng.normal(size=4)
    d = M.frechet_distance(m1, s1, m2, s2)
    assert d >= 0.0
    assert d == pytest.approx(M.frechet_distance(m2, s2, m1, s1), rel=1e-6, abs=1e-8)


def test_diversity_known_values():
    base = np.random.default_rng(0).normal(size=(6, 4))
    assert M.diversity(np.stack([base, base, base])) == 0.0
    v = np.array([3.0, 4.0, 0.0, 0.0])
    assert M.diversity(np.stack([base, base + v])) == pytest.approx(5.0)
    # three seeds on a line at 0, 1, 3: pairwise 1, 3, 2 -> mean 2
    u = np.array([1.0, 0.0, 0.0, 0.0])
    assert M.diversity(np.stack([base, base + u, base + 3 * u])) == pytest.approx(2.0)
    assert M.diversity(base[None]) == 0.0


# --------------------------------------------------------------------------- the autoencoder


@pytest.fixture(scope="module")
def ae_data(tmp_path_factory):
    return make_synthetic_dataset(tmp_path_factory.mktemp("ae") / "data", num_frames=300, window_stride=2)


@pytest.fixture(scope="module")
def trained_ae(ae_data):
    torch.manual_seed(0)
    return AE.train_motion_ae(ae_data, steps=40, batch_size=32)


def test_motion_ae_shapes_and_embedding_scale(trained_ae):
    model, meta = trained_ae
    x = torch.randn(5, 45, 32, 6)
    assert model.encode(x).shape == (5, 64)
    assert model.decode(model.encode(x)).shape == (5, 45, 192)
    assert meta["steps"] == 40 and np.isfinite(meta["loss"])
    with pytest.raises(ValueError):
        model.encode(torch.randn(2, 30, 192))


def test_motion_ae_fid_of_a_distribution_shift(trained_ae, ae_data):
    model, _ = trained_ae
    ds = AE._Windows(ae_data, "train")
    w = ds.batch(np.arange(ds.starts.size)).reshape(-1, 45, 32, 6)
    e = AE.embed_windows(model, w)
    # Standardised over training windows: total variance ~1.
    assert e.var(0).sum() == pytest.approx(1.0, rel=0.1)
    assert M.fid(e, e) == pytest.approx(0.0, abs=1e-6)
    # Every joint turned by 90 degrees: a shifted distribution, far beyond the
    # distance between two interleaved halves of the same windows.
    R = rot.r6d_to_matrix(w.astype(np.float64)) @ rot.axis_angle_to_matrix(np.array([0.0, 0.0, np.radians(90.0)]))
    shifted = AE.embed_windows(model, rot.matrix_to_r6d(R).astype(np.float32))
    same = M.fid(e[0::2], e[1::2])
    assert M.fid(e, shifted) > 1.0 and M.fid(e, shifted) > 10 * same


def test_motion_ae_save_load_and_cache(trained_ae, ae_data, tmp_path):
    model, meta = trained_ae
    AE.save_motion_ae(tmp_path / "ae", model, meta)
    back, meta2 = AE.load_motion_ae(tmp_path / "ae")
    x = torch.randn(3, 45, 192)
    with torch.no_grad():
        torch.testing.assert_close(back.embed(x), model.embed(x))
    assert meta2["data_fingerprint"] == AE.data_fingerprint(ae_data)
    # Cached: load_or_train reuses it for the same data and no more steps...
    again, info = AE.load_or_train(ae_data, tmp_path / "ae", steps=40, log=None)
    assert info["source"].startswith("cached")
    # ...and a tampered file is refused.
    (tmp_path / "ae" / AE.WEIGHTS_FILE).write_bytes(b"junk")
    with pytest.raises(AE.MotionAEError, match="sha256"):
        AE.load_motion_ae(tmp_path / "ae")


def test_clip_windows():
    h = np.arange(100 * 32 * 6, dtype=np.float32).reshape(100, 32, 6)
    w = AE.clip_windows(h)
    assert w.shape == (2, 45, 32, 6)
    np.testing.assert_array_equal(w[1, 0], h[45])
