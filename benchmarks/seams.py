"""Do autoregressive windows join without visible seams?

    python benchmarks/seams.py --data DIR [--model DIR] [--clips 20] [--commits 45,15,5,1] [--sampler auto]
                               [--ae report/motion_ae] [--json FILE]

Streams held-out clips through engine sessions and compares the jerk of the
generated hand joints (world positions, cm/frame^3) at window boundaries
(the frames where one window's output meets the next: jerk stencils spanning
the join) against the jerk inside windows, next to the same split of the
ground truth. A seam shows as a boundary/inside ratio well above the ground
truth's.

Beside the seams, each commit's quality as the evaluation measures it (FID,
MPJPE, Root Error, jerk: ``eval/scoring.py``), so small commits can be compared
with whole windows (commit 45). The motion autoencoder of the FID is the one in
``--ae`` (an evaluation report's ``motion_ae``), trained and cached there if it
is missing.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from handprior_runtime.engine.core import BUNDLED_MODEL  # noqa: E402
from handprior_runtime.engine.options import SessionOptions  # noqa: E402
from handprior_runtime.eval import baselines as BL  # noqa: E402
from handprior_runtime.eval.clips import select_clips  # noqa: E402
from handprior_runtime.eval.generate import generate, make_engine  # noqa: E402
from handprior_runtime.eval.motion_embedding import clip_windows, embed_windows, load_or_train  # noqa: E402
from handprior_runtime.eval.scoring import score, world_hand_positions  # noqa: E402
from handprior_runtime.eval.settings import EvalSettings  # noqa: E402
from handprior_runtime.model.checkpoint import load_checkpoint  # noqa: E402


def boundary_split(positions: np.ndarray, commit: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame jerk norms (T-3, J) split into stencils that straddle a window
    join and those inside one window. Stencil t uses frames t..t+3."""
    j = np.linalg.norm(np.diff(positions, n=3, axis=0), axis=-1)  # (T-3, J)
    t = np.arange(len(j))
    # A join sits between frame k*commit - 1 and k*commit; stencil t covers it if t < k*commit <= t+3.
    joins = np.arange(commit, len(positions), commit)
    straddle = np.zeros(len(j), bool)
    for k in joins:
        straddle |= (t < k) & (k <= t + 3)
    return j[straddle], j[~straddle]


def _mean(x: np.ndarray) -> float | None:
    """None where there is nothing to average: below commit 3 every jerk sample spans a seam."""
    return float(x.mean()) if x.size else None


def _ratio(b: np.ndarray, i: np.ndarray) -> float | None:
    return float(b.mean() / i.mean()) if b.size and i.size else None


def _fmt(x: float | None, width: int, digits: int) -> str:
    return f"{'-':>{width}}" if x is None else f"{x:>{width}.{digits}f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--model", default=str(BUNDLED_MODEL))
    ap.add_argument("--clips", type=int, default=20)
    ap.add_argument("--max-frames", type=int, default=300)
    ap.add_argument("--commits", default="45,15,5,1")
    ap.add_argument("--steps", type=int, default=SessionOptions().steps)
    ap.add_argument("--sampler", default=SessionOptions().sampler)
    ap.add_argument("--ae", default="report/motion_ae", help="motion autoencoder cache (an eval report's motion_ae)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    loaded = load_checkpoint(args.model)
    clips = select_clips(BL.load_clips(args.data, "test"), args.clips, args.max_frames)
    engine = make_engine(loaded, EvalSettings(threads=2))
    ae, _ = load_or_train(args.data, args.ae, log=print)
    gt_windows = np.concatenate([clip_windows(c.hands) for c in clips])
    gt_emb = embed_windows(ae, gt_windows)
    results = []
    for commit in (int(c) for c in args.commits.split(",")):
        preds, _ = generate(engine, clips, [0], SessionOptions(commit=commit, steps=args.steps, sampler=args.sampler))
        quality = score(preds, clips, ae, gt_emb)
        b_all, i_all, gb, gi = [], [], [], []
        for c, hands in zip(clips, preds[0]):
            b, i = boundary_split(world_hand_positions(hands, c), commit)
            b_all.append(b.ravel())
            i_all.append(i.ravel())
            b, i = boundary_split(world_hand_positions(c.hands, c), commit)
            gb.append(b.ravel())
            gi.append(i.ravel())
        b, i, gb, gi = (np.concatenate(x) for x in (b_all, i_all, gb, gi))
        results.append({
            "commit": commit, "boundary_jerk": _mean(b), "inside_jerk": _mean(i), "ratio": _ratio(b, i),
            "gt_boundary_jerk": _mean(gb), "gt_inside_jerk": _mean(gi), "gt_ratio": _ratio(gb, gi),
            **{k: quality[k] for k in ("fid", "mpjpe_cm", "root_err_deg", "jerk")},
        })
    print(f"{len(clips)} test clips, sampler {args.sampler} (prior steps {args.steps}); jerk in cm/frame^3 of world "
          "hand-joint positions")
    print(f"{'commit':>6} {'boundary':>9} {'inside':>8} {'ratio':>6} | {'GT bound':>8} {'GT in':>7} {'GT ratio':>8} | "
          f"{'FID':>6} {'MPJPE':>6} {'Root':>6} {'jerk':>6}")
    for r in results:
        print(f"{r['commit']:>6} {_fmt(r['boundary_jerk'], 9, 3)} {_fmt(r['inside_jerk'], 8, 3)} "
              f"{_fmt(r['ratio'], 6, 2)} | {_fmt(r['gt_boundary_jerk'], 8, 3)} {_fmt(r['gt_inside_jerk'], 7, 3)} "
              f"{_fmt(r['gt_ratio'], 8, 2)} | "
              f"{r['fid']:>6.3f} {r['mpjpe_cm']:>6.2f} {r['root_err_deg']:>6.1f} {r['jerk']:>6.3f}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
