"""Training windows of a built data directory (``handprior data build``).

Layout of a data directory::

    body.npy           (N, 22, 12) float32  [pos (3, cm), vel (3, cm/s), local r6d (6)] per body joint, raw
    hands.npy          (N, 32, 6)  float32  hand state (wrists global, fingers local), HAND_JOINTS order
    windows_train.npy  (W,) int64           start frame of each window of P + L frames
    windows_test.npy   (W',) int64
    stats.json         {"body_mean": (22, 12), "body_std": (22, 12), ...}
    clips.json         each clip's first frame and length (and its labels), in frame order

Window starting at ``s``: frames s .. s+P-1 are the hand history, s+P .. s+P+L-1
the window. Arrays are memory-mapped; :meth:`HandWindowDataset.get_batch` reads
a whole batch with one numpy fancy index per array (no per-item Python), and
:func:`batch_indices` gives a stateless, seeded, rank-sharded batch order.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import torch

from handprior_runtime.core import skeleton as sk
from handprior_runtime.core.features import NORMALISED_FEATURES
from handprior_runtime.core.constants import L, P

WRIST_INDICES = (sk.BODY_JOINTS.index("left_wrist"), sk.BODY_JOINTS.index("right_wrist"))

# The layout and meaning of a built directory's arrays. 2: the template's elbows
# keep the twist the rig's forearm bones carry (core/retarget.py forearm_carrier),
# where format 1 moved it into the wrist. 3: a hand roll the rig's solver holds
# (RigMap.held_twist, the Bandai-Namco hands' 5.4 degrees) is the wrist's rest,
# where format 2 kept it in the captured wrists. The arrays' shapes are the
# same, so only this tells a model trained on the one from the template's
# features of the other.
DATA_FORMAT = "handprior-data/3"
_FORMAT_CHANGES = {
    "handprior-data/1": "its elbows carry no forearm twist (built before the forearm-twist change)",
    "handprior-data/2": "its wrists keep the Bandai-Namco solver's constant 5.4-degree hand roll as motion "
                        "(built before the held-twist change)",
}


class DataFormatError(ValueError):
    pass


def check_data_format(data_dir: str | Path) -> None:
    """Refuse a directory built by another version of ``handprior data build``
    (its manifest's ``format``); one whose manifest names no format, or that has
    none (a test fixture, a hand-made directory), is taken as it is."""
    path = Path(data_dir) / "manifest.json"
    if not path.is_file():
        return
    try:
        found = json.loads(path.read_text()).get("format")
    except (ValueError, AttributeError) as e:
        raise DataFormatError(f"{path}: not a readable manifest ({e})") from None
    if found is not None and found != DATA_FORMAT:
        why = _FORMAT_CHANGES.get(found, "an unknown format")
        raise DataFormatError(f"{data_dir}: built as {found!r}, this handprior reads {DATA_FORMAT!r}: {why}; "
                              f"rebuild it with `handprior data build`")


def load_stats(data_dir: str | Path) -> dict:
    """stats.json with body_mean / body_std as float32 (22, 12) arrays (other keys as stored)."""
    with open(Path(data_dir) / "stats.json") as f:
        stats = json.load(f)
    return stats_from_json(stats)


def stats_from_json(stats: dict) -> dict:
    out = dict(stats)
    for k in ("body_mean", "body_std"):
        if k not in stats:
            raise KeyError(f"stats lack {k!r}")
        out[k] = np.asarray(stats[k], dtype=np.float32)
        if out[k].shape != (sk.NUM_BODY_JOINTS, 12):
            raise ValueError(f"stats {k} has shape {out[k].shape}, expected ({sk.NUM_BODY_JOINTS}, 12)")
    return out


def stats_to_json(stats: dict) -> dict:
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in stats.items()}


class HandWindowDataset(torch.utils.data.Dataset):
    """Windows of a data directory; item ``i`` is a dict of tensors:

    body (L, 22, 12) normalised (pos/vel), body_raw_wrist (L, 2, 3) raw wrist
    positions (cm), history (P, 32, 6), hands (L, 32, 6).
    """

    def __init__(self, data_dir: str | Path, split: str = "train", history_frames: int = P, window_frames: int = L):
        if split not in ("train", "test"):
            raise ValueError(f"split must be 'train' or 'test', got {split!r}")
        self.data_dir = Path(data_dir)
        check_data_format(self.data_dir)
        self.split = split
        self.P, self.L = history_frames, window_frames
        self.body = np.load(self.data_dir / "body.npy", mmap_mode="r", allow_pickle=False)
        self.hands = np.load(self.data_dir / "hands.npy", mmap_mode="r", allow_pickle=False)
        self.starts = np.asarray(np.load(self.data_dir / f"windows_{split}.npy", allow_pickle=False), dtype=np.int64)
        self.stats = load_stats(self.data_dir)
        n = self.body.shape[0]
        if self.body.shape[1:] != (sk.NUM_BODY_JOINTS, 12):
            raise ValueError(f"body.npy has shape {self.body.shape}, expected (N, {sk.NUM_BODY_JOINTS}, 12)")
        if self.hands.shape != (n, len(sk.HAND_JOINTS), 6):
            raise ValueError(f"hands.npy has shape {self.hands.shape}, expected ({n}, {len(sk.HAND_JOINTS)}, 6)")
        if self.starts.ndim != 1 or (self.starts.size and (self.starts.min() < 0 or self.starts.max() + self.P + self.L > n)):
            raise ValueError(f"windows_{split}.npy has starts outside [0, {n - self.P - self.L}]")
        self._offsets = np.arange(self.P + self.L, dtype=np.int64)
        self._mean = self.stats["body_mean"][:, NORMALISED_FEATURES]
        self._inv_std = 1.0 / np.maximum(self.stats["body_std"][:, NORMALISED_FEATURES], 1e-6)

    def __len__(self) -> int:
        return int(self.starts.size)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {k: v[0] for k, v in self.get_batch(np.array([i])).items()}

    def get_batch(self, indices) -> dict[str, torch.Tensor]:
        """A batch of windows (indices into this split) as stacked tensors:
        body (B, L, 22, 12), body_raw_wrist (B, L, 2, 3), history (B, P, 32, 6), hands (B, L, 32, 6)."""
        return self.batch_at(self.starts[np.asarray(indices, dtype=np.int64)])

    def earlier_starts(self, indices, frames_back) -> np.ndarray:
        """(B,) start frames ``frames_back`` earlier than the windows ``indices``,
        or -1 where that would leave the window's clip (the window a stream
        committed its history from, :func:`model.training.own_history`)."""
        starts = self.starts[np.asarray(indices, dtype=np.int64)]
        earlier = starts - np.asarray(frames_back, dtype=np.int64)
        ok = earlier >= self._clip_first[starts]
        return np.where(ok, earlier, -1)

    def frames_into_clip(self, indices) -> np.ndarray:
        """(B,) how many frames of their clip come before the windows ``indices``
        (how far back a stream that reached them can have started)."""
        starts = self.starts[np.asarray(indices, dtype=np.int64)]
        return starts - self._clip_first[starts]

    @functools.cached_property
    def _clip_first(self) -> np.ndarray:
        """(N,) the first frame of each frame's clip (clips.json; a directory
        without one, as :func:`make_synthetic_dataset` writes, is one clip)."""
        first = np.zeros(self.body.shape[0], dtype=np.int64)
        path = self.data_dir / "clips.json"
        if path.exists():
            for c in json.loads(path.read_text()):
                first[c["start"] : c["start"] + c["length"]] = c["start"]
        return first

    def batch_at(self, starts) -> dict[str, torch.Tensor]:
        """:meth:`get_batch` for windows given by their start frames."""
        starts = np.asarray(starts, dtype=np.int64)
        frames = starts[:, None] + self._offsets  # (B, P+L)
        win = frames[:, self.P :]
        n = len(starts)
        body = np.asarray(self.body[win.reshape(-1)], dtype=np.float32).reshape(n, self.L, *self.body.shape[1:])
        hands = np.asarray(self.hands[frames.reshape(-1)], dtype=np.float32).reshape(n, self.P + self.L, *self.hands.shape[1:])
        wrist = body[:, :, WRIST_INDICES, 0:3].copy()
        body[..., NORMALISED_FEATURES] = (body[..., NORMALISED_FEATURES] - self._mean) * self._inv_std
        return {
            "body": torch.from_numpy(body),
            "body_raw_wrist": torch.from_numpy(wrist),
            "history": torch.from_numpy(np.ascontiguousarray(hands[:, : self.P])),
            "hands": torch.from_numpy(np.ascontiguousarray(hands[:, self.P :])),
        }


def collate(items: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Stack per-item dicts (for a torch DataLoader); prefer ``get_batch``."""
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


def batch_indices(num_items: int, batch_size: int, step: int, seed: int, rank: int = 0, world_size: int = 1) -> np.ndarray:
    """Indices of the batch a rank trains on at ``step``: stateless, so resuming
    at any step reproduces the uninterrupted order.

    Global batch number g = step * world_size + rank walks through per-epoch
    permutations (seeded by (seed, epoch)) without replacement; ranks take
    disjoint batches of the same epoch. A dataset smaller than a batch is
    sampled with replacement.
    """
    if num_items < 1:
        raise ValueError("empty dataset")
    g = step * world_size + rank
    if num_items < batch_size:
        return np.random.default_rng([seed, 1, g]).integers(0, num_items, batch_size)
    per_epoch = num_items // batch_size
    epoch, slot = divmod(g, per_epoch)
    perm = _epoch_permutation(num_items, seed, epoch)
    return perm[slot * batch_size : (slot + 1) * batch_size].copy()


@functools.lru_cache(maxsize=4)
def _epoch_permutation(num_items: int, seed: int, epoch: int) -> np.ndarray:
    perm = np.random.default_rng([seed, 0, epoch]).permutation(num_items)
    perm.setflags(write=False)
    return perm


def make_synthetic_dataset(
    directory: str | Path, num_frames: int = 400, seed: int = 0, window_stride: int = 5, test_fraction: float = 0.2
) -> Path:
    """Write a small random data directory in the ``handprior data build`` layout
    (smooth random body features, hands as r6d of smoothly varying random
    rotations, wrist rotations identity). For tests and smoke runs only."""
    from handprior_runtime.core import rotations as rot

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    n, J = num_frames, sk.NUM_BODY_JOINTS

    def walk(shape, scale):
        return np.cumsum(rng.normal(0.0, scale, (n, *shape)), axis=0)

    pos = walk((J, 3), 0.5) + rng.normal(0, 20, (1, J, 3)) + np.array([0.0, 100.0, 0.0])
    vel = np.gradient(pos, axis=0) * 30.0
    body_rot = rot.matrix_to_r6d(rot.axis_angle_to_matrix(walk((J, 3), 0.02) + rng.normal(0, 0.3, (1, J, 3))))
    for w in WRIST_INDICES:
        body_rot[:, w] = rot.identity_r6d()
    body = np.concatenate([pos, vel, body_rot], axis=-1).astype(np.float32)
    hand_aa = walk((len(sk.HAND_JOINTS), 3), 0.03) + rng.normal(0, 0.4, (1, len(sk.HAND_JOINTS), 3))
    hands = rot.matrix_to_r6d(rot.axis_angle_to_matrix(hand_aa)).astype(np.float32)

    starts = np.arange(0, n - (P + L) + 1, window_stride, dtype=np.int64)
    n_test = max(1, int(round(len(starts) * test_fraction))) if len(starts) > 1 else 0
    np.save(directory / "body.npy", body)
    np.save(directory / "hands.npy", hands)
    np.save(directory / "windows_train.npy", starts[: len(starts) - n_test])
    np.save(directory / "windows_test.npy", starts[len(starts) - n_test :])
    mean = body.reshape(-1, J, 12).mean(0)
    std = body.reshape(-1, J, 12).std(0) + 1e-3
    mean[:, 6:], std[:, 6:] = 0.0, 1.0
    stats = {"body_mean": mean.tolist(), "body_std": std.tolist(), "synthetic": True}
    (directory / "stats.json").write_text(json.dumps(stats))
    (directory / "manifest.json").write_text(json.dumps({"synthetic": True, "frames": n, "seed": seed}))
    return directory
