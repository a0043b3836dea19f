"""Attribute functions on real hand geometry: a curled finger is tighter, splayed fingers spread more."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from handprior_runtime.core import rotations as rot
from handprior_runtime.core import skeleton as sk
from handprior_runtime.data import attributes as attr


def _hands(curl_deg: float = 0.0, spread_deg: float = 0.0, frames: int = 3) -> np.ndarray:
    """(T, 32, 6) hand states: every finger joint bent by ``curl_deg`` about the palm's
    side axis, the proximal joints fanned by ``spread_deg`` about the palm normal."""
    aa = np.zeros((frames, len(sk.HAND_JOINTS), 3))
    for j, name in enumerate(sk.HAND_JOINTS):
        if name.endswith("_wrist") or "thumb" in name:
            continue
        finger = name.split("_")[1][:-1]
        aa[:, j, 2] = np.deg2rad(curl_deg) * (-1 if name.startswith("left") else 1)
        if name.endswith("1"):
            fan = {"index": 1.5, "middle": 0.5, "ring": -0.5, "pinky": -1.5}[finger]
            aa[:, j, 1] += np.deg2rad(spread_deg) * fan
    return rot.matrix_to_r6d(rot.axis_angle_to_matrix(aa)).astype(np.float32)


def test_straight_hand_has_zero_raw_tightness():
    raw = attr.fist_raw(_hands())
    assert raw.shape == (3, 2)
    np.testing.assert_allclose(raw.numpy(), 0.0, atol=1e-5)  # the rest pose: every finger straight


def test_tightness_grows_with_curl_in_both_hands():
    vals = [attr.window_attribute("fist", torch.from_numpy(_hands(c))).numpy() for c in (0, 20, 45, 70)]
    for side in range(2):
        series = [v[side] for v in vals]
        assert all(a < b for a, b in zip(series, series[1:])), series


def test_spread_grows_with_fanned_fingers():
    vals = [float(attr.window_attribute("spread", _hands(spread_deg=s)).mean()) for s in (0, 5, 10)]
    assert vals[0] < vals[1] < vals[2]
    assert vals[2] == pytest.approx(10.0, abs=2.5)  # adjacent fingers fanned 10 degrees apart


def test_calibration_is_monotone_and_bounded():
    rng = np.random.default_rng(0)
    c = attr.AttributeCalibration.fit("fist", rng.uniform(0.0, 0.6, 1000))
    x = np.linspace(-1, 2, 50)
    y = c(x)
    assert (np.diff(y) >= 0).all() and y.min() == 0.0 and y.max() == 1.0
    assert c(0.3) == pytest.approx(0.5, abs=0.05)
    assert c(0.15) == pytest.approx(0.25, abs=0.05)  # linear in the raw value
    assert attr.AttributeCalibration.from_dict(c.to_dict()) == c
    t = c(torch.tensor([0.3]))
    assert isinstance(t, torch.Tensor)
    with pytest.raises(ValueError, match="unknown attribute"):
        attr.AttributeCalibration("grip", 0.0, 1.0)
    with pytest.raises(ValueError, match="low < high"):
        attr.AttributeCalibration("fist", 1.0, 0.0)
    with pytest.raises(ValueError, match="do not vary"):
        attr.AttributeCalibration.fit("fist", np.ones(10))


def test_levels_and_soft_encoding():
    K = 5
    assert attr.level_of(np.array([0.0, 0.19, 0.2, 0.99, 1.0]), K).tolist() == [0, 0, 1, 4, 4]
    for k in range(K):  # at a level's centre the encoding is that level's one-hot (what training sees)
        enc = attr.soft_level_encoding(attr.level_centre(k, K), K)
        np.testing.assert_allclose(enc, np.eye(K)[k], atol=1e-6)
    enc = attr.soft_level_encoding(0.8, K)  # between the centres 0.7 and 0.9
    np.testing.assert_allclose(enc, [0, 0, 0, 0.5, 0.5], atol=1e-6)
    with pytest.raises(KeyError, match="unknown attribute"):
        attr.raw_attribute("grip", _hands())
