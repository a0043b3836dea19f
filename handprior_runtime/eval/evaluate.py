"""`handprior eval`: the prior evaluation of paper section 4 on a data directory.

    handprior eval --model DIR --data DIR [--out DIR] [--quick] [--sweep] [--wild] [--controllability]

What it does, all on the data directory's *test* split (clips of a
``handprior data build`` directory, their real or synthetic hands as ground
truth; nothing here depends on how the hands were made), one module per stage:

1. :mod:`clips` rebuilds every test clip's body motion on the template from its
   stored body features, and :mod:`generate` streams it through the real
   runtime path, one :class:`engine.Engine` session per clip and seed, all
   sessions of a model at once so the engine batches their windows.
2. Trains (or reuses) the FID embedding (:mod:`motion_embedding`) on the train
   split; :mod:`ablations` fits the baselines of :mod:`baselines` and trains the
   prior's ablations there.
3. :mod:`scoring` scores every method with :mod:`metrics`, and :mod:`report`
   writes, into ``--out``: ``metrics.json``, ``results.md`` (the paper's table
   layout), PNG plots (``metrics.png``, ``diversity_seeds.png``,
   ``skeleton_strip.png``); with ``--sweep`` (:mod:`sweep`) ``sweep.json`` /
   ``sweep.md`` / ``sweep.png`` (sampler, guidance and commit against speed),
   with ``--wild`` (:mod:`wild`) ``wild.json`` / ``wild.md`` and the BVH files
   of the in-the-wild runs; with ``--controllability`` (:mod:`control_stage`)
   ``controllability.json`` / ``controllability.md`` / ``controllability_fist.png``
   (the control adapters' controllability and the prior's metrics with them).

Caches in ``--out`` (reused by a later run on the same data): ``motion_ae/``,
``baselines/regressor/`` and ``ablations/<variant>/`` (train_prior runs).

This module is the orchestration and the command line; it imports the stages
when it runs, so building the command's flags (from :class:`EvalSettings`)
loads no model code.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

from handprior_runtime.engine.options import SessionOptions
from handprior_runtime.eval.settings import METHODS, EvalSettings


class _Log:
    def __init__(self, stream=None):
        self.stream = stream or sys.stdout
        self.t0 = time.perf_counter()

    def __call__(self, msg: str) -> None:
        print(f"[{time.perf_counter() - self.t0:7.1f}s] {msg}", file=self.stream, flush=True)


def _model_info(model_dir: Path, loaded) -> dict:
    from handprior_runtime.model.checkpoint import read_checkpoint_config

    tr = loaded.meta.get("training", {}) if isinstance(loaded.meta, dict) else {}
    return {"dir": str(model_dir), "sha256": read_checkpoint_config(model_dir).get("sha256"),
            "config": loaded.config.to_dict(),
            "training_step": tr.get("step"), "training_data": tr.get("data_dir"),
            "parameters": sum(p.numel() for p in loaded.model.parameters())}


def run_eval(model_dir: str | Path | None, data_dir: str | Path, out_dir: str | Path,
             settings: EvalSettings = EvalSettings(), log=None) -> dict:
    """The whole evaluation (see the module docstring); returns the metrics.json document.

    torch and the BLAS under numpy run with ``settings.threads`` threads (default 1):
    the models here are small, and on a shared CPU extra threads mostly contend."""
    import torch
    from threadpoolctl import threadpool_limits

    threads = settings.resolved().threads
    prev = torch.get_num_threads()
    try:
        with threadpool_limits(limits=threads):
            return _run_eval(model_dir, data_dir, out_dir, settings, log)
    finally:
        torch.set_num_threads(prev)


def _run_eval(model_dir, data_dir, out_dir, settings: EvalSettings, log) -> dict:
    import numpy as np
    import torch

    from handprior_runtime.core.constants import L
    from handprior_runtime.engine.core import BUNDLED_MODEL
    from handprior_runtime.eval import baselines as BL
    from handprior_runtime.eval import report
    from handprior_runtime.eval.ablations import run_ablations, run_baselines
    from handprior_runtime.eval.clips import select_clips
    from handprior_runtime.eval.generate import make_engine
    from handprior_runtime.eval.motion_embedding import clip_windows, embed_windows, load_or_train
    from handprior_runtime.eval.scoring import Scored, score_ground_truth, train_window_sample
    from handprior_runtime.eval.sweep import run_sweep, sweep_key
    from handprior_runtime.eval.wild import run_wild
    from handprior_runtime.model.checkpoint import load_checkpoint

    log = log or _Log()
    st = settings.resolved()
    data_dir = Path(data_dir)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model_dir = Path(model_dir) if model_dir else BUNDLED_MODEL
    t_start = time.perf_counter()
    loaded = load_checkpoint(model_dir)
    torch.set_num_threads(st.threads)
    if st.controllability:  # its adapters are checked now, not after the rest of the evaluation
        from handprior_runtime.eval.control_stage import check

        check(loaded, st)

    manifest = {}
    if (data_dir / "manifest.json").is_file():
        manifest = json.loads((data_dir / "manifest.json").read_text())
    test_all = BL.load_clips(data_dir, "test")
    if not test_all:
        raise ValueError(f"{data_dir}: the test split has no clips")
    clips = select_clips(test_all, st.clips, st.max_frames)
    seeds = [st.seed + k for k in range(st.seeds)]
    log(f"{len(clips)} of {len(test_all)} test clips ({sum(c.num_frames for c in clips)} frames), {len(seeds)} seeds")

    ae, ae_meta = load_or_train(data_dir, out / "motion_ae", st.fid_model, steps=st.ae_steps, seed=st.seed, log=log)
    gt_windows = np.concatenate([clip_windows(c.hands) for c in clips]) if clips else np.zeros((0, L, 32, 6))
    gt_emb = embed_windows(ae, gt_windows)
    if len(gt_emb) < 2:
        log(f"note: fewer than 2 full {L}-frame test windows: FID is undefined")

    # --- the model, through the streaming runtime
    engine = make_engine(loaded, st)
    opts = st.session_options()
    log(f"generating with the model: {opts.sampler} {opts.steps} steps, guidance {opts.guidance}, "
        f"history weight {opts.history_weight}, commit {opts.commit}")
    model = _model_row(engine, clips, seeds, opts, report.MODEL_LABEL, ae, gt_emb)
    preds = model.samples
    frames = sum(c.num_frames for c in clips) * len(seeds)
    wall = model.metrics["generation_seconds"]
    log(f"model: {frames} frames in {wall:.1f} s ({frames / wall:.0f} FPS batched)")

    # --- the same model under its other sampler: the distilled student beside the
    # prior's own (or the prior beside the student), same clips and seeds
    other = _other_sampler(engine, opts)
    extra: dict[str, Scored] = {}
    if other is not None:
        key, label, other_opts = other
        log(f"generating with {label}")
        extra[key] = _model_row(engine, clips, seeds, other_opts, f"{report.MODEL_LABEL} ({label})", ae, gt_emb)

    # --- what it is compared with, and the ground truth reference
    compared = {**run_baselines(st, data_dir, out, clips, ae, gt_emb, log),
                **run_ablations(st, loaded, data_dir, out, clips, seeds, opts, ae, gt_emb, log)}
    train_w = train_window_sample(data_dir, len(gt_windows), st.seed)
    truth = Scored("Ground truth (reference)", score_ground_truth(clips, ae, gt_emb, train_w), [])
    methods = {**{k: compared[k] for k in METHODS if k in compared}, "model": model, **extra, "ground_truth": truth}
    rows = [(m.label, m.metrics) for m in methods.values()]

    doc = {
        "format": "handprior-eval/1",
        "model": _model_info(model_dir, loaded),
        "data": {"dir": str(data_dir), "hands": manifest.get("hands"), "test_clips_total": len(test_all),
                 "test_clips": [c.name for c in clips], "frames": sum(c.num_frames for c in clips),
                 "fid_windows": int(len(gt_windows))},
        "settings": asdict(st),
        "device": report.device_name(engine),
        "units": {
            "fid": "Frechet distance in the motion-AE embedding (standardised latent / sqrt(D), total variance 1)",
            "diversity": "mean pairwise embedding distance between seeds for the same body (same space as FID)",
            "fps": "hand frames generated per wall-clock second, all test clips and seeds streamed together",
            "mpjpe_cm": "cm, wrist + 5 fingertips per hand, FK at the ground-truth wrist positions",
            "root_err_deg": "degrees, geodesic angle of the wrist rotation in its forearm's frame",
            "jerk": "cm / frame^3 at 30 FPS (x 27000 for cm / s^3): mean |third difference| of the world positions "
                    "of all 2 x 21 hand joints",
        },
        "labels": {k: m.label for k, m in methods.items()},
        "methods": {k: m.metrics for k, m in methods.items()},
        "motion_ae": ae_meta,
    }
    report.write_json(out / "metrics.json", doc)
    (out / "results.md").write_text(report.results_md(doc, rows))
    if st.plots:
        report.plot_metrics(rows, out / "metrics.png")
        if clips:
            report.plot_diversity(clips[0], [preds[s][0] for s in range(len(seeds))], out / "diversity_seeds.png")
            strip = [("ground truth", clips[0].hands)]
            strip += [(f"ours seed {seeds[s]}", preds[s][0]) for s in range(min(2, len(seeds)))]
            if "regressor" in methods:
                strip.append(("regressor", methods["regressor"].samples[0][0]))
            report.plot_skeletons(clips[0], strip, out / "skeleton_strip.png")

    if st.sweep:
        reuse = {sweep_key(opts): (model.metrics, None)} if st.sweep_clips >= len(clips) else None
        doc["sweep"] = run_sweep(engine, clips[: st.sweep_clips], seeds, ae, st, out, log, reuse=reuse)
    if st.wild:
        doc["wild"] = run_wild(engine, clips[: st.wild_clips], replace(opts, seed=seeds[0]), out, log,
                               reference=preds[0][: st.wild_clips])
    if st.controllability:
        from handprior_runtime.eval.control_stage import run_stage

        doc["controllability"] = run_stage(loaded, data_dir, out, st, clips, seeds, opts, ae, gt_emb, log)
    doc["seconds"] = round(time.perf_counter() - t_start, 1)
    report.write_json(out / "metrics.json", doc)
    log(f"wrote {out / 'metrics.json'} and {out / 'results.md'} ({doc['seconds']} s)")
    return doc


def _model_row(engine, clips, seeds: list[int], opts: SessionOptions, label: str, ae, gt_emb):
    """The model's row (a ``Scored``) under ``opts``: all clips and seeds streamed
    together, then one stream alone (latency-bound rather than batched)."""
    from handprior_runtime.eval.generate import generate
    from handprior_runtime.eval.scoring import Scored, score

    preds, wall = generate(engine, clips, seeds, opts)
    frames = sum(c.num_frames for c in clips) * len(seeds)
    row = Scored(label, {**score(preds, clips, ae, gt_emb), "fps": frames / wall, "generation_seconds": wall}, preds)
    _, wall1 = generate(engine, clips[:1], [seeds[0]], opts)
    row.metrics["fps_single_stream"] = clips[0].num_frames / wall1
    return row


def _other_sampler(engine, opts: SessionOptions) -> tuple[str, str, SessionOptions] | None:
    """(methods key, label, options) of the model's other sampler, where the engine serves
    a student: the prior's default sampler when ``opts`` runs the student, else the student
    (None where the student is not trained for ``opts``' guidance)."""
    from handprior_runtime.engine.core import runs_distilled

    student = getattr(engine, "student", None)
    if student is None or not student.fits(opts.guidance):
        return None
    if runs_distilled(opts, None, student):
        o = replace(opts, sampler="ddim")
        return "model_prior_sampler", f"the prior's sampler, ddim {o.steps} steps", o
    o = replace(opts, sampler="distilled")
    return "model_distilled", f"distilled student, {student.steps} steps", o


# --------------------------------------------------------------------------- command line


def register(subparsers) -> None:
    """Add the ``eval`` sub-command to a ``handprior`` argparse sub-parser set: one
    flag per :class:`EvalSettings` field, with its default and help."""
    from handprior_runtime.dataclass_cli import add_fields

    e = subparsers.add_parser("eval", help="evaluate a prior against baselines on a data directory's test split",
                              description=__doc__.split("\n\n")[0])
    e.add_argument("--model", default=None, help="checkpoint directory (default: the bundled model)")
    e.add_argument("--data", default=None, help="a directory written by `handprior data build` (needed unless --captured)")
    e.add_argument("--out", default="eval", help="output directory (metrics.json, results.md, plots, caches)")
    add_fields(e, EvalSettings)
    e.set_defaults(func=_eval_command)


def settings_from_args(args) -> EvalSettings:
    from handprior_runtime.dataclass_cli import given

    return EvalSettings(**given(args, EvalSettings))


def _eval_command(args) -> int:
    settings = settings_from_args(args)
    if settings.captured is not None:
        from handprior_runtime.eval.captured import run_captured

        st = settings.resolved()
        run_captured(args.model, settings.captured, args.out, data_dir=args.data,
                     options=replace(st.session_options(), seed=st.seed),
                     device=st.device, threads=st.threads, plots=st.plots, precision=st.precision,
                     student=st.student)
        print((Path(args.out) / "captured.md").read_text())
        return 0  # --data gave the mean-pose baseline; the split's evaluation is a run of its own
    if args.data is None:
        raise ValueError("handprior eval needs --data DIR (a built data directory) or --captured DIR")
    doc = run_eval(args.model, args.data, args.out, settings)
    print((Path(args.out) / "results.md").read_text())
    if "wild" in doc:
        print((Path(args.out) / "wild.md").read_text())
    if "controllability" in doc:
        print((Path(args.out) / "controllability.md").read_text())
    return 0
