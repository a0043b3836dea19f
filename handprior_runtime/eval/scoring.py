"""One method's hands scored against the test clips' ground truth, with the
metrics of :mod:`metrics`: FID and diversity in the motion embedding, MPJPE,
root error, jerk, hand motion variance and joint limits, frame-weighted over clips."""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from handprior_runtime.core.constants import L
from handprior_runtime.eval import metrics as M
from handprior_runtime.eval.clips import EvalClip
from handprior_runtime.eval.motion_embedding import _Windows, clip_windows, embed_windows

# The results table's metrics: (key, column title, format).
RESULT_COLUMNS = (
    ("fid", "FID ↓", "{:.3f}"),
    ("diversity", "Diversity ↑", "{:.3f}"),
    ("fps", "FPS ↑", "{:.0f}"),
    ("mpjpe_cm", "MPJPE (cm) ↓", "{:.3f}"),
    ("root_err_deg", "Root Err (deg) ↓", "{:.3f}"),
    ("jerk", "Vel. Smooth. ↓", "{:.4f}"),
)


class Scored(NamedTuple):
    """A method's row: its table label, its metrics, its hands ``samples[seed][clip]``."""

    label: str
    metrics: dict
    samples: list


def world_hand_positions(hands: np.ndarray, clip: EvalClip) -> np.ndarray:
    """(T, 32, 6) -> (T, 42, 3) world positions (cm) of both hands' 21 joints."""
    p = M.hand_positions(hands, M.wrist_positions(clip.body))  # (T, 2, 21, 3) facing frame
    w = np.einsum("tij,tkmj->tkmi", clip.face, p) + clip.origin[:, None, None]
    return w.reshape(len(hands), -1, 3)


def _frame_mean(values: list[tuple[float, int]]) -> float:
    num = sum(v * n for v, n in values)
    den = sum(n for _, n in values)
    return float(num / den) if den else float("nan")


def score(preds: list[list[np.ndarray]], clips: list[EvalClip], ae, gt_emb: np.ndarray) -> dict:
    """Metrics of one method: ``preds[seed][clip]`` hand states (S >= 1)."""
    S = len(preds)
    embs = []
    for s in range(S):
        w = [clip_windows(preds[s][c]) for c in range(len(clips))]
        w = np.concatenate(w) if w else np.zeros((0, L, 32, 6), np.float32)
        embs.append(embed_windows(ae, w))
    embs_a = np.stack(embs)  # (S, N, D)
    out: dict = {"samples_per_body": S, "fid_windows": int(embs_a.shape[1])}
    finite = all(np.isfinite(preds[s][c]).all() for s in range(S) for c in range(len(clips)))
    out["finite"] = bool(finite)
    if not finite:
        return {**out, **{k: float("nan") for k, _, _ in RESULT_COLUMNS if k != "fps"}}
    if embs_a.shape[1] >= 2 and len(gt_emb) >= 2:
        per_seed = [M.fid(embs_a[s], gt_emb) for s in range(S)]
        out["fid"] = float(np.mean(per_seed))
        out["fid_per_seed"] = [float(v) for v in per_seed]
    else:
        out["fid"] = float("nan")
    out["diversity"] = M.diversity(embs_a) if S > 1 and embs_a.shape[1] > 0 else 0.0
    mp, tips, root, jerk, var, lim = [], [], [], [], [], []
    for s in range(S):
        for c, clip in enumerate(clips):
            p, T = preds[s][c], clip.num_frames
            mp.append((M.mpjpe(p, clip.hands, clip.body), T))
            tips.append((M.mpjpe(p, clip.hands, clip.body, tips_only=True), T))
            root.append((M.root_error(p, clip.hands, clip.body), T))
            jerk.append((M.jerk(world_hand_positions(p, clip)), T - 3))
            var.append((M.hand_motion_variance(p, clip.body), T))
            lim.append((M.within_limits_fraction(p, clip.body), T))
    out.update(mpjpe_cm=_frame_mean(mp), mpjpe_tips_cm=_frame_mean(tips), root_err_deg=_frame_mean(root),
               jerk=_frame_mean(jerk), hand_motion_variance_cm2=_frame_mean(var), within_limits=_frame_mean(lim))
    return out


def score_ground_truth(clips: list[EvalClip], ae, gt_emb: np.ndarray, train_windows: np.ndarray) -> dict:
    """The reference row: the test hands themselves, and the FID of as many
    *training* windows against the test windows (the floor of this sample size)."""
    out: dict = {"mpjpe_cm": 0.0, "root_err_deg": 0.0, "diversity": float("nan"), "fps": float("nan")}
    if len(train_windows) >= 2 and len(gt_emb) >= 2:
        out["fid"] = M.fid(embed_windows(ae, train_windows), gt_emb)
    else:
        out["fid"] = float("nan")
    out["jerk"] = _frame_mean([(M.jerk(world_hand_positions(c.hands, c)), c.num_frames - 3) for c in clips])
    out["hand_motion_variance_cm2"] = _frame_mean([(M.hand_motion_variance(c.hands, c.body), c.num_frames) for c in clips])
    out["within_limits"] = _frame_mean([(M.within_limits_fraction(c.hands, c.body), c.num_frames) for c in clips])
    return out


def train_window_sample(data_dir: Path, n: int, seed: int) -> np.ndarray:
    """``n`` random L-frame hand windows of the train split (the FID floor's sample)."""
    return train_window_sample_with_starts(data_dir, n, seed)[0]


def train_window_sample_with_starts(data_dir: Path, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`train_window_sample` and each window's first frame (global, in hands.npy)."""
    ds = _Windows(data_dir, "train")
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(ds.starts.size, size=min(n, ds.starts.size), replace=False))
    return ds.batch(idx).reshape(len(idx), L, 32, 6), ds.starts[idx]
