"""The body-hand prior: a transformer diffusion denoiser with Kinematic Chain
Cascading Attention (paper sections 3.2-3.3).

Data flow for one window (B streams, ``P`` history frames, ``L`` window frames)::

    body (B, L, 22, 12)  --E_body-->  1 full-body token + 5 chain tokens per frame
    history (B, P, 192)  --E_hist-->  P history tokens
    x_t (B, L, 192)      --Linear-->  L hand tokens (+ the frame's full-body token)

    [P history tokens ; L hand tokens] + sinusoidal PE
        -> N x [ temporal self-attention -> KCCA (hand tokens only) -> FFN ]
        -> Linear -> x0_hat (B, L, 192)

The network is split so that streaming inference pays for the condition once
per window: :meth:`HandPrior.encode_condition` runs the body/history encoders
and every layer's key/value projections of the body tokens (plus the root
token's half of the KCCA gate), returning a :class:`Condition`; then
:meth:`HandPrior.denoise` runs once per diffusion step on those cached tensors.
``forward`` is the two composed, with explicit tensors for export, and
:class:`ConditionEncoder` / :class:`DenoiseStep` are the two halves as separate
exportable modules (plain tensors in and out, no dicts).

Design choices (the paper leaves these open):

- The diffusion step enters through adaptive layer norm (AdaLN: per-block
  shift/scale/gate from the step embedding, DiT style, zero-initialised so the
  net starts as a plain pre-LN transformer) rather than as an added token: it
  conditions every sublayer directly, and costs one small matmul per *sample*
  (not per token) per call, which is ~1% of the step.
- The full-body token of frame ``n`` is *added* to hand token ``n`` rather than
  appended as L more tokens: that keeps the self-attention at P+L = 55 tokens,
  where appending would more than double its cost.
- The 5 chain tokens per frame are the keys/values of KCCA (each level attends
  over its L tokens of the window), or, with ``use_kcca=False``, all 6L body
  tokens are the memory of a plain cross-attention (the paper's ablation).
- In the last block only the hand tokens are carried past the self-attention
  (the history tokens' outputs are never read), saving ~P/(P+L) of that block.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Callable, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from handprior_runtime.core import skeleton as sk
# P history frames, L window frames (at 30 FPS) and the state sizes are the representation's: core/constants.
from handprior_runtime.core.constants import BODY_FEAT_DIM, DIFFUSION_STEPS, HAND_DIM, L, P, ROT6D

NUM_CHAIN_LEVELS = len(sk.CHAIN_LEVELS)  # 5: root, spine, shoulder, arm, forearm


BODY_ROTATIONS = ("local", "global")
WRIST_FRAMES = ("facing", "forearm")

# --------------------------------------------------------------------------- config


@dataclass(frozen=True)
class PriorConfig:
    """Every architecture and CFG-training knob of the prior."""

    latent_dim: int = 128
    num_layers: int = 4
    num_heads: int = 4
    ff_mult: int = 2  # FFN hidden = ff_mult * latent_dim
    dropout: float = 0.1
    gate_hidden: int = 64  # hidden width of the KCCA gate MLP
    num_body_joints: int = sk.NUM_BODY_JOINTS  # 22
    body_feat_dim: int = BODY_FEAT_DIM  # 12
    hand_dim: int = HAND_DIM  # 192
    history_frames: int = P
    window_frames: int = L
    use_kcca: bool = True  # False: plain cross-attention over all 6L body tokens (ablation)
    use_lower_body: bool = True  # False: the full-body token sees the 14 upper-body joints only (ablation)
    # Classifier-free-guidance training (paper 3.4): drop body+history together
    # (replaced by learnable null embeddings) with p_uncond; drop the history only
    # (cold start) with p_drop_history; with p_truncate_future keep only the first
    # k ~ U[1, L] body frames and hold the last known one for the rest, so that
    # low-latency streaming with few known future frames stays in distribution.
    p_uncond: float = 0.1
    p_drop_history: float = 0.1
    p_truncate_future: float = 0.3
    diffusion_steps: int = DIFFUSION_STEPS
    # Representation of the wrist and of the body rotations inside the network
    # (issue 13, chosen by measurement: see README "Wrist representation").
    # body_rotations: "local" feeds the body features' local rotations as they
    # are; "global" composes them down the chain first, so each body token sees
    # its joint's orientation in the facing frame (the forearm's among them).
    # wrist_frame: "facing" predicts the wrist as a global orientation in the
    # facing frame (paper 3.1); "forearm" maps x_t, the history and x0_hat so the
    # network sees and predicts each wrist relative to its forearm. The map is a
    # rotation of each 6D column, so Gaussian noise stays Gaussian and the
    # diffusion, the losses and everything outside the network are unchanged.
    body_rotations: str = "local"
    wrist_frame: str = "facing"
    # null_wrist_frame: the frame a null (CFG) row predicts the wrist in, with
    # wrist_frame="forearm". "facing": a null row knows no arm (the identity), so
    # guidance extrapolates the local wrist away from a facing-frame orientation
    # and a rollout's history carries that on (README, "Where the prior's wrist
    # error comes from"). "forearm": a null row takes its window's forearm frame
    # like a conditional one, so guidance moves the wrist away from the local
    # wrist marginal. It changes no weight: a "facing" checkpoint fine-tunes into it.
    null_wrist_frame: str = "facing"
    # history_wrists: False hides the wrists' rotations of the history from the
    # network (zeros in their place; the fingers' history stays), so the wrist of
    # a window comes from the body alone and a rollout's own wrists cannot feed
    # back into the next window (README, "Where the prior's wrist error comes
    # from": given the captured history its wrist is 14.5 deg off, given its own
    # 22.7). It changes no weight: a checkpoint with wrist history fine-tunes into it.
    # Measured there: better on Bandai (Root Error 22.8 -> 20.9, 17.0 with the
    # arm-aware null), further from the two captured Mixamo clips; not bundled.
    history_wrists: bool = True
    # null_history: the CFG null row keeps its window's history and replaces the
    # body alone, so guidance extrapolates along what the body adds and not along
    # the history too (the paper's null, False, replaces both). Training gives
    # half the null rows their history and half none (the partner of a cold
    # start). It changes no weight. Measured against the paper's null on the same
    # weights (README, "Hands that hold one pose"): no difference beyond the
    # seeds' spread, so the held pose is not the guidance's; not bundled.
    null_history: bool = False
    # A distilled student (model/distillation.py): the classifier-free guidance
    # scale is an input of the denoiser, so one pass gives the guided x0 that the
    # teacher needs a conditional and an unconditional pass for.
    guidance_input: bool = False

    def __post_init__(self) -> None:
        if self.latent_dim % self.num_heads:
            raise ValueError(f"latent_dim {self.latent_dim} must be divisible by num_heads {self.num_heads}")
        if (self.latent_dim // self.num_heads) % 2:
            raise ValueError("the per-head dimension must be even")
        if self.latent_dim % 2:
            raise ValueError("latent_dim must be even (sinusoidal embeddings)")
        if self.num_body_joints != sk.NUM_BODY_JOINTS:
            raise ValueError(f"the template skeleton has {sk.NUM_BODY_JOINTS} body joints")
        if self.num_layers < 1 or self.history_frames < 1 or self.window_frames < 1:
            raise ValueError("num_layers, history_frames and window_frames must be >= 1")
        if self.body_rotations not in BODY_ROTATIONS:
            raise ValueError(f"body_rotations must be one of {BODY_ROTATIONS}, got {self.body_rotations!r}")
        if self.wrist_frame not in WRIST_FRAMES:
            raise ValueError(f"wrist_frame must be one of {WRIST_FRAMES}, got {self.wrist_frame!r}")
        if self.null_wrist_frame not in WRIST_FRAMES:
            raise ValueError(f"null_wrist_frame must be one of {WRIST_FRAMES}, got {self.null_wrist_frame!r}")
        for name in ("p_uncond", "p_drop_history", "p_truncate_future", "dropout"):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {v}")

    @property
    def arm_aware_null(self) -> bool:
        """True when a null (CFG) row predicts the wrist in its window's forearm frame."""
        return self.wrist_frame == "forearm" and self.null_wrist_frame == "forearm"

    @property
    def head_dim(self) -> int:
        return self.latent_dim // self.num_heads

    @property
    def ff_dim(self) -> int:
        return self.ff_mult * self.latent_dim

    @property
    def seq_len(self) -> int:
        return self.history_frames + self.window_frames

    @property
    def num_memory_levels(self) -> int:
        """Key/value groups per layer: the 5 chain levels (KCCA) or 1 group of 6L tokens."""
        return NUM_CHAIN_LEVELS if self.use_kcca else 1

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "PriorConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown PriorConfig keys: {sorted(unknown)}")
        return cls(**d)

    def replace(self, **changes) -> "PriorConfig":
        return replace(self, **changes)

    def architecture(self) -> dict:
        """The fields that shape the weights: two configs equal here share checkpoints."""
        return {k: v for k, v in self.to_dict().items() if k not in TRAINING_FIELDS}


# PriorConfig fields that change how the network is trained or run, not its weights:
# a checkpoint of one setting fine-tunes into another (``train prior --init``).
TRAINING_FIELDS = frozenset({"dropout", "p_uncond", "p_drop_history", "p_truncate_future", "null_wrist_frame",
                             "history_wrists", "null_history"})


# The wrist relative to its forearm and body orientations in the facing frame:
# 900-step runs on the captured-wrist build gave a wrist error of 21.2 deg
# (forearm, local or global body rotations alike) against 29.5 for the paper's
# facing-frame wrist and 33.0 for a straight wrist; global body rotations had the
# lowest validation loss (0.1123 / 0.1133 / 0.1443). README "Wrist representation".
_REPRESENTATION = {"wrist_frame": "forearm", "body_rotations": "global", "null_wrist_frame": "forearm"}

CONFIGS: dict[str, PriorConfig] = {
    # The paper's configuration (latent 256).
    "paper": PriorConfig(latent_dim=256, num_layers=4, num_heads=4, ff_mult=4, dropout=0.1, gate_hidden=128,
                         **_REPRESENTATION),
    # Small and fast: one denoise call at batch 2 in a few ms on 2 CPU cores.
    "default": PriorConfig(latent_dim=128, num_layers=4, num_heads=4, ff_mult=2, dropout=0.1, gate_hidden=64,
                           **_REPRESENTATION),
    # For tests.
    "tiny": PriorConfig(latent_dim=32, num_layers=2, num_heads=2, ff_mult=2, dropout=0.0, gate_hidden=16),
}


def get_config(name_or_config: str | PriorConfig | dict) -> PriorConfig:
    if isinstance(name_or_config, PriorConfig):
        return name_or_config
    if isinstance(name_or_config, dict):
        return PriorConfig.from_dict(name_or_config)
    try:
        return CONFIGS[name_or_config]
    except KeyError:
        raise KeyError(f"unknown prior config {name_or_config!r}; known: {sorted(CONFIGS)}") from None


# --------------------------------------------------------------------------- helpers


def sinusoidal_embedding(positions: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """(...,) float/int positions -> (..., dim) [sin | cos] embedding."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=positions.device) / half)
    args = positions.to(torch.float32)[..., None] * freqs
    return torch.cat([torch.sin(args), torch.cos(args)], dim=-1)


class MLP(nn.Module):
    """Linear -> SiLU -> Linear."""

    def __init__(self, d_in: int, d_hidden: int, d_out: int):
        super().__init__()
        self.fc1 = nn.Linear(d_in, d_hidden)
        self.fc2 = nn.Linear(d_hidden, d_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.silu(self.fc1(x)))


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    # x (B, S, d); shift/scale (B, d)
    return x * (1.0 + scale[:, None]) + shift[:, None]


def hold_future(body: torch.Tensor, known: torch.Tensor) -> torch.Tensor:
    """Keep the first ``known[b]`` frames of each window and repeat the last known
    one over the rest (how streaming pads body frames not yet seen).

    body: (B, L, J, F); known: (B,) long in [1, L]. Returns (B, L, J, F).
    """
    Lw = body.shape[1]
    frame = torch.arange(Lw, device=body.device)
    src = torch.minimum(frame[None, :], (known.clamp(1, Lw) - 1)[:, None])  # (B, L)
    return torch.gather(body, 1, src[:, :, None, None].expand_as(body))


def sample_condition_masks(
    config: PriorConfig, batch: int, generator: torch.Generator | None = None, device="cpu"
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The CFG-training condition drops for one batch.

    Returns ``keep`` (B,) bool (False: body and history replaced by the null
    embeddings, prob. p_uncond), ``keep_history`` (B,) bool (also False with prob.
    p_drop_history among the kept: cold start), and ``known`` (B,) long, the number
    of known body frames (L, or U[1, L] with prob. p_truncate_future); apply it
    with :func:`hold_future`.
    """
    u = torch.rand(3, batch, generator=generator)
    keep = u[0] >= config.p_uncond
    keep_history = keep & (u[1] >= config.p_drop_history)
    if config.null_history:  # half the null rows keep their history
        keep_history = keep_history | (~keep & (u[1] >= 0.5))
    k = torch.randint(1, config.window_frames + 1, (batch,), generator=generator)
    known = torch.where(u[2] < config.p_truncate_future, k, torch.full_like(k, config.window_frames))
    return keep.to(device), keep_history.to(device), known.to(device)


class Condition(NamedTuple):
    """Everything a denoise step needs from the condition, computed once per window.

    hand_cond:      (B, L, d)   full-body token + PE, added to the hand tokens
    history_tokens: (B, P, d)   E_hist(history) (or the null embedding) + PE
    cross_k:        (N, B, H, G, M, dh) per-layer keys of the body memory
    cross_v:        (N, B, H, G, M, dh) per-layer values
    gate_root:      (N, B, L, gate_hidden) per-layer root-token half of the KCCA
                    gate's first layer (bias included); (N, B, L, 0) without KCCA
    wrist_basis:    (B, L, 2, 3, 3) the frame each wrist is predicted in, per window
                    frame: its forearm's orientation in the facing frame
                    (``wrist_frame="forearm"``) or the identity (``"facing"``)

    N layers, H heads, dh head dim; G = 5 chain levels with M = L tokens each
    (KCCA), or G = 1 group of M = 6L body tokens (plain cross-attention).
    """

    hand_cond: torch.Tensor
    history_tokens: torch.Tensor
    cross_k: torch.Tensor
    cross_v: torch.Tensor
    gate_root: torch.Tensor
    wrist_basis: torch.Tensor

    @property
    def batch_size(self) -> int:
        return int(self.hand_cond.shape[0])

    @staticmethod
    def cat(conds: "list[Condition]") -> "Condition":
        """Concatenate along the batch (e.g. [conditional, unconditional] for CFG)."""
        return Condition(*(torch.cat([c[i] for c in conds], CONDITION_BATCH_AXIS[name])
                           for i, name in enumerate(Condition._fields)))

    def index_select(self, index: torch.Tensor) -> "Condition":
        """Rows ``index`` (1-D long) of the batch."""
        return Condition(*(v.index_select(CONDITION_BATCH_AXIS[name], index) for name, v in zip(Condition._fields, self)))

    def with_wrist_basis(self, basis: torch.Tensor) -> "Condition":
        """The same rows predicting their wrists in ``basis`` (B, L, 2, 3, 3)."""
        return self._replace(wrist_basis=basis.to(self.wrist_basis.dtype))

    def repeat(self, n: int) -> "Condition":
        """Each stream ``n`` times in a row (batch b -> rows b*n .. b*n+n-1)."""
        idx = torch.arange(self.batch_size, device=self.hand_cond.device).repeat_interleave(n)
        return self.index_select(idx)


# Batch axis of each condition tensor (the per-layer ones stack layers first).
# The top-level modules of HandPrior.encode_condition (with the blocks' cross.kv
# and cross.gate_root): HandPrior.encoder_parameter_names.
_ENCODER_MODULES = ("body_full", "body_chain", "hist_enc", "cond_norm", "null_body", "null_history")
# Guidance scales of about 1-3 embedded like diffusion steps of about 100-300.
GUIDANCE_EMBED_SCALE = 100.0

CONDITION_BATCH_AXIS = {"hand_cond": 0, "history_tokens": 0, "cross_k": 1, "cross_v": 1, "gate_root": 1, "wrist_basis": 0}


# --------------------------------------------------------------------------- wrist frame

_BODY_PARENTS = tuple(sk.TEMPLATE.parents[: sk.NUM_BODY_JOINTS])
_FOREARMS = (sk.BODY_JOINTS.index("left_elbow"), sk.BODY_JOINTS.index("right_elbow"))


def body_rotation_matrices(body: torch.Tensor) -> torch.Tensor:
    """(..., 22, 12) body features -> (..., 22, 3, 3) their rotations. The 6D
    channels hold two exact columns of a rotation (they are never normalised), so
    the third is their cross product."""
    c1, c2 = body[..., 6:9], body[..., 9:12]
    return torch.stack([c1, c2, torch.linalg.cross(c1, c2)], dim=-1)


def compose_chain(local: torch.Tensor) -> torch.Tensor:
    """(..., 22, 3, 3) body rotations (the pelvis relative to the heading, the rest
    to their parents) -> orientations in the facing frame."""
    out = [local[..., 0, :, :]]
    for j in range(1, local.shape[-3]):
        out.append(out[_BODY_PARENTS[j]] @ local[..., j, :, :])
    return torch.stack(out, dim=-3)


def rotate_wrists(hands: torch.Tensor, basis: torch.Tensor, inverse: bool = False) -> torch.Tensor:
    """(B, T, 192) hand states with each wrist's two 6D columns rotated by ``basis``
    (B, T, 2, 3, 3): facing -> wrist frame with ``inverse`` (R^T c), back without (R c)."""
    B, T = hands.shape[:2]
    x = hands.reshape(B, T, -1, 2, 3)  # (B, T, 32 joints, 2 columns, 3)
    R = basis.transpose(-1, -2) if inverse else basis
    left, right = (torch.einsum("btij,btcj->btci", R[:, :, s], x[:, :, w]) for s, w in enumerate(sk.HAND_WRISTS))
    w0, w1 = sk.HAND_WRISTS
    parts = [x[:, :, :w0], left[:, :, None], x[:, :, w0 + 1 : w1], right[:, :, None], x[:, :, w1 + 1 :]]
    return torch.cat(parts, dim=2).reshape(hands.shape)


def hide_wrists(hands: torch.Tensor) -> torch.Tensor:
    """(B, T, 192) hand states with both wrists' 6D rotations set to zero
    (PriorConfig.history_wrists False); the fingers' are kept."""
    B, T = hands.shape[:2]
    keep = torch.ones(hands.shape[-1] // ROT6D, 1, dtype=hands.dtype, device=hands.device)
    keep[list(sk.HAND_WRISTS)] = 0
    return (hands.reshape(B, T, -1, ROT6D) * keep).reshape(hands.shape)


def with_wrists(target: torch.Tensor, wrists_from: torch.Tensor) -> torch.Tensor:
    """``target`` (B, T, 192) with its two wrists' 6D entries taken from ``wrists_from``."""
    out = target.unflatten(-1, (-1, ROT6D)).clone()
    wrists = list(sk.HAND_WRISTS)
    out[:, :, wrists] = wrists_from.unflatten(-1, (-1, ROT6D))[:, :, wrists]
    return out.flatten(-2)


# --------------------------------------------------------------------------- blocks


class SelfAttention(nn.Module):
    def __init__(self, cfg: PriorConfig):
        super().__init__()
        self.h, self.dh = cfg.num_heads, cfg.head_dim
        self.qkv = nn.Linear(cfg.latent_dim, 3 * cfg.latent_dim)
        self.out = nn.Linear(cfg.latent_dim, cfg.latent_dim)

    def forward(self, x: torch.Tensor, query_from: int = 0) -> torch.Tensor:
        """x (B, S, d) -> (B, S - query_from, d): queries from x[:, query_from:] only."""
        B, S, d = x.shape
        if query_from == 0:
            q, k, v = self.qkv(x).view(B, S, 3, self.h, self.dh).permute(2, 0, 3, 1, 4).unbind(0)
        else:
            w, b = self.qkv.weight, self.qkv.bias
            q = F.linear(x[:, query_from:], w[:d], b[:d]).view(B, S - query_from, self.h, self.dh).transpose(1, 2)
            k, v = F.linear(x, w[d:], b[d:]).view(B, S, 2, self.h, self.dh).permute(2, 0, 3, 1, 4).unbind(0)
        o = F.scaled_dot_product_attention(q, k, v)  # (B, H, Sq, dh)
        return self.out(o.transpose(1, 2).reshape(B, -1, d))


class KCCA(nn.Module):
    """Kinematic Chain Cascading Attention (paper 3.3).

    alpha = Softmax(MLP_gate([Q_n ; c_root,n]))                      (B, L, 5)
    h_out = sum_k alpha_k * Attention(Q_n, c_k)

    where Attention(Q_n, c_k) attends from the hand query at frame n over the L
    tokens of chain level k across the window. The keys/values of the chain
    tokens and the root half of the gate's first layer are precomputed per window
    (:meth:`project_memory`); the gate's query half runs per step.
    """

    def __init__(self, cfg: PriorConfig):
        super().__init__()
        d = cfg.latent_dim
        self.h, self.dh = cfg.num_heads, cfg.head_dim
        self.q = nn.Linear(d, d)
        self.kv = nn.Linear(d, 2 * d)
        self.out = nn.Linear(d, d)
        # MLP_gate([Q ; c_root]) = W2 silu(Wq Q + Wc c_root + b1) + b2, with the
        # first layer split so that the c_root half is computed once per window.
        self.gate_q = nn.Linear(d, cfg.gate_hidden, bias=False)
        self.gate_root = nn.Linear(d, cfg.gate_hidden)
        self.gate_out = nn.Linear(cfg.gate_hidden, NUM_CHAIN_LEVELS)

    def project_memory(self, chain: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """chain (B, 5, L, d) normalised chain tokens -> k, v (B, H, 5, L, dh), gate_root (B, L, gh)."""
        B, G, M, d = chain.shape
        k, v = self.kv(chain).view(B, G, M, 2, self.h, self.dh).permute(3, 0, 4, 1, 2, 5).unbind(0)
        # Contiguous once per window, so that forward's (B, H, 5L, dh) views cost no copy per step.
        return k.contiguous(), v.contiguous(), self.gate_root(chain[:, 0])

    def gate_weights(self, x: torch.Tensor, gate_root: torch.Tensor) -> torch.Tensor:
        """x (B, L, d) normalised hand tokens (the query source), gate_root (B, L, gh) -> alpha (B, L, 5)."""
        return torch.softmax(self.gate_out(F.silu(self.gate_q(x) + gate_root)), dim=-1)

    def forward(self, x, k, v, gate_root):
        """x (B, L, d); k, v (B, H, 5, L, dh); gate_root (B, L, gh) -> (out (B, L, d), alpha (B, L, 5))."""
        B, Lq, d = x.shape
        G, M = k.shape[2], k.shape[3]
        alpha = self.gate_weights(x, gate_root)
        # The 1/sqrt(dh) on the queries (L x dh values) rather than on the scores (L x 5L).
        q = self.q(x).view(B, Lq, self.h, self.dh).transpose(1, 2) * (self.dh**-0.5)  # (B, H, L, dh)
        # The 5 attentions as one: scores over all 5L keys in one matmul, a softmax
        # per level, each level's weights scaled by its alpha, then one matmul over
        # all 5L values gives sum_k alpha_k Attention(Q, c_k) directly (measured
        # faster than 5 small attentions and their weighted sum; same arithmetic).
        scores = torch.matmul(q, k.reshape(B, self.h, G * M, self.dh).transpose(-1, -2))
        w = torch.softmax(scores.view(B, self.h, Lq, G, M), dim=-1)
        a = alpha[:, None, :, :, None]
        # In place where no backward needs the softmax's output: the weights are the
        # largest tensor of a step (B x 4 x 45 x 225), and a second one cost a quarter
        # of the KCCA's time at 64 windows.
        w = w * a if torch.is_grad_enabled() else w.mul_(a)
        o = torch.matmul(w.view(B, self.h, Lq, G * M), v.reshape(B, self.h, G * M, self.dh))  # (B, H, L, dh)
        return self.out(o.transpose(1, 2).reshape(B, Lq, d)), alpha


class CrossAttention(nn.Module):
    """Plain multi-head cross-attention over all 6L body tokens (the no-KCCA ablation)."""

    def __init__(self, cfg: PriorConfig):
        super().__init__()
        d = cfg.latent_dim
        self.h, self.dh = cfg.num_heads, cfg.head_dim
        self.q = nn.Linear(d, d)
        self.kv = nn.Linear(d, 2 * d)
        self.out = nn.Linear(d, d)

    def project_memory(self, tokens: torch.Tensor):
        """tokens (B, 6L, d) -> k, v (B, H, 1, 6L, dh), gate_root (B, L, 0)."""
        B, M, d = tokens.shape
        k, v = self.kv(tokens).view(B, M, 2, self.h, self.dh).permute(2, 0, 3, 1, 4).unbind(0)
        return k.unsqueeze(2), v.unsqueeze(2), tokens.new_zeros(B, M // 6, 0)

    def forward(self, x, k, v, gate_root):
        B, Lq, d = x.shape
        q = self.q(x).view(B, Lq, self.h, self.dh).transpose(1, 2)
        o = F.scaled_dot_product_attention(q, k[:, :, 0], v[:, :, 0])
        return self.out(o.transpose(1, 2).reshape(B, Lq, d)), None


class Block(nn.Module):
    """Pre-LN block with AdaLN: temporal self-attention over [history ; hand],
    body cross-attention (KCCA or plain) for the hand tokens, FFN."""

    NUM_MOD = 9  # (shift, scale, gate) x 3 sublayers

    def __init__(self, cfg: PriorConfig):
        super().__init__()
        d = cfg.latent_dim
        self.P = cfg.history_frames
        self.norm1 = nn.LayerNorm(d, elementwise_affine=False)
        self.attn = SelfAttention(cfg)
        self.norm2 = nn.LayerNorm(d, elementwise_affine=False)
        self.cross = KCCA(cfg) if cfg.use_kcca else CrossAttention(cfg)
        self.norm3 = nn.LayerNorm(d, elementwise_affine=False)
        self.ff = nn.Sequential(nn.Linear(d, cfg.ff_dim), nn.GELU(approximate="tanh"), nn.Linear(cfg.ff_dim, d))
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, h, mod, k, v, gate_root, last: bool = False):
        """h (B, P+L, d) ((B, L, d) returned when ``last``), mod (B, 9, d)."""
        sh1, sc1, g1, sh2, sc2, g2, sh3, sc3, g3 = mod.unbind(1)
        P = self.P
        x = _modulate(self.norm1(h), sh1, sc1)
        if last:  # only the hand tokens' outputs are used after this block
            h = h[:, P:] + (1.0 + g1[:, None]) * self.drop(self.attn(x, query_from=P))
            hand = h
        else:
            h = h + (1.0 + g1[:, None]) * self.drop(self.attn(x))
            hand = h[:, P:]
        xc = _modulate(self.norm2(hand), sh2, sc2)
        c, alpha = self.cross(xc, k, v, gate_root)
        c = (1.0 + g2[:, None]) * self.drop(c)
        h = hand + c if last else h + F.pad(c, (0, 0, P, 0))
        x = _modulate(self.norm3(h), sh3, sc3)
        h = h + (1.0 + g3[:, None]) * self.drop(self.ff(x))
        return h, alpha


# --------------------------------------------------------------------------- the prior


class HandPrior(nn.Module):
    """The body-hand diffusion prior; predicts x0 (paper 3.2)."""

    def __init__(self, config: PriorConfig | str = "default"):
        super().__init__()
        cfg = get_config(config)
        self.config = cfg
        d = cfg.latent_dim
        self.P, self.L = cfg.history_frames, cfg.window_frames

        body_joints = sk.BODY_JOINTS if cfg.use_lower_body else sk.UPPER_BODY_JOINTS
        self.register_buffer("body_index", torch.tensor([sk.BODY_JOINTS.index(n) for n in body_joints]), persistent=False)
        self.chain_index = [list(g) for g in sk.chain_groups()]
        for i, g in enumerate(self.chain_index):
            self.register_buffer(f"chain_index_{i}", torch.tensor(g), persistent=False)
        Fb = cfg.body_feat_dim

        # E_body: 1 full-body token and 5 chain tokens per frame.
        self.body_full = MLP(len(body_joints) * Fb, d, d)
        self.body_chain = nn.ModuleList(MLP(len(g) * Fb, d, d) for g in self.chain_index)
        self.hist_enc = MLP(cfg.hand_dim, d, d)  # E_hist
        self.in_proj = nn.Linear(cfg.hand_dim, d)  # noisy hands -> latent tokens
        self.cond_norm = nn.LayerNorm(d)
        # Learnable null embeddings for CFG: token 0 = full-body, 1..5 = chain levels.
        self.null_body = nn.Parameter(torch.randn(1 + NUM_CHAIN_LEVELS, d) * 0.02)
        self.null_history = nn.Parameter(torch.randn(d) * 0.02)

        self.register_buffer("pos_emb", sinusoidal_embedding(torch.arange(cfg.seq_len), d), persistent=False)
        self.register_buffer(
            "t_freqs", torch.exp(-math.log(10000.0) * torch.arange(d // 2, dtype=torch.float32) / (d // 2)), persistent=False
        )
        self.t_mlp = MLP(d, d, d)
        if cfg.guidance_input:
            # Added to the step embedding before its SiLU; zero-initialised so a
            # student starts as its teacher's conditional branch.
            self.g_mlp = MLP(d, d, d)
            nn.init.zeros_(self.g_mlp.fc2.weight)
            nn.init.zeros_(self.g_mlp.fc2.bias)
        # AdaLN modulation for all blocks and the final norm in one matmul.
        self.modulation = nn.Linear(d, (cfg.num_layers * Block.NUM_MOD + 2) * d)
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)

        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.num_layers))
        self.final_norm = nn.LayerNorm(d, elementwise_affine=False)
        self.out_proj = nn.Linear(d, cfg.hand_dim)

    # ------------------------------------------------------------------ condition

    def encode_condition(
        self,
        body: torch.Tensor,
        history: torch.Tensor,
        keep: torch.Tensor | None = None,
        keep_history: torch.Tensor | None = None,
    ) -> Condition:
        """Run once per window.

        body: (B, L, 22, 12) normalised body features of the window frames.
        history: (B, P, 192) hand states of the P frames before the window
            (or (B, P, 32, 6)).
        keep: (B,) bool, False -> the null condition (body AND history replaced
            by the learnable null embeddings). Default all True.
        keep_history: (B,) bool, False -> history alone replaced (cold start).
            Default = keep; it is ANDed with keep unless the model's null keeps
            its history (``null_history``).
        """
        cfg = self.config
        B = body.shape[0]
        if history.dim() == 4:
            history = history.reshape(B, history.shape[1], -1)
        dev = body.device
        keep = torch.ones(B, dtype=torch.bool, device=dev) if keep is None else keep.to(dev, torch.bool)
        if keep_history is None:
            keep_history = keep
        else:
            keep_history = keep_history.to(dev, torch.bool)
            if not cfg.null_history:  # a null row has no history of its own
                keep_history = keep_history & keep

        if cfg.body_rotations == "global" or cfg.wrist_frame == "forearm":
            orient = compose_chain(body_rotation_matrices(body))  # (B, L, 22, 3, 3)
        eye = torch.eye(3, dtype=body.dtype, device=dev).expand(B, self.L, 2, 3, 3)
        if cfg.wrist_frame == "forearm":
            forearms = orient[:, :, list(_FOREARMS)]
            # A null row keeps its window's forearm frame (arm_aware_null) or
            # predicts in the facing frame.
            wrist_basis = forearms if cfg.arm_aware_null else torch.where(keep[:, None, None, None, None], forearms, eye)
            # The history frames' own forearms are not part of the condition; the
            # window's first frame stands in for them (exact at the seam). A null
            # row that keeps its history (null_history) sees it as its window's
            # conditional row does, so that null_like can share the encoding.
            history = rotate_wrists(history, forearms[:, :1].expand(-1, history.shape[1], -1, -1, -1), inverse=True)
        else:
            wrist_basis = eye
        if not cfg.history_wrists:
            history = hide_wrists(history)
        if cfg.body_rotations == "global":
            body = torch.cat([body[..., :6], orient[..., :2].transpose(-1, -2).flatten(-2)], dim=-1)

        pe_hist, pe_win = self.pos_emb[: self.P], self.pos_emb[self.P :]
        full = self.body_full(body.index_select(2, self.body_index).flatten(2))  # (B, L, d)
        chains = torch.stack(
            [mlp(body.index_select(2, getattr(self, f"chain_index_{i}")).flatten(2)) for i, mlp in enumerate(self.body_chain)],
            dim=1,
        )  # (B, 5, L, d)
        full = torch.where(keep[:, None, None], full, self.null_body[0])
        chains = torch.where(keep[:, None, None, None], chains, self.null_body[1:, None, :])
        hist = self.hist_enc(history)
        hist = torch.where(keep_history[:, None, None], hist, self.null_history)

        hand_cond = full + pe_win
        history_tokens = hist + pe_hist
        chains = self.cond_norm(chains + pe_win)
        if cfg.use_kcca:
            memory = chains  # (B, 5, L, d)
        else:
            memory = torch.cat([self.cond_norm(hand_cond)[:, None], chains], 1).flatten(1, 2)  # (B, 6L, d)
        ks, vs, gs = zip(*(blk.cross.project_memory(memory) for blk in self.blocks))
        return Condition(hand_cond, history_tokens, torch.stack(ks), torch.stack(vs), torch.stack(gs), wrist_basis)

    def null_condition(self, batch: int, device=None, wrist_basis: torch.Tensor | None = None) -> Condition:
        """The unconditional (CFG null) condition for ``batch`` streams.

        wrist_basis: (batch, L, 2, 3, 3) the rows' forearm frames, taken by an
        ``arm_aware_null`` model (None there: the identity, no arm known); every
        other model ignores it. :meth:`null_like` passes a condition's own."""
        cfg = self.config
        device = device if device is not None else self.pos_emb.device
        dtype = self.in_proj.weight.dtype
        body = torch.zeros(batch, self.L, cfg.num_body_joints, cfg.body_feat_dim, device=device, dtype=dtype)
        hist = torch.zeros(batch, self.P, cfg.hand_dim, device=device, dtype=dtype)
        null = self.encode_condition(body, hist, keep=torch.zeros(batch, dtype=torch.bool, device=device))
        if cfg.arm_aware_null:
            basis = wrist_basis if wrist_basis is not None else torch.eye(3, dtype=dtype, device=device).expand_as(null.wrist_basis)
            null = null.with_wrist_basis(basis)
        return null

    def null_like(self, cond: Condition) -> Condition:
        """The null condition for the rows of ``cond``: the CFG partner of each row
        (with ``null_history``, the row's own history tokens)."""
        null = self.null_condition(cond.batch_size, cond.hand_cond.device, wrist_basis=cond.wrist_basis)
        return null._replace(history_tokens=cond.history_tokens) if self.config.null_history else null

    # ------------------------------------------------------------------ denoiser

    def encoder_parameter_names(self) -> list[str]:
        """The parameters :meth:`encode_condition` uses (and :meth:`denoise` does not):
        a student distilled with them frozen shares its teacher's conditions."""
        names = []
        for name, _ in self.named_parameters():
            top = name.split(".")[0]
            if top in _ENCODER_MODULES or (top == "blocks" and name.split(".")[2:4] in (["cross", "kv"], ["cross", "gate_root"])):
                names.append(name)
        return names

    def denoise(self, x_t: torch.Tensor, t: torch.Tensor, cond: Condition, return_gates: bool = False,
                adapter: "Callable[[int, torch.Tensor], torch.Tensor] | None" = None,
                guidance: torch.Tensor | None = None):
        """One denoiser call.

        x_t: (B, L, 192) noisy hands; t: (B,) long diffusion step in [0, T);
        cond: from :meth:`encode_condition` (batch B).
        adapter: optional control hook (paper 3.5), ``adapter(i, h) -> h`` called on
            the tokens after block i (the hand tokens are the last L); see
            :mod:`handprior_runtime.model.adapters`. None: the prior alone.
        guidance: (B,) float guidance scales, for a ``guidance_input`` model only (required there).
        Returns x0_hat (B, L, 192), and with ``return_gates`` also the list of the
        per-layer KCCA gate weights alpha (B, L, 5) (None entries without KCCA).
        """
        cfg = self.config
        B = x_t.shape[0]
        args = t.to(torch.float32)[:, None] * self.t_freqs.float()  # float32 even in a half-precision model
        temb = torch.cat([torch.sin(args), torch.cos(args)], -1).to(self.in_proj.weight.dtype)
        temb = self.t_mlp(temb)
        if cfg.guidance_input:
            if guidance is None:
                raise ValueError("this model takes the guidance scale as an input (a distilled student): pass guidance")
            gargs = guidance.to(torch.float32)[:, None] * GUIDANCE_EMBED_SCALE * self.t_freqs.float()
            temb = temb + self.g_mlp(torch.cat([torch.sin(gargs), torch.cos(gargs)], -1).to(temb.dtype))
        elif guidance is not None:
            raise ValueError("this model does not take a guidance input (it is guided with two branches)")
        temb = F.silu(temb)
        mod = self.modulation(temb).view(B, cfg.num_layers * Block.NUM_MOD + 2, cfg.latent_dim)

        forearm = cfg.wrist_frame == "forearm"
        if forearm:
            x_t = rotate_wrists(x_t, cond.wrist_basis, inverse=True)
        h = torch.cat([cond.history_tokens, self.in_proj(x_t) + cond.hand_cond], dim=1)  # (B, P+L, d)
        gates = []
        n = len(self.blocks)
        for i, blk in enumerate(self.blocks):
            m = mod[:, i * Block.NUM_MOD : (i + 1) * Block.NUM_MOD]
            h, alpha = blk(h, m, cond.cross_k[i], cond.cross_v[i], cond.gate_root[i], last=(i == n - 1))
            if adapter is not None:
                h = adapter(i, h)
            gates.append(alpha)
        h = _modulate(self.final_norm(h), mod[:, -2], mod[:, -1])
        x0 = self.out_proj(h)
        if forearm:
            x0 = rotate_wrists(x0, cond.wrist_basis)
        return (x0, gates) if return_gates else x0

    def forward(
        self,
        x_t: torch.Tensor,  # (B, L, 192) noisy hand window
        t: torch.Tensor,  # (B,) int64 diffusion step in [0, T)
        body: torch.Tensor,  # (B, L, 22, 12) normalised body features
        history: torch.Tensor,  # (B, P, 192) hand history
        cond_mask: torch.Tensor,  # (B,) bool: False -> null condition (CFG)
        history_mask: torch.Tensor | None = None,  # (B,) bool: False -> history dropped (cold start)
    ) -> torch.Tensor:  # (B, L, 192) x0_hat
        return self.denoise(x_t, t, self.encode_condition(body, history, cond_mask, history_mask))


class _ExportWrapper(nn.Module):
    """A half of the prior with plain tensors in and out, for export."""

    def __init__(self, prior: HandPrior):
        super().__init__()
        self.prior = prior
        self.train(prior.training)


class ConditionEncoder(_ExportWrapper):
    """Export wrapper: the per-window half (tensors in, tuple of tensors out)."""

    def forward(
        self,
        body: torch.Tensor,  # (B, L, 22, 12) normalised body features
        history: torch.Tensor,  # (B, P, 192)
        cond_mask: torch.Tensor,  # (B,) bool
        history_mask: torch.Tensor,  # (B,) bool
    ):
        # -> hand_cond (B, L, d), history_tokens (B, P, d), cross_k / cross_v
        #    (N, B, H, G, M, dh), gate_root (N, B, L, gh), wrist_basis (B, L, 2, 3, 3)
        return tuple(self.prior.encode_condition(body, history, cond_mask, history_mask))


class DenoiseStep(_ExportWrapper):
    """Export wrapper: one denoiser call on a precomputed condition."""

    def forward(
        self,
        x_t: torch.Tensor,  # (B, L, 192)
        t: torch.Tensor,  # (B,) int64
        hand_cond: torch.Tensor,  # (B, L, d)
        history_tokens: torch.Tensor,  # (B, P, d)
        cross_k: torch.Tensor,  # (N, B, H, G, M, dh)
        cross_v: torch.Tensor,  # (N, B, H, G, M, dh)
        gate_root: torch.Tensor,  # (N, B, L, gh)  ((N, B, L, 0) without KCCA)
        wrist_basis: torch.Tensor,  # (B, L, 2, 3, 3)
    ) -> torch.Tensor:  # (B, L, 192) x0_hat
        return self.prior.denoise(x_t, t, Condition(hand_cond, history_tokens, cross_k, cross_v, gate_root, wrist_basis))


class GuidedDenoiseStep(_ExportWrapper):
    """Export wrapper: one call of a distilled student, its guidance scale an input."""

    def forward(
        self,
        x_t: torch.Tensor,  # (B, L, 192)
        t: torch.Tensor,  # (B,) int64
        guidance: torch.Tensor,  # (B,) float32 guidance scales
        hand_cond: torch.Tensor,
        history_tokens: torch.Tensor,
        cross_k: torch.Tensor,
        cross_v: torch.Tensor,
        gate_root: torch.Tensor,
        wrist_basis: torch.Tensor,
    ) -> torch.Tensor:  # (B, L, 192) guided x0_hat
        cond = Condition(hand_cond, history_tokens, cross_k, cross_v, gate_root, wrist_basis)
        return self.prior.denoise(x_t, t, cond, guidance=guidance)


# --------------------------------------------------------------------------- cost


def count_parameters(model: nn.Module, trainable_only: bool = False) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)


def denoiser_flops(config: PriorConfig | str, batch: int = 1, guidance_input: bool | None = None) -> int:
    """Analytic FLOPs (2 x multiply-adds of every matmul) of one :meth:`HandPrior.denoise`
    call; elementwise ops, softmax and norms are not counted (as FlopCounterMode).
    ``guidance_input``: count a student's guidance embedding (default: the config's)."""
    c = get_config(config)
    d, N, Ln, S, D = c.latent_dim, c.num_layers, c.window_frames, c.seq_len, c.hand_dim
    macs = 2 * d * d  # step-embedding MLP
    if c.guidance_input if guidance_input is None else guidance_input:
        macs += 2 * d * d  # guidance-embedding MLP
    macs += d * (N * Block.NUM_MOD + 2) * d  # AdaLN modulation
    macs += Ln * D * d  # input projection
    for i in range(N):
        last = i == N - 1
        nq = Ln if last else S
        macs += nq * d * d + S * 2 * d * d  # q, kv projections
        macs += 2 * nq * S * d  # scores + weighted sum
        macs += nq * d * d  # output projection
        macs += 2 * Ln * d * d  # cross q and out projections
        if c.use_kcca:
            macs += NUM_CHAIN_LEVELS * 2 * Ln * Ln * d  # 5 attentions over L keys
            macs += Ln * d * c.gate_hidden + Ln * c.gate_hidden * NUM_CHAIN_LEVELS  # gate
        else:
            macs += 2 * Ln * 6 * Ln * d
        macs += nq * 2 * d * c.ff_dim  # FFN
    macs += Ln * d * D  # output projection
    return int(2 * macs * batch)
