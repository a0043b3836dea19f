"""Baselines of the prior evaluation (paper sec. 4.2), trained on the same split.

Each deterministic baseline maps one clip's raw body state (T, 22, 12) to a
hand state (T, 32, 6) (wrists global in the facing frame, fingers local), the
same representation the prior produces, with ``fit(train clips)`` first:

- :class:`RestPose` -- every hand joint at its template rest (identity local
  rotation; the wrist straight in line with the forearm, fingers flat).
- :class:`MeanPose` -- the mean training pose: per joint, the chordal mean of
  the local rotations (wrist relative to the forearm) over training frames.
- :class:`NearestNeighbour` -- retrieval after Joerg et al. 2012: the body
  features of every training window (segment + overlap frames, all 22 joints,
  normalised with the data stats, PCA-reduced) in a KD-tree
  (``sklearn.neighbors.NearestNeighbors``); each test segment takes k
  candidates, a Viterbi pass picks the path minimising match cost plus the hand
  discontinuity at the joins, and consecutive segments are stitched with a
  linear cross-fade over the overlap. Hands move between bodies in the local
  form (wrist relative to the forearm), so a retrieved wrist follows the test arm.
- :class:`Body2HandsRegressor` -- a deterministic 1D-conv network (Body2Hands-
  like: per-frame projection, dilated residual temporal convolutions) from the
  normalised body features to the local hand state (wrists relative to the
  forearm, like Body2Hands' local joint rotations), trained with an L1 loss.

The prior's own ablations (KCCA replaced by plain cross-attention, no
lower-body features, and the unchanged recipe at the same budget) are in
:mod:`ablations`.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from handprior_runtime.eval import metrics as M
from handprior_runtime.core import rotations as rot
from handprior_runtime.model.checkpoint import sha256_file
from handprior_runtime.core.features import normalize_body
from handprior_runtime.core.constants import HAND_DIM
from handprior_runtime.data.dataset import check_data_format
from handprior_runtime.eval.motion_embedding import data_fingerprint

BODY_IN = 22 * 12


# --------------------------------------------------------------------------- data


@dataclass
class Clip:
    """One clip of a data directory (arrays are memory-mapped views)."""

    name: str
    body: np.ndarray  # (T, 22, 12) raw body state
    hands: np.ndarray  # (T, 32, 6) hand state
    split: str
    mirrored: bool = False
    wrists: str = "unknown"  # "captured" | "synthetic", as clips.json records each part
    fingers: str = "unknown"
    content: str | None = None  # the clip's labels, where the data has them (the synthetic generator reads them)
    style: str | None = None

    @property
    def num_frames(self) -> int:
        return int(self.body.shape[0])


def load_clips(data_dir: str | Path, split: str | None = None) -> list[Clip]:
    """The clips of a ``handprior data build`` directory (clips.json), optionally one split."""
    d = Path(data_dir)
    path = d / "clips.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found; is {d} a directory written by `handprior data build`?")
    check_data_format(d)
    body = np.load(d / "body.npy", mmap_mode="r", allow_pickle=False)
    hands = np.load(d / "hands.npy", mmap_mode="r", allow_pickle=False)
    out = []
    for c in json.loads(path.read_text()):
        if split is not None and c["split"] != split:
            continue
        a, b = int(c["start"]), int(c["start"]) + int(c["length"])
        out.append(Clip(c["name"], body[a:b], hands[a:b], c["split"], bool(c.get("mirrored", False)),
                        c.get("wrists", "unknown"), c.get("fingers", "unknown"), c.get("content"), c.get("style")))
    return out


def _normalised(body: np.ndarray, stats: dict) -> np.ndarray:
    return normalize_body(np.asarray(body, dtype=np.float32), stats).reshape(len(body), BODY_IN)


# --------------------------------------------------------------------------- simple poses


class Baseline:
    name = "baseline"
    label = "Baseline"
    deterministic = True

    def fit(self, clips: list[Clip], stats: dict) -> "Baseline":
        return self

    def predict(self, body: np.ndarray) -> np.ndarray:
        raise NotImplementedError


class RestPose(Baseline):
    name, label = "rest", "Rest pose"

    def predict(self, body: np.ndarray) -> np.ndarray:
        local = rot.identity_r6d((len(body), 32))
        return M.from_local_state(local, body)


def chordal_mean(R: np.ndarray) -> np.ndarray:
    """(N, ..., 3, 3) -> (..., 3, 3): the rotation nearest to the mean matrix."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64).mean(0))
    d = np.sign(np.linalg.det(U @ Vt))
    U[..., :, 2] *= d[..., None]
    return U @ Vt


class MeanPose(Baseline):
    name, label = "mean", "Mean pose"

    def __init__(self, max_frames: int = 200_000, seed: int = 0):
        self.max_frames, self.seed = max_frames, seed
        self.pose: np.ndarray | None = None  # (32, 6) local state

    def fit(self, clips: list[Clip], stats: dict) -> "MeanPose":
        total = sum(c.num_frames for c in clips)
        stride = max(1, math.ceil(total / self.max_frames))
        local = np.concatenate([M.to_local_state(np.asarray(c.hands[::stride]), np.asarray(c.body[::stride])) for c in clips])
        self.pose = rot.matrix_to_r6d(chordal_mean(rot.r6d_to_matrix(local.astype(np.float64)))).astype(np.float32)
        return self

    def predict(self, body: np.ndarray) -> np.ndarray:
        return M.from_local_state(np.broadcast_to(self.pose, (len(body), 32, 6)), body)


# --------------------------------------------------------------------------- retrieval


class _PCA:
    """Principal components of (up to ``max_rows``) centred rows: an SVD of the
    rows when they are fewer than the features, else an eigendecomposition of
    their scatter matrix (several times faster for many rows)."""

    def __init__(self, dim: int, max_rows: int = 4096, seed: int = 0):
        self.dim, self.max_rows, self.seed = dim, max_rows, seed

    def fit(self, X: np.ndarray) -> "_PCA":
        X = np.asarray(X, dtype=np.float64)
        self.mean_ = X.mean(0)
        rows = X if len(X) <= self.max_rows else X[np.random.default_rng(self.seed).choice(len(X), self.max_rows, replace=False)]
        Xc = rows - self.mean_
        if len(Xc) < Xc.shape[1]:
            _, _, Vt = np.linalg.svd(Xc, full_matrices=False)
        else:
            w, V = np.linalg.eigh(Xc.T @ Xc)
            Vt = V[:, ::-1].T
        self.components_ = np.ascontiguousarray(Vt[: min(self.dim, len(Xc), Xc.shape[1])]).astype(np.float32)
        self.mean_ = self.mean_.astype(np.float32)
        return self

    def transform(self, X: np.ndarray) -> np.ndarray:
        return (np.asarray(X, dtype=np.float32) - self.mean_) @ self.components_.T


class NearestNeighbour(Baseline):
    """See the module docstring. ``segment`` frames are taken per retrieval,
    ``overlap`` more are retrieved for the cross-fade into the next segment."""

    name, label = "nn", "NN retrieval (Joerg et al. 2012)"

    def __init__(self, segment: int = 10, overlap: int = 4, k: int = 8, pca_dim: int = 64, frame_step: int = 2,
                 max_windows: int = 200_000, transition_weight: float = 1.0, seed: int = 0):
        self.segment, self.overlap, self.k = segment, overlap, k
        self.pca_dim, self.frame_step, self.max_windows = pca_dim, frame_step, max_windows
        self.transition_weight, self.seed = transition_weight, seed

    @property
    def span(self) -> int:
        return self.segment + self.overlap

    def _query_features(self, body_n: np.ndarray, starts: np.ndarray) -> np.ndarray:
        """(T, 264) normalised body + window starts -> (W, F) raw window features."""
        offs = np.arange(0, self.span, self.frame_step)
        idx = np.minimum(starts[:, None] + offs, len(body_n) - 1)
        return body_n[idx].reshape(len(starts), -1)

    def fit(self, clips: list[Clip], stats: dict) -> "NearestNeighbour":
        from sklearn.neighbors import NearestNeighbors

        self.stats = stats
        usable = [c for c in clips if c.num_frames >= self.span]
        if not usable:
            raise ValueError(f"no training clip has the {self.span} frames a retrieval window needs")
        total = sum(c.num_frames - self.span + 1 for c in usable)
        stride = max(1, math.ceil(total / self.max_windows))
        self._clips = usable
        starts = [np.arange(0, c.num_frames - self.span + 1, stride) for c in usable]
        self._refs = np.concatenate([np.stack([np.full_like(st, ci), st], 1) for ci, st in enumerate(starts)])
        # PCA on a sample of windows, then every window reduced clip by clip
        # (the raw features of a large database would not fit in memory).
        rng = np.random.default_rng(self.seed)
        pick = np.sort(rng.choice(len(self._refs), size=min(len(self._refs), 4096), replace=False))
        sample = []
        for ci in np.unique(self._refs[pick, 0]):
            rows = self._refs[pick][self._refs[pick, 0] == ci, 1]
            sample.append(self._query_features(_normalised(usable[ci].body, stats), rows))
        self.pca = _PCA(self.pca_dim, seed=self.seed).fit(np.concatenate(sample))
        Z = np.concatenate([self.pca.transform(self._query_features(_normalised(c.body, stats), st))
                            for c, st in zip(usable, starts)])
        self.index = NearestNeighbors(n_neighbors=min(self.k, len(Z)), algorithm="kd_tree").fit(Z)
        return self

    def _segment_hands(self, ref: np.ndarray) -> np.ndarray:
        c = self._clips[int(ref[0])]
        a = int(ref[1])
        return M.to_local_state(np.asarray(c.hands[a : a + self.span]), np.asarray(c.body[a : a + self.span]))

    def predict(self, body: np.ndarray) -> np.ndarray:
        T = len(body)
        starts = np.arange(0, T, self.segment)
        # A segment near the end queries the last full window of the clip and
        # uses the retrieved frames at its offset within it.
        qstarts = np.minimum(starts, max(0, T - self.span))
        offs = starts - qstarts
        q = self.pca.transform(self._query_features(_normalised(body, self.stats), qstarts).astype(np.float32))
        dist, nbr = self.index.kneighbors(q)  # (S, k)
        S, K = nbr.shape
        cache: dict[int, np.ndarray] = {}

        def frames_of(s: int, i: int) -> np.ndarray:
            """segment + overlap frames of candidate i for segment s (local hand state)."""
            if int(i) not in cache:
                cache[int(i)] = self._segment_hands(self._refs[int(i)])
            idx = np.minimum(np.arange(offs[s], offs[s] + self.span), self.span - 1)
            return cache[int(i)][idx]

        # Viterbi over the k candidates per segment: match + transition cost.
        d_scale = max(float(np.median(dist)), 1e-6)
        cost = dist[0] / d_scale
        back = np.zeros((S, K), dtype=np.int64)
        trans_all = []
        for s in range(1, S):
            tails = np.stack([frames_of(s - 1, i)[self.segment :] for i in nbr[s - 1]])  # (K, overlap, 32, 6)
            heads = np.stack([frames_of(s, i)[: self.overlap] for i in nbr[s]])
            trans_all.append(np.abs(tails[:, None] - heads[None]).mean(axis=(2, 3, 4)) if self.overlap else np.zeros((K, K)))
        t_scale = max(float(np.median(np.concatenate([t.ravel() for t in trans_all]))), 1e-6) if trans_all else 1.0
        for s in range(1, S):
            total = cost[:, None] + self.transition_weight * trans_all[s - 1] / t_scale
            back[s] = total.argmin(0)
            cost = total.min(0) + dist[s] / d_scale
        path = np.zeros(S, dtype=np.int64)
        path[-1] = int(cost.argmin())
        for s in range(S - 1, 0, -1):
            path[s - 1] = back[s, path[s]]
        # Stitch: each segment's frames, cross-faded with the previous
        # candidate's overlap frames at the join.
        out = np.zeros((S * self.segment + self.overlap, 32, 6), dtype=np.float64)
        ramp = (np.arange(1, self.overlap + 1) / (self.overlap + 1))[:, None, None]
        prev_tail = None
        for s in range(S):
            h = frames_of(s, nbr[s, path[s]]).astype(np.float64)
            a = s * self.segment
            seg = h[: self.segment].copy()
            if prev_tail is not None and self.overlap > 0:
                seg[: self.overlap] = (1 - ramp) * prev_tail + ramp * seg[: self.overlap]
            out[a : a + self.segment] = seg
            prev_tail = h[self.segment :]
        local = M.orthonormalize(out[:T])
        return M.from_local_state(local, body)


# --------------------------------------------------------------------------- regression


@dataclass(frozen=True)
class RegressorConfig:
    hidden: int = 64
    kernel: int = 5
    dilations: tuple[int, ...] = (1, 2, 4, 1)
    dropout: float = 0.1

    @classmethod
    def from_dict(cls, d: dict) -> "RegressorConfig":
        d = dict(d)
        if "dilations" in d:
            d["dilations"] = tuple(d["dilations"])
        return cls(**d)


class _ResBlock(nn.Module):
    def __init__(self, h: int, k: int, dil: int, dropout: float):
        super().__init__()
        self.conv = nn.Conv1d(h, h, k, padding=dil * (k // 2), dilation=dil)
        self.mix = nn.Conv1d(h, h, 1)
        self.act = nn.GELU()
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.mix(self.drop(self.act(self.conv(self.act(x)))))


class Body2HandsNet(nn.Module):
    """(B, T, 264) normalised body -> (B, T, 192) local hand state (wrists in the
    forearm frame, as Body2Hands predicts local joint rotations; non-causal,
    fully convolutional)."""

    def __init__(self, cfg: RegressorConfig = RegressorConfig()):
        super().__init__()
        self.cfg = cfg
        self.inp = nn.Conv1d(BODY_IN, cfg.hidden, 1)
        self.blocks = nn.Sequential(*[_ResBlock(cfg.hidden, cfg.kernel, d, cfg.dropout) for d in cfg.dilations])
        self.out = nn.Conv1d(cfg.hidden, HAND_DIM, 1)
        base = torch.from_numpy(rot.identity_r6d((32,)).reshape(-1))
        self.register_buffer("bias_pose", base.clone())  # replaced by the training mean at fit

    def forward(self, body: torch.Tensor) -> torch.Tensor:
        h = self.blocks(self.inp(body.transpose(1, 2)))
        return self.out(h).transpose(1, 2) + self.bias_pose


REGRESSOR_FORMAT = "handprior-body2hands-regressor"


class Body2HandsRegressor(Baseline):
    name, label = "regressor", "Body2Hands-like regressor"

    def __init__(self, steps: int = 1200, batch_size: int = 32, window: int = 64, lr: float = 2e-3, seed: int = 0,
                 cache_dir: str | Path | None = None, data_dir: str | Path | None = None,
                 config: RegressorConfig = RegressorConfig(), log=None):
        self.steps, self.batch_size, self.window, self.lr, self.seed = steps, batch_size, window, lr, seed
        self.cache_dir = Path(cache_dir) if cache_dir else None
        self.data_dir = data_dir
        self.config, self.log = config, log
        self.net: Body2HandsNet | None = None
        self.meta: dict = {}

    def _try_cache(self, fingerprint: str | None) -> bool:
        if self.cache_dir is None or not (self.cache_dir / "regressor.json").is_file():
            return False
        try:
            doc = json.loads((self.cache_dir / "regressor.json").read_text())
            w = self.cache_dir / "regressor.safetensors"
            if doc.get("format") != REGRESSOR_FORMAT or sha256_file(w) != doc.get("sha256"):
                return False
            meta = doc.get("meta", {})
            if fingerprint is None or meta.get("data_fingerprint") != fingerprint or int(meta.get("steps", 0)) < self.steps:
                return False
            net = Body2HandsNet(RegressorConfig.from_dict(doc["config"]))
            net.load_state_dict(load_file(str(w)), strict=True)
        except (OSError, ValueError, KeyError, RuntimeError):
            return False
        self.net, self.meta = net.eval(), {**meta, "source": f"cached in {self.cache_dir}"}
        return True

    def fit(self, clips: list[Clip], stats: dict) -> "Body2HandsRegressor":
        self.stats = stats
        fp = data_fingerprint(self.data_dir) if self.data_dir is not None else None
        if self._try_cache(fp):
            return self
        t0 = time.perf_counter()
        usable = [c for c in clips if c.num_frames >= 8]
        if not usable:
            raise ValueError("no training clip long enough for the regressor")
        rng = np.random.default_rng(self.seed)
        torch.manual_seed(self.seed)
        net = Body2HandsNet(self.config)
        lengths = np.array([c.num_frames for c in usable], dtype=np.float64)
        probs = lengths / lengths.sum()
        # Output bias = the mean training hand state, so training starts at the mean pose.
        sample = np.concatenate([M.to_local_state(np.asarray(c.hands[:: max(1, c.num_frames // 50)]),
                                                  np.asarray(c.body[:: max(1, c.num_frames // 50)])) for c in usable])
        sample = sample.reshape(-1, HAND_DIM)
        net.bias_pose.copy_(torch.from_numpy(sample.mean(0).astype(np.float32)))
        opt = torch.optim.AdamW(net.parameters(), lr=self.lr, weight_decay=1e-4)
        W = self.window
        net.train()
        loss_v = float("nan")
        for step in range(self.steps):
            for g in opt.param_groups:
                g["lr"] = self.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * step / max(1, self.steps))))
            xs, ys = [], []
            for ci in rng.choice(len(usable), self.batch_size, p=probs):
                c = usable[ci]
                w = min(W, c.num_frames)
                a = int(rng.integers(0, c.num_frames - w + 1))
                x = _normalised(c.body[a : a + w], stats)
                y = M.to_local_state(np.asarray(c.hands[a : a + w]), np.asarray(c.body[a : a + w])).reshape(w, HAND_DIM)
                if w < W:  # pad short clips by repeating the last frame
                    x = np.concatenate([x, np.repeat(x[-1:], W - w, 0)])
                    y = np.concatenate([y, np.repeat(y[-1:], W - w, 0)])
                xs.append(x)
                ys.append(y)
            x, y = torch.from_numpy(np.stack(xs)), torch.from_numpy(np.stack(ys))
            loss = (net(x) - y).abs().mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            loss_v = float(loss.detach())
        self.net = net.eval()
        self.meta = {"data_fingerprint": fp, "steps": self.steps, "batch_size": self.batch_size, "window": W,
                     "loss": loss_v, "train_seconds": round(time.perf_counter() - t0, 2), "source": "trained",
                     "parameters": sum(p.numel() for p in net.parameters())}
        if self.cache_dir is not None:
            self.cache_dir.mkdir(parents=True, exist_ok=True)
            w = self.cache_dir / "regressor.safetensors"
            save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(w))
            doc = {"format": REGRESSOR_FORMAT, "config": asdict(self.config), "sha256": sha256_file(w), "meta": self.meta}
            (self.cache_dir / "regressor.json").write_text(json.dumps(doc, indent=1) + "\n")
        return self

    @torch.no_grad()
    def predict(self, body: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(_normalised(body, self.stats))[None]
        y = self.net(x)[0].numpy().reshape(len(body), 32, 6)
        return M.from_local_state(M.orthonormalize(y), body)
