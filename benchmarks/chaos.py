"""Chaos benchmark: one well-behaved character under a crowd of hostile and careless clients.

    python benchmarks/chaos.py --seconds 25 --json chaos.json [--url ws://HOST:PORT/v1/stream]

Without ``--url`` it starts its own ``handprior serve`` on a free loopback port
(the bundled model unless ``--model``, on the CPU). A *canary* character streams
at 30 FPS (commit 15) from its own process, so the abusers' client-side work
cannot delay its clock. It streams alone for ``--warmup`` s; then each abuser
below acts once (the first use of each code path: lazy imports, thread pools,
allocator high-water marks), the RSS baseline is taken, and for ``--seconds``
they all run at once, again and again:

* huge rigs: 8000-joint hierarchies (about 1 MB, the message limit) and rigs at
  the 512-joint cap, opened over and over;
* absurd values: a "poisoned" session streams good frames at 30 FPS with one
  absurd message after each (1e30 and 1e308 channel values, roots at 1e39,
  booleans, NaN);
* ping floods: connections ask for 100 kB pongs and never read them;
* churn: open, 20 frames, abrupt disconnect (TCP abort), 15 times a second (the
  issue's 300 cycles in 20 s);
* drops: a session streaming at 30 FPS whose connection is aborted after 3 s, again
  and again;
* REST quitters: whole-clip completions whose clients give up after 1 s;
* slow-loris: sockets that never finish their request headers.

It reports (text table, and ``--json``) whether the canary lost, duplicated or
reordered anything, its longest wait between ``hands`` messages (at most 2 s
to pass), its frame-to-hands latency, any non-finite value it received; whether
the poisoned session's good frames all came back, finite; the server's RSS
growth from the baseline to the peak under abuse (from its ``/metrics``, sampled
every second; under 100 MB to pass), and from the cold start too; ``/healthz``
answering throughout; and what each abuser did and got. Exit status 0 when every
check passes.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import multiprocessing as mp
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import msgpack
import numpy as np
import websockets

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

FPS, COMMIT = 30.0, 15
MAX_GAP_S, MAX_RSS_GROWTH_MB = 2.0, 100.0
_NOT_RUN = {"good_frames_sent": 0, "good_frames_back": 0, "back_in_order_once": True,
            "nonfinite_values": 0}  # the poisoned session's report when --only leaves it out


def pack(msg: dict) -> bytes:
    return msgpack.packb(msg, use_bin_type=True)


def _rig():
    from handprior_runtime.core.bvh import format_bvh
    from handprior_runtime.core.example_rigs import mixamo_rig

    rig = mixamo_rig(fps=FPS)  # metres, Z up, fingers: a rig unlike the model's own
    return rig, format_bvh(rig)


def _motion(rig, frames: int) -> np.ndarray:
    """(frames, C) a gentle sway of every rotation channel and the root."""
    C = rig.motion.shape[1]
    t = np.arange(frames)[:, None] / FPS
    phase = np.linspace(0, 2 * np.pi, C)[None]
    values = 10.0 * np.sin(2 * np.pi * 0.5 * t + phase)
    values[:, :3] = 0.2 * np.sin(2 * np.pi * 0.2 * t + phase[:, :3])  # root: +-20 cm
    return values


# --- the canary (its own process) ----------------------------------------------------------


def canary_main(url: str, http: str, done, warmup: float, out: mp.Queue) -> None:
    out.put(asyncio.run(_canary(url, http, done, warmup)))


async def _canary(url: str, http: str, done, warmup: float, most_s: float = 600.0) -> dict:
    """Stream at 30 FPS until ``done`` (a multiprocessing Event) is set."""
    rig, hierarchy = _rig()
    motion = _motion(rig, int(60 * FPS)).astype("<f4")  # looped
    total = int(most_s * FPS)
    stop = asyncio.Event()
    health = {"checks": 0, "failures": 0, "max_latency_s": 0.0}
    rss: list[tuple[float, float]] = []

    async def healthz() -> None:
        async with httpx.AsyncClient(base_url=http, timeout=2.0) as client:
            while not stop.is_set():
                t = time.perf_counter()
                try:
                    ok = (await client.get("/healthz")).status_code == 200
                except httpx.HTTPError:
                    ok = False
                health["checks"] += 1
                health["failures"] += not ok
                health["max_latency_s"] = max(health["max_latency_s"], time.perf_counter() - t)
                if health["checks"] % 4 == 0:
                    with contextlib.suppress(Exception):  # the RSS is best effort; /healthz is the check
                        rss.append((time.monotonic(), _rss_from_metrics((await client.get("/metrics")).text)))
                await asyncio.sleep(0.25)

    arrivals: list[float] = []
    frames: list[int] = []
    sent_at = np.full(total, np.nan)
    sent = 0
    latency: list[float] = []
    nonfinite = 0
    errors: list[dict] = []
    closed: dict | None = None
    health_task = asyncio.create_task(healthz())
    async with websockets.connect(url, max_size=64 << 20) as ws:
        await ws.send(pack({"type": "open", "session": "canary", "rig": {"hierarchy": hierarchy}, "fps": FPS,
                            "commit": COMMIT, "arrays": "f32"}))
        opened = msgpack.unpackb(await ws.recv())
        assert opened["type"] == "opened", opened
        H = len(opened["hand_joints"])
        start = time.monotonic()

        async def send() -> None:
            nonlocal sent
            for i in range(total):
                if done.is_set():
                    break
                delay = start + i / FPS - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)
                sent_at[i] = time.monotonic()
                await ws.send(pack({"type": "frames", "session": "canary", "first_frame": i,
                                    "channels": motion[i % len(motion)].tobytes()}))
                sent = i + 1
            await ws.send(pack({"type": "close", "session": "canary"}))

        sender = asyncio.create_task(send())
        async for raw in ws:
            msg = msgpack.unpackb(raw)
            if msg["type"] == "hands":
                arrivals.append(time.monotonic())
                rot = np.frombuffer(msg["rotations"], "<f4").reshape(msg["count"], H, 4)
                nonfinite += int((~np.isfinite(rot)).sum())
                frames.extend(range(msg["first_frame"], msg["first_frame"] + msg["count"]))
                latency.extend(arrivals[-1] - sent_at[msg["first_frame"]: msg["first_frame"] + msg["count"]])
            elif msg["type"] == "error":
                errors.append(msg)
            elif msg["type"] == "closed":
                closed = msg
                break
        await sender
    stop.set()
    await health_task
    gaps = np.diff([start] + arrivals)
    measured = [g for a, g in zip(arrivals, gaps) if a - start > warmup]
    expected = list(range(sent))
    return {
        "frames_sent": sent, "hands_frames": len(frames),
        "lost": len(set(expected) - set(frames)), "duplicated": len(frames) - len(set(frames)),
        "reordered": int(sum(1 for a, b in zip(frames, frames[1:]) if b != a + 1)),
        "nonfinite_values": nonfinite, "errors": errors[:5], "closed": closed,
        "max_gap_s": float(max(measured)) if measured else math.inf,
        "gap_p50_s": float(np.median(measured)) if measured else math.inf,
        # From sending a body frame to receiving its hands (commit 15 alone is 0.5 s of it).
        "latency_p50_s": float(np.percentile(latency, 50)), "latency_p99_s": float(np.percentile(latency, 99)),
        "latency_max_s": float(np.max(latency)), "stream_s": float(arrivals[-1] - start) if arrivals else math.inf,
        "seconds": sent / FPS, "healthz": health, "rss": rss, "start": start,
    }


def _rss_from_metrics(text: str) -> float:
    for line in text.splitlines():
        if line.startswith("process_resident_memory_bytes "):
            return float(line.split()[1])
    return math.nan


# --- the abusers ---------------------------------------------------------------------------------


class Abuse:
    def __init__(self, url: str, http: str, stop: asyncio.Event) -> None:
        from tests.server.helpers import rig_with_extra_joints

        self.url, self.http, self.stop = url, http, stop
        self.rig, self.hierarchy = _rig()
        self.C = self.rig.motion.shape[1]
        self.huge = pack({"type": "open", "session": "huge", "rig": {"hierarchy": rig_with_extra_joints(self.rig, 8000)}})
        self.at_cap = pack({"type": "open", "session": "cap", "steps": 2,
                            "rig": {"hierarchy": rig_with_extra_joints(self.rig, 512 - len(self.rig.joints))}})
        self.counts: dict[str, dict] = {}
        self.warmed: set[str] = set()  # abusers that have acted once
        self.go = asyncio.Event()  # then they wait for this (the RSS baseline is taken between)

    def count(self, abuser: str, what: str, n: int = 1) -> None:
        c = self.counts.setdefault(abuser, {})
        c[what] = c.get(what, 0) + n

    def open_msg(self, sid: str, **kw) -> bytes:
        return pack({"type": "open", "session": sid, "rig": {"hierarchy": self.hierarchy}, **kw})

    async def _loop(self, name: str, body, pause: float) -> None:
        while not self.stop.is_set():
            try:
                await body()
            except (OSError, websockets.WebSocketException, asyncio.TimeoutError, httpx.HTTPError) as exc:
                self.count(name, f"client error {type(exc).__name__}")
            self.warmed.add(name)
            await self.go.wait()
            await asyncio.sleep(pause)

    async def huge_rigs(self) -> None:
        async def once() -> None:
            async with websockets.connect(self.url, max_size=64 << 20) as ws:
                await ws.send(self.huge)
                reply = msgpack.unpackb(await ws.recv())
                self.count("huge rigs", f"8000 joints: {reply.get('code', reply['type'])}")
                await ws.send(self.at_cap)
                reply = msgpack.unpackb(await ws.recv())
                self.count("huge rigs", f"512 joints: {reply.get('code', reply['type'])}")
        await self._loop("huge rigs", once, 0.3)

    async def absurd(self) -> dict:
        """One long-lived poisoned session: absurd frames between good ones."""
        row = np.zeros(self.C)
        bad_rows = []
        for column, value in ((0, 1e30), (1, 1e39), (5, 1e308), (7, -1e30), (3, math.nan)):
            r = row.copy()
            r[column] = value
            bad_rows.append({"channels": [r.tolist()]})
        bad_rows.append({"channels": [[True] + row.tolist()[1:]]})
        J = len(self.rig.joints)
        q = np.zeros((1, J, 4))
        q[..., 0] = 1.0
        bad_rows.append({"root": [[0.0, 1e39, 0.0]], "rotations": q.tolist()})
        good = _motion(self.rig, 100000).astype("<f4")
        accepted, answered, nonfinite = 0, 0, 0
        frames: list[int] = []
        async with websockets.connect(self.url, max_size=64 << 20) as ws:
            await ws.send(self.open_msg("poisoned", commit=COMMIT, arrays="f32"))
            opened = msgpack.unpackb(await ws.recv())
            H = len(opened["hand_joints"])

            async def reader() -> None:
                nonlocal answered, nonfinite
                async for raw in ws:
                    msg = msgpack.unpackb(raw)
                    if msg["type"] == "hands":
                        rot = np.frombuffer(msg["rotations"], "<f4").reshape(msg["count"], H, 4)
                        nonfinite += int((~np.isfinite(rot)).sum())
                        frames.extend(range(msg["first_frame"], msg["first_frame"] + msg["count"]))
                        answered += msg["count"]
                    elif msg["type"] == "error":
                        self.count("absurd values", f"refused: {msg['code']}")
                    elif msg["type"] == "closed":
                        return msg

            read = asyncio.create_task(reader())
            k = 0
            while not self.stop.is_set():
                await ws.send(pack({"type": "frames", "session": "poisoned", **bad_rows[k % len(bad_rows)]}))
                k += 1
                if accepted - answered < 60:  # then a good frame, at 30 FPS, flow-controlled
                    await ws.send(pack({"type": "frames", "session": "poisoned", "first_frame": accepted,
                                        "channels": good[accepted].tobytes()}))
                    accepted += 1
                await asyncio.sleep(1 / FPS)
            await ws.send(pack({"type": "close", "session": "poisoned"}))
            closed = await asyncio.wait_for(read, 60)
        return {"good_frames_sent": accepted, "good_frames_back": len(frames),
                "back_in_order_once": frames == list(range(accepted)), "nonfinite_values": nonfinite,
                "closed": closed}

    def _flood_once(self) -> None:  # a thread: plain blocking sockets
        from tests.server.helpers import RawWebsocket, flood_pings

        ws = RawWebsocket(self.url)
        try:
            n = flood_pings(ws, self.hierarchy)
            self.count("ping floods", "pings sent before the server stopped taking them", n)
            reads = self.counts.get("ping floods", {}).get("floods", 0) % 2 == 0
            self.count("ping floods", "floods")
            if reads:  # every other one comes back to read: it must see the close code
                _, code = ws.read_until_closed(timeout=15)
                self.count("ping floods", f"came back to read: close code {code}")
        finally:
            ws.close()

    async def ping_floods(self) -> None:
        async def once() -> None:
            await asyncio.to_thread(self._flood_once)
        await self._loop("ping floods", once, 1.0)

    async def churn(self) -> None:
        rows = [np.zeros(self.C, "<f4").tobytes()] * 20

        async def once() -> None:
            ws = await websockets.connect(self.url)
            await ws.send(self.open_msg("churn"))
            if msgpack.unpackb(await asyncio.wait_for(ws.recv(), 10))["type"] == "opened":
                for r in rows:
                    await ws.send(pack({"type": "frames", "channels": r}))
            ws.transport.abort()
            self.count("churn", "open + 20 frames + abort")
        await self._loop("churn", once, 0.05)  # the pace: 300 cycles in 20 s

    async def drops(self) -> None:
        motion = _motion(self.rig, 90).astype("<f4")

        async def once() -> None:
            ws = await websockets.connect(self.url)
            await ws.send(self.open_msg("dropped", arrays="f32"))
            await asyncio.wait_for(ws.recv(), 10)
            for i in range(len(motion)):
                await ws.send(pack({"type": "frames", "channels": motion[i].tobytes()}))
                await asyncio.sleep(1 / FPS)
            ws.transport.abort()
            self.count("drops", "3 s of streaming, then aborted")
        await self._loop("drops", once, 0.1)

    async def rest_quitters(self) -> None:
        body = {"rig": {"hierarchy": self.hierarchy}, "channels": np.zeros((900, self.C)).tolist()}

        async def once() -> None:
            async with httpx.AsyncClient(base_url=self.http) as client:
                try:
                    r = await client.post("/v1/complete", json=body, timeout=httpx.Timeout(30, read=1.0))
                    self.count("REST quitters", f"answered {r.status_code}")
                except httpx.ReadTimeout:
                    self.count("REST quitters", "gave up after 1 s")
        await self._loop("REST quitters", once, 1.0)

    def _loris_once(self) -> None:
        host, port = httpx.URL(self.http).host, httpx.URL(self.http).port
        with socket.create_connection((host, port), timeout=30) as sock:
            sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: loris\r\n")
            deadline = time.monotonic() + 30
            sock.settimeout(1.0)
            while time.monotonic() < deadline:
                try:
                    if not sock.recv(4096):
                        self.count("slow-loris", "closed by the server")
                        return
                except socket.timeout:
                    sock.sendall(b"X-Slow: y\r\n")
                except OSError:
                    self.count("slow-loris", "closed by the server")
                    return
            self.count("slow-loris", "still open after 30 s")

    async def slow_loris(self) -> None:
        async def once() -> None:
            await asyncio.to_thread(self._loris_once)
        await self._loop("slow-loris", once, 0.5)


ABUSERS = ("huge-rigs", "ping-floods", "churn", "drops", "rest-quitters", "slow-loris", "absurd")


async def run_chaos(url: str, http: str, seconds: float, warmup: float,
                    only: tuple[str, ...] = ABUSERS) -> dict:
    """The canary alone for ``warmup`` s; then every abuser acts once (the first use of
    each code path: lazy imports, pools, allocator high-water marks) and the RSS
    baseline is taken; then ``seconds`` of abuse, all at once."""
    ctx = mp.get_context("spawn")
    results: mp.Queue = ctx.Queue()
    done = ctx.Event()
    canary = ctx.Process(target=canary_main, args=(url, http, done, warmup, results), daemon=True)
    canary.start()
    await asyncio.sleep(warmup)
    rss_cold = await _rss(http)
    stop = asyncio.Event()
    abuse = Abuse(url, http, stop)
    loops = {"huge-rigs": abuse.huge_rigs, "ping-floods": abuse.ping_floods, "churn": abuse.churn,
             "drops": abuse.drops, "rest-quitters": abuse.rest_quitters}
    looped = [loops[name]() for name in only if name in loops]
    tasks = [asyncio.create_task(c) for c in looped]
    while len(abuse.warmed) < len(looped):  # each has acted once; now they wait for go
        await asyncio.sleep(0.1)
    rss_start = await _rss(http)
    abuse_start = time.monotonic()
    abuse.go.set()
    if "slow-loris" in only:
        tasks.append(asyncio.create_task(abuse.slow_loris()))
    poisoned = asyncio.create_task(abuse.absurd()) if "absurd" in only else None
    await asyncio.sleep(seconds)
    stop.set()
    abuse_end = time.monotonic()
    await asyncio.gather(*tasks, return_exceptions=True)
    poisoned_result = await poisoned if poisoned is not None else None
    done.set()
    canary_result = await asyncio.to_thread(results.get, True, 300)
    await asyncio.sleep(3)  # let the last dropped connections go
    rss_end = await _rss(http)
    async with httpx.AsyncClient(base_url=http, timeout=10) as client:
        metrics_text = (await client.get("/metrics")).text
    canary.join(10)
    samples = canary_result.pop("rss")
    during = [r for t, r in samples if abuse_start <= t <= abuse_end + 3] or [rss_start]
    t0 = canary_result.pop("start")
    return {"canary": canary_result, "poisoned_session": poisoned_result, "abusers": abuse.counts,
            "abuse_s": abuse_end - abuse_start, "abuse_window_s": (abuse_start - t0, abuse_end - t0),
            "rss_cold_mb": rss_cold / 1e6, "rss_start_mb": rss_start / 1e6, "rss_peak_mb": max(during) / 1e6,
            "rss_end_mb": rss_end / 1e6, "rss_growth_mb": (max(during) - rss_start) / 1e6,
            "rss_growth_from_cold_mb": (max(during) - rss_cold) / 1e6,
            "rss_samples_mb": [(round(t - t0, 1), round(r / 1e6)) for t, r in samples],
            "server_metrics": _server_counts(metrics_text)}


async def _rss(http: str) -> float:
    async with httpx.AsyncClient(base_url=http, timeout=10) as client:
        return _rss_from_metrics((await client.get("/metrics")).text)


def _server_counts(text: str) -> dict:
    keep = ("handprior_errors_total", "handprior_connections_dropped_total", "handprior_windows_cancelled_total",
            "handprior_windows_replaced_total", "handprior_completions_total", "handprior_sessions_closed_total")
    out = {}
    for line in text.splitlines():
        if line.startswith(keep):
            name, value = line.rsplit(" ", 1)
            out[name] = float(value)
    return out


def checks(report: dict) -> dict[str, bool]:
    c, p = report["canary"], report["poisoned_session"] or _NOT_RUN
    return {
        "canary loses, duplicates, reorders nothing": c["lost"] == c["duplicated"] == c["reordered"] == 0
        and report["abuse_s"] >= 20,
        f"canary waits at most {MAX_GAP_S:g} s between hands": c["max_gap_s"] <= MAX_GAP_S,
        "canary receives no non-finite value": c["nonfinite_values"] == 0,
        "poisoned session's good frames come back, finite": p["back_in_order_once"] and p["nonfinite_values"] == 0,
        f"server RSS grows by less than {MAX_RSS_GROWTH_MB:g} MB": report["rss_growth_mb"] < MAX_RSS_GROWTH_MB,
        "/healthz answers throughout": c["healthz"]["failures"] == 0,
    }


def text_report(report: dict) -> str:
    c, p = report["canary"], report["poisoned_session"] or _NOT_RUN
    lines = ["| check | measured | pass |", "|---|---|:---:|"]
    measured = [
        f"{c['frames_sent']} frames ({c['seconds']:.0f} s, {report['abuse_s']:.0f} s of it under abuse), "
        f"{c['hands_frames']} back; lost {c['lost']}, duplicated {c['duplicated']}, reordered {c['reordered']}",
        f"longest gap {c['max_gap_s']:.2f} s (p50 {c['gap_p50_s']:.2f} s); frame to hands p50 "
        f"{c['latency_p50_s']:.2f} s, p99 {c['latency_p99_s']:.2f} s; last hands {c['stream_s']:.1f} s after the "
        f"first frame ({c['seconds']:.1f} s streamed)",
        f"{c['nonfinite_values']} non-finite values",
        f"{p['good_frames_back']} of {p['good_frames_sent']} good frames back in order, "
        f"{p['nonfinite_values']} non-finite",
        f"{report['rss_start_mb']:.0f} MB after one round of each abuser -> peak {report['rss_peak_mb']:.0f} MB "
        f"(+{report['rss_growth_mb']:.0f} MB), end {report['rss_end_mb']:.0f} MB; cold start "
        f"{report['rss_cold_mb']:.0f} MB (+{report['rss_growth_from_cold_mb']:.0f} MB to the peak)",
        f"{c['healthz']['checks']} checks, {c['healthz']['failures']} failed, slowest "
        f"{c['healthz']['max_latency_s'] * 1000:.0f} ms",
    ]
    for (name, ok), m in zip(checks(report).items(), measured):
        lines.append(f"| {name} | {m} | {'yes' if ok else 'NO'} |")
    lines += ["", "| abuser | what happened (counts) |", "|---|---|"]
    for name, counts in report["abusers"].items():
        lines.append(f"| {name} | " + "; ".join(f"{k}: {v}" for k, v in sorted(counts.items())) + " |")
    return "\n".join(lines)


def start_server(model: str | None) -> tuple[subprocess.Popen, str]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, HANDPRIOR_LOG_LEVEL="warning", HANDPRIOR_DEVICE="cpu", PYTHONWARNINGS="ignore")
    if model:
        env["HANDPRIOR_MODEL"] = model
    # One process: with workers, /metrics gives the RSS of whichever worker answers, and the growth check needs one.
    proc = subprocess.Popen([sys.executable, "-m", "handprior_runtime.cli", "serve", "--port", str(port), "--workers", "1"],
                            cwd=REPO, env=env)
    http = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            if httpx.get(http + "/readyz", timeout=1).status_code == 200:
                return proc, http
        except httpx.HTTPError:
            time.sleep(0.2)
    proc.kill()
    raise RuntimeError("the server did not become ready")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=25.0, help="how long every abuser runs at once, the canary "
                                                              "streaming throughout (at least 20 to pass)")
    p.add_argument("--warmup", type=float, default=2.0, help="seconds the canary streams alone first")
    p.add_argument("--url", default=None, help="an existing server's websocket (default: start one)")
    p.add_argument("--model", default=None, help="model directory for the server started here")
    p.add_argument("--json", default=None, help="write the report here")
    p.add_argument("--only", default=",".join(ABUSERS),
                   help="comma-separated abusers to run (to measure one alone): " + ", ".join(ABUSERS))
    args = p.parse_args(argv)
    only = tuple(a.strip() for a in args.only.split(",") if a.strip())
    if unknown := sorted(set(only) - set(ABUSERS)):
        p.error(f"unknown abuser {', '.join(unknown)}; choose from {', '.join(ABUSERS)}")
    proc = None
    if args.url:
        url = args.url
        http = url.replace("ws://", "http://").replace("wss://", "https://").split("/v1/stream")[0]
    else:
        proc, http = start_server(args.model)
        url = http.replace("http://", "ws://") + "/v1/stream"
    try:
        report = asyncio.run(run_chaos(url, http, args.seconds, args.warmup, only))
    finally:
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
    report["checks"] = checks(report)
    report["command"] = "python benchmarks/chaos.py " + " ".join(argv if argv is not None else sys.argv[1:])
    print(text_report(report))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1, default=str))
    return 0 if all(report["checks"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
