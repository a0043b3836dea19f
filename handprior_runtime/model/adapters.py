"""Semantically-layered control adapters on the frozen prior (paper 3.5-3.6).

The paper's equation, for each chosen stage l of the prior::

    eps_hat(x_n^(tau), ...)_l = eps_theta(x_n^(tau), ...)_l + tanh(gamma_l) * phi_l(x_n^(tau), c)

Here "stage l" is transformer block l of :class:`~handprior_runtime.model.network.HandPrior`:
the residual is added to that block's output hand tokens (the last L tokens),
through the optional ``adapter`` hook of :meth:`HandPrior.denoise`. gamma_l
starts at 0, so an untrained adapter IS the prior. A layer mask picks the
stages: attributes go into the last two blocks (hand-local), text into all.

phi_l(h, c) = W_out silu(W_h LN(h) + W_c c + b): the hand tokens at that stage
(which carry x^(tau) and the diffusion step) and the control embedding c.

Controls per row of a batch (:class:`ControlBatch`): each row is OFF (no
adapter: bit-exactly the prior for that row), NULL (the learned null control
embedding: the control-unconditional branch of classifier-free guidance, and
what training feeds when it drops the control) or ON (its own control vector).
Guidance over the control has its own scale (:func:`combine_guidance`).

Files (:func:`save_adapter` / :func:`load_adapter`): ``adapter.safetensors``
(weights) and ``adapter.json`` (config, calibration, the SHA-256 of the prior
checkpoint's weights it was trained on, and of its own weights). Loading on any
other prior raises :class:`AdapterPriorMismatch`.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Mapping

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from handprior_runtime.data import attributes as attr
from handprior_runtime.model.artifact_files import (
    atomic_write_text,
    load_weights,
    read_format_json,
    sha256_file,
    write_weights,
)

FORMAT = "handprior-control-adapter"
FORMAT_VERSION = 1
WEIGHTS_FILE = "adapter.safetensors"
CONFIG_FILE = "adapter.json"
KINDS = ("attribute", "text")
TEXT_EMBED_DIM = 384  # all-MiniLM-L6-v2 (model/text_encoder.py)

# Row states of a ControlBatch.
OFF, NULL, ON = 0, 1, 2


class AdapterError(RuntimeError):
    """An adapter file is missing, malformed, or fails its checksum."""


class AdapterPriorMismatch(AdapterError):
    """The adapter was trained on another prior than the one it is loaded onto."""


class ControlError(ValueError):
    """A control request is invalid (unknown attribute, level out of range, ...)."""


def default_layers(kind: str, num_layers: int) -> tuple[int, ...]:
    """The paper's layer masks: attributes into the last two stages, text into all."""
    if kind == "attribute":
        return tuple(range(max(0, num_layers - 2), num_layers))
    if kind == "text":
        return tuple(range(num_layers))
    raise ControlError(f"control kind must be one of {', '.join(KINDS)}, got {kind!r}")


@dataclass(frozen=True)
class AdapterConfig:
    """Architecture of one adapter (stored in adapter.json)."""

    kind: str  # "attribute" or "text"
    latent_dim: int  # the prior's token width d
    num_layers: int  # the prior's number of blocks
    layers: tuple[int, ...]  # the stages that receive the control (the layer mask)
    window_frames: int  # the prior's L: the hand tokens are the last L of a block's output
    embed_dim: int = 128  # width of the control embedding c
    hidden: int = 64  # hidden width of each phi_l
    attributes: tuple[str, ...] = attr.ATTRIBUTES  # attribute kind only
    levels: int = attr.DEFAULT_LEVELS  # K, attribute kind only
    text_dim: int = TEXT_EMBED_DIM  # text kind only

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if not self.layers or len(set(self.layers)) != len(self.layers):
            raise ValueError(f"layers must be distinct stage indices, got {self.layers}")
        if min(self.layers) < 0 or max(self.layers) >= self.num_layers:
            raise ValueError(f"layers {self.layers} outside the prior's {self.num_layers} stages")
        unknown = [a for a in self.attributes if a not in attr.ATTRIBUTES]
        if unknown:
            raise ValueError(f"unknown attribute(s) {unknown}; known: {', '.join(attr.ATTRIBUTES)}")
        if self.levels < 2:
            raise ValueError("levels must be >= 2")

    @classmethod
    def for_prior(cls, kind: str, prior_config, **changes) -> "AdapterConfig":
        layers = changes.pop("layers", None) or default_layers(kind, prior_config.num_layers)
        return cls(kind=kind, latent_dim=prior_config.latent_dim, num_layers=prior_config.num_layers,
                   layers=tuple(layers), window_frames=prior_config.window_frames, **changes)

    @property
    def slots(self) -> tuple[tuple[str, str], ...]:
        """(attribute, side) pairs of an attribute control vector, in order."""
        return tuple((a, s) for a in self.attributes for s in attr.SIDES)

    @property
    def control_dim(self) -> int:
        """Length of the control vector: per slot K soft-level weights + a presence bit; or the text embedding."""
        return len(self.slots) * (self.levels + 1) if self.kind == "attribute" else self.text_dim

    def to_dict(self) -> dict:
        d = asdict(self)
        d["layers"], d["attributes"] = list(self.layers), list(self.attributes)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "AdapterConfig":
        d = dict(d)
        d["layers"] = tuple(d["layers"])
        d["attributes"] = tuple(d.get("attributes", attr.ATTRIBUTES))
        return cls(**d)


class Phi(nn.Module):
    """phi_l(h, c) = W_out silu(W_h LN(h) + W_c c + b)."""

    def __init__(self, d: int, e: int, hidden: int):
        super().__init__()
        self.norm = nn.LayerNorm(d, elementwise_affine=False)
        self.w_h = nn.Linear(d, hidden, bias=False)
        self.w_c = nn.Linear(e, hidden)
        self.w_out = nn.Linear(hidden, d)

    def forward(self, hand: torch.Tensor, c_proj: torch.Tensor) -> torch.Tensor:
        """hand (B, L, d), c_proj = w_c(c) (B, hidden) -> (B, L, d)."""
        return self.w_out(F.silu(self.w_h(self.norm(hand)) + c_proj[:, None]))


class ControlAdapter(nn.Module):
    """The adapter's parameters: control encoder, null control embedding, phi_l and gamma_l."""

    def __init__(self, config: AdapterConfig):
        super().__init__()
        self.config = config
        e = config.embed_dim
        self.encoder = nn.Sequential(nn.Linear(config.control_dim, e), nn.SiLU(), nn.Linear(e, e))
        self.null_control = nn.Parameter(torch.randn(e) * 0.02)
        self.phi = nn.ModuleList(Phi(config.latent_dim, e, config.hidden) for _ in config.layers)
        self.gamma = nn.Parameter(torch.zeros(len(config.layers)))  # tanh(0) = 0: starts as the prior

    def embed(self, control: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """control (B, control_dim), state (B,) -> c (B, e); NULL rows get the null embedding."""
        c = self.encoder(control.to(self.null_control.dtype))
        return torch.where((state == NULL)[:, None], self.null_control.expand_as(c), c)

    def bind(self, controls: "ControlBatch") -> "AdapterHook":
        """The per-window part (control embedding and its projections), as the denoiser hook."""
        state = controls.state.to(self.gamma.device)
        c = self.embed(controls.vectors.to(self.gamma.device), state)
        return AdapterHook(self, {l: j for j, l in enumerate(self.config.layers)},
                           [p.w_c(c) for p in self.phi], state != OFF)


class AdapterHook:
    """``hook(i, h) -> h``: what :meth:`HandPrior.denoise` calls after block i."""

    def __init__(self, adapter: ControlAdapter, slot: dict[int, int], c_proj: list[torch.Tensor], active: torch.Tensor):
        self.adapter, self.slot, self.c_proj, self.active = adapter, slot, c_proj, active

    def __call__(self, layer: int, h: torch.Tensor) -> torch.Tensor:
        j = self.slot.get(layer)
        if j is None:
            return h
        window = self.adapter.config.window_frames  # the hand tokens are the last L
        hand = h[:, -window:]
        r = torch.tanh(self.adapter.gamma[j]) * self.adapter.phi[j](hand, self.c_proj[j])
        # OFF rows keep the prior's tokens bit for bit (torch.where, not a multiply by 0).
        hand = torch.where(self.active[:, None, None], hand + r, hand)
        return hand if h.shape[1] == window else torch.cat([h[:, :-window], hand], dim=1)


# --------------------------------------------------------------------------- controls


@dataclass
class ControlBatch:
    """Per-row controls of a batch: ``vectors`` (B, control_dim) and ``state`` (B,) long (OFF / NULL / ON)."""

    vectors: torch.Tensor
    state: torch.Tensor

    @staticmethod
    def off(batch: int, control_dim: int) -> "ControlBatch":
        return ControlBatch(torch.zeros(batch, control_dim), torch.full((batch,), OFF, dtype=torch.long))

    @staticmethod
    def stack(rows: "list[np.ndarray | None]", control_dim: int) -> "ControlBatch":
        """One row per entry: a control vector (ON) or None (OFF)."""
        vec = torch.zeros(len(rows), control_dim)
        state = torch.full((len(rows),), OFF, dtype=torch.long)
        for i, r in enumerate(rows):
            if r is not None:
                vec[i] = torch.as_tensor(np.asarray(r, dtype=np.float32))
                state[i] = ON
        return ControlBatch(vec, state)

    def as_null(self) -> "ControlBatch":
        """The control-unconditional branch: ON rows become NULL, OFF rows stay OFF."""
        return ControlBatch(self.vectors, torch.where(self.state == ON, torch.full_like(self.state, NULL), self.state))

    @staticmethod
    def cat(batches: "list[ControlBatch]") -> "ControlBatch":
        return ControlBatch(torch.cat([b.vectors for b in batches]), torch.cat([b.state for b in batches]))


def parse_attribute_request(values: Mapping[str, float], config: AdapterConfig) -> dict[tuple[str, str], float]:
    """``{"fist": 0.8, "spread_left": 0.2}`` -> {(attribute, side): value}. ``name`` sets both
    hands, ``name_left`` / ``name_right`` one. Values are calibrated levels in [0, 1]."""
    if config.kind != "attribute":
        raise ControlError("this adapter takes text, not attributes")
    if not values:
        raise ControlError("an attribute control needs at least one attribute")
    out: dict[tuple[str, str], float] = {}
    for key, value in values.items():
        name, _, side = str(key).partition("_")
        if name not in config.attributes or side not in ("",) + attr.SIDES:
            raise ControlError(f"unknown attribute {key!r}; known: "
                               + ", ".join(f"{a}, {a}_left, {a}_right" for a in config.attributes))
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise ControlError(f"attribute {key!r} must be a number in [0, 1], got {value!r}") from None
        if not (math.isfinite(v) and 0.0 <= v <= 1.0):
            raise ControlError(f"attribute {key!r} must be in [0, 1], got {value!r}")
        for s in ((side,) if side else attr.SIDES):
            out[(name, s)] = v
    return out


def attribute_vector(values: Mapping[str, float] | Mapping[tuple[str, str], float], config: AdapterConfig) -> np.ndarray:
    """The control vector of an attribute request (see :func:`parse_attribute_request`);
    slots not requested are absent (presence bit 0)."""
    req = values if values and all(isinstance(k, tuple) for k in values) else parse_attribute_request(values, config)
    K = config.levels
    vec = np.zeros(config.control_dim, dtype=np.float32)
    for i, slot in enumerate(config.slots):
        if slot in req:
            vec[i * (K + 1) : i * (K + 1) + K] = attr.soft_level_encoding(req[slot], K)
            vec[i * (K + 1) + K] = 1.0
    return vec


def attribute_vectors_from_levels(levels: torch.Tensor, present: torch.Tensor, config: AdapterConfig) -> torch.Tensor:
    """Training form: levels (B, slots) long, present (B, slots) bool -> (B, control_dim) one-hot vectors."""
    K = config.levels
    onehot = F.one_hot(levels.clamp(0, K - 1), K).float() * present[..., None]
    return torch.cat([onehot, present[..., None].float()], -1).flatten(1)


# --------------------------------------------------------------------------- guidance


def combine_guidance(x_uncond: torch.Tensor, x_body: torch.Tensor, x_control: torch.Tensor,
                     body_scale, control_scale) -> torch.Tensor:
    """Classifier-free guidance over body and control, each with its own scale::

        x = x_uncond + s_body (x_body - x_uncond) + s_control (x_control - x_body)

    x_uncond: body and control null; x_body: body given, control null; x_control:
    both given. Scales are floats or (B,) tensors. With s_control = 1 and OFF rows
    (where x_control == x_body) this is exactly the prior's body guidance.
    """
    def b(s):
        s = torch.as_tensor(s, dtype=x_body.dtype, device=x_body.device)
        return s.view(-1, *([1] * (x_body.dim() - 1))) if s.dim() else s

    return x_uncond + b(body_scale) * (x_body - x_uncond) + b(control_scale) * (x_control - x_body)


def adapted_denoiser(prior, cond, null_cond, adapter: ControlAdapter | None, controls: ControlBatch | None,
                     body_scale: float = 1.0, control_scale: float = 1.0) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """A ``denoise(x_t, t) -> x0`` for :func:`handprior_runtime.engine.samplers.sample`, with the
    adapter and both guidances in one batched prior call (up to 3B rows: uncond, body, control).

    cond / null_cond: :class:`Condition` of the batch and its null condition (null_cond
    is only used when body_scale != 1). Without an adapter (or with every row OFF)
    it is the prior with body guidance alone.
    """
    if adapter is None or controls is None or not bool((controls.state != OFF).any()):
        if body_scale == 1.0:
            return lambda x, t: prior.denoise(x, t, cond)
        both = type(cond).cat([cond, null_cond])
        def fn(x, t):
            c, u = prior.denoise(torch.cat([x, x]), torch.cat([t, t]), both).chunk(2)
            return u + body_scale * (c - u)
        return fn
    guided_control = control_scale != 1.0
    guided_body = body_scale != 1.0
    branches_c = [cond]
    branch_ctl = [controls]
    if guided_control or guided_body:
        branches_c.append(cond)
        branch_ctl.append(controls.as_null())
    if guided_body:
        branches_c.append(null_cond)
        branch_ctl.append(controls.as_null())
    all_cond = type(cond).cat(branches_c) if len(branches_c) > 1 else cond
    hook = adapter.bind(ControlBatch.cat(branch_ctl))
    n = len(branches_c)

    def fn(x, t):
        out = prior.denoise(x.repeat(n, *([1] * (x.dim() - 1))), t.repeat(n), all_cond, adapter=hook)
        parts = out.chunk(n)
        if n == 1:
            return parts[0]
        x_ctl, x_body = parts[0], parts[1]
        x_unc = parts[2] if n == 3 else x_body
        return combine_guidance(x_unc, x_body, x_ctl, body_scale if guided_body else 1.0, control_scale)

    return fn


# --------------------------------------------------------------------------- files


@dataclass
class LoadedAdapter:
    adapter: ControlAdapter  # eval mode
    config: AdapterConfig
    prior_sha256: str
    calibration: dict[str, attr.AttributeCalibration] = field(default_factory=dict)
    meta: dict = field(default_factory=dict)


def save_adapter(directory: str | Path, adapter: ControlAdapter, prior_sha256: str,
                 calibration: Mapping[str, attr.AttributeCalibration] | None = None, meta: dict | None = None) -> Path:
    """Write ``adapter.safetensors`` + ``adapter.json`` into ``directory`` (atomically replaced)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    digest = write_weights(directory / WEIGHTS_FILE, adapter.state_dict(), FORMAT)
    doc = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "config": adapter.config.to_dict(),
        "prior_sha256": prior_sha256, "sha256": digest,
        "calibration": {k: c.to_dict() for k, c in (calibration or {}).items()},
        "gates": [float(torch.tanh(g)) for g in adapter.gamma.detach().cpu()],
        "meta": dict(meta or {}),
    }
    atomic_write_text(directory / CONFIG_FILE, json.dumps(doc, indent=1) + "\n")
    return directory


def read_adapter_config(directory: str | Path) -> dict:
    return read_format_json(directory, CONFIG_FILE, FORMAT, FORMAT_VERSION, AdapterError, "control adapter")


def load_adapter(directory: str | Path, prior_sha256: str, device: str | torch.device = "cpu") -> LoadedAdapter:
    """Load an adapter for the prior whose weights hash to ``prior_sha256``
    (``LoadedModel.meta["checksum"]``); another prior raises :class:`AdapterPriorMismatch`."""
    directory = Path(directory)
    doc = read_adapter_config(directory)
    if doc.get("prior_sha256") != prior_sha256:
        raise AdapterPriorMismatch(
            f"{directory}: this adapter was trained on the prior with weights sha256 {doc.get('prior_sha256')}, "
            f"not on the loaded prior ({prior_sha256}); retrain it on this prior (handprior train adapter)"
        )
    weights = directory / WEIGHTS_FILE
    if not weights.is_file():
        raise AdapterError(f"{weights}: not found")
    if sha256_file(weights) != doc.get("sha256"):
        raise AdapterError(f"{weights}: sha256 mismatch with {CONFIG_FILE}; the file is corrupted or was modified")
    try:
        config = AdapterConfig.from_dict(doc["config"])
        calibration = {k: attr.AttributeCalibration.from_dict(v) for k, v in doc.get("calibration", {}).items()}
    except (KeyError, TypeError, ValueError) as e:
        raise AdapterError(f"{directory / CONFIG_FILE}: invalid config ({e})") from None
    adapter = load_weights(ControlAdapter(config), weights, AdapterError, CONFIG_FILE, device)
    return LoadedAdapter(adapter, config, prior_sha256, calibration, dict(doc.get("meta", {})))
