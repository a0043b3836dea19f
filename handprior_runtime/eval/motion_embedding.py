"""The learned hand-motion embedding behind FID and Diversity (paper sec. 4).

A small 1D-convolutional autoencoder over 45-frame windows of the hand state
(32 joints x r6d = 192 numbers per frame, wrists global in the facing frame,
fingers local), trained on the *training* split of a data directory:

    (B, 45, 192) -> normalise -> per-frame Linear 192->H -> Conv1d k5
                 -> 2 x [Conv1d k4 stride 2] -> flatten (H x 11) -> Linear -> z (B, 64)
    z -> Linear (H x 12) -> 2 x [upsample x2, Conv1d k5] -> crop 45 -> per-frame Linear H->192

H = 64: about 0.1 M parameters, ~25 ms per training step of 128 windows on
one CPU core.

The embedding used by the metrics is the latent standardised over the training
windows and scaled by 1/sqrt(D): every dimension has variance 1/D on training
data, so the total variance is 1 and two independent training windows are
sqrt(2) ~ 1.41 apart in expectation (root mean square), whatever the latent
size. FID and Diversity are computed in that space.

Stored like a prior checkpoint (never pickle)::

    DIR/motion_ae.safetensors   weights + normalisation buffers
    DIR/motion_ae.json          {"format", "format_version", "config", "sha256",
                                 "meta": {"data_fingerprint", "steps", "loss", ...}}
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn

from handprior_runtime.model.checkpoint import sha256_file
from handprior_runtime.core.constants import HAND_DIM, HISTORY_FRAMES, WINDOW_FRAMES

FORMAT = "handprior-motion-ae"
FORMAT_VERSION = 1
WEIGHTS_FILE = "motion_ae.safetensors"
CONFIG_FILE = "motion_ae.json"
HISTORY = HISTORY_FRAMES  # a training window starting at s covers frames s+P .. s+P+L-1
WINDOW = WINDOW_FRAMES  # 45 frames per embedded window


class MotionAEError(RuntimeError):
    pass


@dataclass(frozen=True)
class MotionAEConfig:
    input_dim: int = HAND_DIM  # 192
    window: int = WINDOW  # 45
    hidden: int = 64
    latent_dim: int = 64

    @classmethod
    def from_dict(cls, d: dict) -> "MotionAEConfig":
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})


def _down_len(n: int) -> int:
    return (n + 2 - 4) // 2 + 1  # Conv1d(k=4, s=2, p=1)


class MotionAE(nn.Module):
    def __init__(self, cfg: MotionAEConfig = MotionAEConfig()):
        super().__init__()
        self.cfg = cfg
        H = cfg.hidden
        self.enc_len = _down_len(_down_len(cfg.window))
        self.dec_len = math.ceil(cfg.window / 4)
        self.encoder = nn.Sequential(
            nn.Conv1d(cfg.input_dim, H, 1), nn.GELU(),
            nn.Conv1d(H, H, 5, padding=2), nn.GELU(),
            nn.Conv1d(H, H, 4, stride=2, padding=1), nn.GELU(),
            nn.Conv1d(H, H, 4, stride=2, padding=1), nn.GELU(),
        )
        self.to_latent = nn.Linear(H * self.enc_len, cfg.latent_dim)
        self.from_latent = nn.Linear(cfg.latent_dim, H * self.dec_len)
        self.decoder = nn.Sequential(
            nn.GELU(), nn.Upsample(scale_factor=2), nn.Conv1d(H, H, 5, padding=2), nn.GELU(),
            nn.Upsample(scale_factor=2), nn.Conv1d(H, H, 5, padding=2), nn.GELU(),
        )
        self.out = nn.Conv1d(H, cfg.input_dim, 1)
        # Normalisation of the input (per channel) and of the latent (per
        # dimension), filled from the training data; saved with the weights.
        self.register_buffer("in_mean", torch.zeros(cfg.input_dim))
        self.register_buffer("in_std", torch.ones(cfg.input_dim))
        self.register_buffer("z_mean", torch.zeros(cfg.latent_dim))
        self.register_buffer("z_std", torch.ones(cfg.latent_dim))

    def _flat(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 4:  # (B, T, 32, 6)
            x = x.reshape(x.shape[0], x.shape[1], -1)
        if x.shape[1:] != (self.cfg.window, self.cfg.input_dim):
            raise ValueError(f"expected windows (B, {self.cfg.window}, {self.cfg.input_dim}), got {tuple(x.shape)}")
        return x

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 45, 192) or (B, 45, 32, 6) raw hand state -> (B, latent) raw latent."""
        x = (self._flat(x) - self.in_mean) / self.in_std
        h = self.encoder(x.transpose(1, 2))
        return self.to_latent(h.flatten(1))

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """(B, latent) -> (B, 45, 192) in normalised units."""
        h = self.from_latent(z).view(z.shape[0], self.cfg.hidden, self.dec_len)
        h = self.decoder(h)[..., : self.cfg.window]
        return self.out(h).transpose(1, 2)

    def loss(self, x: torch.Tensor) -> torch.Tensor:
        xn = (self._flat(x) - self.in_mean) / self.in_std
        rec = self.decode(self.encode(x))
        vel = (rec[:, 1:] - rec[:, :-1]) - (xn[:, 1:] - xn[:, :-1])
        return F.mse_loss(rec, xn) + vel.abs().mean()

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        """The metric embedding: standardised latent / sqrt(latent_dim)."""
        return (self.encode(x) - self.z_mean) / self.z_std / math.sqrt(self.cfg.latent_dim)


# --------------------------------------------------------------------------- data


def data_fingerprint(data_dir: str | Path) -> str:
    """Identifies a data directory's training split (stats, train windows, a
    strided sample of the hand arrays) so a cached embedding is not reused on
    other data."""
    d = Path(data_dir)
    h = hashlib.sha256()
    h.update((d / "stats.json").read_bytes())
    h.update(np.load(d / "windows_train.npy", allow_pickle=False).tobytes())
    hands = np.load(d / "hands.npy", mmap_mode="r", allow_pickle=False)
    h.update(repr(hands.shape).encode())
    h.update(np.ascontiguousarray(hands[:: max(1, hands.shape[0] // 997)]).tobytes())
    return h.hexdigest()[:32]


class _Windows:
    """Training windows of a data directory's hands (memory-mapped)."""

    def __init__(self, data_dir: str | Path, split: str = "train"):
        d = Path(data_dir)
        self.hands = np.load(d / "hands.npy", mmap_mode="r", allow_pickle=False)
        self.starts = np.asarray(np.load(d / f"windows_{split}.npy", allow_pickle=False), dtype=np.int64) + HISTORY
        if self.starts.size == 0:
            raise MotionAEError(f"{d}: the {split} split has no windows")
        self._off = np.arange(WINDOW)

    def batch(self, idx: np.ndarray) -> np.ndarray:
        frames = (self.starts[idx][:, None] + self._off).reshape(-1)
        return np.asarray(self.hands[frames], dtype=np.float32).reshape(len(idx), WINDOW, HAND_DIM)


# --------------------------------------------------------------------------- training


def train_motion_ae(
    data_dir: str | Path,
    steps: int = 2000,
    batch_size: int = 128,
    lr: float = 1e-3,
    seed: int = 0,
    config: MotionAEConfig = MotionAEConfig(),
    progress: bool = False,
    log=None,
) -> tuple[MotionAE, dict]:
    """Train on the train split of ``data_dir``; returns (model in eval mode, meta)."""
    t0 = time.perf_counter()
    ds = _Windows(data_dir, "train")
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    model = MotionAE(config)
    # Input normalisation from a sample of training frames.
    sample = ds.batch(rng.integers(0, ds.starts.size, min(2048, ds.starts.size))).reshape(-1, config.input_dim)
    model.in_mean.copy_(torch.from_numpy(sample.mean(0)))
    model.in_std.copy_(torch.from_numpy(np.maximum(sample.std(0), 0.05)))
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    model.train()
    loss_v = float("nan")
    for step in range(steps):
        for g in opt.param_groups:
            g["lr"] = lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * step / max(1, steps))))
        x = torch.from_numpy(ds.batch(rng.integers(0, ds.starts.size, batch_size)))
        loss = model.loss(x)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        loss_v = float(loss.detach())
        if log is not None and progress and (step + 1) % max(1, steps // 5) == 0:
            log(f"  motion AE step {step + 1}/{steps}: loss {loss_v:.4f}")
    model.eval()
    # Latent standardisation over (up to 4096) training windows.
    idx = rng.permutation(ds.starts.size)[:4096]
    with torch.no_grad():
        z = torch.cat([model.encode(torch.from_numpy(ds.batch(idx[i : i + 512]))) for i in range(0, len(idx), 512)])
    model.z_mean.copy_(z.mean(0))
    model.z_std.copy_(z.std(0).clamp_min(1e-6) if len(z) > 1 else torch.ones_like(z[0]))
    meta = {
        "data_fingerprint": data_fingerprint(data_dir),
        "data_dir": str(Path(data_dir).resolve()),
        "steps": steps,
        "batch_size": batch_size,
        "seed": seed,
        "loss": loss_v,
        "train_windows": int(ds.starts.size),
        "train_seconds": round(time.perf_counter() - t0, 2),
    }
    return model, meta


def save_motion_ae(directory: str | Path, model: MotionAE, meta: dict) -> Path:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    tmp = directory / f".{WEIGHTS_FILE}.tmp"
    save_file(tensors, str(tmp), metadata={"format": FORMAT})
    tmp.replace(directory / WEIGHTS_FILE)
    doc = {"format": FORMAT, "format_version": FORMAT_VERSION, "config": asdict(model.cfg),
           "sha256": sha256_file(directory / WEIGHTS_FILE), "meta": meta}
    (directory / CONFIG_FILE).write_text(json.dumps(doc, indent=1) + "\n")
    return directory


def load_motion_ae(directory: str | Path) -> tuple[MotionAE, dict]:
    directory = Path(directory)
    cfg_path, w_path = directory / CONFIG_FILE, directory / WEIGHTS_FILE
    if not cfg_path.is_file() or not w_path.is_file():
        raise MotionAEError(f"{directory}: no motion autoencoder ({CONFIG_FILE} + {WEIGHTS_FILE})")
    doc = json.loads(cfg_path.read_text())
    if doc.get("format") != FORMAT or doc.get("format_version") != FORMAT_VERSION:
        raise MotionAEError(f"{cfg_path}: not a {FORMAT} v{FORMAT_VERSION} file")
    if sha256_file(w_path) != doc.get("sha256"):
        raise MotionAEError(f"{w_path}: sha256 mismatch; refusing to load")
    model = MotionAE(MotionAEConfig.from_dict(doc["config"]))
    model.load_state_dict(load_file(str(w_path)), strict=True)
    return model.eval(), dict(doc.get("meta", {}))


def load_or_train(data_dir: str | Path, cache_dir: str | Path | None, given: str | Path | None = None,
                  steps: int = 2000, seed: int = 0, log=print) -> tuple[MotionAE, dict]:
    """``given`` if set (used as is); else the model cached in ``cache_dir`` if it
    was trained on this data with at least ``steps`` steps; else train one on
    the train split of ``data_dir`` (and cache it)."""
    if given is not None:
        model, meta = load_motion_ae(given)
        fp = data_fingerprint(data_dir)
        if meta.get("data_fingerprint") != fp and log:
            log(f"note: the motion autoencoder in {given} was trained on other data")
        return model, {**meta, "source": str(given)}
    fp = data_fingerprint(data_dir)
    if cache_dir is not None and (Path(cache_dir) / CONFIG_FILE).is_file():
        try:
            model, meta = load_motion_ae(cache_dir)
            if meta.get("data_fingerprint") == fp and int(meta.get("steps", 0)) >= steps:
                return model, {**meta, "source": f"cached in {cache_dir}"}
        except (MotionAEError, ValueError, RuntimeError, KeyError):
            pass
    if log:
        log(f"training the FID motion autoencoder on the train split ({steps} steps)")
    model, meta = train_motion_ae(data_dir, steps=steps, seed=seed, progress=True, log=log)
    if cache_dir is not None:
        save_motion_ae(cache_dir, model, meta)
    return model, {**meta, "source": "trained"}


@torch.no_grad()
def embed_windows(model: MotionAE, windows: np.ndarray, batch: int = 1024) -> np.ndarray:
    """(N, 45, 32, 6) or (N, 45, 192) hand windows -> (N, latent) metric embeddings."""
    w = np.asarray(windows, dtype=np.float32)
    if len(w) == 0:
        return np.zeros((0, model.cfg.latent_dim), np.float32)
    return torch.cat([model.embed(torch.from_numpy(w[i : i + batch])) for i in range(0, len(w), batch)]).numpy()


def clip_windows(hands: np.ndarray, window: int = WINDOW) -> np.ndarray:
    """(T, 32, 6) -> (T // window, window, 32, 6): the non-overlapping windows of a clip."""
    n = len(hands) // window
    return np.asarray(hands[: n * window]).reshape(n, window, *hands.shape[1:])
