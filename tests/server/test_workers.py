"""`handprior serve --workers 2`: a real supervisor and two real worker processes
on one loopback port, driven by real websocket clients."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
import websockets

from handprior_runtime.core.bvh import format_bvh
from handprior_runtime.core.example_rigs import mixamo_rig
from handprior_server.settings import Settings
from handprior_server.workers import worker_settings

from .helpers import REPO, check_hands, identity_frames, metric, open_msg, pack, recv, run, serve_command, start_server
from .helpers import until
from .helpers import model_dir  # noqa: F401  (fixture)

FRAMES = 12


@pytest.fixture(scope="module")
def hierarchy() -> str:
    return format_bvh(mixamo_rig(fps=30.0)).split("MOTION")[0]


@pytest.fixture(scope="module")
def joints() -> int:
    return len(mixamo_rig(fps=30.0).joints)


def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry.name))
    return sorted(out)


def _connections_by_pid(port: int, pids: list[int]) -> dict[int, int]:
    """Established TCP connections on ``port`` held by each of ``pids`` (from /proc)."""
    inodes = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            f = line.split()
            if int(f[1].rsplit(":", 1)[1], 16) == port and f[3] == "01":
                inodes.add(f[9])
    counts = {}
    for pid in pids:
        n = 0
        for fd in Path(f"/proc/{pid}/fd").iterdir():
            try:
                target = os.readlink(fd)
            except OSError:
                continue
            if target.startswith("socket:[") and target[8:-1] in inodes:
                n += 1
        counts[pid] = n
    return counts


async def _stream(url: str, sid: str, hierarchy: str, J: int, hold: asyncio.Event | None = None) -> list[dict]:
    async with websockets.connect(url) as ws:
        await ws.send(pack(open_msg(sid, hierarchy)))
        opened = await recv(ws)
        assert opened["type"] == "opened", opened
        root, rots = identity_frames(1, J)
        for i in range(FRAMES):
            await ws.send(pack({"type": "frames", "session": sid, "first_frame": i, "root": root, "rotations": rots}))
        if hold is not None:
            await hold.wait()
        await ws.send(pack({"type": "close", "session": sid}))
        msgs: list[dict] = []
        await until(ws, lambda m: m["type"] == "closed", keep=msgs)
        return msgs


def test_each_worker_gets_its_share_of_the_limits():
    s = Settings(workers=2, max_sessions=5, max_concurrent_completions=2, max_queued_completions=3)
    w = worker_settings(s)
    assert (w.workers, w.max_sessions, w.max_concurrent_completions, w.max_queued_completions) == (1, 3, 1, 2)
    assert w.threads == max(1, (os.cpu_count() or 1) // 2)
    assert worker_settings(s.model_copy(update={"threads": 3})).threads == 3


def test_unset_workers_are_one_per_core_on_a_cpu_and_one_on_cuda(monkeypatch):
    import torch

    from handprior_server.workers import AUTO_WORKERS_MAX, worker_count

    assert worker_count(Settings(workers=3)) == 3  # given: kept
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for cores, want in ((1, 1), (2, 2), (64, AUTO_WORKERS_MAX)):
        monkeypatch.setattr(os, "sched_getaffinity", lambda pid, n=cores: set(range(n)))
        assert worker_count(Settings(workers=None, device="auto")) == want
    assert worker_count(Settings(workers=None, device="cuda")) == 1
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert worker_count(Settings(workers=None, device="auto")) == 1  # one engine batches every stream on the GPU
    assert worker_count(Settings(workers=None, device="cpu")) == AUTO_WORKERS_MAX  # the CPU asked for: 64 cores


def test_two_workers_share_the_connections_and_add_up_the_metrics(model_dir, tmp_path_factory, hierarchy, joints):
    srv = start_server(tmp_path_factory.mktemp("workers"), model_dir, args=["--workers", "2"])
    try:
        workers = _children(srv.proc.pid)
        assert len(workers) == 2, workers
        hold = asyncio.Event()

        async def main():
            tasks = [asyncio.create_task(_stream(srv.ws, f"c{i}", hierarchy, joints, hold)) for i in range(4)]
            await asyncio.sleep(3.0)
            counts = await asyncio.to_thread(_connections_by_pid, srv.port, workers)
            hold.set()
            return counts, await asyncio.gather(*tasks)

        counts, results = run(main(), timeout=120)
        assert sorted(counts.values()) == [2, 2], counts  # handed in turn, not all to the quicker one
        for i, msgs in enumerate(results):
            check_hands(msgs, f"c{i}", FRAMES)
        # Any worker answers /metrics with every worker's figures (each folds its frame counts once a second).
        time.sleep(1.5)
        for _ in range(4):
            assert metric(srv, "handprior_sessions_opened_total") == 4
            assert metric(srv, "handprior_frames_sent_total") == 4 * FRAMES
    finally:
        assert srv.stop() == 0
    assert "Traceback" not in srv.log_text(), srv.log_text()


def test_a_dead_worker_is_replaced_and_the_other_sessions_go_on(model_dir, tmp_path_factory, hierarchy, joints):
    srv = start_server(tmp_path_factory.mktemp("respawn"), model_dir, args=["--workers", "2"])
    try:
        hold = asyncio.Event()

        async def main():
            first = asyncio.create_task(_stream(srv.ws, "survivor", hierarchy, joints, hold))
            await asyncio.sleep(2.0)
            counts = await asyncio.to_thread(_connections_by_pid, srv.port, _children(srv.proc.pid))
            victim = next(pid for pid, n in counts.items() if n == 0)  # the worker without the session
            os.kill(victim, signal.SIGKILL)
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                kids = _children(srv.proc.pid)
                if victim not in kids and len(kids) == 2:
                    break
                await asyncio.sleep(0.2)
            hold.set()
            survivor = await first
            # New connections go to ready workers only: several in a row all work.
            later = [await _stream(srv.ws, f"later{i}", hierarchy, joints) for i in range(3)]
            return survivor, later

        survivor, later = run(main(), timeout=240)
        check_hands(survivor, "survivor", FRAMES)
        for i, msgs in enumerate(later):
            check_hands(msgs, f"later{i}", FRAMES)
    finally:
        assert srv.stop() == 0
    assert "starting a new one" in srv.log_text()


def test_shutdown_drains_the_sessions_of_every_worker(model_dir, tmp_path_factory, hierarchy, joints):
    srv = start_server(tmp_path_factory.mktemp("drain"), model_dir, args=["--workers", "2"])

    async def one(sid: str, ready: asyncio.Event) -> tuple[dict, list[dict]]:
        async with websockets.connect(srv.ws) as ws:
            await ws.send(pack(open_msg(sid, hierarchy, commit=45)))
            assert (await recv(ws))["type"] == "opened"
            root, rots = identity_frames(1, joints)
            for i in range(20):
                await ws.send(pack({"type": "frames", "session": sid, "first_frame": i, "root": root,
                                    "rotations": rots}))
            await ws.send(pack({"type": "ping"}))
            await until(ws, lambda m: m["type"] == "pong")
            ready.set()
            msgs: list[dict] = []
            closed = await until(ws, lambda m: m["type"] == "closed", timeout=60, keep=msgs)
            return closed, msgs

    async def main():
        flags = [asyncio.Event() for _ in range(2)]
        tasks = [asyncio.create_task(one(f"d{i}", flags[i])) for i in range(2)]
        for f in flags:
            await f.wait()
        srv.proc.send_signal(signal.SIGINT)
        return await asyncio.gather(*tasks)

    try:
        results = run(main(), timeout=120)
        assert srv.proc.wait(60) == 0
    finally:
        srv.stop()
    for i, (closed, msgs) in enumerate(results):
        assert closed["reason"] == "server_shutdown"
        check_hands(msgs, f"d{i}", 20)  # pending frames flushed, not dropped
    assert "Traceback" not in srv.log_text(), srv.log_text()


def test_workers_stop_when_their_supervisor_is_killed(model_dir, tmp_path_factory):
    srv = start_server(tmp_path_factory.mktemp("orphans"), model_dir, args=["--workers", "2"])
    workers = _children(srv.proc.pid)
    assert len(workers) == 2
    srv.proc.kill()
    srv.proc.wait(10)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and any(Path(f"/proc/{pid}").exists() for pid in workers):
        time.sleep(0.2)
    alive = [pid for pid in workers if Path(f"/proc/{pid}").exists()]
    for pid in alive:
        os.kill(pid, signal.SIGKILL)
    assert not alive, "workers outlived their supervisor"


def test_a_worker_that_cannot_start_fails_the_start_in_one_line_each(tmp_path):
    env = dict(os.environ, HANDPRIOR_DEVICE="cpu", PYTHONWARNINGS="ignore")
    res = subprocess.run(serve_command() + ["--port", "0", "--workers", "2", "--model", str(tmp_path / "missing")],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=180)
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if "error:" in ln]
    assert lines and all(ln.startswith("handprior serve: error:") for ln in lines), res.stderr
    assert any("missing" in ln for ln in lines) and "while starting" in lines[-1], res.stderr
