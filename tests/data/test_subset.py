"""Diversity-aware subset: uniform across K-means clusters, not proportional to them."""

from __future__ import annotations

import numpy as np
import pytest

from handprior_runtime.data.subset import diverse_subset, windows_of_clips


def test_subset_covers_every_cluster_even_a_rare_one():
    rng = np.random.default_rng(0)
    # 950 clips of one common motion, 50 of a rare one far away.
    common = rng.normal(0, 1, (950, 8))
    rare = rng.normal(20, 1, (50, 8))
    feats = np.concatenate([common, rare])
    idx = diverse_subset(feats, fraction=0.1, num_clusters=10, seed=0)
    assert len(idx) == 100 and len(set(idx.tolist())) == 100
    rare_share = float((idx >= 950).mean())
    assert rare_share > 0.05  # proportional sampling would give 5%: uniform across clusters gives more
    assert np.array_equal(idx, diverse_subset(feats, 0.1, 10, seed=0))  # seeded
    with pytest.raises(ValueError, match="fraction"):
        diverse_subset(feats, 0.0)


def test_windows_of_clips():
    starts = np.array([0, 5, 10, 100, 105, 300])
    clips = [{"start": 0, "length": 50}, {"start": 100, "length": 10}]
    assert windows_of_clips(starts, clips).tolist() == [0, 1, 2, 3, 4]
