"""What an evaluation writes: the results table (results.md), strict JSON, and
the PNG plots (metrics, samples across seeds, skeleton strip, sweep)."""

from __future__ import annotations

import json
import math
import os
import platform
from pathlib import Path

import numpy as np
import torch

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.constants import MODEL_FPS
from handprior_runtime.core.features import apply_hands
from handprior_runtime.eval import metrics as M
from handprior_runtime.eval.clips import EvalClip
from handprior_runtime.eval.scoring import RESULT_COLUMNS
from handprior_runtime.eval.settings import PRIOR_VARIANTS

MODEL_LABEL = "Our AR-based prior"


# --------------------------------------------------------------------------- tables and JSON


def fmt(v, pattern: str) -> str:
    """``pattern.format(v)``; a missing or non-finite value is a dash."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return pattern.format(v)


def results_table(rows: list[tuple[str, dict]], bold: str | None = None) -> str:
    head = "| Method | " + " | ".join(c[1] for c in RESULT_COLUMNS) + " |"
    sep = "|---|" + "---:|" * len(RESULT_COLUMNS)
    lines = [head, sep]
    for label, m in rows:
        name = f"**{label}**" if label == bold else label
        lines.append(f"| {name} | " + " | ".join(fmt(m.get(k), f) for k, _, f in RESULT_COLUMNS) + " |")
    return "\n".join(lines)


def results_md(doc: dict, rows: list[tuple[str, dict]]) -> str:
    """results.md: the table of ``rows`` with what each column measures."""
    d, s = doc["data"], doc["settings"]
    hands = ", ".join(d.get("hands") or ["unknown"])
    lines = [
        "# Body-hand prior evaluation",
        "",
        f"Test split of `{d['dir']}` ({hands} hands): {len(d['test_clips'])} of {d['test_clips_total']} clips, "
        f"{d['frames']} frames, {d['fid_windows']} FID windows; {s['seeds']} seeds per body. "
        f"Model `{doc['model']['dir']}`; sampler {s['sampler']} {s['steps']} steps, guidance {s['guidance']}, "
        f"history weight {s.get('history_weight', 1.0)}, commit {s['commit']}; device {doc['device']}.",
        "",
        results_table(rows, bold=MODEL_LABEL),
        "",
        "- FID: Fréchet distance in the learned hand-motion embedding (motion autoencoder trained on the train "
        "split; latent standardised, total variance 1), mean over seeds. The ground-truth row's FID is that of as "
        "many *training* windows against the test windows: the floor for this sample size.",
        "- Diversity: mean embedding distance between samples of different seeds for the same body (0 for "
        "deterministic methods).",
        "- FPS: hand frames per wall-clock second with all test clips (and seeds) streamed together through engine "
        "sessions; baselines: whole-clip prediction. Single-stream FPS of the model: "
        f"{fmt(doc['methods']['model'].get('fps_single_stream'), '{:.0f}')}.",
        "- MPJPE: cm, wrist + 5 fingertips per hand, FK with the ground-truth wrist positions (the wrists add 0).",
        "- Root Err: degrees, geodesic angle between predicted and ground-truth wrist rotations in the forearm frame.",
        "- Vel. Smooth.: mean jerk, cm/frame³ at 30 FPS (×27000 for cm/s³), world positions of all 42 hand joints.",
    ]
    if any(k in doc["methods"] for k in PRIOR_VARIANTS):
        lines.append(f"- Prior variants are trained with `train_prior` for {s['baseline_steps']} steps (`--baseline-steps`) "
                     "and compared with the unchanged recipe at the same budget (the 'same recipe' row).")
    return "\n".join(lines) + "\n"


def device_name(engine) -> str:
    dev = engine.backend.device
    if getattr(dev, "type", str(dev)) == "cuda":
        return f"CUDA {torch.cuda.get_device_name(dev)}"
    return f"CPU ({platform.processor() or platform.machine()}, {os.cpu_count()} cores, {torch.get_num_threads()} torch threads)"


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o).__name__)


def _clean(o):
    """NaN/inf -> None for strict JSON."""
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, (float, np.floating)) and not math.isfinite(float(o)):
        return None
    return o


def write_json(path: Path, doc: dict) -> None:
    """Strict JSON (NaN and inf as null; numpy values and paths as plain ones)."""
    path.write_text(json.dumps(_clean(doc), indent=1, default=_json_default) + "\n")


# --------------------------------------------------------------------------- plots


def _figure(w: float, h: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def plot_metrics(rows: list[tuple[str, dict]], path: Path) -> Path:
    fig = _figure(15, 7)
    labels = [r[0] for r in rows]
    for k, (key, title, _) in enumerate(RESULT_COLUMNS):
        ax = fig.add_subplot(2, 3, k + 1)
        vals = [r[1].get(key) for r in rows]
        vals = [v if isinstance(v, (int, float)) and v is not None and math.isfinite(v) else 0.0 for v in vals]
        colors = ["#d62728" if lab == MODEL_LABEL else ("#999999" if lab.startswith("Ground") else "#1f77b4") for lab in labels]
        ax.barh(range(len(vals)), vals, color=colors)
        ax.set_yticks(range(len(vals)))
        ax.set_yticklabels(labels if k % 3 == 0 else [""] * len(labels), fontsize=7)
        ax.invert_yaxis()
        if key == "fps" and any(v > 0 for v in vals):
            ax.set_xscale("log")
        ax.set_title(title, fontsize=9)
        ax.grid(True, axis="x", alpha=0.3)
        ax.tick_params(axis="x", labelsize=7)
    fig.tight_layout()
    fig.savefig(str(path))
    return path


def _finger_curl_deg(hands: np.ndarray) -> np.ndarray:
    """(T, 32, 6) -> (T, 2): mean rotation angle (deg) of each hand's 15 finger joints."""
    R = rot.r6d_to_matrix(np.asarray(hands, dtype=np.float64))
    ang = M.geodesic_deg(R, np.eye(3))
    return np.stack([ang[:, 1:16].mean(-1), ang[:, 17:32].mean(-1)], -1)


def plot_diversity(clip: EvalClip, samples: list[np.ndarray], path: Path) -> Path:
    fig = _figure(11, 5.5)
    t = np.arange(clip.num_frames) / MODEL_FPS
    gt_c = _finger_curl_deg(clip.hands)
    gt_w = M.geodesic_deg(M.wrist_local(clip.hands, clip.body), np.eye(3))
    for row, (what, gt) in enumerate((("mean finger joint angle (deg)", gt_c), ("wrist angle to forearm (deg)", gt_w))):
        for side in range(2):
            ax = fig.add_subplot(2, 2, 2 * row + side + 1)
            for k, h in enumerate(samples):
                v = _finger_curl_deg(h) if row == 0 else M.geodesic_deg(M.wrist_local(h, clip.body), np.eye(3))
                ax.plot(t, v[:, side], lw=1, label=f"seed {k}")
            ax.plot(t, gt[:, side], "k--", lw=1.3, label="ground truth")
            ax.set_title(f"{('left', 'right')[side]} hand: {what}", fontsize=9)
            ax.set_xlabel("s", fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(True, alpha=0.3)
            if row == 0 and side == 0:
                ax.legend(fontsize=7)
    fig.suptitle(f"Samples across seeds for one body: {clip.name}", fontsize=10)
    fig.tight_layout()
    fig.savefig(str(path))
    return path


def plot_skeletons(clip: EvalClip, rows: list[tuple[str, np.ndarray]], path: Path, frames: int = 6) -> Path:
    from handprior_runtime.eval.preview import draw_motions

    motions = [(label, apply_hands(clip.motion, h)) for label, h in rows]
    return draw_motions(motions, path, num_frames=frames, title=f"{clip.name}: ground truth vs samples")


def plot_sweep(entries: list[dict], path: Path) -> Path:
    fig = _figure(13, 4)
    for k, (key, title) in enumerate((("fid", "FID"), ("mpjpe_cm", "MPJPE (cm)"), ("jerk", "jerk (cm/frame³)"))):
        ax = fig.add_subplot(1, 3, k + 1)
        for e in entries:
            x, y = e["metrics"].get("fps"), e["metrics"].get(key)
            if x is None or y is None or not (math.isfinite(x) and math.isfinite(y)):
                continue
            ax.scatter([x], [y], s=18)
            ax.annotate(e["label"], (x, y), fontsize=6, xytext=(3, 3), textcoords="offset points")
        ax.set_xscale("log")
        from matplotlib.ticker import NullFormatter, ScalarFormatter

        ax.xaxis.set_major_formatter(ScalarFormatter())
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("FPS (log)", fontsize=8)
        ax.set_title(f"{title} against speed", fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    fig.savefig(str(path))
    return path
