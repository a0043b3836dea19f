"""The VMC bridge on loopback, for real: a python-osc sender streams a clip as VMC
at 30 FPS through the bridge (the bundled model, in process, from the CLI, or
through a running `handprior serve`) to a python-osc receiver."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import warnings

import numpy as np
import pytest
from pythonosc.osc_bundle import OscBundle

from handprior_runtime.engine.core import EngineConfig, load_engine
from handprior_runtime.engine.session import SessionOptions
from handprior_runtime.integrations.vmc_bridge import Bridge, BridgeConfig
from handprior_runtime.integrations.vmc_hands import LocalHands, RemoteHands
from handprior_runtime.integrations.vmc_rig import FINGER_BONES, WRIST_BONES

from ..conftest import SHARED_DATA
from ..server.helpers import REPO, free_port, start_server, test_model_dir
from .vmc_peers import Receiver, Sender, load_clip, message

BONE = "/VMC/Ext/Bone/Pos"
REAL_CLIP = SHARED_DATA / "dataset-1" / "data" / "dataset-1_bow_active_001.bvh"


@pytest.fixture(scope="module")
def clip():
    """The real Bandai-Namco clip (128 frames) when ../shared is here, else a generated one."""
    return load_clip(REAL_CLIP if REAL_CLIP.exists() else None, frames=120)


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> str:
    return test_model_dir(tmp_path_factory)


def _engine(model: str):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_engine(model, EngineConfig(device="cpu", threads=1))


def _is_generated(m, names=FINGER_BONES) -> bool:
    return m.address == BONE and m.params[0] in names


def _finger_track(receiver: Receiver) -> np.ndarray:
    """(frames, 30, 4) finger rotations from every datagram that carries all 30."""
    out = []
    for p in receiver.packets():
        msgs = list(p) if isinstance(p, OscBundle) else [p]
        got = {m.params[0]: m.params[4:8] for m in msgs if _is_generated(m)}
        if len(got) == len(FINGER_BONES):
            out.append([got[b] for b in FINGER_BONES])
    return np.array(out, dtype=np.float64)


def _assert_generated_hands(track: np.ndarray, frames: int) -> None:
    assert len(track) >= frames // 2, f"only {len(track)} of {frames} frames carried fingers"
    assert np.isfinite(track).all()
    assert np.allclose(np.linalg.norm(track, axis=-1), 1.0, atol=1e-3)
    late = track[-frames // 3:]
    # The sender's fingers are at rest (identity); generated ones are bent ...
    angle = 2 * np.degrees(np.arccos(np.clip(np.abs(late[..., 3]), 0, 1)))
    assert angle.max() > 5.0
    # ... and move from frame to frame.
    assert np.abs(np.diff(late, axis=0)).max() > 1e-3


def _stream_through(clip, source, receiver: Receiver, between=None, **config):
    """Stream ``clip`` through a bridge from ``source`` to ``receiver``, then close
    all of them; returns (what was sent, the bridge) once the receiver is quiet."""
    bridge = Bridge(BridgeConfig(listen=("127.0.0.1", 0), send=receiver.address, fps=30.0, **config), source).start()
    sender = Sender(bridge.address, bundled=True)
    try:
        sent = sender.stream(clip, between=between)
        receiver.wait_quiet()
    finally:
        sender.close()
        bridge.close()
        source.close()
        receiver.close()
    return sent, bridge


def test_body_passes_unchanged_and_fingers_are_generated(clip, model):
    source = LocalHands(_engine(model), SessionOptions(commit=10, steps=4))
    receiver = Receiver()

    def bad_input(s: Sender, k: int) -> None:
        if k == 40:
            s.send_raw(b"\x00\x01 this is not OSC")
            s.send_raw(b"#bundle\x00\x00\x00\x00\x00\x00\x00\x00\x01\x00\x00\x00\x40/VMC")  # truncated element
            ints = message(BONE, ("LeftHand", "s"), *[(v, "i") for v in (0, 0, 0, 0, 0, 0, 1)])
            s.send_raw(ints.dgram)  # wrong argument types: dropped as the spec asks

    sent, bridge = _stream_through(clip, source, receiver, between=bad_input)
    frames = len(clip.positions)
    got = receiver.messages()
    body_sent = [m.dgram for m in sent.messages if not _is_generated(m)]
    body_got = [m.dgram for m in got if not _is_generated(m)]
    # Every body message (bones, root, blend shape, OK, Thru, T) arrives byte for byte, in order.
    assert body_got == body_sent
    _assert_generated_hands(_finger_track(receiver), frames)
    s = bridge.stats.summary()
    assert s["malformed_packets"] == 2 and s["bad_messages"] == 1
    assert s["frames"] == frames and s["forwarded"] == s["packets"] - 3
    assert s["generated_frames"] > frames // 2 and s["hand_lag_frames"]["n"] == s["generated_frames"]
    assert s["errors"] == 0 and s["hand_latency_ms"]["n"] > 0


def test_wrists_are_replaced_when_asked(clip, model):
    source = LocalHands(_engine(model), SessionOptions(commit=10, steps=2))
    receiver = Receiver()
    short = type(clip)(clip.bones, clip.positions[:60], clip.rotations[:60], clip.fps)
    sent, _ = _stream_through(short, source, receiver, wrists=True)
    sent_wrist = {tuple(m.params[4:8]) for m in sent.messages if _is_generated(m, WRIST_BONES)}
    got = [m for m in receiver.messages() if _is_generated(m, WRIST_BONES)]
    assert len(got) == 2 * 60
    replaced = [m for m in got if tuple(m.params[4:8]) not in sent_wrist]
    assert len(replaced) > 40
    body = [m.dgram for m in receiver.messages() if not _is_generated(m, FINGER_BONES + WRIST_BONES)]
    assert body == [m.dgram for m in sent.messages if not _is_generated(m, FINGER_BONES + WRIST_BONES)]


def test_cli_assistant_sends_fingers_only(clip, model, tmp_path):
    """`handprior vmc --assistant` as a user runs it; the sender sends every message
    alone (frames end at /VMC/Ext/T) and one malformed packet."""
    port = free_port()
    receiver = Receiver()
    env = dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "handprior_runtime.cli", "vmc", "--listen", f"127.0.0.1:{port}",
           "--send", f"127.0.0.1:{receiver.address[1]}", "--assistant", "--fps", "30", "--commit", "10",
           "--steps", "4", "--model", model, "--device", "cpu", "--threads", "1"]
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        first = proc.stdout.readline()
        assert "listening on 127.0.0.1" in first, first + proc.stdout.read()
        sender = Sender(("127.0.0.1", port), bundled=False)
        sender.stream(clip, between=lambda s, k: s.send_raw(b"garbage") if k == 20 else None)
        sender.close()
        receiver.wait_quiet()
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
        receiver.close()
    assert proc.returncode == 0, out
    assert "1 malformed packets" in out and f"{len(clip.positions)} frames" in out, out
    packets = receiver.packets()
    assert packets and all(isinstance(p, OscBundle) for p in packets)  # one bundle per frame
    assert all(_is_generated(m) for m in receiver.messages())  # fingers only: no body, no T
    _assert_generated_hands(_finger_track(receiver), len(clip.positions))


def test_hands_from_a_running_server(clip, model, tmp_path):
    server = start_server(tmp_path, model)
    receiver = Receiver()
    source = None
    try:
        source = RemoteHands(server.ws, SessionOptions(commit=10, steps=4))
        bridge = Bridge(BridgeConfig(listen=("127.0.0.1", 0), send=receiver.address), source).start()
        sender = Sender(bridge.address, bundled=True)
        try:
            sent = sender.stream(clip)  # the frame rate is measured from the first frames
            receiver.wait_quiet()
        finally:
            sender.close()
            bridge.close()
    finally:
        if source is not None:
            source.close()
        receiver.close()
        server.stop()
    got = receiver.messages()
    assert [m.dgram for m in got if not _is_generated(m)] == [m.dgram for m in sent.messages if not _is_generated(m)]
    _assert_generated_hands(_finger_track(receiver), len(clip.positions))
    assert bridge.stats.summary()["sessions_opened"] == 1


def test_bad_endpoints_are_one_line_errors(model):
    r = subprocess.run([sys.executable, "-m", "handprior_runtime.cli", "vmc", "--listen", "nowhere"],
                       cwd=REPO, capture_output=True, text=True, env=dict(os.environ, PYTHONWARNINGS="ignore"))
    assert r.returncode == 2 and "expected HOST:PORT" in r.stderr and "Traceback" not in r.stderr
    port = free_port()
    r = subprocess.run([sys.executable, "-m", "handprior_runtime.cli", "vmc", "--listen", f"127.0.0.1:{port}",
                        "--send", f"localhost:{port}"], cwd=REPO, capture_output=True, text=True,
                       env=dict(os.environ, PYTHONWARNINGS="ignore"))
    assert r.returncode == 2 and "is the address the bridge listens on" in r.stderr, r.stderr
    r = subprocess.run([sys.executable, "-m", "handprior_runtime.cli", "vmc", "--url", "ws://127.0.0.1:1/v1/stream"],
                       cwd=REPO, capture_output=True, text=True, env=dict(os.environ, PYTHONWARNINGS="ignore"))
    assert r.returncode == 2 and "cannot open a session" in r.stderr and "Traceback" not in r.stderr, r.stderr
