"""Time `handprior complete` on a long clip (the paper: 9000 frames in 15 s on a laptop CPU).

    python benchmarks/complete_long.py [--frames 9000] [--backend auto] [--steps 8] [--json FILE]

The clip is made by chaining real Bandai-Namco clips of one rig end to end (read
in place from ../shared/data; written to a temporary file, never committed),
then completed by the same code path as the CLI, timed end to end: reading,
retargeting, every window, writing.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from handprior_runtime.core.bvh import BvhData, read_bvh, write_bvh  # noqa: E402
from handprior_runtime.engine.complete import complete_file  # noqa: E402
from handprior_runtime.engine.core import EngineConfig, load_engine, runs_distilled  # noqa: E402
from handprior_runtime.engine.options import BATCH_COMMIT, DEFAULTS  # noqa: E402
from handprior_runtime.engine.precision import PRECISIONS  # noqa: E402
from handprior_runtime.engine.session import SessionOptions  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "bandai-namco" / "dataset-1" / "data"


def long_clip(frames: int) -> BvhData:
    clips = [read_bvh(p) for p in sorted(DATA.glob("dataset-1_*_normal_*.bvh"))]
    motion = np.concatenate([c.motion for c in clips])
    while len(motion) < frames:
        motion = np.concatenate([motion, motion])
    first = clips[0]
    return BvhData(first.joints, first.frame_time, motion[:frames])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=9000)
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--steps", type=int, default=DEFAULTS.steps)
    ap.add_argument("--sampler", default=DEFAULTS.sampler)
    ap.add_argument("--model", default=None)
    ap.add_argument("--json", default=None)
    ap.add_argument("--compile", default="cached", choices=("none", "cached", "aot"),
                    help="compiled denoisers (default cached: as `handprior complete`, those `handprior compile` built)")
    ap.add_argument("--precision", default="auto", choices=PRECISIONS,
                    help="what the engine computes in (default auto, as `handprior complete`: bfloat16 on a CPU "
                         "with native bf16)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "long.bvh", Path(tmp) / "long_hands.bvh"
        clip = long_clip(args.frames)
        write_bvh(src, clip)
        warm = Path(tmp) / "warm.bvh"
        write_bvh(warm, BvhData(clip.joints, clip.frame_time, clip.motion[:200]))
        engine = load_engine(args.model, EngineConfig(backend=args.backend, device="cpu", compile=args.compile,
                                                      precision=args.precision))
        opts = SessionOptions(commit=BATCH_COMMIT, steps=args.steps, sampler=args.sampler)
        complete_file(engine, warm, dst, "bandai", opts, progress=False)  # warm-up (first-call allocations)
        t0 = time.perf_counter()
        n = complete_file(engine, src, dst, "bandai", opts, progress=False)
        wall = time.perf_counter() - t0
    ran = "distilled" if runs_distilled(opts, None, engine.student) else "ddim"
    result = {"frames": n, "seconds": round(wall, 2), "fps": round(n / wall, 1), "backend": engine.backend.name,
              "sampler": args.sampler, "ran": ran, "steps": engine.student.steps if ran == "distilled" else args.steps}
    print(f"{n} frames completed in {wall:.2f} s ({n / wall:.0f} frames/s, {engine.backend.name}, sampler "
          f"{args.sampler}: {ran}, {result['steps']} steps)")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
