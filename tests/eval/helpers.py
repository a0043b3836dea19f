"""Shared data for the evaluation tests (no BVH needed)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from handprior_runtime.core.features import body_features, body_stats, hand_state

from ..rigs import smooth_template_motion


def make_template_data_dir(directory: Path, clips: int = 6, frames: int = 120, test: int = 2, seed: int = 0) -> Path:
    """A data directory in the `handprior data build` layout from smooth random
    template clips (no BVH needed): the last ``test`` clips form the test split."""
    directory.mkdir(parents=True, exist_ok=True)
    bodies, hands, records, windows = [], [], [], {"train": [], "test": []}
    cursor = 0
    for k in range(clips):
        m = smooth_template_motion(frames + 7 * k, seed=seed + k)
        split = "test" if k >= clips - test else "train"
        bodies.append(body_features(m))
        hands.append(hand_state(m))
        T = m.num_frames
        records.append({"name": f"clip{k:02d}", "source": f"clip{k:02d}.bvh", "start": cursor, "length": T,
                        "split": split, "mirrored": False, "hands": "captured", "content": None, "style": None,
                        "segments": []})
        windows[split].extend(range(cursor, cursor + T - 55 + 1, 1 if split == "train" else 15))
        cursor += T
    body, hand = np.concatenate(bodies), np.concatenate(hands)
    train = np.concatenate([b for b, r in zip(bodies, records) if r["split"] == "train"])
    np.save(directory / "body.npy", body)
    np.save(directory / "hands.npy", hand)
    for s, w in windows.items():
        np.save(directory / f"windows_{s}.npy", np.asarray(w, dtype=np.int64))
    (directory / "stats.json").write_text(json.dumps({k: v.tolist() for k, v in body_stats(train).items()}))
    (directory / "clips.json").write_text(json.dumps(records))
    (directory / "manifest.json").write_text(json.dumps({"hands": ["captured"], "clips": clips}))
    return directory
