"""Does the synthetic finger generator move like the captured fingers on the same bodies?

    python benchmarks/generator_calibration.py --captured ../shared/data/real-fingers [--seeds 6] [--fist-curl 0.78]

The generator (data/synthetic_hands.py) is run on each captured clip's own body
and wrists, with ``--seeds`` seeds, and compared with the clip's captured
fingers: per moving hand (captured total flexion varying by more than
``eval.captured.MOVING_STD_DEG``), the correlation over time of the generated
total flexion with the captured one, mean and smallest over the seeds (what
``handprior eval --captured`` asks of a model, which can do no better than its
training data on average); and the pooled hand statistics of
``eval/hand_stats.py`` (elbow coupling, relaxed flexion, how much the fingers
move) of the generated hands beside the captured ones. The captured clips are
measured here, never trained on.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from handprior_runtime.data import anatomy as ha  # noqa: E402
from handprior_runtime.data.synthetic_hands import synthesize_hands  # noqa: E402
from handprior_runtime.eval.captured import (  # noqa: E402
    MOVING_STD_DEG, find_captured_clips, flexion_corr, hand_flexion, on_template)
from handprior_runtime.eval.hand_stats import hand_statistics, pooled, stats_table  # noqa: E402


def flexion_correlations(captured: dict[str, np.ndarray], generated: list[dict[str, np.ndarray]]) -> dict[str, list[float]]:
    """Per moving captured hand (side -> (T,) total flexion), the correlation of each
    generated sample's flexion with it; a generated hand held still counts 0."""
    out: dict[str, list[float]] = {}
    for side, real in captured.items():
        if real.std() <= MOVING_STD_DEG:
            continue
        out[side] = [flexion_corr(real, g[side]) for g in generated]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--captured", required=True, help="folder of BVH clips with captured fingers")
    ap.add_argument("--seeds", type=int, default=6, help="generator seeds per clip")
    ap.add_argument("--fist-curl", type=float, default=ha.CAPTURED_FIST_CURL,
                    help="the tightest curl, as `handprior data build --fist-curl` (default: the bundled build's)")
    args = ap.parse_args(argv)
    try:
        ha.check_fist_curl(args.fist_curl)
        if args.seeds < 1:
            raise ValueError(f"--seeds must be at least 1, got {args.seeds}")
        clips, _ = find_captured_clips(args.captured)
        if not clips:
            raise ValueError(f"{args.captured}: no clips with captured fingers")
    except (ValueError, OSError) as exc:
        print(f"generator_calibration: error: {exc}", file=sys.stderr)
        return 2
    print(f"{len(clips)} captured clips from {args.captured}, {args.seeds} generator seeds, fist curl {args.fist_curl:g}")
    print("\n| clip, hand | flexion corr. with the capture: mean over seeds | smallest | per seed |")
    print("|---|---:|---:|---|")
    real_stats, gen_stats = [], []
    for clip in clips:
        motion = on_template(clip, clip.motion.rotations)
        samples = [synthesize_hands(motion, seed=s, fist_curl=args.fist_curl)[0] for s in range(args.seeds)]
        real_stats.append(hand_statistics(motion))
        gen_stats += [hand_statistics(m) for m in samples]
        for side, corr in flexion_correlations(hand_flexion(motion), [hand_flexion(m) for m in samples]).items():
            print(f"| {clip.name}, {side} | {np.mean(corr):.2f} | {np.min(corr):.2f} | "
                  f"{' / '.join(f'{c:.2f}' for c in corr)} |")
    print()
    print(stats_table([("captured", pooled(real_stats)), (f"generator ({args.seeds} seeds)", pooled(gen_stats))]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
