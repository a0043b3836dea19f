"""Websocket load benchmark: N characters streamed at 30 FPS, each on its own connection.

    python benchmarks/ws_load.py --clients 16 --commit 5 --seconds 20 --json out.json [--url ws://HOST:PORT/v1/stream]

Without ``--url`` it starts its own ``handprior serve`` on a free loopback port
(``--model``, ``--device``, ``--workers`` passed through). The same clients first
stream ``--warmup`` seconds (3) that are not measured. Every client sends one body
frame per message on a 30 FPS clock (never waiting for replies), with ``commit``
15, and records for every frame:

* latency: from sending the body frame to receiving its hand frame;
* added latency: from sending the *last* body frame of the frame's window (the
  moment the window could start) to receiving the hands: what the server adds
  beyond the ``commit`` frames of buffering that the protocol itself implies.

A client keeps real time when every frame came back, in order and once, its
sender kept its clock within one frame period for 99% of the frames (a client on
the server's two cores can stall once for longer; its clock is absolute, so it
catches up), and its added latency p99 stays under ``--realtime-budget`` seconds (default: one
window, commit/fps) so hands do not pile up. It reports p50/p99 of both
latencies per client and overall, and checks that no frame was lost or duplicated.
Meanwhile a process of its own polls ``/healthz`` and ``/metrics`` every quarter
second and reports how long they took to answer (p50, p99, max): the engine must
not starve the server's event loop.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import websockets

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from handprior_runtime.engine.options import DEFAULTS  # noqa: E402  (torch-free)
DEFAULT_CLIP = REPO.parent / "shared" / "data" / "bandai-namco" / "dataset-1" / "data" / "dataset-1_bow_active_001.bvh"


def _bvh(path: Path) -> tuple[str, np.ndarray, float]:
    sys.path.insert(0, str(REPO))
    from handprior_runtime.core.bvh import parse_bvh

    text = path.read_text()
    clip = parse_bvh(text, str(path))
    return text[: text.index("MOTION")], clip.motion, clip.fps


async def run_client(url: str, index: int, header: str, motion: np.ndarray, seconds: float, fps: float = 30.0,
                     commit: int = DEFAULTS.commit, steps: int = DEFAULTS.steps, api_key: str | None = None,
                     seed: int = 0, sampler: str = DEFAULTS.sampler) -> dict:
    """Stream ``seconds`` of frames at ``fps``; return this client's statistics."""
    headers = {"Authorization": f"Bearer {api_key}"} if api_key else None
    total = max(1, int(round(seconds * fps)))
    sent_at = np.zeros(total)
    got_at = np.full(total, np.nan)
    seen = np.zeros(total, dtype=np.int64)
    order_ok = True
    errors: list[dict] = []
    closed: dict | None = None
    late = np.zeros(total)  # how far each frame's send was behind the clock
    async with websockets.connect(url, additional_headers=headers, max_size=64 << 20) as ws:
        sid = f"load{index}"
        await ws.send(msgpack.packb({"type": "open", "session": sid, "rig": {"hierarchy": header}, "fps": fps,
                                     "commit": commit, "steps": steps, "seed": seed + index, "arrays": "f32",
                                     "sampler": sampler}))
        opened = msgpack.unpackb(await ws.recv())
        if opened.get("type") != "opened":
            raise RuntimeError(f"client {index}: open refused: {opened}")
        H = len(opened["hand_joints"])

        async def receive() -> None:
            nonlocal order_ok, closed
            expected = 0
            async for raw in ws:
                msg = msgpack.unpackb(raw)
                kind = msg.get("type")
                if kind == "hands":
                    now = time.perf_counter()
                    f0, n = int(msg["first_frame"]), int(msg["count"])
                    assert len(msg["rotations"]) == n * H * 16
                    if f0 != expected:
                        order_ok = False
                    expected = f0 + n
                    seen[f0:f0 + n] += 1
                    got_at[f0:f0 + n] = now
                elif kind == "error":
                    errors.append(msg)
                elif kind == "closed":
                    closed = msg
                    return

        receiver = asyncio.create_task(receive())
        start = time.perf_counter()
        period = 1.0 / fps
        for i in range(total):
            target = start + i * period
            delay = target - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            else:
                late[i] = -delay
            row = motion[i % len(motion)]
            sent_at[i] = time.perf_counter()
            await ws.send(msgpack.packb({"type": "frames", "session": sid, "first_frame": i,
                                         "channels": row.astype("<f4").tobytes()}))
        await ws.send(msgpack.packb({"type": "close", "session": sid}))
        await asyncio.wait_for(receiver, timeout=120)
    lat = got_at - sent_at
    # The last body frame of frame i's window: windows cover [k*commit, (k+1)*commit); the flushed tail ends at total-1.
    window_end = np.minimum((np.arange(total) // commit + 1) * commit - 1, total - 1)
    added = got_at - sent_at[window_end]
    lost = int((seen == 0).sum())
    dup = int((seen > 1).sum())
    # Real-time check excludes the flushed tail (its window starts at close, not on the clock).
    steady = slice(0, (total // commit) * commit)
    added_p99 = float(np.nanpercentile(added[steady], 99)) if steady.stop else float("nan")
    return {
        "client": index, "frames": total, "lost": lost, "duplicated": dup, "in_order": order_ok,
        "errors": [e.get("code") for e in errors], "closed": (closed or {}).get("reason"),
        "sender_behind_s": float(late.max()), "sender_late_p99_s": float(np.percentile(late, 99)),
        "latency_s": lat, "added_s": added, "added_p99_steady_s": added_p99,
    }


def summarize(results: list[dict], fps: float, commit: int, budget: float | None) -> dict:
    budget = commit / fps if budget is None else budget
    per = []
    for r in results:
        lat, added = r.pop("latency_s"), r.pop("added_s")
        ok = np.isfinite(lat)
        r.update({
            "latency_p50_s": float(np.percentile(lat[ok], 50)) if ok.any() else None,
            "latency_p99_s": float(np.percentile(lat[ok], 99)) if ok.any() else None,
            "added_p50_s": float(np.percentile(added[ok], 50)) if ok.any() else None,
            "added_p99_s": float(np.percentile(added[ok], 99)) if ok.any() else None,
        })
        r["keeps_real_time"] = bool(r["lost"] == 0 and r["duplicated"] == 0 and r["in_order"]
                                    and r["sender_late_p99_s"] <= 1.0 / fps
                                    and r["added_p99_steady_s"] <= budget)
        r["_lat"], r["_added"] = lat[ok], added[ok]
        per.append(r)
    all_lat = np.concatenate([r.pop("_lat") for r in per]) if per else np.zeros(0)
    all_added = np.concatenate([r.pop("_added") for r in per]) if per else np.zeros(0)

    def pct(a, q):
        return float(np.percentile(a, q)) if len(a) else None

    return {
        "clients": len(per), "fps": fps, "commit": commit, "realtime_budget_s": budget,
        "all_real_time": all(r["keeps_real_time"] for r in per),
        "real_time_clients": sum(r["keeps_real_time"] for r in per),
        "lost": sum(r["lost"] for r in per), "duplicated": sum(r["duplicated"] for r in per),
        "latency_p50_s": pct(all_lat, 50), "latency_p99_s": pct(all_lat, 99),
        "added_p50_s": pct(all_added, 50), "added_p99_s": pct(all_added, 99),
        "per_client": per,
    }


POLL_FLAG = "--poll-health"  # argv[1] of the poller process (below)


def _poll_main(base: str, period: float = 0.25) -> int:
    """The poller process: /healthz and /metrics response times until SIGTERM, as JSON on stdout."""
    import httpx

    stop: list[int] = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    key = os.environ.get("HANDPRIOR_API_KEY")
    headers = {"Authorization": f"Bearer {key}"} if key else None
    times: dict[str, list[float]] = {"healthz": [], "metrics": []}
    with httpx.Client(base_url=base, headers=headers, timeout=10) as client:
        while not stop:
            for name in times:
                t0 = time.perf_counter()
                r = client.get(f"/{name}")
                times[name].append(time.perf_counter() - t0 if r.status_code == 200 else float("inf"))
            time.sleep(period)
    print(json.dumps({name: {"polls": len(v), "p50_s": float(np.percentile(v, 50)),
                             "p99_s": float(np.percentile(v, 99)), "max_s": float(np.max(v))}
                      for name, v in times.items() if v}))
    return 0


async def poll_health(url: str, stop: asyncio.Event, api_key: str | None, period: float = 0.25) -> dict:
    """Response times (s) of /healthz and /metrics, polled until ``stop`` from a process of
    its own: polled from this one, each answer also waited for the clients' event loop
    (and its GC passes), which put /healthz's max at 106 ms under 16 clients while a
    separate poller measured 9.5 ms against the same server."""
    base = url.replace("ws://", "http://").replace("wss://", "https://").split("/v1/")[0]
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    env.pop("HANDPRIOR_API_KEY", None)
    if api_key:
        env["HANDPRIOR_API_KEY"] = api_key  # the environment, not argv: no key in the process list
    proc = await asyncio.create_subprocess_exec(sys.executable, str(Path(__file__).resolve()), POLL_FLAG, base,
                                                str(period), stdout=asyncio.subprocess.PIPE, env=env)
    await stop.wait()
    proc.send_signal(signal.SIGTERM)
    out, _ = await proc.communicate()
    return json.loads(out) if out.strip() else {}


async def run_load(url: str, clients: int, seconds: float, fps: float = 30.0, commit: int = DEFAULTS.commit,
                   steps: int = DEFAULTS.steps,
                   clip: Path = DEFAULT_CLIP, api_key: str | None = None, budget: float | None = None,
                   sampler: str = DEFAULTS.sampler) -> dict:
    header, motion, _ = _bvh(clip)
    t0 = time.perf_counter()
    stop = asyncio.Event()
    health = asyncio.create_task(poll_health(url, stop, api_key))
    results = await asyncio.gather(*(run_client(url, i, header, motion, seconds, fps, commit, steps, api_key,
                                                sampler=sampler)
                                     for i in range(clients)))
    stop.set()
    out = summarize(list(results), fps, commit, budget)
    out.update({"seconds": seconds, "steps": steps, "sampler": sampler, "wall_s": time.perf_counter() - t0, "url": url,
                "health": await health})
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(model: str | None, device: str, max_sessions: int, workers: int | None = None) -> tuple[subprocess.Popen, str]:
    import httpx

    port = _free_port()
    env = dict(os.environ, HANDPRIOR_LOG_LEVEL="warning", HANDPRIOR_MAX_SESSIONS=str(max_sessions),
               HANDPRIOR_DEVICE=device, PYTHONWARNINGS="ignore")
    if model:
        env["HANDPRIOR_MODEL"] = model
    # No --workers: the server's own default (one per core on a CPU), as `handprior serve` runs.
    cmd = [sys.executable, "-m", "server", "serve", "--port", str(port)] + (["--workers", str(workers)] if workers else [])
    proc = subprocess.Popen(cmd, cwd=REPO, env=env)
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1).status_code == 200:
                return proc, f"ws://127.0.0.1:{port}/v1/stream"
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise RuntimeError("server did not become ready")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clients", type=int, default=16)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--commit", type=int, default=DEFAULTS.commit)
    p.add_argument("--steps", type=int, default=DEFAULTS.steps)
    p.add_argument("--sampler", default=DEFAULTS.sampler)
    p.add_argument("--url", default=None, help="an existing server's websocket (default: start one)")
    p.add_argument("--model", default=None, help="model directory for the started server")
    p.add_argument("--device", default="auto")
    p.add_argument("--workers", type=int, default=None,
                   help="server processes of the started server (serve --workers; default: the server's own, one "
                        "per core on a CPU)")
    p.add_argument("--clip", type=Path, default=DEFAULT_CLIP)
    p.add_argument("--api-key", default=os.environ.get("HANDPRIOR_API_KEY"))
    p.add_argument("--realtime-budget", type=float, default=None, help="added-latency p99 limit (s)")
    p.add_argument("--json", type=Path, default=None, help="write the full report here")
    p.add_argument("--warmup", type=float, default=3.0,
                   help="seconds the same clients stream first, not measured (a fresh server's first windows "
                        "pay torch's first calls)")
    args = p.parse_args(argv)
    proc = None
    url = args.url
    if url is None:
        proc, url = start_server(args.model, args.device, max(64, args.clients), args.workers)
    try:
        if args.warmup > 0:
            asyncio.run(run_load(url, args.clients, args.warmup, args.fps, args.commit, args.steps,
                                 args.clip, args.api_key, args.realtime_budget, args.sampler))
        report = asyncio.run(run_load(url, args.clients, args.seconds, args.fps, args.commit, args.steps,
                                      args.clip, args.api_key, args.realtime_budget, args.sampler))
        report["warmup_s"] = args.warmup
    finally:
        if proc is not None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
    report["server_workers"] = (args.workers or "default") if proc is not None else None
    print(f"{report['clients']} clients x {args.seconds:g} s at {args.fps:g} FPS, commit {args.commit}, "
          f"sampler {args.sampler}, steps {args.steps}: {report['real_time_clients']}/{report['clients']} keep real time; "
          f"lost {report['lost']}, duplicated {report['duplicated']}")
    print(f"latency p50 {report['latency_p50_s']:.3f} s, p99 {report['latency_p99_s']:.3f} s; "
          f"added p50 {report['added_p50_s']:.3f} s, p99 {report['added_p99_s']:.3f} s")
    for name, h in report["health"].items():
        print(f"/{name}: answered in p50 {1000 * h['p50_s']:.1f} ms, p99 {1000 * h['p99_s']:.1f} ms, "
              f"max {1000 * h['max_s']:.1f} ms ({h['polls']} polls)")
    for r in report["per_client"]:
        print(f"  client {r['client']:2d}: {'real time' if r['keeps_real_time'] else 'BEHIND   '} "
              f"added p50 {r['added_p50_s']:.3f} p99 {r['added_p99_s']:.3f} s, behind {r['sender_behind_s']:.3f} s, "
              f"errors {r['errors'] or 'none'}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))
    return 0 if report["lost"] == 0 and report["duplicated"] == 0 else 1


if __name__ == "__main__":
    if sys.argv[1:2] == [POLL_FLAG]:
        sys.exit(_poll_main(sys.argv[2], float(sys.argv[3])))
    sys.exit(main())
