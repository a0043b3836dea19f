"""Where the time of one streamed frame goes, stage by stage.

    python benchmarks/frame_profile.py [--sessions 16] [--commit 5] [--seconds 10] [--samplers distilled,ddim] [--json F]

Runs the server's own per-frame path in one process, for ``--sessions``
characters each sending one body frame per message (as the websocket clients
of ``ws_load.py`` do): the message is encoded and decoded with the protocol's
codec, parsed and validated as ``server/stream.py`` does, pushed into a real
engine session (bvh channels to motion, retargeting and body features when a
window is due), scheduled and denoised in the batched engine, converted back to
the rig and the ``hands`` reply encoded. Every stage is a real function of the
runtime, timed by a wrapper that charges each call its *own* time (nested timed
calls are charged to their own stage), so the stages add up to the total. The
report is microseconds per generated frame, per stage, for each sampler.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import msgpack
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from handprior_runtime.core.bvh import read_bvh  # noqa: E402
from handprior_runtime.engine import core as engine_core  # noqa: E402
from handprior_runtime.engine import scheduler as sched_mod  # noqa: E402
from handprior_runtime.engine import session as session_mod  # noqa: E402
from handprior_runtime.engine.backends import set_cpu_threads  # noqa: E402
from handprior_runtime.engine.core import BUNDLED_MODEL, Engine, EngineConfig  # noqa: E402
from handprior_runtime.engine import frames as frames_mod  # noqa: E402
from handprior_runtime.engine.options import DEFAULTS, SessionOptions  # noqa: E402
from handprior_runtime.engine.precision import PRECISIONS  # noqa: E402
from handprior_runtime.engine.session import RigSpec  # noqa: E402
from handprior_runtime.model.checkpoint import load_checkpoint  # noqa: E402
from server import protocol as P  # noqa: E402

CLIP = ROOT.parent / "shared" / "data" / "bandai-namco" / "dataset-1" / "data" / "dataset-1_bow_active_001.bvh"

# stage -> the (owner, attribute) callables charged to it
STAGES: dict[str, list[tuple[object, str]]] = {
    "decode message": [(P, "decode"), (P, "parse")],
    "validate frames": [(P, "frames_from_message"), (frames_mod, "check_frames"), (frames_mod, "check_order")],
    "bvh channels to motion": [(session_mod.StreamSession, "push_channels"), (session_mod.StreamSession, "_accept")],
    "retarget + body features": [(session_mod.StreamSession, "_make_model_frames")],
    "window setup": [(session_mod.StreamSession, "_maybe_submit")],
    "scheduling": [(sched_mod.Scheduler, "schedule"), (sched_mod.Scheduler, "update"),
                   (engine_core.BatchEngine, "_admit"), (engine_core.BatchEngine, "tick")],
    "condition encoder": [(engine_core.Runner, "_encode")],
    "denoiser + sampler step": [(engine_core.Runner, "_step"), (engine_core.Runner, "execute")],
    "hands to the rig": [(session_mod.StreamSession, "window_done"), (session_mod.StreamSession, "_emit_output")],
    "encode reply": [(P, "encode")],
}


class Timers:
    """Own-time accounting: a call's time minus that of the timed calls inside it."""

    def __init__(self) -> None:
        self.own: dict[str, float] = {k: 0.0 for k in STAGES}
        self._stack: list[float] = []  # time spent in nested timed calls, per open call

    def wrap(self, stage: str, fn):
        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            self._stack.append(0.0)
            try:
                return fn(*args, **kwargs)
            finally:
                inner = self._stack.pop()
                took = time.perf_counter() - t0
                self.own[stage] += took - inner
                if self._stack:
                    self._stack[-1] += took

        return timed

    @contextmanager
    def installed(self):
        saved = []
        for stage, targets in STAGES.items():
            for owner, name in targets:
                fn = getattr(owner, name, None)
                if fn is None:  # another version of the runtime (a before/after comparison)
                    continue
                saved.append((owner, name, fn))
                setattr(owner, name, self.wrap(stage, fn))
        try:
            yield self
        finally:
            for owner, name, fn in reversed(saved):
                setattr(owner, name, fn)


def run(engine: Engine, header: str, motion: np.ndarray, sessions: int, commit: int, frames: int, sampler: str) -> dict:
    """``sessions`` streams, one frame per message, round-robin; own time per stage."""
    replies: list[int] = [0] * sessions

    def on_frames(k):
        def cb(hf):
            msg = {"type": "hands", "session": f"s{k}", "first_frame": int(hf.first_frame),
                   "count": len(hf.rotations), "rotations": hf.rotations.astype("<f4").tobytes()}
            P.encode(msg, True)
            replies[k] += len(hf.rotations)
        return cb

    opened = [engine.open_session(RigSpec(hierarchy=header), SessionOptions(commit=commit, seed=k, sampler=sampler,
                                                                            max_pending=10**6), on_frames(k))
              for k in range(sessions)]
    timers = Timers()
    t0 = time.perf_counter()
    with timers.installed():
        for i in range(frames):
            for k, s in enumerate(opened):
                row = motion[(i + 13 * k) % len(motion)]
                raw = msgpack.packb({"type": "frames", "session": f"s{k}", "first_frame": i,
                                     "channels": row.astype("<f4").tobytes()})
                msg = P.parse(P.decode(raw))
                form, arrays = P.frames_from_message(msg, len(s.rig.source.joints), s.num_channels)
                frames_mod.check_frames(form, arrays, len(s.rig.source.joints), s.num_channels, first_index=i,
                             bounds=s.frame_bounds)
                frames_mod.check_order(i, msg.first_frame)
                s.push_channels(*arrays, i)
            while engine.tick():  # the engine thread's loop: every due window, batched
                pass
        for s in opened:
            s.flush()
        engine.run_until_idle()
    wall = time.perf_counter() - t0
    for s in opened:
        engine.close_session(s.id)
    out = sum(replies)
    assert out == sessions * frames, f"{out} of {sessions * frames} frames answered"
    per = {k: 1e6 * v / out for k, v in timers.own.items()}
    per["other (the harness loop)"] = 1e6 * wall / out - sum(per.values())
    return {"sampler": sampler, "sessions": sessions, "commit": commit, "frames": out, "wall_s": round(wall, 3),
            "fps": round(out / wall, 1), "us_per_frame": {k: round(v, 1) for k, v in per.items()},
            "total_us_per_frame": round(1e6 * wall / out, 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default=str(BUNDLED_MODEL))
    ap.add_argument("--sessions", type=int, default=16)
    ap.add_argument("--commit", type=int, default=5)
    ap.add_argument("--frames", type=int, default=300, help="frames per session")
    ap.add_argument("--samplers", default="distilled,ddim")
    ap.add_argument("--clip", type=Path, default=CLIP)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", default=None)
    ap.add_argument("--compile", default="cached", choices=("none", "cached", "aot"),
                    help="compiled denoisers (default cached: as `handprior complete`, those `handprior compile` built)")
    ap.add_argument("--precision", default="auto", choices=PRECISIONS,
                    help="what the engine computes in (default auto, as `handprior complete`: bfloat16 on a CPU "
                         "with native bf16)")
    args = ap.parse_args(argv)
    set_cpu_threads(args.threads)
    data = read_bvh(args.clip)
    header = args.clip.read_text().split("MOTION")[0]
    engine = Engine(load_checkpoint(args.model), EngineConfig(backend="torch", device="cpu", max_wait_ms=0.0,
                                                            compile=args.compile, precision=args.precision))
    results = []
    for sampler in args.samplers.split(","):
        if sampler == "distilled" and engine.student is None:
            print("no student served: 'distilled' skipped")
            continue
        run(engine, header, data.motion, args.sessions, args.commit, 30, sampler)  # warm up
        results.append(run(engine, header, data.motion, args.sessions, args.commit, args.frames, sampler))
    stages = list(results[0]["us_per_frame"]) if results else []
    print(f"\n{args.sessions} sessions, commit {args.commit}, one frame per message; microseconds per generated frame")
    print(f"{'stage':<28}" + "".join(f"{r['sampler']:>12}" for r in results))
    for st in stages:
        print(f"{st:<28}" + "".join(f"{r['us_per_frame'][st]:>12.1f}" for r in results))
    print(f"{'total':<28}" + "".join(f"{r['total_us_per_frame']:>12.1f}" for r in results))
    print(f"{'frames/s':<28}" + "".join(f"{r['fps']:>12.1f}" for r in results))
    if args.json:
        doc = {"defaults": {"sampler": DEFAULTS.sampler}, "precision": engine.model_info["precision"], "runs": results}
        Path(args.json).write_text(json.dumps(doc, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
