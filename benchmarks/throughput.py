"""Throughput of the inference engine, measured in one run on one machine.

    python benchmarks/throughput.py [--quick] [--json FILE] [--model DIR] [--steps 8] [--samplers distilled,ddim]
                                    [--guidance 1]
    python benchmarks/throughput.py --controls [--quick] [--json FILE]

Reports generated hand frames per second for one stream and in aggregate for
1, 4, 16 (and 64) concurrent sessions at commits 45, 15, 5, 2 and 1 (the prior's
own sampler: 45, 15 and 5), per-window latency p50/p99, the denoiser's FLOPs per
generated frame and the fraction of this machine's matrix-multiply peak it
reaches (against the peak measured at the start of the run, and against the
larger of the peaks measured just before and after it), for each sampler (the distilled
student: one pass per step; the prior's 'ddim': two, one at ``--guidance`` 1) and backend (torch; ONNX
Runtime runs the prior only). Real model, real BVH bodies. The torch engine runs the
compiled denoisers ``handprior serve`` runs (``--compile aot``, engine/aot.py; built
first if missing), and the denoiser's rate is measured for the eager module too,
between the same two peaks.

``--controls``: the cost of the control adapters instead (torch backend, the
bundled adapters): aggregate frames per second with every session controlled
(attribute and text at their default control guidance, 2 and 1.5, attribute
at 1.5 and text at 2: a control guidance equal to the body guidance, 1.5, needs
no body-only branch) against no session controlled, for
1, 4 and 16 sessions (``--quick``: 1 and 16) at commit 15 and 45, and the time of
one denoiser step for 1, 16 and 64 windows.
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

from handprior_runtime.engine import precision  # noqa: E402
from handprior_runtime.engine.backends import set_cpu_threads  # noqa: E402
from handprior_runtime.core.bvh import read_bvh  # noqa: E402
from handprior_runtime.model.checkpoint import load_checkpoint  # noqa: E402
from handprior_runtime.engine.core import BUNDLED_MODEL, Engine, EngineConfig  # noqa: E402
from handprior_runtime.model.network import denoiser_flops  # noqa: E402
from handprior_runtime.engine.guided_call import needs_null  # noqa: E402
from handprior_runtime.engine.options import BATCH_COMMIT, DEFAULTS  # noqa: E402
from handprior_runtime.engine.session import RigSpec, SessionOptions  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "bandai-namco" / "dataset-1" / "data"


def matmul_peak_gflops(seconds: float = 1.5, n: int = 1024, dtype: torch.dtype = torch.float32) -> float:
    """Sustained GEMM rate of this machine with the engine's thread count: float32, the
    denoiser's reference whatever it computes in (``dtype`` to measure another)."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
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


def run_case(engine: Engine, body, hierarchy: str, sessions: int, commit: int, steps: int, frames: int,
             controls=None, sampler: str = "ddim", guidance: float = DEFAULTS.guidance) -> dict:
    """``sessions`` streams each pushing ``frames`` frames in chunks of ``commit``
    (as a live source would), all served by one engine, each with ``controls``
    (None: none); wall time until every frame is answered."""
    got = [0] * sessions
    opened = []
    for k in range(sessions):
        def cb(f, k=k):
            got[k] += len(f.rotations)

        opened.append(engine.open_session(RigSpec(preset="bandai", hierarchy=hierarchy),
                                          SessionOptions(commit=commit, steps=steps, seed=k, max_pending=10**6,
                                                         sampler=sampler, guidance=guidance), cb,
                                          controls=controls))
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
        "sampler": sampler, "sessions": sessions, "commit": commit, "steps": steps, "frames_per_session": frames,
        "wall_s": round(wall, 3), "fps_aggregate": round(sessions * frames / wall, 1),
        "fps_per_session": round(frames / wall, 1),
        "window_ms_p50": round(float(np.percentile(lat, 50)), 2), "window_ms_p99": round(float(np.percentile(lat, 99)), 2),
        "mean_batch": round(float(np.mean(st["batch_sizes"])), 1),
    }


def one_stream(engine: Engine, body, hierarchy: str, steps: int, frames: int, sampler: str = "ddim",
               guidance: float = DEFAULTS.guidance) -> dict:
    """A whole clip through one session, windows back to back (commit 45)."""
    got = []
    s = engine.open_session(RigSpec(preset="bandai", hierarchy=hierarchy),
                            SessionOptions(commit=BATCH_COMMIT, steps=steps, max_pending=10**6, sampler=sampler,
                                           guidance=guidance),
                            got.append)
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


def denoiser_rate(engine: Engine, batch: int, seconds: float = 1.0, student: bool = False, eager: bool = False,
                  rows: int | None = None) -> float:
    """Denoiser calls per second at ``batch`` windows of ``rows`` rows in all (default: one
    row per window for the student, two for the prior: both guidance branches). ``eager``:
    the model's own torch module, not the compiled package the engine runs."""
    cfg = engine.loaded.config
    body = np.zeros((batch, cfg.window_frames, cfg.num_body_joints, cfg.body_feat_dim), np.float32)
    hist = np.zeros((batch, cfg.history_frames, 32, 6), np.float32)
    c = engine.backend.encode(body, hist, np.ones(batch, bool))
    rows = rows or (batch if student else 2 * batch)
    cond = engine.backend.batch([(c, k) for k in range(batch)], nulls=rows - batch)
    x = torch.randn(rows, cfg.window_frames, cfg.hand_dim)
    t = torch.full((rows,), 10, dtype=torch.long)
    backend = engine.runner.student_backend if student else engine.backend
    g = torch.full((rows,), DEFAULTS.guidance) if student else None
    if eager:
        x_in = x.to(backend.dtype)

        def call():
            with torch.inference_mode():
                return backend.model.denoise(x_in, t, cond, guidance=g)
    else:
        call = lambda: backend.denoise(x, t, cond, guidance=g)  # noqa: E731
    for _ in range(3):
        call()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        call()
        n += 1
    return n / (time.perf_counter() - t0)


def controlled_denoiser_ms(engine: Engine, batch: int, controls, repeats: int = 15) -> float:
    """Best-of time (ms) of one engine step's denoiser work for ``batch`` windows that all have
    ``controls`` (None: none): the call the runner makes, rows and hooks included."""
    from handprior_runtime.engine import guided_call

    cfg = engine.loaded.config
    body = np.zeros((batch, cfg.window_frames, cfg.num_body_joints, cfg.body_feat_dim), np.float32)
    hist = np.zeros((batch, cfg.history_frames, 32, 6), np.float32)
    c = engine.backend.encode(body, hist, np.ones(batch, bool))
    call = guided_call.plan(engine.backend, [(c, k) for k in range(batch)], [controls] * batch,
                            [SessionOptions().guidance] * batch)
    x = torch.randn(batch, cfg.window_frames, cfg.hand_dim)
    t = torch.full((batch,), 10, dtype=torch.long)

    def step():
        return call.denoise(engine.backend, x, t)

    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        step()
        best = min(best, time.perf_counter() - t0)
    return 1000 * best


def controls_cost(model: str, steps: int, quick: bool) -> dict:
    """The adapters' cost (see the module docstring). On a shared CPU each case is run
    ``rounds`` times, interleaved with the others, and the best round is kept."""
    from handprior_runtime.engine.controls import ControlRequest

    body, hierarchy = _clip()
    engine = Engine(load_checkpoint(model), EngineConfig(backend="torch", device="cpu", max_wait_ms=0.0))
    served = engine.model_info["controls"]
    kinds = {"none": None}
    if served["attribute"]["available"]:
        kinds["attribute"] = engine.resolve_controls(ControlRequest({"fist": 0.8}))
        kinds["attribute, control guidance = body guidance"] = engine.resolve_controls(
            ControlRequest({"fist": 0.8}, guidance=SessionOptions().guidance))
    if served["text"]["available"]:
        kinds["text"] = engine.resolve_controls(ControlRequest(text="waving with an open hand"))
        # The text default equals the body guidance (no body-only branch); 2 needs that branch.
        kinds["text, control guidance 2"] = engine.resolve_controls(
            ControlRequest(text="waving with an open hand", guidance=2.0))
    if len(kinds) == 1:
        raise SystemExit(f"no control is served for {model}: {served}")
    counts, frames, rounds = ([1, 16], 180, 3) if quick else ([1, 4, 16], 450, 3)
    one_stream(engine, body, hierarchy, steps, 90)  # warm up
    best: dict[tuple, dict] = {}
    for _ in range(rounds):
        for commit in (15, 45):
            for n in counts:
                for kind, controls in kinds.items():
                    r = dict(run_case(engine, body, hierarchy, n, commit, steps, frames, controls), controls=kind)
                    key = (commit, n, kind)
                    if key not in best or r["fps_aggregate"] > best[key]["fps_aggregate"]:
                        best[key] = r
    cases = list(best.values())
    for c in cases:
        c["cost_vs_none"] = round(best[(c["commit"], c["sessions"], "none")]["fps_aggregate"] / c["fps_aggregate"], 3)
    denoiser = [{"windows": b, "controls": kind, "ms": round(controlled_denoiser_ms(engine, b, controls), 2)}
                for b in (1, 16, 64) for kind, controls in kinds.items()]
    for d in denoiser:
        d["cost_vs_none"] = round(d["ms"] / next(e["ms"] for e in denoiser
                                                 if e["windows"] == d["windows"] and e["controls"] == "none"), 3)
    defaults = ", ".join(f"{k} {v:g}" for k, v in served["guidance"]["default"].items())
    print(f"\ncontrols (torch, {steps} steps, control guidance by default {defaults}, body guidance "
          f"{SessionOptions().guidance:g}); cost = time per frame against no controls; best of {rounds} rounds")
    print(f"{'commit':>6} {'sessions':>8} {'controls':<46} {'agg fps':>9} {'cost':>6}")
    for c in cases:
        print(f"{c['commit']:>6} {c['sessions']:>8} {c['controls']:<46} {c['fps_aggregate']:>9} {c['cost_vs_none']:>6}")
    print(f"\n{'windows':>7} {'controls':<46} {'step ms':>8} {'cost':>6}   (one denoiser step, best of 15)")
    for d in denoiser:
        print(f"{d['windows']:>7} {d['controls']:<46} {d['ms']:>8} {d['cost_vs_none']:>6}")
    return {"controls": served, "rounds": rounds, "cases": cases, "denoiser_step": denoiser}


# Commits measured per sampler: the student is what small commits are for.
COMMITS = {"distilled": (45, 15, 5, 2, 1), "ddim": (45, 15, 5)}


def sampler_cases(engine: Engine, body, hierarchy: str, sampler: str, steps: int, counts: list[int], frames: int,
                  quick: bool, peak: float, guidance: float = DEFAULTS.guidance) -> dict:
    """One sampler on one engine: one stream, the session/commit grid, the denoiser's rate."""
    r: dict = {"cases": [], "guidance": guidance}
    if counts:
        one_stream(engine, body, hierarchy, steps, 90, sampler, guidance)  # warm up
        r["one_stream"] = one_stream(engine, body, hierarchy, steps, 900 if quick else 2700, sampler, guidance)
    for commit in COMMITS[sampler] if counts else ():
        for n in counts:
            r["cases"].append(run_case(engine, body, hierarchy, n, commit, steps, frames, sampler=sampler,
                                       guidance=guidance))
    student = sampler == "distilled"
    branches = 1 if student or not needs_null(guidance) else 2  # rows per window of a prior's call
    passes = engine.student.steps if student else branches * steps  # denoiser passes (rows per window) per window
    flops_call = denoiser_flops(engine.loaded.config, batch=1, guidance_input=student)
    compiled = engine.compiled()["student" if student else "prior"]
    for b in (1, 16, 64, 128):
        # The peak again just before and after: this VM's peak moved between 100 and
        # 322 GFLOP/s over a day, sometimes within seconds, so each round's share is
        # taken against the larger of its two adjacent peaks, and the median of three
        # rounds is reported. The eager module is measured between the same two peaks
        # when the engine runs a compiled one, so both shares come from one machine state.
        rounds = []
        for _ in range(3):
            before = matmul_peak_gflops(1.0)
            rate = denoiser_rate(engine, b, student=student, rows=branches * b)
            eager = denoiser_rate(engine, b, student=student, eager=True, rows=branches * b) if compiled != "none" else rate
            rounds.append((rate, eager, max(before, matmul_peak_gflops(1.0))))
        rows = branches * b
        gf = lambda calls: calls * rows * flops_call / 1e9  # noqa: E731
        med = lambda xs: float(np.median(xs))  # noqa: E731
        rate, eager = med([x[0] for x in rounds]), med([x[1] for x in rounds])
        adjacent = med([x[2] for x in rounds])
        r.setdefault("denoiser", []).append({
            "windows": b, "rows": rows, "compiled": compiled, "calls_per_s": round(rate, 1), "gflops": round(gf(rate), 2),
            "fraction_of_peak": round(gf(rate) / peak, 3),
            "adjacent_peak_gflops": round(adjacent, 1),
            "fraction_of_adjacent_peak": round(med([gf(x[0]) / x[2] for x in rounds]), 3),
            "eager_gflops": round(gf(eager), 2),
            "eager_fraction_of_adjacent_peak": round(med([gf(x[1]) / x[2] for x in rounds]), 3),
            "speedup_over_eager": round(med([x[0] / x[1] for x in rounds]), 2),
            "rounds": [{"gflops": round(gf(a), 2), "eager_gflops": round(gf(e), 2), "adjacent_peak_gflops": round(p, 1)}
                       for a, e, p in rounds],
        })
    r["passes_per_window"] = passes
    r["flops_per_generated_frame"] = {c: int(passes * flops_call / c) for c in COMMITS[sampler]}
    return r


# The end-to-end cases the compiled denoisers are compared on (--compile-ab): the
# student's one stream, and 1 and 16 sessions at commit 5 (the real-time case).
AB_CASES = ((1, 45, 900), (1, 5, 180), (16, 5, 180))
# The engines compared there: (compile, precision), the first the reference.
AB_ENGINES = (("none", "float32"), ("aot", "float32"), ("aot", "bfloat16"))


def compile_ab(loaded, body, hierarchy: str, rounds: int = 3) -> dict:
    """The same cases on an eager float32 engine, one running the compiled float32 packages and
    one the compiled bfloat16 ones (AB_ENGINES; bfloat16 only where the CPU has native bf16),
    alternating in ``rounds`` rounds (this VM's speed drifts within minutes); medians and
    their ratios to the first."""
    variants = [v for v in AB_ENGINES if v[1] != "bfloat16" or precision.cpu_has_native_bf16()]
    engines = {f"{mode}/{prec}": Engine(loaded, EngineConfig(backend="torch", device="cpu", max_wait_ms=0.0,
                                                              compile=mode, precision=prec))
               for mode, prec in variants}
    for e in engines.values():
        one_stream(e, body, hierarchy, 1, 90, "distilled")  # warm up
    fps: dict = {(mode, case): [] for mode in engines for case in AB_CASES}
    for _ in range(rounds):
        for case in AB_CASES:
            for mode, e in engines.items():
                n, commit, frames = case
                fps[(mode, case)].append(run_case(e, body, hierarchy, n, commit, 1, frames,
                                                  sampler="distilled")["fps_aggregate"])
    out = []
    ref = next(iter(engines))
    print(f"\ncompiled (float32, bfloat16) against eager float32, the student, {rounds} alternating rounds "
          f"(median aggregate frames/s)")
    for case in AB_CASES:
        n, commit, _ = case
        med = {name: float(np.median(fps[(name, case)])) for name in engines}
        out.append({"sessions": n, "commit": commit, "fps": {k: round(v, 1) for k, v in med.items()},
                    "ratio": {k: round(v / med[ref], 2) for k, v in med.items()},
                    "rounds": {name: fps[(name, case)] for name in engines}})
        print(f"  {n:>2} sessions, commit {commit:>2}: " + "  ".join(
            f"{name} {v:8.1f} ({v / med[ref]:.2f}x)" for name, v in med.items()))
    return {"compiled": {name: e.compiled() for name, e in engines.items()}, "cases": out}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default=str(BUNDLED_MODEL))
    ap.add_argument("--student", default=None, help="student directory (default: the bundled one where it fits)")
    ap.add_argument("--steps", type=int, default=DEFAULTS.steps, help="steps of the prior's sampler")
    ap.add_argument("--samplers", default="distilled,ddim")
    ap.add_argument("--guidance", type=float, default=DEFAULTS.guidance,
                    help="the sessions' body guidance (the prior's call has a null row per window where it is not 1)")
    ap.add_argument("--quick", action="store_true", help="fewer frames and session counts (a few minutes)")
    ap.add_argument("--backends", default="torch,onnx")
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--controls", action="store_true", help="measure the control adapters' cost instead")
    ap.add_argument("--threads", type=int, default=None, help="CPU threads (default: cores)")
    ap.add_argument("--denoiser-only", action="store_true", help="only the batched denoiser's rate (a minute)")
    ap.add_argument("--compile-ab", action="store_true",
                    help="also compare eager and compiled engines end to end, alternating (AB_CASES)")
    ap.add_argument("--compile", default="aot", choices=("none", "aot", "torch"),
                    help="the denoisers the engine runs (EngineConfig.compile; default aot, what `handprior serve` "
                         "runs once its packages are built: they are built first if missing)")
    ap.add_argument("--precision", default="auto", choices=precision.PRECISIONS,
                    help="what the engine computes in (default auto, what `handprior serve` runs: bfloat16 on a "
                         "CPU with native bf16); the matmul peak is float32's either way")
    args = ap.parse_args(argv)

    threads = set_cpu_threads(args.threads)
    if args.controls:
        results = {"machine": {"cpu": platform.processor() or platform.machine(), "threads": threads,
                               "torch": torch.__version__}, **controls_cost(args.model, args.steps, args.quick)}
        if args.json:
            Path(args.json).write_text(json.dumps(results, indent=2))
            print(f"\nwrote {args.json}")
        return 0
    body, hierarchy = _clip()
    loaded = load_checkpoint(args.model)
    cfg = loaded.config
    counts = [] if args.denoiser_only else [1, 4, 16] if args.quick else [1, 4, 16, 64]
    frames = 180 if args.quick else 450
    peak = matmul_peak_gflops()
    # For the record: the bf16 GEMM peak where the CPU has native bf16 (about 4x float32's here).
    peak_bf16 = matmul_peak_gflops(dtype=torch.bfloat16) if precision.cpu_has_native_bf16() else None
    results = {"machine": {"cpu": platform.processor() or platform.machine(), "threads": threads,
                           "torch": torch.__version__, "matmul_peak_gflops": round(peak, 1),
                           "matmul_peak_gflops_bfloat16": peak_bf16 and round(peak_bf16, 1)},
               "compile": args.compile, "precision": args.precision,
               "model": {"config": cfg.to_dict(), "flops_per_denoise_per_window": denoiser_flops(cfg, batch=1)},
               "backends": {}}
    for name in args.backends.split(","):
        engine = Engine(loaded, EngineConfig(backend=name, device="cpu", max_wait_ms=0.0, student=args.student,
                                             compile=args.compile if name == "torch" else "none",
                                             precision=args.precision if name == "torch" else "float32"))
        out = {}
        for sampler in args.samplers.split(","):
            if sampler == "distilled" and engine.student is None:
                print(f"[{name}] no student served: sampler 'distilled' skipped")
                continue
            out[sampler] = sampler_cases(engine, body, hierarchy, sampler, args.steps, counts, frames, args.quick,
                                         peak, args.guidance)
        if engine.student is not None:
            results["student"] = engine.model_info["student"]
        results["backends"][name] = out
        results.setdefault("precisions", {})[name] = engine.model_info["precision"]

    print(f"\nmatmul peak {peak:.1f} GFLOP/s float32" + (f", {peak_bf16:.1f} bfloat16" if peak_bf16 else "") +
          f" ({threads} threads); engine precision {results['precisions']}; prior denoiser "
          f"{denoiser_flops(cfg, batch=1) / 1e6:.1f} MFLOP per window-pass; prior sampler {args.steps} steps at "
          f"guidance {args.guidance:g}")
    for name, samplers in results["backends"].items():
        for sampler, r in samplers.items():
            print(f"\n[{name}, {sampler}: {r['passes_per_window']} passes/window]")
            if "one_stream" in r:
                o = r["one_stream"]
                print(f"one stream (commit 45): {o['fps']} frames/s, window p50 {o['window_ms_p50']} ms, "
                      f"p99 {o['window_ms_p99']} ms")
                print(f"{'commit':>6} {'sessions':>8} {'agg fps':>9} {'per-sess':>9} {'p50 ms':>8} {'p99 ms':>8} {'batch':>6}")
            for c in r["cases"]:
                print(f"{c['commit']:>6} {c['sessions']:>8} {c['fps_aggregate']:>9} {c['fps_per_session']:>9} "
                      f"{c['window_ms_p50']:>8} {c['window_ms_p99']:>8} {c['mean_batch']:>6}")
            for d in r["denoiser"]:
                print(f"  denoiser ({d['compiled']}), {d['windows']:>3} windows ({d['rows']:>3} rows)/call: "
                      f"{d['gflops']} GFLOP/s = {100 * d['fraction_of_peak']:.0f}% of the run's peak, "
                      f"{100 * d['fraction_of_adjacent_peak']:.0f}% of the adjacent peak ({d['adjacent_peak_gflops']}); "
                      f"eager {d['eager_gflops']} = {100 * d['eager_fraction_of_adjacent_peak']:.0f}%; "
                      f"{d['speedup_over_eager']}x (medians of 3 rounds)")
    if args.compile_ab:
        results["compile_ab"] = compile_ab(loaded, body, hierarchy)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
