"""``handprior serve --workers N``: N server processes behind one port.

Why: one process runs the websocket event loop, the frame decoding and the
engine's per-window Python under one GIL. With 16 streams on a 2-core CPU the
engine thread waited on it and the server used 1.1 of the 2 cores while falling
seconds behind (README, speed). Worker processes each have their own GIL, engine
and batched scheduler, and a session stays in the worker of its connection.

The supervisor (this process) binds and listens, starts the workers
(``python -m server.workers``; settings in the environment, never on the command
line, since they hold the API key), and accepts every connection itself, handing
it to the workers in turn over a Unix socket (SCM_RIGHTS). Workers that shared
the listening socket and accepted for themselves got 16 simultaneous clients
split 17/0, 4/13 and 1/16 (one event loop accepts everything pending at once);
handed round, they get 8 and 8. Meanwhile it watches the workers:

- a worker that fails while starting stops the others, and the start fails with
  its error (printed by the worker as one line);
- a worker that dies later is started again (its sessions are lost; the others
  go on), and gets no connection until it is ready;
- SIGINT / SIGTERM reach the supervisor alone (the workers run in sessions of
  their own, so a terminal's Ctrl+C is not seen twice, which would make uvicorn
  skip the drain); it stops accepting, asks each worker once to drain and stop,
  and waits for them. A worker whose supervisor is gone (even killed) drains and
  stops by itself.

Limits are shared: each worker takes ``ceil(limit / workers)`` of the session and
completion limits, and ``threads`` defaults to the cores divided among workers.
``/metrics`` adds every worker's counters, histograms and gauges (prometheus
multiprocess mode, files in a temporary directory of the supervisor's); the
process figures (memory, CPU) are those of the worker that answered.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import selectors
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

log = logging.getLogger("handprior.server.workers")

WORKER_ENV = "HANDPRIOR_WORKER"  # JSON: the worker's index, settings and the fds of its two channels
MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"  # prometheus_client reads it when imported
START_TIMEOUT_S = 300.0  # loading torch and the model takes seconds; a worker silent this long has failed
RESTART_DELAY_S = 1.0
BACKLOG = 2048  # uvicorn's default


AUTO_WORKERS_MAX = 4  # unset workers on a CPU: one per core up to this (each loads the models; measured on 2)


def worker_count(settings) -> int:
    """``settings.workers``, or where it is unset: one worker per core this process may run
    on (its CPU affinity, which containers' cpusets narrow), at most AUTO_WORKERS_MAX, on a
    CPU device; 1 on CUDA, where one engine batches every stream on the device."""
    if settings.workers is not None:
        return settings.workers
    import torch

    if settings.device == "cuda" or (settings.device == "auto" and torch.cuda.is_available()):
        return 1
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(cores, AUTO_WORKERS_MAX))


class WorkerStartError(RuntimeError):
    """A worker exited, or stayed silent, while starting (its own error is on stderr)."""


def worker_settings(settings):
    """The settings of one of ``settings.workers`` workers: its share of the limits
    and of the cores (``settings.workers`` resolved: :func:`worker_count`)."""
    n = settings.workers
    share = {name: math.ceil(getattr(settings, name) / n)
             for name in ("max_sessions", "max_concurrent_completions", "max_queued_completions",
                          "max_outgoing_bytes_total")}
    threads = settings.threads or max(1, (os.cpu_count() or 1) // n)
    return settings.model_copy(update={**share, "threads": threads, "workers": 1})


def _settings_json(settings) -> str:
    data = settings.model_dump(mode="json")
    data["api_key"] = settings.key  # model_dump masks a SecretStr
    return json.dumps(data)


# --------------------------------------------------------------------------- supervisor


@dataclass
class _Worker:
    index: int
    proc: subprocess.Popen
    channel: socket.socket  # connections go to the worker over it
    ready_fd: int  # read end of the pipe the worker writes one byte to once it serves
    started: bool = False

    def poll_ready(self) -> None:
        if not self.started:
            try:
                self.started = bool(os.read(self.ready_fd, 1))
            except BlockingIOError:
                pass

    def hand(self, conn: socket.socket) -> bool:
        try:
            socket.send_fds(self.channel, [b"c"], [conn.fileno()])
            return True
        except OSError:  # the worker is gone; the caller tries the next one
            return False

    def close(self) -> None:
        self.channel.close()
        try:
            os.close(self.ready_fd)
        except OSError:
            pass


def _spawn(index: int, settings_json: str, metrics_dir: str) -> _Worker:
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
    r, w = os.pipe()
    os.set_blocking(r, False)
    env = dict(os.environ)
    env[MULTIPROC_ENV] = metrics_dir
    env[WORKER_ENV] = json.dumps({"index": index, "channel_fd": theirs.fileno(), "ready_fd": w,
                                  "settings": settings_json})
    proc = subprocess.Popen([sys.executable, "-m", __name__], pass_fds=(theirs.fileno(), w), env=env,
                            start_new_session=True)
    theirs.close()
    os.close(w)
    return _Worker(index, proc, ours, r)


def supervise(settings, sock: socket.socket) -> None:
    """Serve on the bound ``sock`` with ``settings.workers`` workers until
    SIGINT/SIGTERM. Raises WorkerStartError when a worker fails to start."""
    from prometheus_client import multiprocess

    from .cli import configure_logging

    if not hasattr(socket, "send_fds"):
        raise ValueError("--workers above 1 needs a POSIX system (connections are handed over as file descriptors)")
    configure_logging(settings)
    metrics_dir = tempfile.mkdtemp(prefix="handprior-metrics-")
    settings_json = _settings_json(worker_settings(settings))
    stopping = threading.Event()

    def stop(signum=None, frame=None) -> None:
        stopping.set()

    previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    sock.listen(BACKLOG)
    sock.setblocking(False)
    selector = selectors.DefaultSelector()
    begun = time.monotonic()
    workers = [_spawn(i, settings_json, metrics_dir) for i in range(settings.workers)]
    serving = False  # connections are accepted once every worker is ready; until then they wait in the backlog
    turn = 0
    try:
        while not stopping.is_set():
            for k, wk in enumerate(workers):
                wk.poll_ready()
                rc = wk.proc.poll()
                if rc is None:
                    continue
                wk.close()
                multiprocess.mark_process_dead(wk.proc.pid, metrics_dir)
                if not serving:
                    raise WorkerStartError(f"worker {wk.index} exited with code {rc} while starting "
                                           "(its error is above)")
                log.warning("worker %d (pid %d) exited with code %s; starting a new one", wk.index, wk.proc.pid, rc)
                time.sleep(RESTART_DELAY_S)
                workers[k] = _spawn(wk.index, settings_json, metrics_dir)
            if not serving:
                if all(wk.started for wk in workers):
                    serving = True
                    selector.register(sock, selectors.EVENT_READ)
                    logging.getLogger("uvicorn.error").info(
                        "Uvicorn running on http://%s:%d with %d workers (Press CTRL+C to quit)",
                        settings.host, sock.getsockname()[1], len(workers))
                elif time.monotonic() - begun > START_TIMEOUT_S:
                    raise WorkerStartError(f"the workers did not start within {START_TIMEOUT_S:.0f} s")
                else:
                    time.sleep(0.05)
                    continue
            if not selector.select(timeout=0.1):
                continue
            turn = _accept_pending(sock, workers, turn)
    finally:
        selector.close()
        for wk in workers:
            if wk.proc.poll() is None:
                wk.proc.send_signal(signal.SIGTERM)
        _wait_all(workers, timeout=settings.shutdown_timeout_s + 20)
        for wk in workers:
            wk.close()
        for s, h in previous.items():
            signal.signal(s, h)
        shutil.rmtree(metrics_dir, ignore_errors=True)


def _accept_pending(sock: socket.socket, workers: list[_Worker], turn: int) -> int:
    """Hand every pending connection to the next ready worker in turn; returns the next turn."""
    while True:
        try:
            conn, _ = sock.accept()
        except (BlockingIOError, InterruptedError):
            return turn
        except OSError as exc:  # e.g. out of file descriptors: the connection stays queued
            log.warning("accept failed: %s", exc)
            return turn
        with conn:
            for _ in range(len(workers)):
                wk = workers[turn % len(workers)]
                turn += 1
                if wk.started and wk.proc.poll() is None and wk.hand(conn):
                    break
            else:
                log.warning("no worker could take a connection; it is closed")


def _wait_all(workers: list[_Worker], timeout: float) -> None:
    deadline = time.monotonic() + timeout
    for wk in workers:
        try:
            wk.proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            wk.proc.kill()
            wk.proc.wait()


# --------------------------------------------------------------------------- worker


def receive_connections(channel: socket.socket, loop: asyncio.AbstractEventLoop,
                        serve_one: Callable[[socket.socket], Any], orphaned: Callable[[], None]) -> threading.Thread:
    """A thread taking the connections the supervisor hands over on ``channel``
    and passing each to ``serve_one`` on ``loop``. When the channel closes (the
    supervisor is gone, even killed) it calls ``orphaned()`` on ``loop`` and ends."""

    def run() -> None:
        while True:
            try:
                msg, fds, _, _ = socket.recv_fds(channel, 16, 8)
            except OSError:
                msg, fds = b"", []
            if not msg and not fds:
                try:
                    loop.call_soon_threadsafe(orphaned)
                except RuntimeError:  # the loop has closed already
                    pass
                return
            for fd in fds:
                conn = socket.socket(fileno=fd)
                conn.setblocking(False)
                try:
                    loop.call_soon_threadsafe(serve_one, conn)
                except RuntimeError:  # the loop has closed: shutting down
                    conn.close()
                    return

    thread = threading.Thread(target=run, name="handprior-accept", daemon=True)
    thread.start()
    return thread


def worker_main() -> int:
    """A worker: its settings and channels from ``WORKER_ENV``; serve until SIGTERM."""
    from handprior_runtime.cli import describe_error, is_known_error

    from .cli import serve_on
    from .settings import Settings

    spec = json.loads(os.environ.pop(WORKER_ENV))
    settings = Settings(**json.loads(spec["settings"]))
    channel = socket.socket(fileno=spec["channel_fd"])
    ready = spec["ready_fd"]

    def started(server) -> None:
        loop = asyncio.get_running_loop()
        config = server.config

        def serve_one(conn: socket.socket) -> None:
            # The protocol uvicorn's own listener would build (uvicorn.Server.startup).
            def protocol():
                return config.http_protocol_class(config=config, server_state=server.server_state,
                                                  app_state=server.lifespan.state)

            loop.create_task(loop.connect_accepted_socket(protocol, sock=conn))

        def orphaned() -> None:  # nobody hands out connections any more: drain the sessions and stop
            server.should_exit = True

        receive_connections(channel, loop, serve_one, orphaned)
        os.write(ready, b"1")
        os.close(ready)

    try:
        serve_on(settings, None, on_started=started, announce=False)
    except Exception as exc:
        if not is_known_error(exc):
            raise
        print(f"handprior serve: error: worker {spec['index']}: {describe_error(exc)}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(worker_main())
