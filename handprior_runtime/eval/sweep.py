"""Quality against speed: the evaluation's metrics for one sampler setting
(sampler, steps, guidance, commit) at a time, changed one factor at a time from
the session defaults; writes sweep.json / sweep.md / sweep.png."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from handprior_runtime.core.constants import DIFFUSION_STEPS, WINDOW_FRAMES
from handprior_runtime.engine.options import DEFAULTS as D
from handprior_runtime.engine.options import SessionOptions
from handprior_runtime.eval.clips import EvalClip
from handprior_runtime.eval.generate import generate
from handprior_runtime.eval.motion_embedding import clip_windows, embed_windows
from handprior_runtime.eval.report import fmt, plot_sweep, write_json
from handprior_runtime.eval.scoring import RESULT_COLUMNS, score
from handprior_runtime.eval.settings import EvalSettings


def _vary(**change) -> tuple[str, int, float, int]:
    """(sampler, steps, guidance, commit): the session defaults with ``change`` applied."""
    o = {"sampler": D.sampler, "steps": D.steps, "guidance": D.guidance, "commit": D.commit, **change}
    return (o["sampler"], o["steps"], o["guidance"], o["commit"])


SWEEP_CONFIGS: tuple[tuple[str, int, float, int], ...] = (
    _vary(),
    _vary(sampler="ddpm", steps=DIFFUSION_STEPS),
    _vary(sampler="ddpm", steps=DIFFUSION_STEPS, commit=WINDOW_FRAMES),  # the paper's configuration
    # The prior's own sampler at three step counts (the default runs the distilled
    # student, which has its own steps, where the model has one).
    _vary(sampler="ddim"),
    _vary(sampler="ddim", steps=4),
    _vary(sampler="ddim", steps=16),
    _vary(guidance=1.5),  # the default before 2026-12-24 (README, how much guidance)
    _vary(guidance=2.5),
    _vary(guidance=4.0),
    _vary(commit=WINDOW_FRAMES),
    _vary(commit=5),
)


def sweep_key(o: SessionOptions) -> tuple:
    return (o.sampler, o.steps, float(o.guidance), o.commit)


def run_sweep(engine, clips: list[EvalClip], seeds: list[int], ae, st: EvalSettings, out: Path, log,
              reuse: dict | None = None, configs=SWEEP_CONFIGS) -> list[dict]:
    """The same metrics for each (sampler, steps, guidance, commit); writes sweep.json / .md / .png."""
    gt_w = np.concatenate([clip_windows(c.hands) for c in clips])
    gt_emb = embed_windows(ae, gt_w)
    entries = []
    frames = sum(c.num_frames for c in clips) * len(seeds)
    for sampler, steps, g, commit in configs:
        o = SessionOptions(commit=commit, steps=steps, sampler=sampler, guidance=g)
        label = f"{sampler} {steps}, s={g:g}, commit {commit}"
        if reuse and sweep_key(o) in reuse:
            m = reuse[sweep_key(o)][0]
        else:
            p, w = generate(engine, clips, seeds, o)
            m = {**score(p, clips, ae, gt_emb), "fps": frames / w, "generation_seconds": w}
        entries.append({"label": label, "sampler": sampler, "steps": steps, "guidance": g, "commit": commit,
                        "metrics": m})
        log(f"sweep {label}: FID {fmt(m.get('fid'), '{:.3f}')}, MPJPE {fmt(m.get('mpjpe_cm'), '{:.3f}')}, "
            f"{fmt(m.get('fps'), '{:.0f}')} FPS")
    lines = ["# Quality against speed", "",
             f"{len(clips)} test clips, {len(seeds)} seeds; one factor changed at a time from the default "
             f"({D.sampler} {D.steps}, guidance {D.guidance:g}, commit {D.commit}). FPS: batched over all clips and "
             "seeds on this device.", "",
             "| Sampler | Steps | Guidance | Commit | " + " | ".join(c[1] for c in RESULT_COLUMNS) + " |",
             "|---|---:|---:|---:|" + "---:|" * len(RESULT_COLUMNS)]
    for e in entries:
        lines.append(f"| {e['sampler']} | {e['steps']} | {e['guidance']:g} | {e['commit']} | "
                     + " | ".join(fmt(e["metrics"].get(k), f) for k, _, f in RESULT_COLUMNS) + " |")
    (out / "sweep.md").write_text("\n".join(lines) + "\n")
    write_json(out / "sweep.json", {"clips": [c.name for c in clips], "seeds": seeds, "entries": entries})
    if st.plots:
        plot_sweep(entries, out / "sweep.png")
    return entries
