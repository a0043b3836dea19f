"""How much of a model's wrist is set by its history's fingers?

    python benchmarks/history_coupling.py --model DIR --data DATA [--windows 128] [--seed 0]

On ``--windows`` test windows of a data build, each with its own body and its
own history's wrists, the model (a student's one pass, or a prior's default
sampler) generates the window twice from the same noise: once with the history's
fingers replaced by the training split's most closed hand (a fist) and once by
its most open hand. Printed: how far its wrists move between the two (mean
geodesic angle over windows, frames and both wrists), beside how far they move
between two noise draws with the window's own history, and how far its fingers
follow the history (mean joint angle, fist minus open). A wrist that moves with
the history's fingers turns as the stream's hand opens (README, "Fingers from
one teacher, wrists from another").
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
from handprior_runtime.core import skeleton as sk  # noqa: E402
from handprior_runtime.data.dataset import HandWindowDataset  # noqa: E402
from handprior_runtime.engine.options import DEFAULTS  # noqa: E402
from handprior_runtime.eval.metrics import geodesic_deg  # noqa: E402
from handprior_runtime.model.checkpoint import CheckpointError  # noqa: E402
from handprior_runtime.model.distillation import load_teacher, sample_with  # noqa: E402
from handprior_runtime.model.network import with_wrists  # noqa: E402
from handprior_runtime.model.training import window_batch  # noqa: E402

WRISTS = list(sk.HAND_WRISTS)
FINGERS = [sk.HAND_JOINTS.index(n) for n in sk.FINGER_JOINTS]
CANDIDATES = 2000  # training windows searched for the fist and the open hand


def angles_between_deg(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    """Geodesic angles (deg, (...)) between two sets of 6D rotations (..., 6)."""
    Ra, Rb = (rot.r6d_to_matrix(x.double().numpy()) for x in (a, b))
    return geodesic_deg(Ra, Rb)


def joint_angles_deg(r6d: torch.Tensor) -> np.ndarray:
    """Rotation angles (deg, (...)) of 6D rotations (..., 6): their angle from rest."""
    return angles_between_deg(r6d, torch.as_tensor(rot.identity_r6d(tuple(r6d.shape[:-1]))))


def with_history_fingers(history: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """Histories (B, P, 192) whose fingers are ``pose``'s (P, 192), their wrists their own."""
    return with_wrists(pose.expand_as(history), history)


def fist_and_open(ds: HandWindowDataset) -> tuple[torch.Tensor, torch.Tensor]:
    """The histories (P, 192) among the split's windows whose fingers bend most and least."""
    idx = np.linspace(0, len(ds) - 1, min(CANDIDATES, len(ds))).round().astype(np.int64)
    hist = window_batch(ds, idx, torch.device("cpu"))["history"]
    closure = joint_angles_deg(hist.unflatten(-1, (-1, 6))[:, :, FINGERS]).mean((1, 2))
    return hist[int(closure.argmax())], hist[int(closure.argmin())]


@torch.no_grad()
def coupling(model_dir: str, data_dir: str, windows: int, seed: int) -> dict[str, float]:
    teacher, _ = load_teacher(model_dir, DEFAULTS.steps, torch.device("cpu"))
    m = teacher.model
    P, L = m.config.history_frames, m.config.window_frames
    fist, open_hand = fist_and_open(HandWindowDataset(data_dir, "train", P, L))
    test = HandWindowDataset(data_dir, "test", P, L)
    if len(test) == 0:
        raise ValueError(f"{data_dir}: no test windows")
    idx = np.linspace(0, len(test) - 1, min(windows, len(test))).round().astype(np.int64)
    b = window_batch(test, idx, torch.device("cpu"))
    g = torch.Generator().manual_seed(seed)
    noise = [torch.randn(b["hands"].shape, generator=g) for _ in range(2)]
    w = torch.full((len(idx),), DEFAULTS.guidance)

    def sample(history: torch.Tensor, x_T: torch.Tensor) -> torch.Tensor:
        cond = m.encode_condition(b["body"], history)
        return sample_with(teacher, cond, m.null_like(cond), x_T, w).unflatten(-1, (-1, 6))

    closed, opened = (sample(with_history_fingers(b["history"], pose), noise[0]) for pose in (fist, open_hand))
    own = [sample(b["history"], x) for x in noise]
    return {
        "windows": float(len(idx)),
        "wrist_history_deg": float(angles_between_deg(closed[:, :, WRISTS], opened[:, :, WRISTS]).mean()),
        "wrist_noise_deg": float(angles_between_deg(own[0][:, :, WRISTS], own[1][:, :, WRISTS]).mean()),
        "fingers_follow_deg": float(joint_angles_deg(closed[:, :, FINGERS]).mean()
                                    - joint_angles_deg(opened[:, :, FINGERS]).mean()),
        "history_fist_deg": float(joint_angles_deg(fist.unflatten(-1, (-1, 6))[:, FINGERS]).mean()),
        "history_open_deg": float(joint_angles_deg(open_hand.unflatten(-1, (-1, 6))[:, FINGERS]).mean()),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="a student or prior checkpoint directory")
    ap.add_argument("--data", required=True, help="data directory from `handprior data build`")
    ap.add_argument("--windows", type=int, default=128, help="test windows")
    ap.add_argument("--seed", type=int, default=0, help="seed of the noise")
    args = ap.parse_args(argv)
    try:
        if args.windows < 1:
            raise ValueError(f"--windows must be at least 1, got {args.windows}")
        r = coupling(args.model, args.data, args.windows, args.seed)
    except (ValueError, OSError, KeyError, CheckpointError) as exc:
        print(f"history_coupling: error: {exc}", file=sys.stderr)
        return 2
    print(f"{args.model} on {int(r['windows'])} test windows of {args.data} "
          f"(history fingers: fist {r['history_fist_deg']:.1f}, open {r['history_open_deg']:.1f} deg mean joint)")
    print(f"wrists move {r['wrist_history_deg']:.1f} deg from the fist's history to the open hand's, "
          f"{r['wrist_noise_deg']:.1f} deg between two noise draws; "
          f"its fingers follow by {r['fingers_follow_deg']:+.1f} deg mean joint")
    return 0


if __name__ == "__main__":
    sys.exit(main())
