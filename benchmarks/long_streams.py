"""Do the hands of a long stream keep changing, as the training data's do?

    python benchmarks/long_streams.py --data DATA [--model DIR] [--sampler auto] [--clips 12]
                                      [--frames 1200] [--seeds 2] [--commit 15] [--history-weight 1]
                                      [--json FILE] [--plot FILE.png]

The test clips of a data build are a few seconds long, so an evaluation on them
cannot show what a stream of minutes does. Here each of ``--clips`` held-out
clips is played forth and back until it is ``--frames`` long (40 s at 30 FPS by
default: the body keeps moving and never jumps) and streamed through the engine
with the model's own history, ``--seeds`` samples each. The reference is the
training data's own generator (``data/synthetic_hands.py``) run on the same long
bodies with the clip's labels, as many draws as there are samples.

Everything is measured on the total finger flexion of a hand (the sum of its 15
joints' angles from flat, averaged over the two hands):

- per sixth of the stream, the mean over clips (a drift shows as a trend);
- over time within a stream: its standard deviation, and how far it moves from
  one second to the next (a hand that has locked onto one pose barely moves);
- over clips: the spread of the streams' means (a hand locked onto a fist or a
  flat hand for the whole stream pulls it apart);
- the correlation over time with the generator's draws, the generator's own
  draws with each other as its ceiling (how much of the flexion the body decides).

And where a stream's hold comes from, on ``--windows`` test windows with their
captured history: how often the window's flexion changes by more than
``POSE_CHANGE_DEG`` within the first 15 frames (what a commit-15 stream emits)
and within the whole window, in the data and in the prior's samples (DDIM 8 and
the 50-step DDPM, guidance 1.5). A sampler that changes the pose far less often
than the data does holds a stream in one pose.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from handprior_runtime.core import rotations as rot  # noqa: E402
from handprior_runtime.core.skeleton import HAND_WRISTS, TEMPLATE, hand_rot_joints  # noqa: E402
from handprior_runtime.engine.core import BUNDLED_MODEL  # noqa: E402
from handprior_runtime.eval.baselines import Clip, load_clips  # noqa: E402
from handprior_runtime.eval.captured import total_flexion  # noqa: E402
from handprior_runtime.eval.clips import select_clips  # noqa: E402
from handprior_runtime.eval.generate import generate, make_engine  # noqa: E402
from handprior_runtime.eval.settings import EvalSettings  # noqa: E402
from handprior_runtime.model.checkpoint import load_checkpoint  # noqa: E402

SIXTHS = 6
POSE_CHANGE_DEG = 50.0  # of a hand's total flexion: about 3 deg on every finger joint
FINGER_STATE = [i for i in range(32) if i not in HAND_WRISTS]  # hand state: each side's wrist, then its 15 finger joints
FINGER_JOINTS = TEMPLATE.indices([j for side in ("left", "right") for j in hand_rot_joints(side)[1:]])


def forth_and_back(a: np.ndarray, frames: int) -> np.ndarray:
    """``a`` played forwards, then backwards, and so on, cut to ``frames``."""
    order = np.concatenate([np.arange(len(a)), np.arange(len(a))[::-1]])
    return np.asarray(a)[np.resize(order, frames)]


def long_clips(data: str, clips: int, frames: int) -> list[Clip]:
    """``clips`` unmirrored test clips of at least 4 s, spread over the split, made ``frames`` long."""
    pool = sorted((c for c in load_clips(data, "test") if c.num_frames >= 120 and not c.mirrored), key=lambda c: c.name)
    if not pool:
        raise SystemExit(f"{data}: no unmirrored test clip of 120 frames or more")
    pick = np.unique(np.linspace(0, len(pool) - 1, min(clips, len(pool))).astype(int))
    return [replace(pool[i], body=forth_and_back(pool[i].body, frames), hands=forth_and_back(pool[i].hands, frames))
            for i in pick]


def flexion_of_state(hands: np.ndarray) -> np.ndarray:
    """(T, 32, 6) hand state -> (T,) total finger flexion (deg) per hand, averaged over the two hands."""
    return total_flexion(rot.r6d_to_matrix(np.asarray(hands, dtype=np.float64)[:, FINGER_STATE])) / 2


def flexion_of_motion(rotations: np.ndarray) -> np.ndarray:
    """(T, J, 3, 3) template local rotations -> (T,) as :func:`flexion_of_state`."""
    return total_flexion(rotations[:, FINGER_JOINTS]) / 2


def statistics(flex: list[np.ndarray], fps: float) -> dict:
    """Of streams of total flexion (deg): per-sixth means, spread over time and over streams."""
    F = np.stack(flex)
    sixths = np.stack([[f[i].mean() for i in np.array_split(np.arange(len(f)), SIXTHS)] for f in F])
    sec = int(round(fps))
    per_second = F[:, : F.shape[1] // sec * sec].reshape(len(F), -1, sec).mean(-1)
    return {"per_sixth": sixths.mean(0).tolist(),
            "std_over_time": float(F.std(axis=1).mean()),
            "change_per_second": float(np.abs(np.diff(per_second, axis=1)).mean()),
            "spread_of_stream_means": float(F.mean(axis=1).std())}


def correlation(a: list[np.ndarray], b: list[np.ndarray]) -> float:
    return float(np.mean([np.corrcoef(x, y)[0, 1] for x, y in zip(a, b) if x.std() > 0 and y.std() > 0]))


def pose_changes(model, data: str, windows: int, seed: int = 0) -> dict:
    """Fractions of test windows (captured history) whose flexion moves by more than
    POSE_CHANGE_DEG from the first frame to frame 15 and to the last: data and samples."""
    import torch

    from handprior_runtime.data.dataset import HandWindowDataset
    from handprior_runtime.engine import samplers
    from handprior_runtime.engine.options import SessionOptions

    ds = HandWindowDataset(data, "test")
    b = ds.get_batch(np.random.default_rng(seed).choice(len(ds), min(windows, len(ds)), replace=False))
    B = len(b["body"])

    def moved(hands: np.ndarray) -> dict:
        F = np.stack([flexion_of_state(h) for h in hands.reshape(B, ds.L, 32, 6)])
        return {"first 15 frames": float(np.mean(np.abs(F[:, 14] - F[:, 0]) > POSE_CHANGE_DEG)),
                "whole window": float(np.mean(np.abs(F[:, -1] - F[:, 0]) > POSE_CHANGE_DEG))}

    out = {"windows": B, "data": moved(b["hands"].numpy())}
    history = b["history"].reshape(B, ds.P, -1)  # (B, P, 192)
    with torch.no_grad():
        cond = model.encode_condition(b["body"], history)
        both = type(cond).cat([cond, model.null_like(cond)])
        fn = samplers.guided(lambda x, t: model.denoise(x, t, both), 1.5)
        for name, opts in (("DDIM 8", SessionOptions(sampler="ddim", steps=8, guidance=1.5)),
                           ("DDPM 50", SessionOptions(sampler="ddpm", steps=50, guidance=1.5))):
            x_T = torch.randn(B, ds.L, history.shape[-1], generator=torch.Generator().manual_seed(seed + 1))
            x0 = samplers.sample(fn, x_T, opts, torch.Generator().manual_seed(seed + 2), schedule=samplers.schedule_for(opts.steps))
            out[name] = moved(x0.numpy())
    return out


def run(args: argparse.Namespace) -> dict:
    from handprior_runtime.data.build import build_fist_curl
    from handprior_runtime.data.synthetic_hands import synthesize_hands

    t0 = time.perf_counter()
    fist_curl = build_fist_curl(args.data)  # the data's own generator
    clips = long_clips(args.data, args.clips, args.frames)
    test = select_clips(clips, None, args.frames)
    seeds = list(range(args.seeds))
    settings = EvalSettings(threads=args.threads, sampler=args.sampler, commit=args.commit,
                            history_weight=args.history_weight)
    loaded = load_checkpoint(args.model)
    preds, wall = generate(make_engine(loaded, settings), test, seeds, settings.session_options())
    generated = [flexion_of_state(preds[s][i]) for s in seeds for i in range(len(test))]
    # The generator's draws, one per sample: seeds no build used (a build draws one per clip).
    drawn = {s: [flexion_of_motion(synthesize_hands(e.motion, content=c.content, style=c.style, seed=1000 + s,
                                                       fist_curl=fist_curl)[0].rotations)
                 for c, e in zip(clips, test)] for s in (*seeds, len(seeds))}
    generator = [f for s in seeds for f in drawn[s]]
    other_draw = [f for s in seeds for f in drawn[s + 1]]
    fps = 30.0
    return {
        "clips": [c.name for c in clips], "frames": args.frames, "seeds": args.seeds, "commit": args.commit,
        "model": str(args.model), "sampler": args.sampler, "history_weight": args.history_weight,
        "generated": statistics(generated, fps) | {"corr_with_generator": correlation(generated, generator)},
        "generator": statistics(generator, fps) | {"corr_with_generator": correlation(generator, other_draw)},
        "pose_changes": pose_changes(loaded.model.eval(), args.data, args.windows) if args.windows else None,
        "stream_seconds": wall, "seconds": time.perf_counter() - t0,
        "series": {"generated": [f.tolist() for f in generated[: len(test)]], "generator": [f.tolist() for f in generator[: len(test)]]},
    }


def table(doc: dict) -> str:
    g, d = doc["generated"], doc["generator"]
    rows = [("mean flexion per sixth of the stream (deg)", " ".join(f"{v:.0f}" for v in g["per_sixth"]),
             " ".join(f"{v:.0f}" for v in d["per_sixth"])),
            ("std over time within a stream (deg)", f"{g['std_over_time']:.0f}", f"{d['std_over_time']:.0f}"),
            ("change from one second to the next (deg)", f"{g['change_per_second']:.1f}", f"{d['change_per_second']:.1f}"),
            ("spread of the streams' means over clips (deg)", f"{g['spread_of_stream_means']:.0f}", f"{d['spread_of_stream_means']:.0f}"),
            ("correlation over time with a generator draw", f"{g['corr_with_generator']:.2f}",
             f"{d['corr_with_generator']:.2f} (draw with draw)")]
    lines = ["| total finger flexion of a hand | generated | training data's generator |", "|---|---|---|"]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    pc = doc.get("pose_changes")
    if pc:
        lines += ["", f"Test windows with their captured history ({pc['windows']}): share whose hand's flexion moves by more "
                  f"than {POSE_CHANGE_DEG:.0f} deg", "", "| | within the first 15 frames | within the window (45) |", "|---|---:|---:|"]
        lines += [f"| {k} | {v['first 15 frames']:.3f} | {v['whole window']:.3f} |" for k, v in pc.items() if k != "windows"]
    return "\n".join(lines)


def plot(doc: dict, path: Path, panels: int = 6) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = min(panels, len(doc["clips"]))
    fig, axes = plt.subplots(n, 1, figsize=(10, 1.6 * n), sharex=True)
    for ax, name, g, d in zip(np.atleast_1d(axes), doc["clips"], doc["series"]["generated"], doc["series"]["generator"]):
        t = np.arange(len(g)) / 30.0
        ax.plot(t, d, color="0.5", lw=1, label="training data's generator")
        ax.plot(t, g, color="tab:red", lw=1.2, label="generated (own history)")
        ax.set_ylabel("deg", fontsize=8)
        ax.set_title(name, fontsize=8, loc="left")
    np.atleast_1d(axes)[0].legend(fontsize=7, loc="upper right")
    np.atleast_1d(axes)[-1].set_xlabel("s (the clip played forth and back)")
    fig.suptitle(f"Total finger flexion of a hand over a long stream ({doc['sampler']}, commit {doc['commit']}, "
                 f"history weight {doc.get('history_weight', 1.0):g})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="a `handprior data build` directory")
    ap.add_argument("--model", default=str(BUNDLED_MODEL))
    ap.add_argument("--sampler", default="auto", help="auto (the student where it fits), distilled, ddim, ddpm")
    ap.add_argument("--clips", type=int, default=12)
    ap.add_argument("--frames", type=int, default=1200, help="frames per stream (30 FPS)")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--commit", type=int, default=15)
    ap.add_argument("--history-weight", type=float, default=1.0,
                    help="the streams' SessionOptions.history_weight (1: the paper's sampler)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--windows", type=int, default=512, help="test windows of the pose-change count (0: skip it)")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--plot", type=Path, help="a PNG of the flexion over time, generated against the generator")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    doc = run(args)
    print(f"{len(doc['clips'])} test clips played forth and back to {args.frames} frames, {args.seeds} seeds, "
          f"sampler {args.sampler}, commit {args.commit}, history weight {args.history_weight:g}; {doc['seconds']:.0f} s")
    print(table(doc))
    if args.json:
        args.json.write_text(json.dumps(doc, indent=1))
    if args.plot:
        plot(doc, args.plot)
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
