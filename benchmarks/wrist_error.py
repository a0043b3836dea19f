"""Where a prior's wrist error comes from, on the test split of a data build.

    python benchmarks/wrist_error.py --data DATA [--model DIR] [--sampler auto|ddim] [--clips 20] [--seeds 4]
                                     [--captured-history]

The wrist error is the angle of the wrist relative to its forearm (the
evaluation's Root Error). Two parts:

* test windows with their captured history (teacher forcing): the model's single
  pass from pure noise (t = T-1, its estimate of the conditional mean), and a
  DDIM 8 sample with guidance 1.5, each with the captured history and with none;
* whole test clips streamed through the engine (the model's own history, its
  default sampler), several seeds per body: one sample, the mean of the seeds'
  samples per frame, how far the samples spread around that mean, and how far
  the captured wrist moves around its own clip mean;
* the same clips streamed with the captured history put in before every window
  (``--captured-history``), which tells the model's rollout apart from the
  engine's handling of the history.

Both next to a constant wrist: straight (identity) and the training windows'
mean. A model whose wrists are no nearer the capture than the training mean
has not learned them from the body.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from handprior_runtime.core.skeleton import HAND_JOINTS  # noqa: E402
from handprior_runtime.data.dataset import HandWindowDataset  # noqa: E402
from handprior_runtime.engine import samplers  # noqa: E402
from handprior_runtime.engine.options import SessionOptions  # noqa: E402
from handprior_runtime.eval.baselines import chordal_mean, load_clips  # noqa: E402
from handprior_runtime.eval.clips import select_clips  # noqa: E402
from handprior_runtime.eval.generate import generate, generate_with_history, make_engine  # noqa: E402
from handprior_runtime.eval.captured import FIRST_FRAMES  # noqa: E402
from handprior_runtime.eval.metrics import forearm_twist, geodesic_deg, wrist_local  # noqa: E402
from handprior_runtime.eval.settings import EvalSettings  # noqa: E402
from handprior_runtime.model.checkpoint import load_checkpoint  # noqa: E402

BUNDLED = REPO / "handprior_runtime" / "assets" / "default_model"


def _mean_wrist(W: np.ndarray) -> np.ndarray:
    """(N, 2, 3, 3) wrist rotations -> (2, 3, 3) chordal mean per hand."""
    return np.stack([chordal_mean(W[:, h]) for h in range(2)])


def _angle(A: np.ndarray, B: np.ndarray) -> float:
    return float(geodesic_deg(A, np.broadcast_to(B, A.shape)).mean())


def teacher_forced(model, data: str, windows: int, seed: int) -> dict:
    ds, train = HandWindowDataset(data, "test"), HandWindowDataset(data, "train")
    rng = np.random.default_rng(seed)
    b = ds.get_batch(rng.choice(len(ds), min(windows, len(ds)), replace=False))
    B = len(b["body"])
    body, hist, hands = b["body"], b["history"].reshape(B, ds.P, -1), b["hands"]
    G = wrist_local(hands.numpy(), body.numpy())
    tb = train.get_batch(rng.choice(len(train), min(4 * windows, len(train)), replace=False))
    mean_w = _mean_wrist(wrist_local(tb["hands"].numpy(), tb["body"].numpy()).reshape(-1, 2, 3, 3))
    out = {"straight": _angle(G, np.eye(3)), "training mean": _angle(G, mean_w)}

    def err(x0: torch.Tensor) -> float:
        return float(geodesic_deg(wrist_local(x0.numpy().reshape(hands.shape), body.numpy()), G).mean())

    T = model.config.diffusion_steps
    with torch.no_grad():
        for name, keep_history in (("captured history", None), ("no history", torch.zeros(B, dtype=torch.bool))):
            cond = model.encode_condition(body, hist, keep_history=keep_history)
            x_T = torch.randn(B, ds.L, hist.shape[-1], generator=torch.Generator().manual_seed(seed))
            out[f"{name}: one pass from noise"] = err(model.denoise(x_T, torch.full((B,), T - 1), cond))
            both = type(cond).cat([cond, model.null_like(cond)])
            fn = samplers.guided(lambda x, t: model.denoise(x, t, both), 1.5)
            opts = SessionOptions(sampler="ddim", steps=8, guidance=1.5)
            x0 = samplers.sample(fn, x_T.clone(), opts, torch.Generator().manual_seed(seed + 1),
                                 schedule=samplers.schedule_for(8))
            out[f"{name}: DDIM 8, guidance 1.5"] = err(x0)
    return out


def rollouts(loaded, data: str, clips: int, seeds: int, threads: int | None, sampler: str) -> dict:
    settings = EvalSettings(threads=threads, sampler=sampler)
    test = select_clips(load_clips(data, "test"), clips, 300)
    train = select_clips(load_clips(data, "train"), 3 * clips, 300)
    mean_w = _mean_wrist(np.concatenate([wrist_local(c.hands, c.body) for c in train]))
    preds, _ = generate(make_engine(loaded, settings), test, list(range(seeds)), settings.session_options())
    rows: dict[str, list[float]] = {k: [] for k in ("one sample", "mean of the samples", "training mean", "straight",
                                                    "samples around their mean", "capture around its clip mean")}
    train_twist = np.concatenate([forearm_twist(wrist_local(c.hands, c.body)) for c in train]).mean(0)  # (2,)
    twists: list[tuple[np.ndarray, np.ndarray]] = []
    for ci, c in enumerate(test):
        G = wrist_local(c.hands, c.body)  # (T, 2, 3, 3)
        S = np.stack([wrist_local(preds[s][ci], c.body) for s in range(seeds)])
        M = np.stack([[chordal_mean(S[:, t, h]) for h in range(2)] for t in range(len(G))])
        rows["one sample"].append(float(geodesic_deg(S, G[None]).mean()))
        rows["mean of the samples"].append(float(geodesic_deg(M, G).mean()))
        rows["training mean"].append(_angle(G, mean_w))
        rows["straight"].append(_angle(G, np.eye(3)))
        rows["samples around their mean"].append(float(geodesic_deg(S, M[None]).mean()))
        rows["capture around its clip mean"].append(_angle(G, _mean_wrist(G)))
        twists.append((forearm_twist(G), forearm_twist(S[0])))
    # The first window of each clip (1.5 s): the twist from the body alone, before the
    # stream's own history feeds back (README: the captured clips read high there).
    first = {"twist about the forearm, first 1.5 s: generated":
             float(np.mean([p[:FIRST_FRAMES].mean() for _, p in twists])),
             "twist about the forearm, first 1.5 s: captured":
             float(np.mean([g[:FIRST_FRAMES].mean() for g, _ in twists]))}
    tg, tp = (np.concatenate(t) for t in zip(*twists))  # (frames, 2): captured, seed 0's
    # The twist about the forearm (pronation) alone: how much of it the body tells.
    twist = {"twist about the forearm: one sample, |error|": float(np.abs(tp - tg).mean()),
             "twist about the forearm: training mean, |error|": float(np.abs(train_twist - tg).mean()),
             "twist about the forearm: correlation, one sample": float(np.mean([np.corrcoef(tg[:, h], tp[:, h])[0, 1] for h in range(2)]))}
    return {k: float(np.mean(v)) for k, v in rows.items()} | twist | first | {"clips": len(test), "seeds": seeds}


def captured_history_rollouts(loaded, data: str, clips: int, threads: int | None, sampler: str) -> float:
    """Wrist error of one seed's rollouts whose every window gets the captured
    history of its P frames in place of the hands the session emitted."""
    settings = EvalSettings(threads=threads, sampler=sampler)
    test = select_clips(load_clips(data, "test"), clips, 300)
    engine = make_engine(loaded, settings)
    preds = generate_with_history(engine, test, [0], settings.session_options(), [c.hands for c in test],
                                  list(range(len(HAND_JOINTS))))
    return float(np.mean([geodesic_deg(wrist_local(preds[0][i], c.body), wrist_local(c.hands, c.body)).mean()
                          for i, c in enumerate(test)]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="a `handprior data build` directory")
    ap.add_argument("--model", default=str(BUNDLED))
    ap.add_argument("--windows", type=int, default=256)
    ap.add_argument("--clips", type=int, default=20)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sampler", default="auto", help="the clips' sampler (auto: the student where it fits)")
    ap.add_argument("--captured-history", action="store_true",
                    help="also stream the clips with the captured history before every window (one seed)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    loaded = load_checkpoint(args.model)
    t0 = time.perf_counter()
    print(f"{args.model}: wrist error against the capture, degrees")
    for k, v in teacher_forced(loaded.model.eval(), args.data, args.windows, args.seed).items():
        print(f"  windows, {k:<40} {v:6.2f}")
    roll = rollouts(loaded, args.data, args.clips, args.seeds, args.threads, args.sampler)
    for k, v in roll.items():
        if k not in ("clips", "seeds"):
            print(f"  clips,   {k:<40} {v:6.2f}")
    if args.captured_history:
        v = captured_history_rollouts(loaded, args.data, args.clips, args.threads, args.sampler)
        print(f"  clips,   {'captured history before every window':<40} {v:6.2f}")
    print(f"({args.windows} test windows; {roll['clips']} test clips x {roll['seeds']} seeds, sampler {args.sampler}; "
          f"{time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
