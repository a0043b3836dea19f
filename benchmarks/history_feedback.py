"""What a stream's own history does to its fingers, on clips with captured fingers.

    python benchmarks/history_feedback.py [--captured DIR] [--model DIR] [--sampler auto|ddim] [--seed 0]

Each clip of DIR (default: ``../shared/data/real-fingers``; any rig with finger
joints) is retargeted onto the template and streamed through the engine with
the model's default settings, five ways:

* ``own``: as a user's stream runs, every window given the hands the session emitted;
* ``captured history``: the captured history (wrists and fingers) put in before every window;
* ``captured fingers``: the history's fingers captured, its wrists the session's;
* ``captured wrists``: the history's wrists captured, its fingers the session's;
* ``static body``: as ``own``, but every body joint held at the training data's
  mean rotation (only the root moves), so the body tells the fingers nothing.

Per hand it prints the generated total finger flexion (the sum of the 15 finger
joints' angles from flat, degrees; mean, and mean over the last half), its
standard deviation over time and its correlation with the capture's, next to
the captured and the training data's generator's (the synthetic hands, on the
same body). A stream whose fingers run to one pose and stay there shows as a
mean far from the capture's with a small standard deviation in ``own``; where
``captured history`` and ``captured fingers`` follow the capture and ``captured
wrists`` does not, it is the feedback of the stream's own fingers; ``static
body`` shows how much of the pose the body itself asks for.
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

from handprior_runtime.core import rotations as rot  # noqa: E402
from handprior_runtime.core.constants import MODEL_FPS  # noqa: E402
from handprior_runtime.core.features import body_features, hand_state  # noqa: E402
from handprior_runtime.core.kinematics import Motion  # noqa: E402
from handprior_runtime.core.skeleton import BODY_JOINTS, HAND_JOINTS, HAND_WRISTS, TEMPLATE, hand_rot_joints  # noqa: E402
from handprior_runtime.data.build import build_fist_curl  # noqa: E402
from handprior_runtime.eval.captured import find_captured_clips, on_template, synthetic_on, total_flexion  # noqa: E402
from handprior_runtime.eval.clips import EvalClip, motion_from_features  # noqa: E402
from handprior_runtime.eval.generate import generate_with_history, make_engine  # noqa: E402
from handprior_runtime.eval.settings import EvalSettings  # noqa: E402
from handprior_runtime.model.checkpoint import load_checkpoint  # noqa: E402

BUNDLED = REPO / "handprior_runtime" / "assets" / "default_model"
CAPTURED = REPO.parent / "shared" / "data" / "real-fingers"
WRISTS = list(HAND_WRISTS)
FINGERS = [i for i in range(len(HAND_JOINTS)) if i not in WRISTS]

# mode -> (entries of the history taken from the capture, whether the body is held at the mean)
MODES: dict[str, tuple[list[int], bool]] = {
    "own": ([], False),
    "captured history": (WRISTS + FINGERS, False),
    "captured fingers": (FINGERS, False),
    "captured wrists": (WRISTS, False),
    "static body": ([], True),
}


def eval_clip(name: str, motion: Motion) -> EvalClip:
    """A template clip as the evaluation streams it (hands: the clip's own)."""
    body = body_features(motion)
    m, face, origin = motion_from_features(body)
    return EvalClip(name, body, hand_state(motion), m, face, origin)


def static_body(motion: Motion, mean_body: np.ndarray) -> Motion:
    """``motion`` with every body joint at the training data's mean rotation (the root's path kept)."""
    R = motion.rotations.copy()
    for i, name in enumerate(BODY_JOINTS):
        if not name.endswith("wrist"):
            R[:, TEMPLATE.index(name)] = rot.r6d_to_matrix(mean_body[i, 6:].astype(np.float64))
    return Motion(motion.skeleton, R, motion.positions, motion.fps)


def mean_body_state(data_dir: Path) -> np.ndarray:
    """(22, 12) the training data's mean body state (its rotation entries: a mean 6D per joint)."""
    body = np.load(data_dir / "body.npy", mmap_mode="r")
    return np.asarray(body[:: max(1, len(body) // 20000)], dtype=np.float64).mean(axis=0)


def hand_total_flexion(hands: np.ndarray, side: str) -> np.ndarray:
    """(T, 32, 6) hand state -> (T,) one hand's total finger flexion (deg)."""
    fingers = [HAND_JOINTS.index(j) for j in hand_rot_joints(side)[1:]]
    return total_flexion(rot.r6d_to_matrix(np.asarray(hands, dtype=np.float64)[:, fingers]))


def row(label: str, flexion: np.ndarray, captured: np.ndarray | None) -> str:
    half = flexion[len(flexion) // 2 :]
    corr = "" if captured is None or flexion.std() < 1e-6 or captured.std() < 1e-6 else \
        f"{np.corrcoef(flexion, captured)[0, 1]:+6.2f}"
    return f"    {label:<18} {flexion.mean():7.0f} {half.mean():8.0f} {flexion.std():7.0f} {corr:>7}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--captured", default=str(CAPTURED), help="a folder of BVH clips with captured fingers")
    ap.add_argument("--model", default=str(BUNDLED))
    ap.add_argument("--data", default=None, help="the model's data build (default: the one its checkpoint names), "
                                                 "for the static body's mean pose")
    ap.add_argument("--sampler", default="auto", help="auto: the student where it fits; ddim: the prior's")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    loaded = load_checkpoint(args.model)
    data = Path(args.data or loaded.meta.get("training", {}).get("data_dir", ""))
    if not (data / "body.npy").is_file():
        ap.error(f"{data}: no body.npy there; name the model's data build with --data")
    t0 = time.perf_counter()
    settings = EvalSettings(sampler=args.sampler, threads=args.threads)
    engine = make_engine(loaded, settings)
    options = settings.resolved().session_options()
    found, _ = find_captured_clips(args.captured)
    motions = [on_template(c, c.motion.rotations) for c in found]
    clips = [eval_clip(c.name, m) for c, m in zip(found, motions)]
    truth = [c.hands for c in clips]
    synthetic = [hand_state(synthetic_on(c, build_fist_curl(data))) for c in found]
    mean_body = mean_body_state(data)
    held = [eval_clip(c.name, static_body(m, mean_body)) for c, m in zip(found, motions)]
    runs: dict[str, list[np.ndarray]] = {}
    for mode, (entries, hold) in MODES.items():
        runs[mode] = generate_with_history(engine, held if hold else clips, [args.seed], options, truth, entries)[0]
    print(f"{args.model}, sampler {args.sampler}, seed {args.seed}: total finger flexion (deg) per hand")
    print(f"    {'':<18} {'mean':>7} {'2nd half':>8} {'std':>7} {'corr':>7}")
    for i, c in enumerate(clips):
        for side in ("left", "right"):
            cap = hand_total_flexion(truth[i], side)
            print(f"  {c.name}, {side} hand")
            print(row("captured", cap, None))
            print(row("synthetic", hand_total_flexion(synthetic[i], side), cap))
            for mode in MODES:
                print(row(mode, hand_total_flexion(runs[mode][i], side), cap))
    print(f"({len(clips)} clips, {sum(c.num_frames for c in clips) / MODEL_FPS:.1f} s at 30 FPS; {time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
