"""Training of the body-hand prior (paper 3.4), single process or DDP.

:func:`train_prior` is what ``handprior train prior`` calls; every knob of a
run is a field of the one :class:`TrainConfig` (the command's flags are built
from its fields). Layout of ``out_dir``::

    train_config.json  the run's TrainConfig (``--resume`` continues with it)
    checkpoint/        the latest checkpoint (load_checkpoint); the final one at the end
    best/              the checkpoint with the lowest validation loss so far
    state/             resume state: trainer.safetensors (weights, EMA, optimizer
                       tensors) + trainer.json (step, scalars); written only by this trainer
    train_log.jsonl    one JSON record per logged train step / validation
    loss_curve.png     train and validation loss

Reproducibility: every random draw of step ``s`` (batch choice, diffusion
steps, noise, CFG drops, dropout) is derived from ``(seed, s, rank)``, not from
a running RNG state, so a resumed run follows the uninterrupted trajectory.

Distributed: under ``torchrun --nproc_per_node N`` (WORLD_SIZE > 1 in the
environment) the model is wrapped in DistributedDataParallel (NCCL on CUDA,
gloo on CPU); rank r trains on global batches s*N + r (disjoint shards of the
same epoch order), ``batch_size`` is per process, and only rank 0 validates and
writes files.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from handprior_runtime.data.dataset import HandWindowDataset, batch_indices
from handprior_runtime.dataclass_cli import check_choice
from handprior_runtime.engine import samplers
from handprior_runtime.engine.options import SessionOptions
from handprior_runtime.model.checkpoint import load_checkpoint, save_checkpoint
from handprior_runtime.model.diffusion import CosineSchedule
from handprior_runtime.model.losses import REC_NORMS, hand_joint_positions, prior_loss
from handprior_runtime.model.network import (
    CONFIGS,
    WRIST_FRAMES,
    Condition,
    HandPrior,
    PriorConfig,
    count_parameters,
    get_config,
    hold_future,
    sample_condition_masks,
    with_wrists,
)
from handprior_runtime.model.train_state import check_run_dir, load_train_state, save_train_state

STATE_DIR = "state"
CHECKPOINT_DIR = "checkpoint"
BEST_DIR = "best"
LOG_FILE = "train_log.jsonl"
CURVE_FILE = "loss_curve.png"
CONFIG_FILE = "train_config.json"
AMP_MODES = ("auto", "bf16", "fp16", "off")
TRAIN_PARAMS = ("all", "null")  # TrainConfig.train_params
FINGER_SWAP_LOSSES = ("all", "wrists")  # TrainConfig.finger_swap_loss
# The null (CFG) embeddings: what train_params="null" trains.
NULL_PARAMS = frozenset({"null_body", "null_history"})


def _knob(default, help: str, *, fixed: bool = True, choices: tuple | None = None, cli: bool = True):
    """A TrainConfig field. ``help`` is its --help text; ``fixed``: it shapes the
    training trajectory, so a resumed run must keep it; ``choices``: the allowed
    values (also the flag's choices)."""
    return field(default=default, metadata={"help": help, "fixed": fixed, "choices": choices, "cli": cli})


@dataclass(frozen=True)
class TrainConfig:
    """Every knob of a training run, in one place (see the module docstring).

    ``handprior train prior`` builds one flag per field, with these defaults and
    help texts; a run saves its config as ``out_dir/train_config.json`` and a
    resumed run continues with it. The fields marked ``fixed`` (model config,
    batch, optimiser, seed) define the trajectory and cannot change on resume;
    the others (length, logging, validation, device) may.
    """

    config: str | PriorConfig = _knob("default", "model config, a name of network.CONFIGS (Python may pass a "
                                                 "PriorConfig)", choices=tuple(CONFIGS))
    steps: int = _knob(20000, "total optimizer steps of the run (the LR schedule spans them)", fixed=False)
    batch_size: int = _knob(64, "windows per step per process")
    lr: float = _knob(3e-4, "peak learning rate (AdamW)")
    seed: int = _knob(0, "every random draw of step s derives from (seed, s, rank)")
    weight_decay: float = _knob(0.01, "AdamW weight decay (matrices only)")
    warmup_steps: int | None = _knob(None, "linear LR warm-up steps (default: steps / 20, at most 1000)")
    min_lr_ratio: float = _knob(0.05, "the cosine decay ends at this fraction of lr")
    grad_clip: float = _knob(1.0, "gradient norm clip (0: off)")
    ema_decay: float = _knob(0.999, "EMA of the weights, used for validation and the checkpoints (0: off)")
    history_noise: float = _knob(0.0, "std of Gaussian noise added to every entry of the history's 6D rotations: "
                                      "a streaming model is fed its own, imperfect history, and one trained on "
                                      "the captured history only leaned on it (README, 'Where the prior's wrist "
                                      "error comes from')")
    own_history: float = _knob(0.0, "fraction of windows whose history is the model's own: the frames a "
                                    "stream would have committed from the window P to L frames earlier, "
                                    "predicted by the model in training (one pass from noise, no gradient) "
                                    "from that window's body and captured history; on its own history a "
                                    "model trained on the captured one drifts (README, 'Where the prior's "
                                    "wrist error comes from')")
    history_windows: int = _knob(1, "windows of the model's own stream behind an --own-history window's "
                                    "history (more than 1: the history after 1 to this many windows of its "
                                    "own, rollout_history; 1: one window)")
    finger_swap: float = _knob(0.0, "fraction of windows that take another window's fingers, history and window "
                                    "alike, and keep their own body and wrists, so that a history's fingers stop "
                                    "turning the wrist; it also weakens how the fingers follow the body (README, "
                                    "'Wrists apart from the fingers')")
    finger_swap_loss: str = _knob("all", "what of a --finger-swap window is trained: all (its wrists and the other "
                                         "body's fingers) or wrists (its fingers, made for another body, are left "
                                         "out of the loss, so the fingers keep following their own body)",
                                  choices=FINGER_SWAP_LOSSES)
    wrist_weight: float = _knob(1.0, "weight of the wrists' rotations in L_rec against each finger joint's (1: "
                                      "the paper's plain mean; the wrists are 2 of the 32 rotations)")
    rec_norm: str = _knob("l1", "norm of L_rec: l1 (the paper's; the denoiser learns the conditional median, "
                                "which stays in the history's pose), l2 (squared error: the mean the samplers "
                                "assume), or l2-fingers (l2 on the fingers, l1 on the wrists); README, 'Hands "
                                "that hold one pose'. Validation reports the paper's L1",
                          choices=REC_NORMS)
    null_wrist_frame: str | None = _knob(None, "the frame a null (CFG) row predicts its wrist in, overriding the "
                                               "model config's (PriorConfig.null_wrist_frame): forearm (its "
                                               "window's forearm, the default configs') or facing (the identity, "
                                               "as the bundled prior's first stages were trained)",
                                         choices=WRIST_FRAMES)
    history_wrists: bool | None = _knob(None, "whether the network sees the wrists of the history, overriding the "
                                              "model config's (PriorConfig.history_wrists; --no-history-wrists: "
                                              "the window's wrist from the body alone; default: the config's)")
    null_history: bool | None = _knob(None, "whether the null (CFG) row keeps its window's history, overriding "
                                            "the model config's (PriorConfig.null_history; --null-history: "
                                            "guidance along the body alone, not the history; default: the config's)")
    train_params: str = _knob("all", "which weights train: all, or null (the null (CFG) embeddings alone, every "
                                     "window given the null condition; validation too): the conditional branch "
                                     "stays bit-identical, for a change of how the null row works (PriorConfig "
                                     "null_wrist_frame) on an --init checkpoint", choices=TRAIN_PARAMS)
    init: str | None = _knob(None, "start from this checkpoint's weights (fine-tuning; its architecture must be "
                                   "the run's, its training-only fields such as null_wrist_frame may differ); "
                                   "the optimiser, the schedule and the EMA start afresh")
    amp: str = _knob("auto", "mixed precision: auto (bf16, or fp16 with loss scaling, on CUDA; off on CPU)",
                     fixed=False, choices=AMP_MODES)
    val_every: int = _knob(500, "validation period in steps (rank 0, test split; also at the end)", fixed=False)
    ckpt_every: int = _knob(1000, "checkpoint + resume-state period in steps (also at the end)", fixed=False)
    val_batches: int = _knob(8, "test-split batches per validation", fixed=False)
    sample_eval_windows: int = _knob(8, "test windows sampled with full DDPM per validation (0: none)", fixed=False)
    cfg_scale: float = _knob(1.0, "guidance scale of those validation samples", fixed=False)
    log_every: int = _knob(10, "train-loss log period in steps", fixed=False)
    device: str = _knob("auto", "auto (CUDA when present, else CPU), cpu, cuda, cuda:1", fixed=False)
    threads: int | None = _knob(None, "CPU threads (default: cores / processes)", fixed=False)

    def __post_init__(self) -> None:
        if isinstance(self.config, str) and self.config not in CONFIGS:
            raise ValueError(f"config must be one of {', '.join(CONFIGS)} (or a PriorConfig), got {self.config!r}")
        if not isinstance(self.config, (str, PriorConfig)):
            raise ValueError(f"config must be a name or a PriorConfig, got {type(self.config).__name__}")
        for name in ("steps", "batch_size", "val_every", "ckpt_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("val_batches", "sample_eval_windows", "weight_decay", "grad_clip", "history_noise", "wrist_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("own_history", "finger_swap"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if self.history_windows < 1:
            raise ValueError(f"history_windows must be >= 1, got {self.history_windows}")
        if self.warmup_steps is not None and self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {self.warmup_steps}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")
        if not self.lr > 0 or not 0 <= self.min_lr_ratio <= 1 or not 0 <= self.ema_decay < 1:
            raise ValueError(f"need lr > 0, min_lr_ratio in [0, 1] and ema_decay in [0, 1); got {self.lr}, "
                             f"{self.min_lr_ratio}, {self.ema_decay}")
        for name, choices in (("amp", AMP_MODES), ("train_params", TRAIN_PARAMS), ("rec_norm", REC_NORMS),
                              ("finger_swap_loss", FINGER_SWAP_LOSSES)):
            check_choice(name, getattr(self, name), choices)

    @property
    def prior_config(self) -> PriorConfig:
        cfg = get_config(self.config)
        overrides = {name: value for name in ("null_wrist_frame", "history_wrists", "null_history")
                     if (value := getattr(self, name)) is not None}
        return cfg.replace(**overrides)

    @property
    def config_label(self) -> str:
        return self.config if isinstance(self.config, str) else "custom"

    def to_json(self) -> dict:
        doc = asdict(self)
        if isinstance(self.config, PriorConfig):
            doc["config"] = self.config.to_dict()
        return doc

    @classmethod
    def from_json(cls, doc: dict, source: str | Path = "train config") -> "TrainConfig":
        """The inverse of :meth:`to_json`; a bad document raises ValueError naming ``source``."""
        if not isinstance(doc, dict):
            raise ValueError(f"{source}: expected a JSON object of TrainConfig fields")
        unknown = sorted(set(doc) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"{source}: unknown TrainConfig field(s) {', '.join(unknown)}")
        doc = dict(doc)
        if isinstance(doc.get("config"), dict):
            doc["config"] = PriorConfig.from_dict(doc["config"])
        try:
            return cls(**doc)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{source}: {e}") from None

    def changed_fixed_fields(self, other: "TrainConfig") -> list[str]:
        """The ``fixed`` fields (see the class docstring) in which ``other`` differs."""
        return [f.name for f in fields(self) if f.metadata["fixed"]
                and (self.prior_config if f.name == "config" else getattr(self, f.name))
                != (other.prior_config if f.name == "config" else getattr(other, f.name))]


def load_train_config(out_dir: str | Path) -> TrainConfig | None:
    """The TrainConfig a run in ``out_dir`` saved (None where it saved none)."""
    path = Path(out_dir) / CONFIG_FILE
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
    except ValueError as e:
        raise ValueError(f"{path}: cannot be parsed as JSON ({e})") from None
    return TrainConfig.from_json(doc, path)


def _save_train_config(out_dir: Path, config: TrainConfig) -> None:
    fd, tmp = tempfile.mkstemp(dir=out_dir, prefix=f".{CONFIG_FILE}.")
    with os.fdopen(fd, "w") as f:
        f.write(json.dumps(config.to_json(), indent=1) + "\n")
    os.replace(tmp, out_dir / CONFIG_FILE)


@dataclass
class TrainResult:
    out_dir: Path
    checkpoint_dir: Path  # the latest / final checkpoint
    best_dir: Path | None  # lowest validation loss (None without a test split)
    step: int  # optimizer steps done
    train_loss: float | None  # last logged train loss
    best_val_loss: float | None

    @property
    def checkpoint(self) -> Path:
        """Alias of ``checkpoint_dir``."""
        return self.checkpoint_dir


# --------------------------------------------------------------------------- helpers


def derived_seed(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1, dtype=np.uint64)[0] % (2**63 - 1))


def lr_at(step: int, base_lr: float, total_steps: int, warmup_steps: int, min_lr_ratio: float) -> float:
    """Linear warm-up to ``base_lr`` over ``warmup_steps``, then cosine decay to ``min_lr_ratio * base_lr``."""
    if warmup_steps > 0 and step < warmup_steps:
        return base_lr * (step + 1) / warmup_steps
    span = max(1, total_steps - warmup_steps)
    progress = min(1.0, (step - warmup_steps) / span)
    return base_lr * (min_lr_ratio + (1 - min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))


def _resolve_device(device: str | torch.device, local_rank: int) -> torch.device:
    if str(device) == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(device)
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda", local_rank if torch.cuda.device_count() > local_rank else 0)
    return device


def _resolve_amp(amp, device: torch.device) -> torch.dtype | None:
    """None (full precision) or the autocast dtype; mixed precision on CUDA only."""
    if amp in (False, None, "off", "none", "fp32", "no"):
        return None
    if device.type != "cuda":
        if amp in ("auto", True):
            return None
        raise ValueError(f"mixed precision ({amp!r}) is supported on CUDA only")
    if amp in ("auto", True):
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    if amp == "bf16":
        return torch.bfloat16
    if amp == "fp16":
        return torch.float16
    raise ValueError(f"amp must be 'auto', 'bf16', 'fp16' or 'off', got {amp!r}")


def _param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict]:
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            (decay if p.dim() >= 2 and "null" not in name else no_decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def window_batch(ds: HandWindowDataset, idx: np.ndarray, device: torch.device) -> dict[str, torch.Tensor]:
    """The windows ``idx`` of ``ds`` on ``device``, hands flattened per frame."""
    return _on_device(ds.get_batch(idx), ds, device)


def _on_device(b: dict[str, torch.Tensor], ds: HandWindowDataset, device: torch.device) -> dict[str, torch.Tensor]:
    B = b["body"].shape[0]
    return {
        "body": b["body"].to(device, non_blocking=True),
        "wrist": b["body_raw_wrist"].to(device, non_blocking=True),
        "history": b["history"].reshape(B, ds.P, -1).to(device, non_blocking=True),
        "hands": b["hands"].reshape(B, ds.L, -1).to(device, non_blocking=True),
    }


HistoryPredictor = Callable[[torch.Tensor, dict], torch.Tensor]  # (noise (n, L, D), batch of n windows) -> x0


def one_pass(model: HandPrior) -> HistoryPredictor:
    """A prior's prediction of a window from its body and captured history: one
    pass from noise (its conditional mean), in eval mode, without gradient."""
    def predict(noise: torch.Tensor, prev: dict) -> torch.Tensor:
        n = noise.shape[0]
        ones = torch.ones(n, dtype=torch.bool, device=noise.device)
        t = torch.full((n,), model.config.diffusion_steps - 1, dtype=torch.long, device=noise.device)
        was_training = model.training
        model.eval()
        with torch.no_grad():
            x0 = model(noise, t, prev["body"], prev["history"], ones, ones)
        model.train(was_training)
        return x0
    return predict


def own_history(predict: HistoryPredictor, ds: HandWindowDataset, idx: np.ndarray, history: torch.Tensor,
                fraction: float, g: torch.Generator, device: torch.device) -> torch.Tensor:
    """``history`` (B, P, D) with a ``fraction`` of its windows' history replaced
    by what a stream would have fed the model: the frames [c - P, c) of its own
    prediction for the window c frames earlier (c uniform in [P, L], the commits
    whose history comes from one window), made by ``predict`` (a prior:
    :func:`one_pass`; a student: its sampler) from that window's body and
    captured history. Windows whose earlier window would leave their clip keep
    the captured history."""
    B, P, L = len(idx), ds.P, ds.L
    pick = torch.rand(B, generator=g) < fraction
    back = torch.randint(P, L + 1, (B,), generator=g)
    noise = torch.randn(B, L, history.shape[-1], generator=g)
    earlier = ds.earlier_starts(idx, back.numpy())
    rows = np.flatnonzero(pick.numpy() & (earlier >= 0))
    if rows.size == 0:
        return history
    prev = _on_device(ds.batch_at(earlier[rows]), ds, device)
    x0 = predict(noise[rows].to(device), prev)
    frames = (back[rows, None] - P + torch.arange(P)).to(device)  # (n, P) rows of the earlier window
    out = history.clone()
    out[torch.as_tensor(rows, device=device)] = torch.gather(x0, 1, frames[..., None].expand(-1, -1, x0.shape[-1]))
    return out


def rollout_history(predict: HistoryPredictor, ds: HandWindowDataset, idx: np.ndarray, history: torch.Tensor,
                    fraction: float, windows: int, g: torch.Generator, device: torch.device) -> torch.Tensor:
    """:func:`own_history` over several windows: a ``fraction`` of the windows get
    the history a stream would have fed the model after ``k`` windows of its own
    (``k`` uniform in [1, ``windows``], one commit ``c`` uniform in [P, L] per window
    row; ``k`` cut to the windows its clip has room for before it). The stream
    starts ``k c`` frames earlier from the captured history; each of its windows
    is predicted by ``predict`` from its body and the history the previous one
    left (its frames [c - P, c)), as a session commits them. A stream's own
    fingers drift over many windows, not one (README, "How the streamed fingers
    hold one pose"), which one window of rollout does not show the model. Windows
    with no room for one window before them keep the captured history. With
    ``windows`` 1 it is :func:`own_history` (the same draws, so one-window runs
    keep their trajectory)."""
    if windows == 1:
        return own_history(predict, ds, idx, history, fraction, g, device)
    B, P, L = len(idx), ds.P, ds.L
    pick = torch.rand(B, generator=g) < fraction
    commit = torch.randint(P, L + 1, (B,), generator=g)
    depth = torch.randint(1, windows + 1, (B,), generator=g)
    noise = torch.randn(windows, B, L, history.shape[-1], generator=g)
    depth = torch.minimum(depth, torch.from_numpy(ds.frames_into_clip(idx)) // commit)
    rows = np.flatnonzero(pick.numpy() & (depth >= 1).numpy())
    if rows.size == 0:
        return history
    starts = ds.starts[np.asarray(idx, dtype=np.int64)][rows]
    c, k = commit[rows].numpy(), depth[rows].numpy()
    carried = torch.zeros(len(rows), P, history.shape[-1], device=device)
    for i in range(windows):  # aligned at the end: a row of depth k runs the last k of these
        back = windows - i  # this step's window starts back * c frames before the row's own
        active = np.flatnonzero(k >= back)
        if active.size == 0:
            continue
        prev = _on_device(ds.batch_at(starts[active] - back * c[active]), ds, device)
        fresh = torch.as_tensor(k[active] == back, device=device)[:, None, None]
        act = torch.as_tensor(active, device=device)
        prev["history"] = torch.where(fresh, prev["history"], carried[act])
        x0 = predict(noise[i, rows[active]].to(device), prev)
        frames = (torch.as_tensor(c[active], device=device)[:, None] - P + torch.arange(P, device=device))
        carried[act] = torch.gather(x0, 1, frames[..., None].expand(-1, -1, x0.shape[-1]))
    out = history.clone()
    out[torch.as_tensor(rows, device=device)] = carried
    return out


def swap_fingers(history: torch.Tensor, hands: torch.Tensor, fraction: float,
                 g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``history`` (B, P, D) and ``hands`` (B, L, D) with a ``fraction`` of the rows'
    fingers taken from another row of the batch (and a (B,) mask of those rows), its history's and its window's
    together (so the window still continues its history), the row keeping its own
    wrists. A prior trained on whole rows moved its wrists 1.7-2.1x the noise's
    spread when only its history's fingers changed; rows whose fingers are another
    body's show it that the wrist comes from the body (1.3x at a fraction of 0.5),
    and also that the fingers follow the body less (README, "Wrists apart from the
    fingers")."""
    B = hands.shape[0]
    swapped = torch.rand(B, generator=g) < fraction
    rows = torch.nonzero(swapped).flatten()
    partner = torch.randperm(B, generator=g)
    if rows.numel() == 0:
        return history, hands, swapped.to(hands.device)
    src, dst = partner[rows].to(hands.device), rows.to(hands.device)
    history, hands = history.clone(), hands.clone()
    history[dst] = with_wrists(history[src], history[dst])
    hands[dst] = with_wrists(hands[src], hands[dst])
    return history, hands, swapped.to(hands.device)


def wrists_only(pred: torch.Tensor, target: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """``pred`` (B, L, D) with the fingers of the ``rows`` (a (B,) mask) replaced by
    ``target``'s, so that a loss on the result trains only those rows' wrists
    (TrainConfig.finger_swap_loss 'wrists'): a swapped row's fingers were made for
    another body, and training them teaches the fingers not to follow their own
    (README, "Wrists apart from the fingers")."""
    return torch.where(rows.view(-1, 1, 1), with_wrists(target, pred), pred)


# ---- resume state (safetensors for tensors, JSON for scalars; no pickle)


def _save_state(path: Path, model, ema, opt, scaler, info: dict) -> None:
    scaler_state = scaler.state_dict() if scaler is not None and scaler.is_enabled() else None
    save_train_state(path, "trainer", {"model": model, "ema": ema}, opt, dict(info, scaler=scaler_state))


def _load_state(path: Path, model, ema, opt, scaler, device) -> dict:
    doc, modules = load_train_state(path, "trainer", opt, device)
    model.load_state_dict(modules["model"])
    if ema is not None:
        ema.load_state_dict(modules.get("ema") or model.state_dict())
    if scaler is not None and doc.get("scaler"):
        scaler.load_state_dict(doc["scaler"])
    return doc


def truncate_log(path: Path, step: int) -> list[dict]:
    """Keep the records up to ``step`` (a resumed run rewrites what came after)."""
    if not path.is_file():
        return []
    records = []
    for line in path.read_text().splitlines():
        if line.strip():
            rec = json.loads(line)
            if rec.get("step", 0) <= step:
                records.append(rec)
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    return records


def plot_loss_curve(records: list[dict], path: str | Path) -> None:
    """Train and validation loss against step, to a PNG (no pyplot global state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    tr = [(r["step"], r["loss"]) for r in records if r.get("kind") == "train"]
    va = [(r["step"], r["loss"]) for r in records if r.get("kind") == "val"]
    if tr:
        ax.plot(*zip(*tr), label="train", lw=1)
    if va:
        ax.plot(*zip(*va), "o-", label="validation", lw=1.5, ms=3)
    if tr or va:
        if all(v > 0 for _, v in tr + va):
            ax.set_yscale("log")
        ax.legend()
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title("hand prior")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(str(path))


@torch.no_grad()
def evaluate(
    model: HandPrior,
    ds: HandWindowDataset,
    schedule: CosineSchedule,
    batch_size: int,
    num_batches: int,
    seed: int,
    device: torch.device,
    sample_windows: int = 0,
    cfg_scale: float = 1.0,
    null_rows: bool = False,
) -> dict[str, float]:
    """Deterministic validation: the training loss (condition kept, or with
    ``null_rows`` the null condition) on the first ``num_batches`` batches of
    ``ds``, and, with ``sample_windows`` > 0, full DDPM samples of that many
    windows: mean |r6d| error and mean joint position error (cm) against the
    ground truth."""
    was_training = model.training
    model.eval()
    sums: dict[str, float] = {}
    count = 0
    n = len(ds)
    for i in range(num_batches):
        idx = np.arange(i * batch_size, min(n, (i + 1) * batch_size))
        if idx.size == 0:
            break
        b = window_batch(ds, idx, device)
        B = idx.size
        g = torch.Generator().manual_seed(derived_seed(seed, 7, i))
        t = torch.randint(0, schedule.num_steps, (B,), generator=g).to(device)
        noise = torch.randn(b["hands"].shape, generator=g).to(device)
        keep = torch.full((B,), not null_rows, dtype=torch.bool, device=device)
        x0_hat = model(schedule.q_sample(b["hands"], t, noise), t, b["body"], b["history"], keep)
        total, terms = prior_loss(x0_hat, b["hands"], b["wrist"])
        for k, v in {"loss": total, **terms}.items():
            sums[k] = sums.get(k, 0.0) + float(v) * B
        count += B
    out = {k: v / max(count, 1) for k, v in sums.items()}
    if sample_windows > 0 and n > 0:
        idx = np.arange(min(n, sample_windows))
        b = window_batch(ds, idx, device)
        B = idx.size
        cond = model.encode_condition(b["body"], b["history"])
        if cfg_scale != 1.0:
            cond = Condition.cat([cond, model.null_like(cond)])
        g = torch.Generator().manual_seed(derived_seed(seed, 11))
        x0 = _ddpm_samples(lambda x, t: model.denoise(x, t, cond), b["hands"].shape, schedule, g, cfg_scale, device)
        out["sample_l1"] = float((x0 - b["hands"]).abs().mean())
        pos_hat = hand_joint_positions(x0, b["wrist"])
        pos = hand_joint_positions(b["hands"], b["wrist"])
        out["sample_mpjpe_cm"] = float((pos_hat - pos).norm(dim=-1).mean())
    model.train(was_training)
    return out


def _ddpm_samples(denoise, shape, schedule: CosineSchedule, g: torch.Generator, cfg_scale: float, device) -> torch.Tensor:
    """Full ancestral DDPM over the training schedule with the engine's sampler
    functions (``denoise`` returns 2B rows [cond ; uncond] when cfg_scale != 1)."""
    opts = SessionOptions(sampler="ddpm", steps=schedule.num_steps, guidance=cfg_scale)
    fn = samplers.guided(denoise, cfg_scale) if cfg_scale != 1.0 else denoise
    x_T = torch.randn(*shape, generator=g).to(device)
    return samplers.sample(fn, x_T, opts, g, schedule=schedule)


# --------------------------------------------------------------------------- main entry


def train_prior(
    data_dir: str | Path,
    out_dir: str | Path,
    config: TrainConfig | None = None,
    *,
    resume: bool = False,
    overwrite: bool = False,
    stop_at: int | None = None,
    extra: dict | None = None,
    progress: bool = True,
) -> TrainResult:
    """Train the prior on ``data_dir`` into ``out_dir`` (see the module docstring).

    config: the run's knobs (default ``TrainConfig()``); with ``resume`` and no
        config, the one the run saved in ``out_dir/train_config.json``.
    resume: continue from ``out_dir/state`` (a fresh start if there is none); a
        given config must keep the saved run's fixed fields. Without it an
        ``out_dir`` holding a run is refused unless ``overwrite``.
    extra: metadata stored in every checkpoint's config.json "meta" (licence /
        attribution text, dataset description, ...).
    stop_at: stop after this step as if interrupted (state saved; resume=True
        continues to ``config.steps``). Ctrl-C also saves the state before re-raising.
    """
    out_dir = Path(out_dir)
    config = _run_config(out_dir, config, resume)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(world)))
    distributed = world > 1
    dev = _resolve_device(config.device, local_rank)

    created_pg = False
    if distributed:
        import torch.distributed as dist

        if not dist.is_initialized():
            if dev.type == "cuda":
                torch.cuda.set_device(dev)
            dist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
            created_pg = True

    prev_threads = torch.get_num_threads()
    if dev.type == "cpu":
        torch.set_num_threads(config.threads or max(1, (os.cpu_count() or 1) // max(1, local_world)))
    prev_rng = torch.get_rng_state()
    try:
        return _train(
            Path(data_dir), out_dir, config, _Run(world=world, rank=rank, dev=dev), resume=resume,
            overwrite=overwrite, stop_at=stop_at, extra=extra, progress=progress,
        )
    finally:
        torch.set_rng_state(prev_rng)
        torch.set_num_threads(prev_threads)
        if created_pg:
            import torch.distributed as dist

            dist.destroy_process_group()


@dataclass(frozen=True)
class _Run:
    """Where this process trains: its rank among ``world`` processes, its device."""

    world: int
    rank: int
    dev: torch.device

    @property
    def distributed(self) -> bool:
        return self.world > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def _run_config(out_dir: Path, config: TrainConfig | None, resume: bool) -> TrainConfig:
    """The config to train with: the given one, or on resume the saved one
    (a given one must then agree with it in every fixed field)."""
    saved = load_train_config(out_dir) if resume else None
    if saved is None or config is None:
        return saved or config or TrainConfig()
    changed = saved.changed_fixed_fields(config)
    if changed:
        def show(c: TrainConfig, name: str):
            return c.config_label if name == "config" else getattr(c, name)

        was = ", ".join(f"{n}={show(saved, n)!r}" for n in changed)
        given = ", ".join(f"{n}={show(config, n)!r}" for n in changed)
        raise ValueError(f"{out_dir / CONFIG_FILE}: the run was started with {was}; resuming cannot change "
                         f"{'it' if len(changed) == 1 else 'them'} (given {given}); train into another "
                         "output directory, or start over with overwrite (--overwrite)")
    return config


def _load_init(model: HandPrior, path: str) -> None:
    """``model`` takes the weights of the checkpoint at ``path``, whose config must be its own."""
    loaded = load_checkpoint(path)
    # Training-only fields (CFG dropout, the null row's wrist frame) may differ.
    theirs, ours = loaded.config.architecture(), model.config.architecture()
    if theirs != ours:
        diff = ", ".join(f"{k}: {theirs.get(k)!r} there, {ours.get(k)!r} here" for k in ours if theirs.get(k) != ours[k])
        raise ValueError(f"{path}: --init needs a checkpoint of the run's model config ({diff})")
    model.load_state_dict(loaded.model.state_dict())


def _check_data_dir(data_dir: Path) -> None:
    if not data_dir.is_dir():
        raise FileNotFoundError(f"{data_dir}: no such data directory (make one with `handprior data build`)")
    missing = [f for f in ("body.npy", "hands.npy", "windows_train.npy") if not (data_dir / f).is_file()]
    if missing:
        raise ValueError(f"{data_dir}: not a data directory written by `handprior data build` "
                         f"(no {', '.join(missing)})")


def _train(data_dir: Path, out_dir: Path, c: TrainConfig, run: _Run, *, resume: bool, overwrite: bool,
           stop_at: int | None, extra: dict | None, progress: bool) -> TrainResult:
    from tqdm import tqdm

    cfg = c.prior_config
    dev, is_main = run.dev, run.is_main
    amp_dtype = _resolve_amp(c.amp, dev)
    warmup_steps = c.warmup_steps if c.warmup_steps is not None else min(1000, max(1, c.steps // 20))
    _check_data_dir(data_dir)

    state_dir = out_dir / STATE_DIR
    log_path, curve_path = out_dir / LOG_FILE, out_dir / CURVE_FILE
    has_state = check_run_dir(out_dir, state_dir / "trainer.json", "a training run", resume=resume, overwrite=overwrite)

    train_ds = HandWindowDataset(data_dir, "train", cfg.history_frames, cfg.window_frames)
    try:
        test_ds = HandWindowDataset(data_dir, "test", cfg.history_frames, cfg.window_frames)
        if len(test_ds) == 0:
            test_ds = None
    except FileNotFoundError:
        test_ds = None
    if len(train_ds) == 0:
        raise ValueError(f"{data_dir}: the train split has no windows")

    torch.manual_seed(c.seed)
    model = HandPrior(cfg).to(dev)
    if c.init is not None and not (resume and has_state):
        _load_init(model, c.init)
    ema = None
    if c.ema_decay > 0 and is_main:
        ema = copy.deepcopy(model).eval()
        ema.requires_grad_(False)
    if c.train_params == "null":
        for name, p in model.named_parameters():
            p.requires_grad_(name in NULL_PARAMS)
    opt = torch.optim.AdamW(_param_groups(model, c.weight_decay), lr=c.lr, betas=(0.9, 0.99), eps=1e-8)
    scaler = torch.amp.GradScaler("cuda", enabled=amp_dtype == torch.float16) if dev.type == "cuda" else None
    schedule = CosineSchedule(cfg.diffusion_steps).to(dev)

    start_step, best_val, records = 0, None, []
    if resume and has_state:
        saved_cfg = json.loads((state_dir / "trainer.json").read_text())["config"]
        if saved_cfg != cfg.to_dict():
            raise ValueError(
                f"{state_dir}: the saved run used another model config ({saved_cfg}); cannot resume with "
                f"{c.config_label!r}"
            )
        info = _load_state(state_dir, model, ema, opt, scaler, dev)
        start_step, best_val = int(info["step"]), info.get("best_val_loss")
        if is_main:
            records = truncate_log(log_path, start_step)
    elif is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
        log_path.write_text("")
    if is_main:
        _save_train_config(out_dir, c)
    if start_step >= c.steps:
        if is_main:
            tqdm.write(f"{out_dir}: already trained for {start_step} of {c.steps} steps")

    train_model = model
    if run.distributed:
        from torch.nn.parallel import DistributedDataParallel as DDP

        train_model = DDP(model, device_ids=[dev.index] if dev.type == "cuda" else None)
    model.train()

    stats = train_ds.stats
    meta_base = {
        "training": {
            "config_name": c.config_label,
            "data_dir": str(data_dir.resolve()),
            "batch_size": c.batch_size,
            "world_size": run.world,
            "lr": c.lr,
            "seed": c.seed,
            "total_steps": c.steps,
            "ema_decay": c.ema_decay,
            "history_noise": c.history_noise,
            "wrist_weight": c.wrist_weight,
            "own_history": c.own_history,
            "history_windows": c.history_windows,
            "finger_swap": c.finger_swap,
            "finger_swap_loss": c.finger_swap_loss,
            "rec_norm": c.rec_norm,
            "init": c.init,
            "parameters": count_parameters(model),
            "train_windows": len(train_ds),
        },
        **(extra or {}),
    }

    def run_info(step: int) -> dict:
        return {"step": step, "config": cfg.to_dict(), "best_val_loss": best_val, "seed": c.seed, "batch_size": c.batch_size}

    def save_all(step: int, val: float | None) -> None:
        weights = ema if ema is not None else model
        meta = copy.deepcopy(meta_base)
        meta["training"].update(step=step, val_loss=val, best_val_loss=best_val)
        save_checkpoint(out_dir / CHECKPOINT_DIR, weights, stats, meta)
        _save_state(state_dir, model, ema, opt, scaler, run_info(step))
        plot_loss_curve(records, curve_path)

    def log(rec: dict) -> None:
        records.append(rec)
        with open(log_path, "a") as f:
            f.write(json.dumps(rec) + "\n")

    def validate(step: int) -> float | None:
        nonlocal best_val
        if test_ds is None:
            return None
        res = evaluate(
            ema if ema is not None else model, test_ds, schedule, c.batch_size, c.val_batches, c.seed, dev,
            sample_windows=c.sample_eval_windows, cfg_scale=c.cfg_scale, null_rows=c.train_params == "null",
        )
        log({"kind": "val", "step": step, **res})
        if best_val is None or res["loss"] < best_val:
            best_val = res["loss"]
            meta = copy.deepcopy(meta_base)
            meta["training"].update(step=step, val_loss=res["loss"], best_val_loss=best_val)
            save_checkpoint(out_dir / BEST_DIR, ema if ema is not None else model, stats, meta)
        return res["loss"]

    end_step = c.steps if stop_at is None else min(c.steps, stop_at)
    bar = tqdm(total=c.steps, initial=start_step, disable=not (is_main and progress), dynamic_ncols=True, mininterval=0.5, desc="prior")
    autocast = (lambda: torch.autocast("cuda", dtype=amp_dtype)) if amp_dtype is not None else contextlib.nullcontext
    acc = torch.zeros(4, device=dev)  # summed (loss, rec, geo, sym) since the last log; synced only when logging
    acc_n, last_loss, wps = 0, None, 0.0
    t_log, paused = time.perf_counter(), 0.0  # paused: validation / checkpoint seconds since the last log
    step = start_step
    val_loss = None
    try:
        while step < end_step:
            s = step
            for group in opt.param_groups:
                group["lr"] = lr_at(s, c.lr, c.steps, warmup_steps, c.min_lr_ratio)
            idx = batch_indices(len(train_ds), c.batch_size, s, c.seed, run.rank, run.world)
            b = window_batch(train_ds, idx, dev)
            B = len(idx)
            g = torch.Generator().manual_seed(derived_seed(c.seed, s, run.rank, 1))
            torch.manual_seed(derived_seed(c.seed, s, run.rank, 2))  # dropout
            t = torch.randint(0, schedule.num_steps, (B,), generator=g).to(dev)
            noise = torch.randn(b["hands"].shape, generator=g).to(dev)
            keep, keep_hist, known = sample_condition_masks(cfg, B, g, dev)
            if c.train_params == "null":
                keep = torch.zeros_like(keep)
            if c.history_noise > 0:  # drawn after the others, so runs without it keep their trajectory
                b["history"] = b["history"] + c.history_noise * torch.randn(b["history"].shape, generator=g).to(dev)
            if c.own_history > 0:  # drawn after the others too
                b["history"] = rollout_history(one_pass(model), train_ds, idx, b["history"], c.own_history,
                                               c.history_windows, g, dev)
            swapped = None
            if c.finger_swap > 0:  # drawn last, so runs without it keep their trajectory
                b["history"], b["hands"], swapped = swap_fingers(b["history"], b["hands"], c.finger_swap, g)
            body = hold_future(b["body"], known)
            x_t = schedule.q_sample(b["hands"], t, noise)
            with autocast():
                x0_hat = train_model(x_t, t, body, b["history"], keep, keep_hist)
            x0_hat = x0_hat.float()
            if swapped is not None and c.finger_swap_loss == "wrists":
                x0_hat = wrists_only(x0_hat, b["hands"], swapped)
            loss, terms = prior_loss(x0_hat, b["hands"], b["wrist"], wrist_weight=c.wrist_weight, rec_norm=c.rec_norm)
            opt.zero_grad(set_to_none=True)
            if scaler is not None and scaler.is_enabled():
                scaler.scale(loss).backward()
                scaler.unscale_(opt)
                torch.nn.utils.clip_grad_norm_(model.parameters(), c.grad_clip)
                scaler.step(opt)
                scaler.update()
            else:
                loss.backward()
                if c.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), c.grad_clip)
                opt.step()
            step = s + 1
            if ema is not None:
                decay = min(c.ema_decay, (1 + step) / (10 + step))
                with torch.no_grad():
                    for pe, pm in zip(ema.parameters(), model.parameters()):
                        pe.lerp_(pm, 1.0 - decay)

            acc += torch.stack([loss.detach(), terms["rec"], terms["geo"], terms["sym"]])
            acc_n += 1
            if step % c.log_every == 0 or step == end_step:
                mean = acc / acc_n
                if run.distributed:
                    import torch.distributed as dist

                    dist.all_reduce(mean)
                    mean /= run.world
                mean = mean.tolist()  # syncs the device
                now = time.perf_counter()
                wps = acc_n * B * run.world / max(now - t_log - paused, 1e-9)
                t_log, paused, acc_n = now, 0.0, 0
                acc.zero_()
                last_loss = mean[0]
                if not math.isfinite(last_loss):
                    raise FloatingPointError(f"non-finite training loss {last_loss} at step {step}; lower lr or check the data")
                if is_main:
                    log({"kind": "train", "step": step, "loss": mean[0], "rec": mean[1], "geo": mean[2], "sym": mean[3],
                         "lr": opt.param_groups[0]["lr"], "windows_per_s": wps})
            bar.update(1)
            if is_main:
                bar.set_postfix(loss=f"{last_loss:.4f}" if last_loss is not None else "-", wps=f"{wps:.0f}", refresh=False)
                t_pause = time.perf_counter()
                if step % c.val_every == 0 or step == c.steps:
                    val_loss = validate(step)
                if step % c.ckpt_every == 0 or step == end_step:
                    save_all(step, val_loss)
                paused += time.perf_counter() - t_pause
    except KeyboardInterrupt:
        if is_main and step > start_step:
            save_all(step, val_loss)
            tqdm.write(f"interrupted at step {step}; resume with resume=True (--resume)")
        raise
    finally:
        bar.close()
    if is_main and step == start_step and not (out_dir / CHECKPOINT_DIR).is_dir():
        save_all(step, val_loss)
    if run.distributed:
        import torch.distributed as dist

        dist.barrier()
    best_dir = out_dir / BEST_DIR
    return TrainResult(
        out_dir=out_dir,
        checkpoint_dir=out_dir / CHECKPOINT_DIR,
        best_dir=best_dir if best_dir.is_dir() else None,
        step=step,
        train_loss=last_loss,
        best_val_loss=best_val,
    )
