"""Throughput of the inference engine, measured in one run on one machine.

    python benchmarks/throughput.py [--quick] [--json FILE] [--model DIR] [--steps 8]

Reports generated hand frames per second for one stream and in aggregate for
1, 4, 16 and 64 concurrent sessions (commit 45 and 15), per-window latency
p50/p99, the denoiser's FLOPs per generated frame and the fraction of this
machine's matrix-multiply peak it reaches (the peak measured in the same run),
for the torch and ONNX Runtime backends. Real model, real BVH bodies.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from handprior_runtime.engine.backends import set_cpu_threads  # noqa: E402
from handprior_runtime.core.bvh import read_bvh  # noqa: E402
from handprior_runtime.model.checkpoint import load_checkpoint  # noqa: E402
from handprior_runtime.engine.core import BUNDLED_MODEL, Engine, EngineConfig  # noqa: E402
from handprior_runtime.model.network import denoiser_flops  # noqa: E402
from handprior_runtime.engine.session import RigSpec, SessionOptions  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "bandai-namco" / "dataset-1" / "data"


def matmul_peak_gflops(seconds: float = 1.5, n: int = 1024) -> float:
    """Sustained fp32 GEMM rate of this machine with the engine's thread count."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    for _ in range(3):
        a @ b
    reps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a @ b
        reps += 1
    return 2 * n**3 * reps / (time.perf_counter() - t0) / 1e9


def _clip():
    path = sorted(DATA.glob("dataset-1_dance-short_*.bvh"))[0] if DATA.is_dir() else None
    if path is None:
        raise SystemExit(f"benchmark bodies not found under {DATA}")
    data = read_bvh(path)
    return data, path.read_text().split("MOTION")[0]


def run_case(engine: Engine, body, hierarchy: str, sessions: int, commit: int, steps: int, frames: int) -> dict:
    """``sessions`` streams each pushing ``frames`` frames in chunks of ``commit``
    (as a live source would), all served by one engine; wall time until every
    frame is answered."""
    got = [0] * sessions
    opened = []
    for k in range(sessions):
        def cb(f, k=k):
            got[k] += len(f.rotations)

        opened.append(engine.open_session(RigSpec(preset="bandai", hierarchy=hierarchy),
                                          SessionOptions(commit=commit, steps=steps, seed=k, max_pending=10**6), cb))
    engine.stats()  # reset counters
    motion = body.motion
    t0 = time.perf_counter()
    for a in range(0, frames, commit):
        for k, s in enumerate(opened):
            lo = (a + 37 * k) % (len(motion) - commit)
            s.push_channels(motion[lo : lo + min(commit, frames - a)])
        engine.run_until_idle()
    for s in opened:
        s.flush()
    engine.run_until_idle()
    wall = time.perf_counter() - t0
    st = engine.stats()
    for s in opened:
        engine.close_session(s.id)
    assert got == [frames] * sessions, f"lost frames: {got}"
    lat = np.array(st["window_latency_s"]) * 1000
    return {
        "sessions": sessions, "commit": commit, "steps": steps, "frames_per_session": frames,
        "wall_s": round(wall, 3), "fps_aggregate": round(sessions * frames / wall, 1),
        "fps_per_session": round(frames / wall, 1),
        "window_ms_p50": round(float(np.percentile(lat, 50)), 2), "window_ms_p99": round(float(np.percentile(lat, 99)), 2),
        "mean_batch": round(float(np.mean(st["batch_sizes"])), 1),
    }


def one_stream(engine: Engine, body, hierarchy: str, steps: int, frames: int) -> dict:
    """A whole clip through one session, windows back to back (commit 45)."""
    got = []
    s = engine.open_session(RigSpec(preset="bandai", hierarchy=hierarchy),
                            SessionOptions(commit=45, steps=steps, max_pending=10**6), got.append)
    motion = np.concatenate([body.motion] * (frames // len(body.motion) + 1))[:frames]
    engine.stats()
    t0 = time.perf_counter()
    s.push_channels(motion)
    s.flush()
    engine.run_until_idle()
    wall = time.perf_counter() - t0
    st = engine.stats()
    engine.close_session(s.id)
    assert sum(len(f.rotations) for f in got) == frames
    lat = np.array(st["window_latency_s"]) * 1000
    return {"frames": frames, "wall_s": round(wall, 3), "fps": round(frames / wall, 1),
            "window_ms_p50": round(float(np.percentile(lat, 50)), 2), "window_ms_p99": round(float(np.percentile(lat, 99)), 2)}


def denoiser_rate(engine: Engine, batch: int, seconds: float = 1.0) -> float:
    """Denoiser calls per second at ``batch`` windows (2x rows with CFG)."""
    cfg = engine.loaded.config
    body = np.zeros((batch, cfg.window_frames, cfg.num_body_joints, cfg.body_feat_dim), np.float32)
    hist = np.zeros((batch, cfg.history_frames, 32, 6), np.float32)
    c = engine.backend.encode(body, hist, np.ones(batch, bool))
    cond = engine.backend.batch([(c, k) for k in range(batch)], nulls=batch)
    x = torch.randn(2 * batch, cfg.window_frames, cfg.hand_dim)
    t = torch.full((2 * batch,), 10, dtype=torch.long)
    for _ in range(3):
        engine.backend.denoise(x, t, cond)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        engine.backend.denoise(x, t, cond)
        n += 1
    return n / (time.perf_counter() - t0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default=str(BUNDLED_MODEL))
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--quick", action="store_true", help="fewer frames and session counts (about a minute)")
    ap.add_argument("--backends", default="torch,onnx")
    ap.add_argument("--json", default=None, help="write the results here")
    args = ap.parse_args(argv)

    threads = set_cpu_threads()
    body, hierarchy = _clip()
    loaded = load_checkpoint(args.model)
    cfg = loaded.config
    counts = [1, 4, 16] if args.quick else [1, 4, 16, 64]
    frames = 180 if args.quick else 450
    peak = matmul_peak_gflops()
    flops_call = denoiser_flops(cfg, batch=1)  # one window, one branch
    results = {"machine": {"cpu": platform.processor() or platform.machine(), "threads": threads,
                           "torch": torch.__version__, "matmul_peak_gflops": round(peak, 1)},
               "model": {"config": cfg.to_dict(), "flops_per_denoise_per_window": flops_call}, "backends": {}}
    for name in args.backends.split(","):
        engine = Engine(loaded, EngineConfig(backend=name, device="cpu", max_wait_ms=0.0))
        one_stream(engine, body, hierarchy, args.steps, 90)  # warm up
        r = {"one_stream": one_stream(engine, body, hierarchy, args.steps, 900 if args.quick else 2700), "cases": []}
        for commit in (45, 15):
            for n in counts:
                r["cases"].append(run_case(engine, body, hierarchy, n, commit, args.steps, frames))
        # Efficiency of the batched denoiser alone: FLOPs per second over the peak.
        for b in (1, 16, 64):
            rate = denoiser_rate(engine, b)
            r.setdefault("denoiser", []).append({
                "windows": b, "calls_per_s": round(rate, 1),
                "gflops": round(rate * 2 * b * flops_call / 1e9, 2),
                "fraction_of_peak": round(rate * 2 * b * flops_call / 1e9 / peak, 3),
            })
        r["flops_per_generated_frame"] = {c: int(2 * flops_call * args.steps / c) for c in (45, 15)}
        results["backends"][name] = r

    print(f"\nmatmul peak {peak:.1f} GFLOP/s ({threads} threads); denoiser {flops_call / 1e6:.1f} MFLOP per window-step "
          f"(x2 with CFG); {args.steps} steps")
    for name, r in results["backends"].items():
        o = r["one_stream"]
        print(f"\n[{name}] one stream (commit 45): {o['fps']} frames/s, window p50 {o['window_ms_p50']} ms, p99 {o['window_ms_p99']} ms")
        print(f"{'commit':>6} {'sessions':>8} {'agg fps':>9} {'per-sess':>9} {'p50 ms':>8} {'p99 ms':>8} {'batch':>6}")
        for c in r["cases"]:
            print(f"{c['commit']:>6} {c['sessions']:>8} {c['fps_aggregate']:>9} {c['fps_per_session']:>9} "
                  f"{c['window_ms_p50']:>8} {c['window_ms_p99']:>8} {c['mean_batch']:>6}")
        for d in r["denoiser"]:
            print(f"  denoiser, {d['windows']:>2} windows/call: {d['gflops']} GFLOP/s = {100 * d['fraction_of_peak']:.0f}% of peak")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
