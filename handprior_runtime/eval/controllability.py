"""Controllability of the control adapters (issue 10, paper 4.3).

- attribute: hands sampled over test bodies at each requested fist level; the
  fist tightness of the generated hands is MEASURED with the same attribute
  functions that labelled the training windows (data/attributes.py, calibrated
  by the adapter's own calibration); reported per level, with Spearman
  correlations (over the per-level means and over every sample) and a plot.
- text: how often the generated motion matches the prompt's hand behaviour,
  measured with the attribute functions (a prompt names a clenched or an open
  hand: the measured tightness must lie on that side of the median), for the
  adapter against the prior alone on the same bodies and noise.

Sampling is the reference sampler (engine/samplers.py ``sample``) over the
denoiser of :func:`handprior_runtime.model.adapters.adapted_denoiser`; one
window per test body, conditioned on its ground-truth history.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

from handprior_runtime.data import attributes as attr
from handprior_runtime.data.dataset import HandWindowDataset
from handprior_runtime.engine.options import SessionOptions
from handprior_runtime.engine.samplers import sample
from handprior_runtime.model import adapters as ad

DEFAULT_LEVELS = (0.1, 0.3, 0.5, 0.7, 0.9)

# Prompts with the side of the fist-tightness median their hands must be on.
TEXT_PROMPTS: dict[str, str] = {
    "clenches both hands into tight fists": "clenched",
    "stands with both hands clenched in fists": "clenched",
    "punches with the fingers curled tight": "clenched",
    "waves with the fingers spread open": "open",
    "stands with both hands open, fingers spread": "open",
    "holds both hands flat, fingers together": "open",
}


def _spearman(x, y) -> float:
    """Spearman's rho; NaN where either side is constant (no relation to rank, e.g. closed gates)."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    return float(spearmanr(x, y).statistic)


@dataclass
class AttributeControllability:
    attribute: str
    levels: list[float]
    measured_mean: list[float]  # per requested level, over bodies and hands
    measured_std: list[float]
    prior_mean: float  # the prior alone (adapter off) on the same bodies and noise
    spearman_levels: float  # requested level vs per-level mean
    spearman_samples: float  # requested level vs every sample's measurement
    windows: int
    settings: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class TextControllability:
    prompts: dict[str, dict]  # prompt -> {"expect", "adapter_match", "prior_match"}
    adapter_match_rate: float
    prior_match_rate: float
    windows: int
    settings: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def _test_windows(data_dir: str | Path, prior_config, num_windows: int) -> tuple[HandWindowDataset, dict]:
    ds = HandWindowDataset(data_dir, "test", prior_config.history_frames, prior_config.window_frames)
    if len(ds) == 0:
        raise ValueError(f"{data_dir}: the test split has no windows")
    idx = np.unique(np.linspace(0, len(ds) - 1, min(num_windows, len(ds))).round().astype(np.int64))
    return ds, ds.get_batch(idx)


@torch.no_grad()
def _generate(prior, batch: dict, adapter, controls, opts: SessionOptions, control_scale: float, seed: int) -> torch.Tensor:
    """(B, L, 32, 6) hands sampled for the batch's bodies with the given per-row controls."""
    B = batch["body"].shape[0]
    dev = next(prior.parameters()).device
    cond = prior.encode_condition(batch["body"].to(dev), batch["history"].reshape(B, prior.P, -1).to(dev))
    null = prior.null_condition(B, dev)
    fn = ad.adapted_denoiser(prior, cond, null, adapter, controls, opts.guidance, control_scale)
    g = torch.Generator().manual_seed(seed)
    x_T = torch.randn(B, prior.L, prior.config.hand_dim, generator=g).to(dev)
    return sample(fn, x_T, opts, g).reshape(B, prior.L, -1, 6).cpu()


def attribute_controllability(prior, loaded_adapter: ad.LoadedAdapter, data_dir: str | Path,
                              attribute: str = "fist", levels=DEFAULT_LEVELS, num_windows: int = 32,
                              opts: SessionOptions = SessionOptions(), control_scale: float = 1.0,
                              seed: int = 0) -> AttributeControllability:
    """Measured ``attribute`` of hands generated at each requested level (see the module docstring)."""
    cfg = loaded_adapter.config
    if cfg.kind != "attribute":
        raise ValueError("attribute controllability needs an attribute adapter")
    if attribute not in loaded_adapter.calibration:
        raise ValueError(f"the adapter carries no calibration for {attribute!r}")
    calib = loaded_adapter.calibration[attribute]
    _, batch = _test_windows(data_dir, prior.config, num_windows)
    B = batch["body"].shape[0]

    def measure(hands: torch.Tensor) -> np.ndarray:
        return calib(attr.window_attribute(attribute, hands).numpy()).mean(-1)  # (B,) both hands averaged

    base = measure(_generate(prior, batch, None, None, opts, control_scale, seed))
    per_level, xs, ys = [], [], []
    for v in levels:
        vec = ad.attribute_vector({attribute: float(v)}, cfg)
        controls = ad.ControlBatch.stack([vec] * B, cfg.control_dim)
        m = measure(_generate(prior, batch, loaded_adapter.adapter, controls, opts, control_scale, seed))
        per_level.append(m)
        xs += [float(v)] * B
        ys += m.tolist()
    means = [float(m.mean()) for m in per_level]
    return AttributeControllability(
        attribute=attribute, levels=[float(v) for v in levels], measured_mean=means,
        measured_std=[float(m.std()) for m in per_level], prior_mean=float(base.mean()),
        spearman_levels=_spearman(levels, means), spearman_samples=_spearman(xs, ys),
        windows=B, settings={"sampler": asdict(opts), "control_scale": control_scale, "seed": seed},
    )


def plot_attribute_controllability(result: AttributeControllability, path: str | Path) -> None:
    """Requested against measured level (mean +- std over the test bodies), the prior alone dashed."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.errorbar(result.levels, result.measured_mean, yerr=result.measured_std, fmt="o-", capsize=3, label="adapter")
    ax.axhline(result.prior_mean, ls="--", color="grey", label="prior alone")
    ax.plot([0, 1], [0, 1], ":", color="k", lw=0.8, label="requested = measured")
    ax.set_xlabel(f"requested {result.attribute} level")
    ax.set_ylabel(f"measured {result.attribute} (calibrated)")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_title(f"{result.attribute}: Spearman {result.spearman_levels:.2f} (levels), "
                 f"{result.spearman_samples:.2f} (samples)", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(str(path))


def text_controllability(prior, loaded_adapter: ad.LoadedAdapter, data_dir: str | Path,
                         prompts: dict[str, str] | None = None, num_windows: int = 32,
                         opts: SessionOptions = SessionOptions(), control_scale: float = 1.0,
                         seed: int = 0) -> TextControllability:
    """Match rate of the prompts' hand behaviour, adapter against the prior alone."""
    from handprior_runtime.model import text_encoder

    if loaded_adapter.config.kind != "text":
        raise ValueError("text controllability needs a text adapter")
    prompts = prompts or TEXT_PROMPTS
    ds, batch = _test_windows(data_dir, prior.config, num_windows)
    B = batch["body"].shape[0]
    # The measuring stick: the fist-tightness CDF of the test split's own hands.
    gt = ds.get_batch(np.arange(0, len(ds), max(1, len(ds) // 1000)))["hands"]
    calib = attr.AttributeCalibration.fit("fist", attr.window_attribute("fist", gt).numpy())

    def matches(hands: torch.Tensor, expect: str) -> np.ndarray:
        m = calib(attr.window_attribute("fist", hands).numpy()).mean(-1)
        return m >= 0.5 if expect == "clenched" else m < 0.5

    base = _generate(prior, batch, None, None, opts, control_scale, seed)
    emb = text_encoder.encode(list(prompts))
    rows, a_all, p_all = {}, [], []
    for (prompt, expect), e in zip(prompts.items(), emb):
        controls = ad.ControlBatch.stack([e] * B, loaded_adapter.config.control_dim)
        hands = _generate(prior, batch, loaded_adapter.adapter, controls, opts, control_scale, seed)
        a, p = matches(hands, expect), matches(base, expect)
        rows[prompt] = {"expect": expect, "adapter_match": float(a.mean()), "prior_match": float(p.mean())}
        a_all.append(a)
        p_all.append(p)
    return TextControllability(rows, float(np.concatenate(a_all).mean()), float(np.concatenate(p_all).mean()), B,
                               {"sampler": asdict(opts), "control_scale": control_scale, "seed": seed})


def write_report(result, path: str | Path) -> None:
    Path(path).write_text(json.dumps(result.to_dict(), indent=1) + "\n")
