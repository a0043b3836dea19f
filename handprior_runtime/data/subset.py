"""Diversity-aware choice of the small labelled set (paper 3.6, "Sampling Strategy").

K-means (K = 50) over body-motion features of the pool's clips, then clips drawn
uniformly across clusters (round robin over the clusters, a random unpicked
clip of each in turn) until the requested fraction (10% by default, as the
paper's few labelled hours are to its 100) is reached, so the labelled set
spans the body dynamics of the whole pool rather than its most common motion.

A clip's feature: per body joint and channel, the mean and standard deviation
of its normalised body state over its frames (how it is posed and how much it
moves), standardised over the pool.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from handprior_runtime.core.features import normalize_body
from handprior_runtime.data.dataset import load_stats

NUM_CLUSTERS = 50
DEFAULT_FRACTION = 0.10


def clip_features(body: np.ndarray, clips: list[dict], stats: dict) -> np.ndarray:
    """(C, 2 * 22 * 12) per-clip mean and std of the normalised body state."""
    feats = []
    for c in clips:
        b = normalize_body(np.asarray(body[c["start"] : c["start"] + c["length"]], dtype=np.float32), stats)
        flat = b.reshape(len(b), -1)
        feats.append(np.concatenate([flat.mean(0), flat.std(0)]))
    return np.asarray(feats, dtype=np.float64)


def diverse_subset(features: np.ndarray, fraction: float = DEFAULT_FRACTION, num_clusters: int = NUM_CLUSTERS,
                   seed: int = 0) -> np.ndarray:
    """Indices (sorted) of about ``fraction`` of the rows, drawn uniformly across K-means clusters."""
    n = len(features)
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    if n == 0:
        raise ValueError("no clips to choose from")
    want = max(1, int(round(fraction * n)))
    k = min(num_clusters, n)
    x = (features - features.mean(0)) / np.maximum(features.std(0), 1e-6)
    # Imported here: the engine imports this module (via the adapters) and sklearn
    # would add a second to every server start.
    from sklearn.cluster import KMeans

    labels = KMeans(n_clusters=k, n_init=4, random_state=seed).fit_predict(x)
    rng = np.random.default_rng(seed)
    pools = [list(rng.permutation(np.flatnonzero(labels == c))) for c in rng.permutation(k)]
    chosen: list[int] = []
    while len(chosen) < want:
        for pool in pools:
            if pool and len(chosen) < want:
                chosen.append(int(pool.pop()))
    return np.sort(np.asarray(chosen, dtype=np.int64))


def labelled_clips(data_dir: str | Path, split: str = "train", fraction: float = DEFAULT_FRACTION,
                   num_clusters: int = NUM_CLUSTERS, seed: int = 0) -> list[dict]:
    """The clip records (clips.json) of ``split`` chosen as the labelled set of a data directory."""
    data_dir = Path(data_dir)
    path = data_dir / "clips.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found; build the data directory with `handprior data build`")
    clips = [c for c in json.loads(path.read_text()) if c.get("split") == split]
    if not clips:
        raise ValueError(f"{path}: no clips in the {split!r} split")
    body = np.load(data_dir / "body.npy", mmap_mode="r", allow_pickle=False)
    idx = diverse_subset(clip_features(body, clips, load_stats(data_dir)), fraction, num_clusters, seed)
    return [clips[i] for i in idx]


def windows_of_clips(starts: np.ndarray, clips: list[dict]) -> np.ndarray:
    """Positions in ``starts`` (a split's window start frames) of the windows lying in ``clips``."""
    starts = np.asarray(starts)
    keep = np.zeros(len(starts), dtype=bool)
    for c in clips:
        keep |= (starts >= c["start"]) & (starts < c["start"] + c["length"])
    return np.flatnonzero(keep)
