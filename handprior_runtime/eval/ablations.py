"""The rows the model is compared with: the baselines of :mod:`baselines` fitted
on the train split and scored, and the prior's ablations (:data:`PRIOR_VARIANTS`:
KCCA replaced by plain cross-attention, no lower-body features, and the unchanged
recipe at the same budget) trained with :func:`training.train_prior` and
streamed through engine sessions like the model."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from handprior_runtime.data.dataset import load_stats
from handprior_runtime.engine.options import SessionOptions
from handprior_runtime.eval import baselines as BL
from handprior_runtime.eval.clips import EvalClip
from handprior_runtime.eval.generate import generate, make_engine
from handprior_runtime.eval.scoring import Scored, score
from handprior_runtime.eval.settings import BASELINES, PRIOR_VARIANTS, EvalSettings
from handprior_runtime.model.checkpoint import LoadedModel, load_checkpoint

_SIMPLE = {"rest": BL.RestPose, "mean": BL.MeanPose, "nn": BL.NearestNeighbour}


def run_baselines(st: EvalSettings, data_dir: Path, out: Path, clips: list[EvalClip], ae, gt_emb: np.ndarray,
                  log) -> dict[str, Scored]:
    """The baselines among ``st.baselines``, fitted on the train split and scored
    (the regressor's training is cached in ``out/baselines/regressor``)."""
    rows: dict[str, Scored] = {}
    names = [n for n in st.baselines if n in BASELINES]
    if not names:
        return rows
    stats = load_stats(data_dir)
    train_clips = BL.load_clips(data_dir, "train")
    for name in names:
        if name == "regressor":
            bl = BL.Body2HandsRegressor(steps=st.regressor_steps, cache_dir=out / "baselines" / "regressor",
                                        data_dir=data_dir, seed=st.seed)
        else:
            bl = _SIMPLE[name]()
        t0 = time.perf_counter()
        bl.fit(train_clips, stats)
        fit_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        p = [bl.predict(c.body) for c in clips]
        pred_s = time.perf_counter() - t0
        res = score([p], clips, ae, gt_emb)
        res.update(fps=sum(c.num_frames for c in clips) / max(pred_s, 1e-9), fit_seconds=fit_s, deterministic=True)
        if getattr(bl, "meta", None):
            res["training"] = bl.meta
        rows[name] = Scored(bl.label, res, [p])
        log(f"{bl.label}: fitted in {fit_s:.1f} s")
    return rows


def run_ablations(st: EvalSettings, loaded: LoadedModel, data_dir: Path, out: Path, clips: list[EvalClip],
                  seeds: list[int], options: SessionOptions, ae, gt_emb: np.ndarray, log) -> dict[str, Scored]:
    """The prior variants among ``st.baselines``, each trained for
    ``st.baseline_steps`` with the evaluated model's recipe (cached in
    ``out/ablations/<name>``), streamed and scored like the model. The unchanged
    recipe at that budget is added unless the model itself is that run."""
    variants = [v for v in st.baselines if v in PRIOR_VARIANTS]
    rows: dict[str, Scored] = {}
    if not variants:
        return rows
    tr = loaded.meta.get("training", {})
    same_data = tr.get("data_dir") == str(data_dir.resolve())
    if not (same_data and tr.get("step") == st.baseline_steps) and "same-budget" not in variants:
        variants = ["same-budget"] + variants  # a like-for-like reference at the variants' budget
    frames = sum(c.num_frames for c in clips) * len(seeds)
    for v in variants:
        label, overrides = PRIOR_VARIANTS[v]
        log(f"training prior variant {v} ({st.baseline_steps} steps)")
        t0 = time.perf_counter()
        ckpt = train_prior_variant(data_dir, out / "ablations" / v, loaded.config, overrides, st.baseline_steps,
                                   batch_size=int(tr.get("batch_size", 64)), lr=float(tr.get("lr", 3e-4)),
                                   seed=st.seed, device=st.device, num_threads=st.threads)
        fit_s = time.perf_counter() - t0
        p, w = generate(make_engine(load_checkpoint(ckpt), st), clips, seeds, options)
        rows[v] = Scored(label.format(steps=st.baseline_steps),
                         {**score(p, clips, ae, gt_emb), "fps": frames / w, "fit_seconds": fit_s,
                          "steps": st.baseline_steps, "overrides": overrides}, p)
        torch.set_num_threads(st.threads)  # training set its own
    return rows


def train_prior_variant(data_dir: str | Path, out_dir: str | Path, base_config, overrides: dict, steps: int,
                        batch_size: int = 64, lr: float = 3e-4, seed: int = 0, device: str = "auto",
                        num_threads: int | None = None) -> Path:
    """Train (or resume / reuse, if ``out_dir`` already holds the same run) a
    prior with ``base_config`` + ``overrides`` for ``steps`` steps; returns its
    checkpoint directory."""
    from handprior_runtime.model.network import get_config
    from handprior_runtime.model.training import TrainConfig, load_train_config, train_prior

    config = TrainConfig(config=get_config(base_config).replace(**overrides), steps=steps, batch_size=batch_size,
                         lr=lr, seed=seed, val_every=steps, ckpt_every=steps, device=device, val_batches=2,
                         sample_eval_windows=0, threads=num_threads)
    extra = {"evaluation_variant": overrides, "licence": "evaluation only"}
    state = Path(out_dir) / "state" / "trainer.json"
    resume = False
    if state.is_file():
        try:
            done = int(json.loads(state.read_text()).get("step", 0))
            ckpt_meta = json.loads((Path(out_dir) / "checkpoint" / "config.json").read_text())["meta"]
            same_data = ckpt_meta["training"]["data_dir"] == str(Path(data_dir).resolve())
            saved = load_train_config(out_dir)
        except (OSError, ValueError, KeyError, TypeError):
            done, same_data, saved = steps + 1, False, None
        # Resume only the same recipe on the same data, not past this budget; anything else starts over.
        resume = done <= steps and same_data and saved is not None and not saved.changed_fixed_fields(config)
    result = train_prior(data_dir, out_dir, config, resume=resume, overwrite=not resume, extra=extra, progress=False)
    return result.checkpoint_dir
