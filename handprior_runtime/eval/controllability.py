"""Controllability of the control adapters (issue 10, paper 4.3).

- attribute: hands sampled over test bodies at each requested fist level; the
  fist tightness of the generated hands is MEASURED with the same attribute
  functions that labelled the training windows (data/attributes.py, calibrated
  by the adapter's own calibration); reported per level, with Spearman
  correlations (over the per-level means and over every sample) and a plot.
- text: how often the generated motion matches the prompt's hand behaviour,
  measured with the attribute functions (a prompt names a clenched or an open
  hand: the measured tightness, calibrated on the test split's own hands, must
  lie on that side of 0.5), for the adapter against the prior alone on the same
  bodies and noise.

Sampling is the reference sampler (engine/samplers.py ``sample``) over the
denoiser of :func:`handprior_runtime.model.adapters.adapted_denoiser`. Each
test body streams ``rollout`` consecutive windows, the first from its ground-truth
history, each next one from the hands generated before it (as the runtime does),
and what is measured are the frames after the first window.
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

# Prompts and the side of 0.5 (calibrated fist tightness) their hands must be on.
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


def _test_windows(data_dir: str | Path, prior_config, num_windows: int, rollout: int = 1) -> tuple[HandWindowDataset, list[dict]]:
    """Up to ``num_windows`` test bodies, each ``rollout`` consecutive windows of one clip:
    a list of ``rollout`` batches (window k of every body)."""
    ds = HandWindowDataset(data_dir, "test", prior_config.history_frames, prior_config.window_frames)
    if len(ds) == 0:
        raise ValueError(f"{data_dir}: the test split has no windows")
    # Window k of a body starts k * L frames later; windows never cross a clip, so
    # every one of them being a test window keeps the body inside one clip.
    pos = {int(s): i for i, s in enumerate(ds.starts)}
    ok = [i for i, s in enumerate(ds.starts) if all(int(s) + k * ds.L in pos for k in range(rollout))]
    if not ok:
        raise ValueError(f"{data_dir}: no test clip is long enough for {rollout} consecutive windows")
    pick = np.asarray(ok)[np.unique(np.linspace(0, len(ok) - 1, min(num_windows, len(ok))).round().astype(np.int64))]
    return ds, [ds.get_batch([pos[int(ds.starts[i]) + k * ds.L] for i in pick]) for k in range(rollout)]


@torch.no_grad()
def _generate(prior, batches: list[dict], adapter, controls, opts: SessionOptions, control_scale: float,
              seed: int) -> torch.Tensor:
    """(B, W * L, 32, 6) hands sampled autoregressively over W consecutive windows, as the
    runtime streams them: window 0 from the ground-truth history, each next one from the
    last P generated frames, every window with the given per-row controls."""
    B = batches[0]["body"].shape[0]
    dev = next(prior.parameters()).device
    g = torch.Generator().manual_seed(seed)
    history = batches[0]["history"].reshape(B, prior.P, -1).to(dev)
    out = []
    for batch in batches:
        cond = prior.encode_condition(batch["body"].to(dev), history)
        null = prior.null_like(cond)
        fn = ad.adapted_denoiser(prior, cond, null, adapter, controls, opts.guidance, control_scale)
        x_T = torch.randn(B, prior.L, prior.config.hand_dim, generator=g).to(dev)
        x = sample(fn, x_T, opts, g)
        history = x[:, -prior.P :]
        out.append(x.reshape(B, prior.L, -1, 6).cpu())
    return torch.cat(out, 1)


def attribute_controllability(prior, loaded_adapter: ad.LoadedAdapter, data_dir: str | Path,
                              attribute: str = "fist", levels=DEFAULT_LEVELS, num_windows: int = 32,
                              opts: SessionOptions = SessionOptions(), control_scale: float = 1.0,
                              seed: int = 0, rollout: int = 3) -> AttributeControllability:
    """Measured ``attribute`` of hands generated at each requested level (see the module docstring),
    over ``rollout`` streamed windows per test body (all measured frames after the first window
    when rollout > 1: the first still continues the ground-truth history)."""
    cfg = loaded_adapter.config
    if cfg.kind != "attribute":
        raise ValueError("attribute controllability needs an attribute adapter")
    if attribute not in loaded_adapter.calibration:
        raise ValueError(f"the adapter carries no calibration for {attribute!r}")
    calib = loaded_adapter.calibration[attribute]
    _, batch = _test_windows(data_dir, prior.config, num_windows, rollout)
    B = batch[0]["body"].shape[0]
    skip = prior.L if rollout > 1 else 0

    def measure(hands: torch.Tensor) -> np.ndarray:
        return calib(attr.window_attribute(attribute, hands[:, skip:]).numpy()).mean(-1)  # (B,) both hands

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
        windows=B, settings={"sampler": asdict(opts), "control_scale": control_scale, "seed": seed, "rollout": rollout},
    )


def plot_attribute_controllability(results: "AttributeControllability | list[AttributeControllability]",
                                   path: str | Path) -> None:
    """Requested against measured level (mean +- std over the test bodies), one curve per
    result (e.g. per control guidance, all of one attribute), the prior alone dashed."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    results = results if isinstance(results, list) else [results]
    name = results[0].attribute
    fig = Figure(figsize=(5, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for r in results:
        label = f"adapter, control guidance {r.settings.get('control_scale', 1.0):g} (Spearman {r.spearman_levels:.2f})"
        ax.errorbar(r.levels, r.measured_mean, yerr=r.measured_std, fmt="o-", capsize=3, label=label)
    ax.axhline(results[0].prior_mean, ls="--", color="grey", label="prior alone")
    ax.plot([0, 1], [0, 1], ":", color="k", lw=0.8, label="requested = measured")
    ax.set_xlabel(f"requested {name} level")
    ax.set_ylabel(f"measured {name} (calibrated)")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_title(f"{name}: measured on {results[0].windows} test bodies; Spearman over samples "
                 + ", ".join(f"{r.spearman_samples:.2f}" for r in results), fontsize=8)
    ax.legend(fontsize=7)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(str(path))


def text_controllability(prior, loaded_adapter: ad.LoadedAdapter, data_dir: str | Path,
                         prompts: dict[str, str] | None = None, num_windows: int = 32,
                         opts: SessionOptions = SessionOptions(), control_scale: float = 1.0,
                         seed: int = 0, rollout: int = 3) -> TextControllability:
    """Match rate of the prompts' hand behaviour, adapter against the prior alone."""
    from handprior_runtime.model import text_encoder

    if loaded_adapter.config.kind != "text":
        raise ValueError("text controllability needs a text adapter")
    prompts = prompts or TEXT_PROMPTS
    ds, batch = _test_windows(data_dir, prior.config, num_windows, rollout)
    B = batch[0]["body"].shape[0]
    skip = prior.L if rollout > 1 else 0
    # The measuring stick: the fist-tightness CDF of the test split's own hands.
    gt = ds.get_batch(np.arange(0, len(ds), max(1, len(ds) // 1000)))["hands"]
    calib = attr.AttributeCalibration.fit("fist", attr.window_attribute("fist", gt).numpy())

    def matches(hands: torch.Tensor, expect: str) -> np.ndarray:
        m = calib(attr.window_attribute("fist", hands[:, skip:]).numpy()).mean(-1)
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
                               {"sampler": asdict(opts), "control_scale": control_scale, "seed": seed, "rollout": rollout})


def write_report(result, path: str | Path) -> None:
    Path(path).write_text(json.dumps(result.to_dict(), indent=1) + "\n")


def run_controllability(prior_dir: str | Path, adapter_dir: str | Path, data_dir: str | Path, out_dir: str | Path,
                        num_windows: int = 32, control_scales=(1.0, 2.0), rollout: int = 3, seed: int = 0) -> list:
    """Load a prior and its adapter, measure controllability at each control guidance
    scale, and write ``controllability_<kind>_cs<scale>.json`` (+ ``.png`` for attributes)
    into ``out_dir``; returns the results. What ``handprior eval`` is meant to call."""
    from handprior_runtime.model.checkpoint import load_checkpoint

    loaded = load_checkpoint(prior_dir)
    adapter = ad.load_adapter(adapter_dir, loaded.meta["checksum"])
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    results = []
    for cs in control_scales:
        stem = out_dir / f"controllability_{adapter.config.kind}_cs{cs:g}"
        if adapter.config.kind == "attribute":
            res = attribute_controllability(loaded.model, adapter, data_dir, num_windows=num_windows,
                                            control_scale=cs, seed=seed, rollout=rollout)
            plot_attribute_controllability(res, stem.with_suffix(".png"))
        else:
            res = text_controllability(loaded.model, adapter, data_dir, num_windows=num_windows,
                                       control_scale=cs, seed=seed, rollout=rollout)
        write_report(res, stem.with_suffix(".json"))
        results.append(res)
    return results
