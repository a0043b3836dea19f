"""`handprior eval`: the prior evaluation of paper section 4 on a data directory.

    handprior eval --model DIR --data DIR [--out DIR] [--quick] [--sweep] [--wild]

What it does, all on the data directory's *test* split (clips of a
``handprior data build`` directory, their real or synthetic hands as ground
truth; nothing here depends on how the hands were made):

1. Rebuilds every test clip's body motion on the template from its stored body
   features (exactly: the features are re-derived bit for bit, see
   :func:`motion_from_features`) and streams it through the real runtime path,
   one :class:`engine.Engine` session per clip and seed, all sessions of a
   model at once so the engine batches their windows.
2. Trains (or reuses) the FID embedding (:mod:`motion_ae`) on the train split,
   and the baselines of :mod:`baselines` on the train split.
3. Scores every method with :mod:`metrics` and writes, into ``--out``:
   ``metrics.json``, ``results.md`` (the paper's table layout), PNG plots
   (``metrics.png``, ``diversity_seeds.png``, ``skeleton_strip.png``),
   with ``--sweep`` ``sweep.json`` / ``sweep.md`` / ``sweep.png`` (sampler,
   guidance and commit against speed), with ``--wild`` ``wild.json`` /
   ``wild.md`` and the BVH files of the in-the-wild runs.

Caches in ``--out`` (reused by a later run on the same data): ``motion_ae/``,
``baselines/regressor/`` and ``ablations/<variant>/`` (train_prior runs).
"""

from __future__ import annotations

import json
import math
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from handprior_runtime.eval import baselines as BL
from handprior_runtime.eval import metrics as M
from handprior_runtime.core import rotations as rot
from handprior_runtime.core.bvh import format_bvh, parse_bvh
from handprior_runtime.model.checkpoint import LoadedModel, load_checkpoint
from handprior_runtime.core.example_rigs import mixamo_rig
from handprior_runtime.core.features import apply_hands, body_features, hand_state
from handprior_runtime.core.kinematics import Motion
from handprior_runtime.eval.motion_embedding import clip_windows, embed_windows, load_or_train
from handprior_runtime.model.network import L
from handprior_runtime.core.retarget import PRESETS, TARGET_FPS, bvh_to_motion, build_retargeter, motion_to_bvh, resample, to_source, to_template
from handprior_runtime.engine.session import RigSpec, SessionOptions, build_rig
from handprior_runtime.core.skeleton import BODY_JOINTS, LOWER_BODY_JOINTS, TEMPLATE

MODEL_FPS = TARGET_FPS  # the model's frame rate
BODY_INDEX = np.array(TEMPLATE.indices(BODY_JOINTS))
FROZEN_VARIANCE_CM2 = 0.05  # hand motion variance below this (cm^2, forearm frame) counts as frozen hands
LIMITS_OK_FRACTION = 0.95  # share of hand rotations inside the anatomical limits that counts as respected
RESULT_COLUMNS = (
    ("fid", "FID ↓", "{:.3f}"),
    ("diversity", "Diversity ↑", "{:.3f}"),
    ("fps", "FPS ↑", "{:.0f}"),
    ("mpjpe_cm", "MPJPE (cm) ↓", "{:.3f}"),
    ("root_err_deg", "Root Err (deg) ↓", "{:.3f}"),
    ("jerk", "Vel. Smooth. ↓", "{:.4f}"),
)
MODEL_LABEL = "Our AR-based prior"


# --------------------------------------------------------------------------- settings


@dataclass
class EvalSettings:
    """Knobs of an evaluation; ``None`` entries take the quick / full default (:meth:`resolved`)."""

    quick: bool = False
    clips: int | None = None  # test clips evaluated (all / quick 20)
    seeds: int | None = None  # samples per body (3 / quick 2)
    max_frames: int | None = None  # frames per clip (all / quick 300)
    commit: int = 15  # session commit: frames emitted per window
    steps: int = 8  # sampler steps per window
    sampler: str = "ddim"
    guidance: float = 1.5
    baselines: tuple[str, ...] = ("rest", "mean", "nn", "regressor", "no-kcca", "no-lower-body")
    baseline_steps: int | None = None  # train_prior steps of the prior variants (300 / quick 30)
    ae_steps: int | None = None  # FID autoencoder training steps (1500 / quick 300)
    regressor_steps: int | None = None  # Body2Hands-like regressor steps (1000 / quick 200)
    fid_model: str | None = None  # a trained motion AE directory to use instead of training one
    device: str = "auto"
    threads: int | None = None  # CPU threads (None: 1 -- small models on a shared CPU run best on one)
    sweep: bool = False
    sweep_clips: int | None = None  # clips of the sweep (8 / quick 6)
    wild: bool = False
    wild_clips: int | None = None  # clips of the in-the-wild runs (4 / quick 2)
    plots: bool = True
    seed: int = 0

    def resolved(self) -> "EvalSettings":
        q = self.quick

        def pick(v, full, quick):
            return v if v is not None else (quick if q else full)

        return replace(
            self,
            clips=pick(self.clips, None, 20),
            seeds=pick(self.seeds, 3, 2),
            max_frames=pick(self.max_frames, None, 300),
            baseline_steps=pick(self.baseline_steps, 300, 30),
            ae_steps=pick(self.ae_steps, 1500, 300),
            regressor_steps=pick(self.regressor_steps, 1000, 200),
            sweep_clips=pick(self.sweep_clips, 8, 6),
            wild_clips=pick(self.wild_clips, 4, 2),
            threads=self.threads if self.threads is not None else 1,
            baselines=tuple(self.baselines),
        )

    def session_options(self) -> SessionOptions:
        return SessionOptions(commit=self.commit, steps=self.steps, sampler=self.sampler, guidance=self.guidance)


# --------------------------------------------------------------------------- clips


def motion_from_features(body: np.ndarray, fps: float = MODEL_FPS) -> tuple[Motion, np.ndarray, np.ndarray]:
    """A template clip whose :func:`features.body_features` are ``body`` (T, 22, 12).

    The features are facing-frame (heading and ground position removed), so the
    world trajectory is rebuilt: frame t's joints one frame earlier are, in
    frame t's facing coordinates, ``pos_t - vel_t / fps``; a 2D rigid fit
    (yaw + ground translation, Procrustes over the 22 joints) to ``pos_{t-1}``
    gives the heading change and step of every frame. The first frame faces +Z
    at the origin. Hand joints hold the rest pose (they are no input).
    Returns (motion, facing rotations (T, 3, 3), facing origins (T, 3)).
    """
    b = np.asarray(body, dtype=np.float64)
    T = len(b)
    pos, vel = b[..., 0:3], b[..., 3:6]
    local = rot.r6d_to_matrix(b[..., 6:12])
    if T == 0:
        raise ValueError("motion_from_features needs at least one frame")
    # Per frame t >= 1: fit q = Rot(a) p + d in the ground plane (x, z).
    P = pos[:-1][..., [0, 2]]  # (T-1, 22, 2) joints of frame t-1 in frame t-1's coordinates
    Q = (pos[1:] - vel[1:] / fps)[..., [0, 2]]  # the same joints in frame t's coordinates
    pm, qm = P.mean(1, keepdims=True), Q.mean(1, keepdims=True)
    H = np.einsum("tji,tjk->tik", P - pm, Q - qm)
    a = np.arctan2(H[:, 0, 1] - H[:, 1, 0], H[:, 0, 0] + H[:, 1, 1])
    c, s = np.cos(a), np.sin(a)
    rot2 = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (T-1, 2, 2)
    d = qm[:, 0] - np.einsum("tij,tj->ti", rot2, pm[:, 0])
    # Frame t's heading is frame t-1's turned by a (all rotations about +Y).
    yaw = np.concatenate([[0.0], np.cumsum(a)])
    cy, sy = np.cos(yaw), np.sin(yaw)
    face = np.zeros((T, 3, 3))
    face[:, 0, 0], face[:, 0, 2], face[:, 1, 1], face[:, 2, 0], face[:, 2, 2] = cy, sy, 1.0, -sy, cy
    d3 = np.zeros((T, 3))
    d3[1:, 0], d3[1:, 2] = d[:, 0], d[:, 1]
    origin = -np.cumsum(np.einsum("tij,tj->ti", face, d3), axis=0)
    m = Motion.rest(TEMPLATE, T, fps)
    m.rotations[:, BODY_INDEX] = local
    m.rotations[:, 0] = face @ local[:, 0]
    m.positions[:, 0] = origin + np.einsum("tij,tj->ti", face, pos[:, 0])
    return m, face, origin


@dataclass
class EvalClip:
    name: str
    body: np.ndarray  # (T, 22, 12) raw body state
    hands: np.ndarray  # (T, 32, 6) ground truth
    motion: Motion  # template body (hands at rest), body_features(motion) == body
    face: np.ndarray  # (T, 3, 3) facing rotations of the rebuilt trajectory
    origin: np.ndarray  # (T, 3)
    mirrored: bool = False

    @property
    def num_frames(self) -> int:
        return len(self.body)


def select_clips(clips: list[BL.Clip], limit: int | None, max_frames: int | None, min_frames: int = 4) -> list[EvalClip]:
    """Up to ``limit`` clips spread evenly over the name-sorted list, each cut to ``max_frames``."""
    clips = sorted((c for c in clips if c.num_frames >= min_frames), key=lambda c: c.name)
    if limit is not None and len(clips) > limit:
        idx = np.unique(np.round(np.linspace(0, len(clips) - 1, limit)).astype(int))
        clips = [clips[i] for i in idx]
    out = []
    for c in clips:
        T = c.num_frames if max_frames is None else min(c.num_frames, max_frames)
        body = np.array(c.body[:T], dtype=np.float32)
        m, face, origin = motion_from_features(body)
        out.append(EvalClip(c.name, body, np.array(c.hands[:T], dtype=np.float32), m, face, origin, c.mirrored))
    return out


# --------------------------------------------------------------------------- streaming


def template_rig_spec() -> RigSpec:
    """The template's 22 body joints as a client rig (no fingers: the session adds the template hand)."""
    joints = []
    for j, n in enumerate(BODY_JOINTS):
        p = TEMPLATE.parents[j]
        joints.append({"name": n, "parent": TEMPLATE.names[p] if p >= 0 else None, "offset": TEMPLATE.offsets[j].tolist()})
    return RigSpec(joint_map={n: n for n in BODY_JOINTS}, joints=joints)


@dataclass
class _RigInput:
    on_rig: Motion  # the clip on the session's (extended) rig skeleton
    root: np.ndarray  # (T, 3)
    quats: np.ndarray  # (T, 22, 4) local rotations of the rig's own joints


def _rig_input(motion: Motion, rig) -> _RigInput:
    skel = rig.retargeter.source
    T = motion.num_frames
    rest = Motion(skel, rot.identity((T, len(skel))), np.broadcast_to(skel.offsets, (T, len(skel), 3)).copy(), motion.fps)
    on_rig = to_source(motion, rest, rig.retargeter, BODY_JOINTS)
    src = rig.source_index
    root = on_rig.positions[:, src[0]]
    return _RigInput(on_rig, root, rot.matrix_to_quat(on_rig.rotations[:, src]))


def rig_quats_to_hands(quats: np.ndarray, rig, on_rig: Motion) -> np.ndarray:
    """A session's output (T, H, 4) local quaternions of ``rig.hand_indices`` ->
    the template hand state (T, 32, 6), through the rig's own retargeter."""
    R = on_rig.rotations.copy()
    R[:, rig.hand_indices] = rot.quat_to_matrix(np.asarray(quats, dtype=np.float64))
    tm = to_template(Motion(rig.retargeter.source, R, on_rig.positions, on_rig.fps), rig.retargeter)
    return hand_state(tm)


def generate(engine, clips: list[EvalClip], seeds: list[int], options: SessionOptions) -> tuple[list[list[np.ndarray]], float]:
    """Hands for every (seed, clip) through engine sessions: all sessions of a
    chunk are opened and fed at once, then the engine runs them together.
    Returns (hands[seed][clip] (T, 32, 6), wall seconds of the streaming)."""
    spec = template_rig_spec()
    rig = build_rig(spec)
    inputs = [_rig_input(c.motion, rig) for c in clips]
    jobs = [(si, ci) for si in range(len(seeds)) for ci in range(len(clips))]
    out: list[list[np.ndarray | None]] = [[None] * len(clips) for _ in seeds]
    per_chunk = max(1, engine.config.max_sessions - len(engine.sessions))
    wall = 0.0
    for a in range(0, len(jobs), per_chunk):
        chunk = jobs[a : a + per_chunk]
        t0 = time.perf_counter()
        open_ = []
        for si, ci in chunk:
            got: list = []
            T = clips[ci].num_frames
            opts = replace(options, seed=int(seeds[si]), fps=MODEL_FPS, max_pending=max(options.max_pending, T + 1))
            s = engine.open_session(spec, opts, got.append)
            s.push_quaternions(inputs[ci].root, inputs[ci].quats)
            s.flush()
            open_.append((si, ci, s, got))
        engine.run_until_idle()
        wall += time.perf_counter() - t0
        for si, ci, s, got in open_:
            q = np.concatenate([f.rotations for f in got])
            if len(q) != clips[ci].num_frames:
                raise RuntimeError(f"session for {clips[ci].name} returned {len(q)} of {clips[ci].num_frames} frames")
            out[si][ci] = rig_quats_to_hands(q, s.rig, inputs[ci].on_rig)
            engine.close_session(s.id)
    return out, wall  # type: ignore[return-value]


def make_engine(loaded: LoadedModel, settings: EvalSettings, max_sessions: int = 512):
    from handprior_runtime.engine.core import Engine, EngineConfig

    cfg = EngineConfig(device=settings.device, backend="torch", max_wait_ms=0.0, max_batch=256,
                       threads=settings.threads, max_sessions=max_sessions)
    return Engine(loaded, cfg)


# --------------------------------------------------------------------------- scoring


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


def _train_window_sample(data_dir: Path, n: int, seed: int) -> np.ndarray:
    from handprior_runtime.eval.motion_embedding import _Windows

    ds = _Windows(data_dir, "train")
    rng = np.random.default_rng(seed)
    idx = rng.choice(ds.starts.size, size=min(n, ds.starts.size), replace=False)
    return ds.batch(np.sort(idx)).reshape(len(idx), L, 32, 6)


# --------------------------------------------------------------------------- report


def _fmt(v, pattern: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return pattern.format(v)


def results_table(rows: list[tuple[str, dict]], bold: str | None = None) -> str:
    head = "| Method | " + " | ".join(c[1] for c in RESULT_COLUMNS) + " |"
    sep = "|---|" + "---:|" * len(RESULT_COLUMNS)
    lines = [head, sep]
    for label, m in rows:
        name = f"**{label}**" if label == bold else label
        lines.append(f"| {name} | " + " | ".join(_fmt(m.get(k), f) for k, _, f in RESULT_COLUMNS) + " |")
    return "\n".join(lines)


def _device_name(engine) -> str:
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


# --------------------------------------------------------------------------- the evaluation


class _Log:
    def __init__(self, stream=None):
        self.stream = stream or sys.stdout
        self.t0 = time.perf_counter()

    def __call__(self, msg: str) -> None:
        print(f"[{time.perf_counter() - self.t0:7.1f}s] {msg}", file=self.stream, flush=True)


def _model_info(model_dir: Path, loaded: LoadedModel) -> dict:
    tr = loaded.meta.get("training", {}) if isinstance(loaded.meta, dict) else {}
    from handprior_runtime.model.checkpoint import read_checkpoint_config

    return {"dir": str(model_dir), "sha256": read_checkpoint_config(model_dir).get("sha256"),
            "config": loaded.config.to_dict(),
            "training_step": tr.get("step"), "training_data": tr.get("data_dir"),
            "parameters": sum(p.numel() for p in loaded.model.parameters())}


def run_eval(model_dir: str | Path | None, data_dir: str | Path, out_dir: str | Path,
             settings: EvalSettings = EvalSettings(), log=None) -> dict:
    """The whole evaluation (see the module docstring); returns the metrics.json document.

    torch and the BLAS under numpy run with ``settings.threads`` threads (default 1):
    the models here are small, and on a shared CPU extra threads mostly contend."""
    from threadpoolctl import threadpool_limits

    threads = settings.resolved().threads
    prev = torch.get_num_threads()
    try:
        with threadpool_limits(limits=threads):
            return _run_eval(model_dir, data_dir, out_dir, settings, log)
    finally:
        torch.set_num_threads(prev)


def _run_eval(model_dir, data_dir, out_dir, settings: EvalSettings, log) -> dict:
    from handprior_runtime.engine.core import BUNDLED_MODEL

    log = log or _Log()
    st = settings.resolved()
    data_dir = Path(data_dir)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model_dir = Path(model_dir) if model_dir else BUNDLED_MODEL
    unknown = [b for b in st.baselines if b not in ("rest", "mean", "nn", "regressor", *BL.PRIOR_VARIANTS)]
    if unknown:
        raise ValueError(f"unknown baselines {unknown}; known: rest, mean, nn, regressor, {', '.join(BL.PRIOR_VARIANTS)}")
    t_start = time.perf_counter()
    loaded = load_checkpoint(model_dir)
    torch.set_num_threads(st.threads)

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

    results: dict[str, dict] = {}
    labels: dict[str, str] = {}
    samples: dict[str, list[list[np.ndarray]]] = {}

    # --- the model, through the streaming runtime
    engine = make_engine(loaded, st)
    opts = st.session_options()
    opts.validate()
    log(f"generating with the model: {opts.sampler} {opts.steps} steps, guidance {opts.guidance}, commit {opts.commit}")
    preds, wall = generate(engine, clips, seeds, opts)
    frames = sum(c.num_frames for c in clips) * len(seeds)
    results["model"] = {**score(preds, clips, ae, gt_emb), "fps": frames / wall, "generation_seconds": wall}
    labels["model"], samples["model"] = MODEL_LABEL, preds
    # One stream alone (latency-bound rather than batched).
    single, wall1 = generate(engine, clips[:1], [seeds[0]], opts)
    results["model"]["fps_single_stream"] = clips[0].num_frames / wall1
    log(f"model: {frames} frames in {wall:.1f} s ({frames / wall:.0f} FPS batched)")

    # --- baselines
    stats = _data_stats(data_dir)
    train_clips = BL.load_clips(data_dir, "train")
    simple = {"rest": BL.RestPose, "mean": BL.MeanPose, "nn": BL.NearestNeighbour}
    for name in st.baselines:
        if name in simple or name == "regressor":
            if name == "regressor":
                bl = BL.Body2HandsRegressor(steps=st.regressor_steps, cache_dir=out / "baselines" / "regressor",
                                            data_dir=data_dir, seed=st.seed)
            else:
                bl = simple[name]()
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
            results[name], labels[name], samples[name] = res, bl.label, [p]
            log(f"{bl.label}: fitted in {fit_s:.1f} s")
    variants = [v for v in st.baselines if v in BL.PRIOR_VARIANTS]
    if variants:
        tr = loaded.meta.get("training", {})
        same_data = tr.get("data_dir") == str(data_dir.resolve())
        if not (same_data and tr.get("step") == st.baseline_steps):
            variants = ["same-budget"] + variants  # a like-for-like reference at the variants' budget
        for v in variants:
            lab, overrides = BL.PRIOR_VARIANTS[v]
            log(f"training prior variant {v} ({st.baseline_steps} steps)")
            t0 = time.perf_counter()
            ckpt = BL.train_prior_variant(data_dir, out / "ablations" / v, loaded.config, overrides, st.baseline_steps,
                                          batch_size=int(tr.get("batch_size", 64)), lr=float(tr.get("lr", 3e-4)),
                                          seed=st.seed, device=st.device, num_threads=st.threads)
            fit_s = time.perf_counter() - t0
            eng_v = make_engine(load_checkpoint(ckpt), st)
            p, w = generate(eng_v, clips, seeds, opts)
            results[v] = {**score(p, clips, ae, gt_emb), "fps": frames / w, "fit_seconds": fit_s,
                          "steps": st.baseline_steps, "overrides": overrides}
            labels[v], samples[v] = lab.format(steps=st.baseline_steps), p
            torch.set_num_threads(st.threads)

    # --- ground truth reference
    train_w = _train_window_sample(data_dir, len(gt_windows), st.seed)
    results["ground_truth"] = score_ground_truth(clips, ae, gt_emb, train_w)
    labels["ground_truth"] = "Ground truth (reference)"

    order = [k for k in ("rest", "mean", "nn", "regressor", "same-budget", "no-kcca", "no-lower-body") if k in results]
    rows = [(labels[k], results[k]) for k in order] + [(labels["model"], results["model"]),
                                                      (labels["ground_truth"], results["ground_truth"])]
    device = _device_name(engine)
    doc = {
        "format": "handprior-eval/1",
        "model": _model_info(model_dir, loaded),
        "data": {"dir": str(data_dir), "hands": manifest.get("hands"), "test_clips_total": len(test_all),
                 "test_clips": [c.name for c in clips], "frames": sum(c.num_frames for c in clips),
                 "fid_windows": int(len(gt_windows))},
        "settings": asdict(st),
        "device": device,
        "units": {
            "fid": "Frechet distance in the motion-AE embedding (standardised latent / sqrt(D), total variance 1)",
            "diversity": "mean pairwise embedding distance between seeds for the same body (same space as FID)",
            "fps": "hand frames generated per wall-clock second, all test clips and seeds streamed together",
            "mpjpe_cm": "cm, wrist + 5 fingertips per hand, FK at the ground-truth wrist positions",
            "root_err_deg": "degrees, geodesic angle of the wrist rotation in its forearm's frame",
            "jerk": "cm / frame^3 at 30 FPS (x 27000 for cm / s^3): mean |third difference| of the world positions "
                    "of all 2 x 21 hand joints",
        },
        "labels": labels,
        "methods": results,
        "motion_ae": ae_meta,
    }
    write_json(out / "metrics.json", doc)
    (out / "results.md").write_text(_results_md(doc, rows))
    if st.plots:
        plot_metrics(rows, out / "metrics.png")
        if clips:
            plot_diversity(clips[0], [preds[s][0] for s in range(len(seeds))], out / "diversity_seeds.png")
            strip = [("ground truth", clips[0].hands)] + [(f"ours seed {seeds[s]}", preds[s][0]) for s in range(min(2, len(seeds)))]
            if "regressor" in samples:
                strip.append(("regressor", samples["regressor"][0][0]))
            plot_skeletons(clips[0], strip, out / "skeleton_strip.png")

    if st.sweep:
        doc["sweep"] = run_sweep(engine, clips[: st.sweep_clips], seeds, ae, st, out, log,
                                 reuse={_sweep_key(opts): (results["model"], None)} if st.sweep_clips >= len(clips) else None)
    if st.wild:
        doc["wild"] = run_wild(engine, clips[: st.wild_clips], replace(opts, seed=seeds[0]), out, log,
                               reference=preds[0][: st.wild_clips])
    doc["seconds"] = round(time.perf_counter() - t_start, 1)
    write_json(out / "metrics.json", doc)
    log(f"wrote {out / 'metrics.json'} and {out / 'results.md'} ({doc['seconds']} s)")
    return doc


def _data_stats(data_dir: Path) -> dict:
    from handprior_runtime.data.dataset import load_stats

    return load_stats(data_dir)


def _results_md(doc: dict, rows: list[tuple[str, dict]]) -> str:
    d, s = doc["data"], doc["settings"]
    hands = ", ".join(d.get("hands") or ["unknown"])
    lines = [
        "# Body-hand prior evaluation",
        "",
        f"Test split of `{d['dir']}` ({hands} hands): {len(d['test_clips'])} of {d['test_clips_total']} clips, "
        f"{d['frames']} frames, {d['fid_windows']} FID windows; {s['seeds']} seeds per body. "
        f"Model `{doc['model']['dir']}`; sampler {s['sampler']} {s['steps']} steps, guidance {s['guidance']}, "
        f"commit {s['commit']}; device {doc['device']}.",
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
        f"{_fmt(doc['methods']['model'].get('fps_single_stream'), '{:.0f}')}.",
        "- MPJPE: cm, wrist + 5 fingertips per hand, FK with the ground-truth wrist positions (the wrists add 0).",
        "- Root Err: degrees, geodesic angle between predicted and ground-truth wrist rotations in the forearm frame.",
        "- Vel. Smooth.: mean jerk, cm/frame³ at 30 FPS (×27000 for cm/s³), world positions of all 42 hand joints.",
    ]
    if any(k in doc["methods"] for k in BL.PRIOR_VARIANTS):
        lines.append(f"- Prior variants are trained with `train_prior` for {s['baseline_steps']} steps (`--baseline-steps`) "
                     "and compared with the unchanged recipe at the same budget (the 'same recipe' row).")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- sweep

SWEEP_CONFIGS: tuple[tuple[str, int, float, int], ...] = (
    # (sampler, steps, guidance, commit): one factor at a time around the default
    ("ddim", 8, 1.5, 15),
    ("ddpm", 50, 1.5, 15),
    ("ddpm", 50, 1.5, 45),  # the paper's configuration
    ("ddim", 4, 1.5, 15),
    ("ddim", 16, 1.5, 15),
    ("ddim", 8, 1.0, 15),
    ("ddim", 8, 2.5, 15),
    ("ddim", 8, 4.0, 15),
    ("ddim", 8, 1.5, 45),
    ("ddim", 8, 1.5, 5),
)


def _sweep_key(o: SessionOptions) -> tuple:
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
        if reuse and _sweep_key(o) in reuse:
            m = reuse[_sweep_key(o)][0]
        else:
            p, w = generate(engine, clips, seeds, o)
            m = {**score(p, clips, ae, gt_emb), "fps": frames / w, "generation_seconds": w}
        entries.append({"label": label, "sampler": sampler, "steps": steps, "guidance": g, "commit": commit,
                        "metrics": m})
        log(f"sweep {label}: FID {_fmt(m.get('fid'), '{:.3f}')}, MPJPE {_fmt(m.get('mpjpe_cm'), '{:.3f}')}, "
            f"{_fmt(m.get('fps'), '{:.0f}')} FPS")
    lines = ["# Quality against speed", "",
             f"{len(clips)} test clips, {len(seeds)} seeds; one factor changed at a time from the default "
             f"(ddim 8, guidance 1.5, commit 15). FPS: batched over all clips and seeds on this device.", "",
             "| Sampler | Steps | Guidance | Commit | " + " | ".join(c[1] for c in RESULT_COLUMNS) + " |",
             "|---|---:|---:|---:|" + "---:|" * len(RESULT_COLUMNS)]
    for e in entries:
        lines.append(f"| {e['sampler']} | {e['steps']} | {e['guidance']:g} | {e['commit']} | "
                     + " | ".join(_fmt(e["metrics"].get(k), f) for k, _, f in RESULT_COLUMNS) + " |")
    (out / "sweep.md").write_text("\n".join(lines) + "\n")
    write_json(out / "sweep.json", {"clips": [c.name for c in clips], "seeds": seeds, "entries": entries})
    if st.plots:
        plot_sweep(entries, out / "sweep.png")
    return entries


# --------------------------------------------------------------------------- in the wild

def to_mixamo_bvh(motion: Motion, fps: float = 24.0) -> str:
    """A template body clip as a Mixamo-rig BVH at ``fps`` (the in-the-wild input)."""
    rig = mixamo_rig(fingers=False, fps=fps)
    m = resample(motion, fps)
    src = bvh_to_motion(rig)
    T = m.num_frames
    rest = Motion(src.skeleton, rot.identity((T, len(src.skeleton))), np.broadcast_to(src.skeleton.offsets, (T, len(src.skeleton), 3)).copy(), fps)
    rt = build_retargeter(Motion(src.skeleton, rot.identity((1, len(src.skeleton))), src.skeleton.offsets[None].copy(), fps),
                          PRESETS["mixamo"])
    on_rig = to_source(m, rest, rt, BODY_JOINTS)
    return format_bvh(motion_to_bvh(on_rig, rig))


def upper_body_only(motion: Motion) -> Motion:
    """The clip with the legs held at their rest pose (identity local rotations)."""
    rots = motion.rotations.copy()
    rots[:, TEMPLATE.indices(LOWER_BODY_JOINTS)] = np.eye(3)
    return Motion(motion.skeleton, rots, motion.positions.copy(), motion.fps)


def _wild_checks(hands: np.ndarray, body: np.ndarray, gt_hands: np.ndarray, gt_body: np.ndarray,
                 reference: np.ndarray | None, world: np.ndarray) -> dict:
    finite = bool(np.isfinite(hands).all())
    T = min(len(hands), len(gt_hands))
    out = {"frames": int(len(hands)), "finite": finite}
    if not finite:
        return {**out, "ok": False}
    var = M.hand_motion_variance(hands, body)
    lim = M.within_limits_fraction(hands, body)
    out.update(
        root_err_deg=M.root_error(hands[:T], gt_hands[:T], body[:T], gt_body[:T]),
        jerk=M.jerk(world) if len(world) >= 4 else float("nan"),
        hand_motion_variance_cm2=var,
        gt_hand_motion_variance_cm2=M.hand_motion_variance(gt_hands, gt_body),
        within_limits=lim,
        frozen=bool(var < FROZEN_VARIANCE_CM2),
    )
    if reference is not None:
        Tr = min(T, len(reference))
        out["root_err_vs_clean_deg"] = M.root_error(hands[:Tr], reference[:Tr], body[:Tr], gt_body[:Tr])
    out["ok"] = bool(finite and not out["frozen"] and lim >= LIMITS_OK_FRACTION)
    return out


def run_wild(engine, clips: list[EvalClip], options: SessionOptions, out: Path, log,
             reference: list[np.ndarray] | None = None) -> dict:
    """In-the-wild inputs built from test clips (never trained on): (a) the clip
    retargeted to a Mixamo-named, metre-scaled, Z-up, A-pose, 24 FPS rig
    without fingers, written as BVH and completed through :mod:`complete`;
    (b) the template clip with the legs held at rest. Root Error against the
    clip's ground-truth hands and against the model's completion of the clean
    clip, jerk, hand motion variance, joint limits and NaN checks."""
    from handprior_runtime.engine.complete import complete_bvh_text

    wdir = out / "wild"
    wdir.mkdir(parents=True, exist_ok=True)
    res: dict = {"mixamo_bvh": [], "upper_body_only": []}
    for k, c in enumerate(clips):
        text = to_mixamo_bvh(c.motion, fps=24.0)
        stem = c.name.replace("#", "_")
        (wdir / f"{stem}.mixamo.bvh").write_text(text)
        t0 = time.perf_counter()
        done = complete_bvh_text(engine, text, "mixamo", options)
        secs = time.perf_counter() - t0
        (wdir / f"{stem}.mixamo.completed.bvh").write_text(done)
        rig = build_rig(RigSpec(preset="mixamo", hierarchy=text))
        data = parse_bvh(done, "completed.bvh")
        tm = resample(to_template(bvh_to_motion(data), rig.retargeter), MODEL_FPS)
        hands, body = hand_state(tm), body_features(tm)
        T = min(len(hands), c.num_frames)
        world = _world_from_motion(apply_hands(tm, hands))
        entry = {"clip": c.name, "seconds": secs, **_wild_checks(hands[:T], body[:T], c.hands, c.body,
                                                                   reference[k] if reference else None, world[:T])}
        res["mixamo_bvh"].append(entry)
    # (b) upper body only, through engine sessions on the template rig
    half = [EvalClip(c.name, body_features(upper_body_only(c.motion)), c.hands, upper_body_only(c.motion), c.face,
                     c.origin, c.mirrored) for c in clips]
    preds, _ = generate(engine, half, [options.seed], options)
    for k, (c, h) in enumerate(zip(half, preds[0])):
        world = world_hand_positions(h, c)
        entry = {"clip": c.name, **_wild_checks(h, c.body, clips[k].hands, clips[k].body,
                                                   reference[k] if reference else None, world)}
        res["upper_body_only"].append(entry)
    summary = {}
    for key, entries in res.items():
        ok = [e for e in entries if e.get("finite")]
        summary[key] = {
            "clips": len(entries),
            "all_ok": all(e["ok"] for e in entries),
            **{m: float(np.mean([e[m] for e in ok])) if ok else float("nan")
               for m in ("root_err_deg", "root_err_vs_clean_deg", "jerk", "hand_motion_variance_cm2",
                         "gt_hand_motion_variance_cm2", "within_limits") if all(m in e for e in ok)},
            "any_nan": any(not e["finite"] for e in entries),
            "any_frozen": any(e.get("frozen", False) for e in entries),
        }
    res["summary"] = summary
    res["thresholds"] = {"frozen_variance_cm2": FROZEN_VARIANCE_CM2, "limits_ok_fraction": LIMITS_OK_FRACTION}
    write_json(out / "wild.json", res)
    lines = ["# In-the-wild inputs", "",
             "Test clips the model never trained on: (a) retargeted to a Mixamo-named rig (metres, Z up, A-pose rest, "
             "24 FPS, no fingers), written as BVH and completed with `complete.py`; (b) the body cut to the upper half "
             "(legs held at rest), streamed through engine sessions.", "",
             "| Input | Clips | Root Err vs GT (deg) | Root Err vs clean input (deg) | Jerk (cm/frame³) | "
             "Hand motion var. (cm²) [GT] | Within limits | NaN | Frozen | OK |",
             "|---|---:|---:|---:|---:|---:|---:|---|---|---|"]
    for key, name in (("mixamo_bvh", "Mixamo rig BVH"), ("upper_body_only", "Upper body only")):
        s = summary[key]
        lines.append(
            f"| {name} | {s['clips']} | {_fmt(s.get('root_err_deg'), '{:.2f}')} | {_fmt(s.get('root_err_vs_clean_deg'), '{:.2f}')} | "
            f"{_fmt(s.get('jerk'), '{:.4f}')} | {_fmt(s.get('hand_motion_variance_cm2'), '{:.2f}')} "
            f"[{_fmt(s.get('gt_hand_motion_variance_cm2'), '{:.2f}')}] | {_fmt(s.get('within_limits'), '{:.3f}')} | "
            f"{'yes' if s['any_nan'] else 'no'} | {'yes' if s['any_frozen'] else 'no'} | {'yes' if s['all_ok'] else 'NO'} |")
    lines += ["", f"Frozen: hand motion variance (forearm frame) below {FROZEN_VARIANCE_CM2} cm²; limits respected: at least "
              f"{LIMITS_OK_FRACTION:.0%} of hand rotations inside `hand_anatomy.within_limits` (1° slack)."]
    (out / "wild.md").write_text("\n".join(lines) + "\n")
    log(f"wild: mixamo ok={summary['mixamo_bvh']['all_ok']}, upper body ok={summary['upper_body_only']['all_ok']}")
    return res


def _world_from_motion(m: Motion) -> np.ndarray:
    """(T, 42, 3) world positions of both hands' 21 joints of a template clip."""
    from handprior_runtime.core.skeleton import hand_subtree

    _, pos = m.fk()
    idx = hand_subtree("left")[0] + hand_subtree("right")[0]
    return pos[:, idx]


# --------------------------------------------------------------------------- command line


def register(subparsers) -> None:
    """Add the ``eval`` sub-command to a ``handprior`` argparse sub-parser set."""
    e = subparsers.add_parser("eval", help="evaluate a prior against baselines on a data directory's test split",
                              description=__doc__.split("\n\n")[0])
    e.add_argument("--model", default=None, help="checkpoint directory (default: the bundled model)")
    e.add_argument("--data", required=True, help="a directory written by `handprior data build`")
    e.add_argument("--out", default="eval", help="output directory (metrics.json, results.md, plots, caches)")
    e.add_argument("--quick", action="store_true", help="a subset: 20 test clips of <= 300 frames, 2 seeds, small budgets")
    e.add_argument("--sweep", action="store_true", help="also sampler / guidance / commit against speed (sweep.md)")
    e.add_argument("--wild", action="store_true", help="also in-the-wild inputs: another rig via BVH, upper body only")
    e.add_argument("--clips", type=int, default=None, help="test clips to evaluate (default: all; quick 20)")
    e.add_argument("--seeds", type=int, default=None, help="samples per body (default 3; quick 2)")
    e.add_argument("--max-frames", type=int, default=None, help="cut clips to this many frames")
    e.add_argument("--commit", type=int, default=15, help="frames emitted per window (45: the paper's windows)")
    e.add_argument("--steps", type=int, default=8, help="sampler steps per window")
    e.add_argument("--sampler", default="ddim", choices=["ddim", "ddpm"])
    e.add_argument("--guidance", type=float, default=1.5)
    e.add_argument("--baselines", default="rest,mean,nn,regressor,no-kcca,no-lower-body",
                   help="comma list of rest, mean, nn, regressor, no-kcca, no-lower-body (or 'none')")
    e.add_argument("--baseline-steps", type=int, default=None,
                   help="train_prior steps for the prior variants (default 300; quick 30)")
    e.add_argument("--ae-steps", type=int, default=None, help="FID autoencoder training steps (default 1500; quick 300)")
    e.add_argument("--regressor-steps", type=int, default=None, help="regressor training steps (default 1000; quick 200)")
    e.add_argument("--fid-model", default=None, help="a motion autoencoder directory to use instead of training one")
    e.add_argument("--device", default="auto", help="auto, cpu, cuda")
    e.add_argument("--threads", type=int, default=None, help="CPU threads (default 1)")
    e.add_argument("--no-plots", action="store_true")
    e.add_argument("--seed", type=int, default=0)
    e.set_defaults(func=_eval_command)


def settings_from_args(args) -> EvalSettings:
    bl = () if args.baselines.strip() in ("", "none") else tuple(b.strip() for b in args.baselines.split(",") if b.strip())
    return EvalSettings(
        quick=args.quick, clips=args.clips, seeds=args.seeds, max_frames=args.max_frames, commit=args.commit,
        steps=args.steps, sampler=args.sampler, guidance=args.guidance, baselines=bl, baseline_steps=args.baseline_steps,
        ae_steps=args.ae_steps, regressor_steps=args.regressor_steps, fid_model=args.fid_model, device=args.device,
        threads=args.threads, sweep=args.sweep, wild=args.wild, plots=not args.no_plots, seed=args.seed,
    )


def _eval_command(args) -> int:
    from handprior_runtime.model.checkpoint import CheckpointError
    from handprior_runtime.eval.motion_embedding import MotionAEError

    settings = settings_from_args(args)
    settings.session_options().validate()
    try:
        doc = run_eval(args.model, args.data, args.out, settings)
    except (CheckpointError, MotionAEError) as exc:
        print(f"handprior eval: error: {exc}", file=sys.stderr)
        return 2
    print((Path(args.out) / "results.md").read_text())
    if "wild" in doc:
        print((Path(args.out) / "wild.md").read_text())
    return 0
