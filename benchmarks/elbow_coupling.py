"""Does a prior's finger flexion follow the elbow's bend as its training data's does?

    python benchmarks/elbow_coupling.py --data DATA [--model DIR] [--windows 384] [--guidance 1.5]

Captured hands close as the elbow bends (3-6 degrees of total flexion per degree
of elbow on the real-finger clips, README "How the fingers follow the elbow").
Here, on ``--windows`` test windows of a data build, the total finger flexion
of each hand (its 15 joints' angles from flat, summed) is regressed on the
elbow's bend, for the data's own hands and for the model's samples (a prior's
DDIM 8, a distilled student's own passes; guidance as given) with the window's
captured history and with none (the cold start):

* between windows: each window's mean flexion against its mean bend (does a
  window with a bent arm get a more closed hand?);
* within windows: each frame's deviation from its window's mean flexion
  against the bend's deviation (does the hand close as the arm bends during the
  1.5 s?).

A prior that learned the data's coupling has the data's slopes; one that
learned it weaker has smaller ones; a student that kept its teacher's has its
teacher's.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from handprior_runtime.core import rotations as rot  # noqa: E402
from handprior_runtime.core.skeleton import HAND_WRISTS, SIDES  # noqa: E402
from handprior_runtime.data.dataset import HandWindowDataset  # noqa: E402
from handprior_runtime.engine.core import BUNDLED_MODEL  # noqa: E402
from handprior_runtime.engine.options import SessionOptions  # noqa: E402
from handprior_runtime.eval.captured import total_flexion  # noqa: E402
from handprior_runtime.eval.hand_stats import elbow_bend_deg  # noqa: E402
from handprior_runtime.model.checkpoint import CheckpointError  # noqa: E402
from handprior_runtime.model.distillation import Teacher, load_teacher, sample_with  # noqa: E402

# Each side's 15 finger joints in the (32, 6) hand state: its wrist, then its fingers.
FINGERS = {side: list(range(w + 1, w + 16)) for side, w in zip(SIDES, HAND_WRISTS)}


def flexion(hands: np.ndarray, side: str) -> np.ndarray:
    """(B, L, 32, 6) hand states -> (B, L) total flexion of one hand (deg)."""
    B, L = hands.shape[:2]
    R = rot.r6d_to_matrix(np.asarray(hands, dtype=np.float64)[:, :, FINGERS[side]])
    return total_flexion(R.reshape(B * L, 15, 3, 3)).reshape(B, L)


def coupling(bend: np.ndarray, flex: np.ndarray) -> dict[str, float]:
    """Between-window and within-window correlation and slope (deg of flexion per deg of bend)."""
    mb, mf = bend.mean(1), flex.mean(1)
    db, df = (bend - bend.mean(1, keepdims=True)).ravel(), (flex - flex.mean(1, keepdims=True)).ravel()
    return {"between_corr": float(np.corrcoef(mb, mf)[0, 1]), "between_slope": float(np.polyfit(mb, mf, 1)[0]),
            "within_corr": float(np.corrcoef(db, df)[0, 1]), "within_slope": float((db * df).sum() / (db * db).sum())}


def samples(teacher: Teacher, batch: dict, guidance: float, seed: int) -> dict[str, np.ndarray]:
    """Samples of the windows of ``batch``, with their captured history and with none:
    a prior's DDIM 8, a student's own passes (``distillation.sample_with``)."""
    model = teacher.model
    B, L = batch["hands"].shape[:2]
    history = batch["history"].reshape(B, batch["history"].shape[1], -1)
    w = torch.full((B,), guidance)
    out = {}
    with torch.no_grad():
        for name, keep in (("with history", True), ("cold start", False)):
            cond = model.encode_condition(batch["body"], history, keep_history=torch.full((B,), keep))
            x_T = torch.randn(B, L, history.shape[-1], generator=torch.Generator().manual_seed(seed + 1))
            out[name] = sample_with(teacher, cond, model.null_like(cond), x_T, w).numpy().reshape(B, L, 32, 6)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="a `handprior data build` directory")
    ap.add_argument("--model", default=str(BUNDLED_MODEL))
    ap.add_argument("--windows", type=int, default=384, help="test windows, drawn with --seed")
    ap.add_argument("--guidance", type=float, default=SessionOptions().guidance)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        ds = HandWindowDataset(args.data, "test")
        teacher, _ = load_teacher(args.model, 8, torch.device("cpu"))
    except (OSError, ValueError, CheckpointError) as exc:
        print(f"elbow_coupling: error: {exc}", file=sys.stderr)
        return 2
    idx = np.random.default_rng(args.seed).choice(len(ds), min(args.windows, len(ds)), replace=False)
    batch = ds.get_batch(idx)
    body = np.load(Path(args.data) / "body.npy", mmap_mode="r", allow_pickle=False)
    frames = (ds.starts[idx] + ds.P)[:, None] + np.arange(ds.L)
    positions = np.asarray(body[frames.reshape(-1)][:, :, 0:3]).reshape(len(idx), ds.L, -1, 3)  # raw cm
    hands = {"data": batch["hands"].numpy(), **samples(teacher, batch, args.guidance, args.seed)}
    sampler = f"a student, {len(teacher.timesteps)} pass(es)" if teacher.model.config.guidance_input else "DDIM 8"
    print(f"{len(idx)} test windows of {args.data}; {args.model}, {sampler}, guidance {args.guidance:g}")
    print("| hand | hands | between windows: corr / slope | within windows: corr / slope |")
    print("|---|---|---:|---:|")
    for side in SIDES:
        bend = elbow_bend_deg(positions, side)
        for name, h in hands.items():
            c = coupling(bend, flexion(h, side))
            print(f"| {side} | {name} | {c['between_corr']:.2f} / {c['between_slope']:.2f} | "
                  f"{c['within_corr']:.2f} / {c['within_slope']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
