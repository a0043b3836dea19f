"""Training of a control adapter on a frozen prior (paper 3.6).

:func:`train_adapter` is what ``handprior train adapter`` calls (the command is
built by :func:`register_adapter`). The prior is loaded from its checkpoint,
frozen (no gradients, eval mode) and never written; only the adapter learns,
with the prior's own diffusion loss (paper 3.4) on the labelled subset:

- ``attribute`` (self-supervised): each training window is labelled with its
  own per-hand fist tightness and finger spread (data/attributes.py),
  calibrated to [0, 1] over the labelled windows and discretised into K levels;
  single (attribute, hand) slots are dropped at random so partial requests
  (only ``fist``) are in distribution.
- ``text`` (weakly supervised): each window's caption (data/captions.py),
  embedded once per distinct caption (model/text_encoder.py).

The whole control is dropped (replaced by the learned null embedding) with
``p_drop_control`` for classifier-free guidance over the control, and the
prior's own condition drops (body/history null, cold start, truncated future)
are applied as in its training so every inference branch is in distribution.

End to end (``end_to_end``, the paper's "Ours (end-to-end)" row): the same
architecture trained jointly from scratch on the same labelled subset, prior
and adapter together; the prior from ``prior_dir`` only gives its config (and
is not loaded for its weights). The from-scratch prior is saved in ``prior/``
and the adapter against it.

Layout of ``out_dir``::

    adapter_train_config.json  the run's AdapterTrainConfig (resume continues with it)
    adapter/                   the adapter (adapter.safetensors + adapter.json), latest
    prior/                     end to end only: the prior trained with it (a checkpoint directory)
    state/                     resume state: state.safetensors (adapter + optimizer) + state.json
    train_log.jsonl            one JSON record per logged step
    loss_curve.png             the training loss
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch

from handprior_runtime.data import attributes as attr
from handprior_runtime.data.dataset import HandWindowDataset, batch_indices
from handprior_runtime.data.subset import labelled_clips, windows_of_clips
from handprior_runtime.model import adapters as ad
from handprior_runtime.model.checkpoint import load_checkpoint
from handprior_runtime.model.diffusion import CosineSchedule
from handprior_runtime.model.losses import prior_loss
from handprior_runtime.model.network import hold_future, sample_condition_masks
from handprior_runtime.model.train_state import check_run_dir, load_train_state, save_train_state
from handprior_runtime.model.training import derived_seed, plot_loss_curve, truncate_log

ADAPTER_DIR = "adapter"
PRIOR_DIR = "prior"  # end to end only
STATE_DIR = "state"
LOG_FILE = "train_log.jsonl"
CURVE_FILE = "loss_curve.png"
CONFIG_FILE = "adapter_train_config.json"
CALIBRATION_WINDOWS = 4000  # labelled windows the attribute calibration is fitted on (at most)


@dataclass(frozen=True)
class AdapterTrainConfig:
    """Every knob of an adapter training run (``handprior train adapter`` has one flag per field)."""

    steps: int = 1500  # optimizer steps
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 0.0
    seed: int = 0
    levels: int = attr.DEFAULT_LEVELS  # K attribute levels
    fraction: float = 0.10  # labelled share of the train clips (diversity-aware subset)
    clusters: int = 50  # K-means clusters of the subset selection
    p_drop_control: float = 0.1  # control -> null embedding (CFG over the control)
    p_drop_slot: float = 0.3  # attribute kind: one (attribute, hand) slot marked absent
    # Windows are drawn with probability freq(hand state)^-balance (0: uniform). Both
    # hands in fists are about 1% of the labelled windows: drawn uniformly, a text control
    # toward them is barely trained (the text recipe uses 0.5; the classes are
    # data/captions.py hand_state_classes).
    balance: float = 0.0
    embed_dim: int = 128
    hidden: int = 64
    log_every: int = 25
    ckpt_every: int = 250
    threads: int = 1  # CPU threads (a shared machine)
    device: str = "cpu"
    end_to_end: bool = False  # train a fresh prior of the same architecture with the adapter (a baseline)
    prior_lr: float = 3e-4  # end to end only: the from-scratch prior's learning rate (the prior recipe's)

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "log_every", "ckpt_every", "threads", "levels", "clusters"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 < self.fraction <= 1.0:
            raise ValueError(f"fraction must be in (0, 1], got {self.fraction}")
        if not 0.0 <= self.balance <= 1.0:
            raise ValueError(f"balance must be in [0, 1], got {self.balance}")
        for name in ("p_drop_control", "p_drop_slot"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)}")
        for name in ("lr", "prior_lr"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")


@dataclass
class AdapterTrainResult:
    out_dir: Path
    adapter_dir: Path
    step: int
    train_loss: float | None


def _window_labels(ds: HandWindowDataset, positions: np.ndarray) -> dict[str, np.ndarray]:
    """Raw window attributes (n, 2) per attribute of the windows ``positions`` (in chunks)."""
    out = {a: [] for a in attr.ATTRIBUTES}
    for i in range(0, len(positions), 256):
        hands = ds.get_batch(positions[i : i + 256])["hands"]
        for a in attr.ATTRIBUTES:
            out[a].append(attr.window_attribute(a, hands).numpy())
    return {a: np.concatenate(v) for a, v in out.items()}


def _draw_weights(ds: HandWindowDataset, positions: np.ndarray, balance: float) -> np.ndarray | None:
    """Probability of drawing each labelled window: freq(its two hands' states)^-balance."""
    from handprior_runtime.data.captions import STATE_WORDS, hand_state_classes

    if balance == 0.0:
        return None
    codes = np.concatenate([hand_state_classes(ds.get_batch(positions[i : i + 256])["hands"])
                            for i in range(0, len(positions), 256)])
    cls = codes[:, 0] * len(STATE_WORDS) + codes[:, 1]
    freq = np.bincount(cls)[cls] / len(cls)
    w = freq ** -balance
    return w / w.sum()


def _batch(positions: np.ndarray, weights: np.ndarray | None, c: AdapterTrainConfig, step: int) -> np.ndarray:
    """The labelled windows of ``step``: stateless in the step, so a resumed run draws the same."""
    if weights is None:
        return positions[batch_indices(positions.size, c.batch_size, step, c.seed)]
    return positions[np.random.default_rng([c.seed, 3, step]).choice(positions.size, c.batch_size, p=weights)]


class _TextLabels:
    """Per labelled window, the indices of its caption variants (n, VARIANTS); per caption, its embedding."""

    def __init__(self, data_dir: Path, ds: HandWindowDataset, positions: np.ndarray):
        from handprior_runtime.data.captions import window_caption_variants
        from handprior_runtime.model import text_encoder

        variants = window_caption_variants(data_dir, ds.starts[positions], ds.P, ds.L)
        self.texts = sorted({c for v in variants for c in v})
        index = {c: i for i, c in enumerate(self.texts)}
        self.caption_index = np.array([[index[c] for c in v] for v in variants], dtype=np.int64)
        self.embeddings = torch.as_tensor(text_encoder.encode(self.texts))

    def vectors(self, rows: np.ndarray, gen: torch.Generator) -> torch.Tensor:
        """(B, D) embeddings of one caption variant per window, drawn with ``gen``."""
        variant = torch.randint(0, self.caption_index.shape[1], (len(rows),), generator=gen).numpy()
        return self.embeddings[self.caption_index[rows, variant]]


def _save_state(path: Path, adapter: ad.ControlAdapter, opt: torch.optim.Optimizer, info: dict,
                prior: torch.nn.Module | None = None) -> None:
    """Resume state: adapter (and, end to end, prior) weights and the optimizer."""
    save_train_state(path, "state", {"adapter": adapter, "prior": prior}, opt, info)


def _load_state(path: Path, adapter: ad.ControlAdapter, opt: torch.optim.Optimizer,
                prior: torch.nn.Module | None = None) -> dict:
    doc, modules = load_train_state(path, "state", opt)
    adapter.load_state_dict(modules["adapter"])
    if prior is not None:
        prior.load_state_dict(modules["prior"])
    return doc


def prior_fingerprint(model: torch.nn.Module) -> str:
    """SHA-256 over the prior's parameters and buffers (what "frozen" must keep)."""
    import hashlib

    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def train_adapter(prior_dir: str | Path, data_dir: str | Path, control: str, out_dir: str | Path,
                  config: AdapterTrainConfig | None = None, *, resume: bool = False, overwrite: bool = False,
                  stop_at: int | None = None, progress: bool = True) -> AdapterTrainResult:
    """Train an ``attribute`` or ``text`` adapter for the prior in ``prior_dir`` (see the module docstring).

    resume: continue the run in ``out_dir`` (its saved config is used); without it an
    ``out_dir`` holding a run is refused unless ``overwrite``. stop_at: stop after
    that step as if interrupted (state saved).
    """
    from tqdm import tqdm

    if control not in ad.KINDS:
        raise ValueError(f"control must be one of {', '.join(ad.KINDS)}, got {control!r}")
    out_dir, data_dir = Path(out_dir), Path(data_dir)
    saved_path = out_dir / CONFIG_FILE
    has_state = check_run_dir(out_dir, out_dir / STATE_DIR / "state.json", "an adapter run",
                              resume=resume, overwrite=overwrite)
    if resume and saved_path.is_file():
        doc = json.loads(saved_path.read_text())
        if doc.get("control") != control:
            raise ValueError(f"{saved_path}: the run trains a {doc.get('control')!r} adapter, not {control!r}")
        config = AdapterTrainConfig(**doc["config"])
    c = config or AdapterTrainConfig()
    if control == "text":
        from handprior_runtime.model import text_encoder

        text_encoder.require()

    prev_threads = torch.get_num_threads()
    torch.set_num_threads(c.threads)
    try:
        dev = torch.device(c.device)
        loaded = load_checkpoint(prior_dir, dev)
        pcfg = loaded.config
        ds = HandWindowDataset(data_dir, "train", pcfg.history_frames, pcfg.window_frames)
        if c.end_to_end:  # the same architecture from scratch, trained with the adapter
            from handprior_runtime.model.network import HandPrior

            torch.manual_seed(c.seed + 1)
            prior = HandPrior(pcfg).to(dev).train()
        else:
            prior = loaded.model.eval().requires_grad_(False)
        clips = labelled_clips(data_dir, "train", c.fraction, c.clusters, c.seed)
        positions = windows_of_clips(ds.starts, clips)
        if positions.size == 0:
            raise ValueError(f"{data_dir}: the labelled clips hold no training windows")

        acfg = ad.AdapterConfig.for_prior(control, pcfg, embed_dim=c.embed_dim, hidden=c.hidden, levels=c.levels)
        torch.manual_seed(c.seed)
        adapter = ad.ControlAdapter(acfg).to(dev).train()
        # The gates start at 0 and carry the whole effect: they learn 5x faster than the rest.
        rest = [p for n, p in adapter.named_parameters() if n != "gamma"]
        groups = [{"params": rest, "lr_scale": 1.0}, {"params": [adapter.gamma], "lr_scale": 5.0}]
        if c.end_to_end:
            groups.append({"params": list(prior.parameters()), "lr_scale": c.prior_lr / c.lr})
        opt = torch.optim.AdamW(groups, lr=c.lr, weight_decay=c.weight_decay)

        calibration: dict[str, attr.AttributeCalibration] = {}
        text = None
        if control == "attribute":
            rng = np.random.default_rng(c.seed)
            sample = np.sort(rng.choice(positions, min(CALIBRATION_WINDOWS, positions.size), replace=False))
            raw = _window_labels(ds, sample)
            calibration = {a: attr.AttributeCalibration.fit(a, raw[a]) for a in acfg.attributes}
        else:
            text = _TextLabels(data_dir, ds, positions)

        weights = _draw_weights(ds, positions, c.balance)
        out_dir.mkdir(parents=True, exist_ok=True)
        start, records = 0, []
        if resume and has_state:
            start = int(_load_state(out_dir / STATE_DIR, adapter, opt, prior if c.end_to_end else None)["step"])
            records = truncate_log(out_dir / LOG_FILE, start)
        else:
            (out_dir / LOG_FILE).write_text("")
        saved_path.write_text(json.dumps({"control": control, "config": asdict(c), "prior": str(prior_dir),
                                          "data": str(data_dir)}, indent=1) + "\n")

        fingerprint = prior_fingerprint(prior)
        meta = {"control": control, "prior_dir": str(prior_dir), "data_dir": str(data_dir.resolve()),
                "labelled_clips": len(clips), "labelled_windows": int(positions.size),
                "train": asdict(c), "prior_fingerprint": fingerprint}
        if text is not None:
            meta["captions"] = len(text.texts)

        def save(step: int) -> None:
            prior_sha = loaded.meta["checksum"]
            if c.end_to_end:
                from handprior_runtime.model.checkpoint import read_checkpoint_config, save_checkpoint

                save_checkpoint(out_dir / PRIOR_DIR, prior, ds.stats,
                                {"training": {"end_to_end": True, "control": control, "step": step,
                                              "data_dir": str(data_dir.resolve()), "labelled_clips": len(clips)},
                                 "licence": loaded.meta.get("licence"), "attribution": loaded.meta.get("attribution")})
                prior_sha = read_checkpoint_config(out_dir / PRIOR_DIR)["sha256"]
            ad.save_adapter(out_dir / ADAPTER_DIR, adapter, prior_sha, calibration, dict(meta, step=step))
            _save_state(out_dir / STATE_DIR, adapter, opt, {"step": step}, prior if c.end_to_end else None)
            plot_loss_curve(records, out_dir / CURVE_FILE)

        schedule = CosineSchedule(pcfg.diffusion_steps).to(dev)
        end = c.steps if stop_at is None else min(stop_at, c.steps)
        bar = tqdm(total=c.steps, initial=start, disable=not progress, desc=f"{control} adapter", dynamic_ncols=True)
        acc, acc_n, last = 0.0, 0, None
        step = start
        for step in range(start, end):
            for g in opt.param_groups:  # cosine decay to 10%
                g["lr"] = g["lr_scale"] * c.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * step / c.steps)))
            pick = _batch(positions, weights, c, step)
            b = ds.get_batch(pick)
            B = len(pick)
            gen = torch.Generator().manual_seed(derived_seed(c.seed, step, 1))
            if c.end_to_end:  # the fresh prior's dropout: drawn per step, so a resumed run follows the same path
                torch.manual_seed(derived_seed(c.seed, step, 2))
            hands = b["hands"].reshape(B, ds.L, -1).to(dev)
            history = b["history"].reshape(B, ds.P, -1).to(dev)
            t = torch.randint(0, schedule.num_steps, (B,), generator=gen).to(dev)
            noise = torch.randn(hands.shape, generator=gen).to(dev)
            keep, keep_hist, known = sample_condition_masks(pcfg, B, gen, dev)
            with torch.set_grad_enabled(c.end_to_end):
                cond = prior.encode_condition(hold_future(b["body"].to(dev), known), history, keep, keep_hist)
            u = torch.rand(B, generator=gen)
            state = torch.where(u < c.p_drop_control, ad.NULL, ad.ON)
            if control == "attribute":
                values = torch.stack([attr.window_attribute(a, b["hands"]) for a in acfg.attributes], 1)  # (B, A, 2)
                levels = torch.stack([attr.level_of(calibration[a](values[:, i]), acfg.levels)
                                      for i, a in enumerate(acfg.attributes)], 1).flatten(1)  # slots order
                present = torch.rand(levels.shape, generator=gen) >= c.p_drop_slot
                vectors = ad.attribute_vectors_from_levels(levels, present, acfg)
            else:
                vectors = text.vectors(np.searchsorted(positions, pick), gen)
            hook = adapter.bind(ad.ControlBatch(vectors.to(dev), state.to(dev)))
            x0 = prior.denoise(schedule.q_sample(hands, t, noise), t, cond, adapter=hook)
            loss, _ = prior_loss(x0, hands, b["body_raw_wrist"].to(dev))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], 1.0)
            opt.step()
            acc += float(loss.detach())
            acc_n += 1
            done = step + 1
            if done % c.log_every == 0 or done == end:
                last = acc / acc_n
                if not math.isfinite(last):
                    raise FloatingPointError(f"non-finite adapter loss {last} at step {done}; lower lr")
                rec = {"kind": "train", "step": done, "loss": last,
                       "gates": [round(float(torch.tanh(g)), 4) for g in adapter.gamma.detach()]}
                records.append(rec)
                with open(out_dir / LOG_FILE, "a") as f:
                    f.write(json.dumps(rec) + "\n")
                acc, acc_n = 0.0, 0
                bar.set_postfix(loss=f"{last:.4f}", refresh=False)
            if done % c.ckpt_every == 0 or done == end:
                save(done)
            bar.update(1)
            step = done
        bar.close()
        if step == start and not (out_dir / ADAPTER_DIR).is_dir():
            save(step)
        if not c.end_to_end and prior_fingerprint(prior) != fingerprint:
            raise RuntimeError("the prior's weights changed during adapter training (it must stay frozen)")
        return AdapterTrainResult(out_dir, out_dir / ADAPTER_DIR, step, last)
    finally:
        torch.set_num_threads(prev_threads)


# --------------------------------------------------------------------------- CLI


ADAPTER_HELP = "train a control adapter (attribute or text) on a frozen prior"


def register_adapter(subparsers) -> argparse.ArgumentParser:
    """Add ``adapter`` to the subparsers of ``handprior train`` (flags from AdapterTrainConfig)."""
    p = subparsers.add_parser("adapter", help=ADAPTER_HELP)
    add_adapter_arguments(p)
    p.set_defaults(func=run_adapter_command)
    return p


def add_adapter_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of ``handprior train adapter`` (``handprior``'s parser adds them only once
    the command is chosen, so its --help imports no torch)."""
    p.add_argument("--prior", required=True, help="prior checkpoint directory (e.g. handprior_runtime/assets/default_model)")
    p.add_argument("--data", required=True, help="data directory from `handprior data build`")
    p.add_argument("--control", required=True, choices=ad.KINDS)
    p.add_argument("--out", required=True, help="output directory (adapter/, state/, loss_curve.png)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--overwrite", action="store_true", help="start over in an --out that holds a run")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    defaults = AdapterTrainConfig()
    for f in fields(AdapterTrainConfig):
        flag, default = f"--{f.name.replace('_', '-')}", getattr(defaults, f.name)
        if isinstance(default, bool):
            p.add_argument(flag, action="store_const", const=True, default=None, help=f"(default {default})")
        else:
            p.add_argument(flag, type=type(default), default=None, help=f"(default {default})")


def run_adapter_command(args: argparse.Namespace) -> int:
    given = {f.name: getattr(args, f.name) for f in fields(AdapterTrainConfig) if getattr(args, f.name) is not None}
    try:
        config = None if (args.resume and not given) else AdapterTrainConfig(**given)
        res = train_adapter(args.prior, args.data, args.control, args.out, config, resume=args.resume,
                            overwrite=args.overwrite, progress=not args.quiet)
    except (ValueError, FileNotFoundError, FileExistsError, ad.AdapterError, RuntimeError) as e:
        print(f"handprior train adapter: error: {e}", file=sys.stderr)
        return 2
    print(f"adapter: {res.adapter_dir} (step {res.step}, loss {res.train_loss})")
    return 0
