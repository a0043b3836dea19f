"""A VMC sender and receiver built on python-osc, for the bridge tests and the
benchmark: the sender streams a clip as a VMC performer would, the receiver keeps
every message it gets, in arrival order, as python-osc parses it."""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message import OscMessage
from pythonosc.osc_message_builder import OscMessageBuilder

from handprior_runtime.core.retarget import load_motion
from handprior_runtime.core.skeleton import TEMPLATE
from handprior_runtime.integrations.vmc_rig import VmcClip, template_to_vmc

FPS = 30.0


def message(address: str, *args: tuple[object, str]) -> OscMessage:
    b = OscMessageBuilder(address)
    for value, kind in args:
        b.add_arg(value, kind)
    return b.build()


def bone(name: str, pos, quat) -> OscMessage:
    return message("/VMC/Ext/Bone/Pos", (name, "s"), *[(float(v), "f") for v in (*pos, *quat)])


def load_clip(path=None, frames: int = 120) -> VmcClip:
    """A real clip (Bandai-Namco BVH retargeted onto the template, 30 FPS) when
    ``path`` is given, else a smooth generated body, as VMC would stream it."""
    if path is not None:
        motion, _, _ = load_motion(path)
    else:
        from tests.rigs import smooth_template_motion

        motion = smooth_template_motion(frames, seed=1, amplitude=0.3)
        fingers = [j for j, n in enumerate(TEMPLATE.names) if n.startswith(("left_", "right_"))
                   and any(f in n for f in ("thumb", "index", "middle", "ring", "pinky"))]
        motion.rotations[:, fingers] = np.eye(3)  # a body-only capture: fingers at rest
    return template_to_vmc(motion)


def frame_messages(clip: VmcClip, k: int) -> list[OscMessage]:
    return [bone(b, clip.positions[k, i], clip.rotations[k, i]) for i, b in enumerate(clip.bones)]


@dataclass
class Sent:
    """What a sender sent, in order: every message, and the datagrams."""

    messages: list[OscMessage] = field(default_factory=list)
    send_times: list[float] = field(default_factory=list)  # perf_counter per frame


class Sender:
    """Streams a clip to ``target`` at ``fps`` in real time. ``bundled``: one bundle
    per frame (root, bones, a blend shape) then /VMC/Ext/OK, a /VMC/Thru message and
    /VMC/Ext/T unbundled, like VirtualMotionCapture; otherwise every message alone."""

    def __init__(self, target: tuple[str, int], bundled: bool = True, fps: float = FPS) -> None:
        self.target, self.bundled, self.fps = target, bundled, fps
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sent = Sent()

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.target)

    def _send(self, msg: OscMessage) -> None:
        self.sent.messages.append(msg)
        self.sock.sendto(msg.dgram, self.target)

    def stream(self, clip: VmcClip, between=None) -> Sent:
        t0 = time.perf_counter()
        for k in range(len(clip.positions)):
            bones = frame_messages(clip, k)
            root = message("/VMC/Ext/Root/Pos", ("root", "s"), *[(v, "f") for v in (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)])
            blend = message("/VMC/Ext/Blend/Val", ("A", "s"), (float(k % 10) / 10, "f"))
            tail = [message("/VMC/Ext/OK", (1, "i")), message("/VMC/Thru/handprior/frame", (str(k), "s")),
                    message("/VMC/Ext/T", (k / self.fps, "f"))]
            self.sent.send_times.append(time.perf_counter())
            if self.bundled:
                b = OscBundleBuilder(IMMEDIATELY)
                for m in [root, *bones, blend]:
                    b.add_content(m)
                    self.sent.messages.append(m)
                self.sock.sendto(b.build().dgram, self.target)
            else:
                for m in [root, *bones]:
                    self._send(m)
            for m in tail:
                self._send(m)
            if between is not None:
                between(self, k)
            while time.perf_counter() < t0 + (k + 1) / self.fps:
                time.sleep(0.0005)
        return self.sent

    def close(self) -> None:
        self.sock.close()


class Receiver:
    """Keeps every datagram (arrival time, bytes) on a free loopback port."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.address = self.sock.getsockname()
        self.datagrams: list[tuple[float, bytes]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, _ = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            self.datagrams.append((time.perf_counter(), data))

    def wait_quiet(self, seconds: float = 0.5, limit: float = 20.0) -> None:
        """Until nothing has arrived for ``seconds``."""
        deadline = time.monotonic() + limit
        n = -1
        while time.monotonic() < deadline and n != len(self.datagrams):
            n = len(self.datagrams)
            time.sleep(seconds)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()

    def packets(self) -> list[OscBundle | OscMessage]:
        return [OscBundle(d) if OscBundle.dgram_is_bundle(d) else OscMessage(d) for _, d in self.datagrams]

    def messages(self) -> list[OscMessage]:
        out: list[OscMessage] = []

        def walk(p):
            if isinstance(p, OscBundle):
                for c in p:
                    walk(c)
            else:
                out.append(p)

        for p in self.packets():
            walk(p)
        return out
