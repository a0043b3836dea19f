"""Where does a rig keep the forearm's twist: in the forearm, or in the hand?

    python benchmarks/twist_split.py CLIP_OR_DIR [...] [--rig PRESET|map.json] [--max-clips N]

Pronation turns the palm about the forearm. Rigs keep that turn in different
joints: the Bandai-Namco rig in its lower arm, Mixamo rigs in the hand joint,
some in twist bones between. What the forearm's bones carry is body, which the
model is given (``core/retarget.py``'s docstring); what the hand joint carries
is the wrist the model generates. Per clip, through the retargeter, this
prints each side's twist of the template elbow (the forearm's, relative to the
upper arm) and of the template wrist about the forearm (the hand's own), mean
and standard deviation over time in degrees, and then over all clips: the
share of the twist's variance the forearm carries.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from handprior_runtime.core.bvh import BvhError  # noqa: E402
from handprior_runtime.core.retarget import RetargetError, load_motion  # noqa: E402
from handprior_runtime.core.skeleton import SIDES, TEMPLATE  # noqa: E402
from handprior_runtime.eval.metrics import forearm_twist  # noqa: E402


def twists(path: Path, rig: str | None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per side: (T,) twist (deg) of the forearm and (T,) of the hand about it,
    on the template at 30 FPS; both about +X, so mirror-image arms share a sign."""
    motion, _, _ = load_motion(path, rig)
    out = {}
    for side in SIDES:
        # Template joint frames are the world's at rest, where both forearms lie along X.
        elbow, wrist = (motion.rotations[:, TEMPLATE.index(f"{side}_{j}")] for j in ("elbow", "wrist"))
        out[side] = (forearm_twist(elbow), forearm_twist(wrist))
    return out


def clips(paths: list[str], limit: int) -> list[Path]:
    found: list[Path] = []
    for p in map(Path, paths):
        found += sorted(p.rglob("*.bvh")) if p.is_dir() else [p]
    if not found:
        raise SystemExit("twist_split: no .bvh clips in " + ", ".join(paths))
    return found[:: max(1, len(found) // limit)][:limit] if limit else found


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("paths", nargs="+", help="BVH clips or folders of them")
    ap.add_argument("--rig", default=None, help="rig preset or JSON joint map (default: detected per clip)")
    ap.add_argument("--max-clips", type=int, default=40, help="clips read, spread over the list (0: all)")
    a = ap.parse_args()
    print("| clip | side | forearm twist: mean ± std | hand twist about the forearm: mean ± std |")
    print("|---|---|---:|---:|")
    var = {"forearm": [], "hand": []}
    for path in clips(a.paths, a.max_clips):
        try:
            per_side = twists(path, a.rig)
        except (BvhError, RetargetError, OSError) as err:
            print(f"twist_split: skipped {path.name}: {err}", file=sys.stderr)
            continue
        for side, (forearm, hand) in per_side.items():
            print(f"| {path.stem} | {side} | {forearm.mean():.1f} ± {forearm.std():.1f} | {hand.mean():.1f} ± {hand.std():.1f} |")
            var["forearm"].append(forearm.var())
            var["hand"].append(hand.var())
    if var["forearm"]:
        f, h = (float(np.mean(v)) for v in var.values())
        print(f"\n{len(var['hand']) // 2} clips: mean std over time, forearm {np.sqrt(f):.1f} deg, hand {np.sqrt(h):.1f} deg; "
              f"the forearm carries {100 * f / (f + h + 1e-12):.0f}% of the twist's variance")


if __name__ == "__main__":
    main()
