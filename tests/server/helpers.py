"""Shared pieces of the server tests: the model, a real server subprocess, clips.

No tests here. The model is the bundled one when it exists (or
$HANDPRIOR_TEST_MODEL), else a randomly initialised checkpoint of the default
architecture written once per test session: the engine, scheduler, batching and
retargeting are all real either way; only the hands are not meaningful.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import httpx
import msgpack
import numpy as np
import pytest
from websockets.client import ClientProtocol
from websockets.frames import Opcode
from websockets.protocol import State
from websockets.uri import parse_uri

from handprior_runtime.core.bvh import BvhData, BvhJoint, format_bvh

REPO = Path(__file__).resolve().parents[2]
CLIENT_DIR = REPO / "clients" / "python"
if str(CLIENT_DIR) not in sys.path:
    sys.path.insert(0, str(CLIENT_DIR))

# Starlette's TestClient warns (StarletteDeprecationWarning) when it runs on httpx rather
# than httpx2; the tests treat warnings as errors, so import it once here with that silenced.
from starlette.exceptions import StarletteDeprecationWarning  # noqa: E402

with warnings.catch_warnings():
    warnings.simplefilter("ignore", StarletteDeprecationWarning)
    from starlette.testclient import TestClient, WebSocketDenialResponse  # noqa: E402, F401  (re-exported)

BUNDLED = REPO / "handprior_runtime" / "assets" / "default_model"

_model_cache: dict[str, str] = {}


def test_model_dir(tmp_factory) -> str:
    """A model directory for the tests (see module docstring)."""
    env = os.environ.get("HANDPRIOR_TEST_MODEL")
    if env:
        return env
    if (BUNDLED / "config.json").is_file():
        return str(BUNDLED)
    if "random" not in _model_cache:
        import torch

        from handprior_runtime.model.checkpoint import save_checkpoint
        from handprior_runtime.model.network import HandPrior, PriorConfig

        torch.manual_seed(0)
        d = tmp_factory.mktemp("model") / "random_test_model"
        stats = {"body_mean": np.zeros((22, 12), np.float32), "body_std": np.ones((22, 12), np.float32)}
        save_checkpoint(d, HandPrior(PriorConfig()), stats,
                        extra={"licence": "test only: random weights", "attribution": "none"})
        _model_cache["random"] = str(d)
    return _model_cache["random"]


test_model_dir.__test__ = False  # not a test


def quiet_engine_factory(settings):
    """Build the engine with warnings silenced (the one-off ONNX export warns;
    the test config turns warnings into errors)."""
    from handprior_server.app import build_engine

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return build_engine(settings)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bvh_header(path: Path) -> str:
    text = path.read_text()
    return text[: text.index("MOTION")]


def serve_command() -> list[str]:
    """The real `handprior serve`, in a fresh interpreter of this venv."""
    return [sys.executable, "-m", "handprior_runtime.cli", "serve"]


class LiveServer:
    def __init__(self, proc: subprocess.Popen, port: int, log: Path, key: str | None) -> None:
        self.proc, self.port, self.log, self.key = proc, port, log, key
        self.http = f"http://127.0.0.1:{port}"
        self.ws = f"ws://127.0.0.1:{port}/v1/stream"

    def stop(self, timeout: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        return self.proc.returncode

    def log_text(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""


def start_server(tmp: Path, model: str, env: dict | None = None, args: list[str] | None = None,
                 timeout: float = 120.0) -> LiveServer:
    port = free_port()
    log = tmp / f"server-{port}.log"
    full_env = dict(os.environ)
    full_env.update({"HANDPRIOR_MODEL": model, "HANDPRIOR_DEVICE": "cpu", "HANDPRIOR_LOG_LEVEL": "warning",
                     "PYTHONWARNINGS": "ignore"})
    full_env.update(env or {})
    cmd = serve_command() + ["--host", "127.0.0.1", "--port", str(port)] + (args or [])
    with open(log, "wb") as f:
        proc = subprocess.Popen(cmd, cwd=REPO, env=full_env, stdout=f, stderr=subprocess.STDOUT)
    server = LiveServer(proc, port, log, full_env.get("HANDPRIOR_API_KEY"))
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}:\n{server.log_text()}")
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(server.http + "/readyz", timeout=1.0).status_code == 200:
                return server
        time.sleep(0.1)
    server.stop()
    raise RuntimeError(f"server not ready after {timeout} s:\n{server.log_text()}")


@pytest.fixture(scope="session")
def model_dir(tmp_path_factory) -> str:
    return test_model_dir(tmp_path_factory)


@pytest.fixture(scope="session")
def clip(real_bvh):
    from handprior_runtime.core.bvh import read_bvh

    return read_bvh(real_bvh)


@pytest.fixture(scope="session")
def header(real_bvh) -> str:
    return bvh_header(real_bvh)


# --- websocket conversations ------------------------------------------------------


def run(coro, timeout: float = 60.0):
    return asyncio.run(asyncio.wait_for(coro, timeout))


def pack(msg: dict) -> bytes:
    return msgpack.packb(msg, use_bin_type=True)


async def recv(ws, timeout: float = 30.0) -> dict:
    raw = await asyncio.wait_for(ws.recv(), timeout)
    return msgpack.unpackb(raw) if isinstance(raw, bytes) else json.loads(raw)


async def until(ws, pred, timeout: float = 30.0, keep: list | None = None) -> dict:
    """Read messages until pred(msg); the others go to ``keep``."""
    while True:
        msg = await recv(ws, timeout)
        if pred(msg):
            return msg
        if keep is not None:
            keep.append(msg)


def open_msg(sid: str, header: str, **kw) -> dict:
    return {"type": "open", "session": sid, "rig": {"hierarchy": header}, "steps": 1, "commit": 5, **kw}


def identity_frames(T: int, J: int) -> tuple[list, list]:
    q = np.zeros((T, J, 4))
    q[..., 0] = 1.0
    return [[0.0, 90.0, 0.0]] * T, q.tolist()


def check_hands(msgs: list[dict], sid: str, total: int) -> None:
    """Hands for ``sid`` cover 0..total-1 exactly once, in order."""
    idx = []
    for m in msgs:
        if m.get("type") == "hands" and m["session"] == sid:
            idx.extend(range(m["first_frame"], m["first_frame"] + m["count"]))
    assert idx == list(range(total)), (sid, idx[:10], len(idx))


def metric(server: LiveServer, name: str, **labels: str) -> float:
    """One sample of the server's /metrics (0 when absent)."""
    from prometheus_client.parser import text_string_to_metric_families

    text = httpx.get(server.http + "/metrics", timeout=10).text
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if sample.name == name and all(sample.labels.get(k) == v for k, v in labels.items()):
                return float(sample.value)
    return 0.0


class RawWebsocket:
    """A websocket client on a plain socket (websockets' sans-I/O protocol), so the
    test decides exactly when it reads: real client libraries read in the background."""

    def __init__(self, url: str) -> None:
        uri = parse_uri(url)
        self.sock = socket.create_connection((uri.host, uri.port), timeout=10)
        self.proto = ClientProtocol(uri, max_size=None)
        self.proto.send_request(self.proto.connect())
        self._flush()
        while self.proto.state is State.CONNECTING:
            self.proto.receive_data(self.sock.recv(65536))
        assert self.proto.state is State.OPEN, self.proto.handshake_exc
        self.proto.events_received()  # the handshake response

    def _flush(self) -> None:
        self.sock.sendall(b"".join(self.proto.data_to_send()))

    def send(self, msg: dict, timeout: float | None = None) -> bool:
        """False if the socket would not take it within ``timeout`` (the peer stopped reading)."""
        self.proto.send_binary(pack(msg))
        self.sock.settimeout(timeout)
        try:
            self._flush()
            return True
        except (socket.timeout, OSError):
            return False
        finally:
            self.sock.settimeout(None)

    def read_until_closed(self, timeout: float = 20.0) -> tuple[list[dict], int | None]:
        """Messages until the close frame (its code), EOF or a reset (None)."""
        msgs: list[dict] = []
        self.sock.settimeout(timeout)
        while True:
            try:
                data = self.sock.recv(1 << 20)
            except (ConnectionResetError, socket.timeout):
                return msgs, None
            if not data:
                return msgs, None
            self.proto.receive_data(data)
            for frame in self.proto.events_received():
                if frame.opcode is Opcode.CLOSE:
                    return msgs, self.proto.close_rcvd.code if self.proto.close_rcvd else None
                if frame.opcode is Opcode.BINARY:
                    msgs.append(msgpack.unpackb(frame.data))

    def close(self) -> None:
        self.sock.close()


def rig_with_extra_joints(rig: BvhData, extra: int) -> str:
    """``rig``'s HIERARCHY text with ``extra`` more joints under its root."""
    joints = list(rig.joints) + [BvhJoint(f"extra_{k}", 0, np.array([0.0, 0.01, 0.0]),
                                          ("Zrotation", "Xrotation", "Yrotation"), np.zeros(3)) for k in range(extra)]
    return format_bvh(BvhData(joints, rig.frame_time, np.zeros((0, sum(len(j.channels) for j in joints)))))


def flood_pings(ws: RawWebsocket, hierarchy: str, size: int = 100_000, limit: int = 2000) -> int:
    """Open a session, then ask for big pongs without reading them; the pings sent
    before the socket stopped taking more (at most ``limit``)."""
    ws.send(open_msg("unread", hierarchy))
    big = "x" * size
    for k in range(limit):
        if not ws.send({"type": "ping", "id": big}, timeout=2.0):
            return k
    return limit
