"""VMC bridge lag: what `handprior vmc` adds between a VMC sender and its receiver.

    python benchmarks/vmc_lag.py --senders 1 4 --seconds 20 [--commit 10 --steps 8] [--json out.json]

For each sender count it starts `handprior vmc` (the local engine, CPU) as a user
would, then N python-osc senders each stream a real clip (Bandai-Namco, looped;
a generated one without ../shared) as VMC bundles at 30 FPS to the bridge, and
also, the same bytes, straight to a second receiver. Per body frame:

* added lag: arrival through the bridge minus arrival on the direct path (the
  body's delay in the bridge: parse, swap the finger rotations, send);
* hand age: from the bridge's own counters, how long after its body frame a hand
  frame was generated, and how many frames older than the body it rode with.

Prints p50/p99 of each per sender count; ``--json`` writes them.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from handprior_runtime.engine.options import DEFAULTS  # noqa: E402
from tests.integrations.vmc_peers import Receiver, frame_messages, load_clip, message  # noqa: E402

CLIP = REPO.parent / "shared" / "data" / "bandai-namco" / "dataset-1" / "data" / "dataset-1_bow_active_001.bvh"
FPS = 30.0
MARK = "/VMC/Thru/handprior/bench"  # a body message naming the sender and frame


def _free_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stream(sid: int, clip, bridge: tuple, direct: tuple, seconds: float, sent: dict) -> None:
    import socket

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    n = int(seconds * FPS)
    T = len(clip.positions)
    # Prebuilt datagrams: the sender's own encoding must not be what is timed.
    frames = []
    for k in range(n):
        b = OscBundleBuilder(IMMEDIATELY)
        for m in [message(MARK, (f"{sid}:{k}", "s")), *frame_messages(clip, k % T)]:
            b.add_content(m)
        frames.append(b.build().dgram)
    t0 = time.perf_counter() + 0.1 + sid / (FPS * 4)  # senders out of phase, as real ones are
    for k, dgram in enumerate(frames):
        due = t0 + k / FPS
        time.sleep(max(0.0, due - time.perf_counter() - 0.002))
        while time.perf_counter() < due:
            time.sleep(0.0002)
        sock.sendto(dgram, direct)
        sock.sendto(dgram, bridge)
        sent[(sid, k)] = time.perf_counter()
    sock.close()


def _arrivals(receiver: Receiver) -> dict:
    out = {}
    for t, d in receiver.datagrams:
        if not OscBundle.dgram_is_bundle(d):
            continue
        for m in OscBundle(d):
            if getattr(m, "address", None) == MARK:
                sid, k = m.params[0].split(":")
                out[(int(sid), int(k))] = t
                break
    return out


def run(senders: int, args, clip) -> dict:
    port = _free_port()
    via, direct = Receiver(), Receiver()
    stats = Path(tempfile.mkdtemp()) / "stats.json"
    cmd = [sys.executable, "-m", "handprior_runtime.cli", "vmc", "--listen", f"127.0.0.1:{port}",
           "--send", f"127.0.0.1:{via.address[1]}", "--fps", str(FPS), "--commit", str(args.commit),
           "--steps", str(args.steps), "--device", args.device, "--threads", str(args.threads),
           "--stats-json", str(stats)]
    if args.model:
        cmd += ["--model", args.model]
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = proc.stdout.readline()
        if "listening" not in line:
            raise SystemExit(f"the bridge did not start: {line}{proc.stdout.read()}")
        sent: dict = {}
        threads = [threading.Thread(target=_stream, args=(i, clip, ("127.0.0.1", port), direct.address,
                                                          args.seconds, sent)) for i in range(senders)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        via.wait_quiet(0.5)
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
        via.close()
        direct.close()
    a, b = _arrivals(via), _arrivals(direct)
    added = np.array([(a[k] - b[k]) * 1e3 for k in b if k in a])
    lost = len(sent) - len(a)
    s = json.loads(stats.read_text())

    def pct(x):
        return {"p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99))} if len(x) else None

    return {"senders": senders, "frames": len(sent), "lost": lost, "added_lag_ms": pct(added),
            "hand_latency_ms": s["hand_latency_ms"], "hand_lag_frames": s["hand_lag_frames"],
            "frames_with_generated_hands": s["generated_frames"], "bridge": out.strip().splitlines()[-1]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--senders", type=int, nargs="+", default=[1, 4])
    p.add_argument("--seconds", type=float, default=20.0, help="streaming time per sender count")
    p.add_argument("--commit", type=int, default=10)
    p.add_argument("--steps", type=int, default=DEFAULTS.steps)
    p.add_argument("--model", default=None)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1, help="the engine's CPU threads (1: no contention on small machines)")
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args()
    clip = load_clip(CLIP if CLIP.exists() else None, frames=120)
    results = []
    for n in args.senders:
        r = run(n, args, clip)
        results.append(r)
        al, hl, hf = r["added_lag_ms"], r["hand_latency_ms"], r["hand_lag_frames"]
        print(f"{n} sender(s), {r['frames']} frames, {r['lost']} lost: added lag p50 {al['p50']:.2f} ms, "
              f"p99 {al['p99']:.2f} ms; hands generated p50 {hl['p50']:.0f} ms, p99 {hl['p99']:.0f} ms after "
              f"their body frame, sent p50 {hf['p50']:.0f}, p99 {hf['p99']:.0f} frames behind it", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"commit": args.commit, "steps": args.steps, "fps": FPS,
                                               "results": results}, indent=1))


if __name__ == "__main__":
    main()
