"""The VMC bridge: an OSC-over-UDP proxy that fills in the hands.

Every datagram from a sender (XR Animator, SlimeVR, VSeeFace, ...) is forwarded
to the receiver the moment it arrives, unchanged, except the rotations of the 30
finger bones (and, with ``wrists``, of ``LeftHand``/``RightHand``), which are
replaced with the latest generated ones. Body frames also go, off the receive
thread, to a hand generator (:mod:`vmc_hands`); its hands arrive some frames
later and ride along with the next body frame, so the body is never held back
and the hands' age is measured (:class:`BridgeStats`).

Frames (VMC leaves the period open): a bundle carrying body bone messages is one
frame; bone messages outside bundles make a frame that ``/VMC/Ext/T`` closes
(then the generated bones follow as one bundle, before the ``/VMC/Ext/T``). The
latest value of every bone is kept, so a frame may carry only the bones that moved.

Bad input never stops the bridge: a datagram that is not OSC is dropped and
counted (``malformed_packets``); a bone or root message with too few arguments,
arguments of the wrong type, or non-finite values is dropped and counted
(``bad_messages``), as the specification asks receivers to ignore them; unknown
addresses are forwarded untouched. Each sender address is its own stream (and
session), forgotten after ``idle_timeout_s`` of silence.
"""

from __future__ import annotations

import functools
import logging
import math
import queue
import socket
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_message import OscMessage
from pythonosc.parsing import osc_types

from handprior_runtime.integrations.vmc_hands import HandSource, HandStream
from handprior_runtime.integrations.vmc_rig import (
    FINGER_BONES,
    HUMAN_BONE_NAMES,
    WRIST_BONES,
    VmcRig,
    build_vmc_rig,
    rig_pose,
    rig_to_unity_quat,
)

log = logging.getLogger("handprior.vmc")

BONE = "/VMC/Ext/Bone/Pos"  # s name, f px py pz, f qx qy qz qw
ROOT = "/VMC/Ext/Root/Pos"  # s name, f px py pz, f qx qy qz qw [, f scale xyz, f offset xyz]
TIME = "/VMC/Ext/T"  # f time: the sender's clock, ends a frame of unbundled messages

# Senders run at one of these rates; a measured rate within 8 % snaps to it.
STANDARD_RATES = (24.0, 25.0, 30.0, 48.0, 50.0, 60.0, 72.0, 90.0, 120.0, 144.0, 240.0)
MAX_DATAGRAM = 65535
_HUMANOID = frozenset(HUMAN_BONE_NAMES)


@dataclass(frozen=True)
class BridgeConfig:
    listen: tuple[str, int]  # where senders send (VMC performers usually send to 39539 or 39540)
    send: tuple[str, int]  # the receiver (marionette) or the next hop
    assistant: bool = False  # send only the generated bones, for receivers that layer sources
    wrists: bool = False  # replace the wrists' rotations too
    fps: float | None = None  # the senders' frame rate; None: measured from each sender's first frames
    fps_frames: int = 8  # frames timed to measure a rate
    idle_timeout_s: float = 5.0  # a sender silent this long is forgotten and its session closed

    def validate(self) -> None:
        if _same_endpoint(self.listen, self.send):
            raise ValueError(f"--send {self.send[0]}:{self.send[1]} is the address the bridge listens on")
        if self.fps is not None and not 1.0 <= self.fps <= 240.0:
            raise ValueError(f"fps must be in [1, 240], got {self.fps}")

    def replaced(self) -> frozenset[str]:
        return frozenset(FINGER_BONES + (WRIST_BONES if self.wrists else ()))


def estimate_fps(times: list[float]) -> float:
    """A sender's frame rate from its frames' arrival times: the median interval,
    snapped to a standard rate when close, clamped to what sessions accept."""
    if len(times) < 2:
        return 30.0
    dt = float(np.median(np.diff(times)))
    fps = 1.0 / dt if dt > 1e-6 else 240.0
    near = min(STANDARD_RATES, key=lambda r: abs(r - fps))
    if abs(near - fps) <= 0.08 * near:
        fps = near
    return float(min(240.0, max(1.0, fps)))


def parse_packet(data: bytes) -> OscBundle | OscMessage:
    """One datagram as python-osc reads it; ValueError if it is not OSC."""
    try:
        if OscBundle.dgram_is_bundle(data):
            return OscBundle(data)
        return OscMessage(data)
    except Exception as exc:  # python-osc raises several ParseError kinds, struct and index errors
        raise ValueError(f"not an OSC packet: {exc}") from None


def transform_value(msg: OscMessage) -> tuple[str, tuple[float, ...]] | None:
    """(name, (px, py, pz, qx, qy, qz, qw)) of a bone or root message, None if its
    arguments are not a string and seven finite floats (extra arguments are allowed)."""
    p = msg.params
    if len(p) < 8 or not isinstance(p[0], str):
        return None
    vals = p[1:8]
    if not all(type(v) is float and math.isfinite(v) for v in vals):
        return None
    if vals[3] == vals[4] == vals[5] == vals[6] == 0.0:
        return None  # a zero quaternion is no rotation
    return p[0], tuple(vals)


def _messages(bundle: OscBundle):
    for c in bundle:
        if isinstance(c, OscBundle):
            yield from _messages(c)
        else:
            yield c


@functools.lru_cache(maxsize=256)
def _bone_prefix(name: str) -> bytes:
    return osc_types.write_string(BONE) + osc_types.write_string(",sfffffff") + osc_types.write_string(name)


def bone_dgram(name: str, pos, quat_xyzw) -> bytes:
    """``/VMC/Ext/Bone/Pos name px py pz qx qy qz qw`` encoded with python-osc's
    writers (the same bytes as its OscMessageBuilder, without re-parsing them)."""
    return _bone_prefix(name) + b"".join(osc_types.write_float(float(v)) for v in (*pos, *quat_xyzw))


def bundle_dgram(timetag: bytes, parts: list[bytes]) -> bytes:
    """An OSC bundle of already-encoded elements; ``timetag`` is the 8 bytes of an
    incoming bundle's time tag (kept exactly) or :data:`IMMEDIATELY_TAG`."""
    return _BUNDLE + timetag + b"".join(osc_types.write_int(len(p)) + p for p in parts)


_BUNDLE = b"#bundle\x00"
IMMEDIATELY_TAG = osc_types.write_date(osc_types.IMMEDIATELY)


def _pct(samples: list[float], q: float) -> float | None:
    return float(np.percentile(samples, q)) if samples else None


@dataclass
class BridgeStats:
    """Counters and lag samples. ``forward_ms``: datagram in -> out (the body's
    delay through the bridge); ``hand_latency_ms``: body frame in -> its hands
    generated; ``hand_lag_frames``: how many frames older than the body the hands
    sent with it were."""

    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys((
        "packets", "frames", "forwarded", "generated_frames", "malformed_packets", "bad_messages",
        "frames_without_hands", "dropped_frames", "rejected_frames", "send_errors", "errors", "senders",
        "sessions_opened"), 0))
    forward_ms: list[float] = field(default_factory=list)
    hand_latency_ms: list[float] = field(default_factory=list)
    hand_lag_frames: list[int] = field(default_factory=list)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def add(self, key: str, n: int = 1) -> None:
        with self._lock:
            self.counts[key] += n

    def summary(self) -> dict:
        with self._lock:
            out = dict(self.counts)
            for name in ("forward_ms", "hand_latency_ms", "hand_lag_frames"):
                s = getattr(self, name)
                out[name] = {"p50": _pct(s, 50), "p99": _pct(s, 99), "n": len(s)}
        return out

    def line(self) -> str:
        s = self.summary()

        def f(d, unit=""):
            return "-" if d["p50"] is None else f"p50 {d['p50']:.2f}{unit} p99 {d['p99']:.2f}{unit}"

        return (f"{s['packets']} packets, {s['frames']} frames ({s['generated_frames']} with generated hands), "
                f"{s['malformed_packets']} malformed packets and {s['bad_messages']} bad messages dropped, "
                f"{s['dropped_frames']} frames not sent to the generator; forwarding {f(s['forward_ms'], ' ms')}; "
                f"hands {f(s['hand_latency_ms'], ' ms')} after their body frame, "
                f"{f(s['hand_lag_frames'])} frames behind the body sent with them")


class _Link:
    """One hand session of a sender: which bridge frame each pushed frame was."""

    def __init__(self, stream: HandStream, rig: VmcRig) -> None:
        self.stream, self.rig = stream, rig
        self.frames: dict[int, tuple[int, float]] = {}  # engine frame -> (bridge frame, arrival time)
        self.pushed = 0


class _Sender:
    """Everything the bridge keeps about one sender address."""

    def __init__(self, addr, now: float) -> None:
        self.addr = addr
        self.bones: dict[str, tuple[float, ...]] = {}  # latest value of every bone (Unity)
        self.root: tuple[float, ...] | None = None
        self.frames = 0  # body frames seen
        self.open_frame = False  # unbundled body messages since the last /VMC/Ext/T
        self.last_seen = now
        # Written by the generator's thread, read by the receive thread.
        self.lock = threading.Lock()
        self.hands: dict[str, tuple[float, ...]] | None = None  # bone -> generated rotation (x, y, z, w)
        self.hand_frame = -1  # the bridge frame the latest hands belong to
        self.rest: dict[str, np.ndarray] = {}  # positions for generated bones the sender never sends
        # Used by the pusher thread only.
        self.link: _Link | None = None
        self.fps: float | None = None
        self.times: list[float] = []
        self.backlog: list[tuple] = []
        self.failed_rig: dict | None = None


class Bridge:
    """``Bridge(config, source)``; :meth:`serve_forever` (or :meth:`start`), then :meth:`close`."""

    def __init__(self, config: BridgeConfig, source: HandSource) -> None:
        config.validate()
        self.config = config
        self.source = source
        self.stats = BridgeStats()
        self.replaced = config.replaced()
        family = socket.AF_INET6 if ":" in config.listen[0] else socket.AF_INET
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            self.sock.bind(config.listen)
        except OSError as exc:
            self.sock.close()
            raise OSError(f"cannot listen on {config.listen[0]}:{config.listen[1]}: {exc.strerror or exc}") from None
        self.sock.settimeout(0.1)
        # Room for bursts while the generator holds the GIL (the kernel caps it at rmem_max).
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.address = self.sock.getsockname()[:2]
        self.out = socket.socket(socket.AF_INET6 if ":" in config.send[0] else socket.AF_INET, socket.SOCK_DGRAM)
        self.senders: dict[object, _Sender] = {}
        self._work: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._pusher = threading.Thread(target=self._push_loop, name="handprior-vmc-push", daemon=True)
        self._pusher.start()
        self._thread: threading.Thread | None = None
        self._last_sweep = time.monotonic()

    # --- running ------------------------------------------------------------------------

    def serve_forever(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except socket.timeout:
                self._sweep()
                continue
            except OSError:
                if self._stop.is_set():
                    break
                self.stats.add("errors")
                continue
            t = time.perf_counter()
            try:
                self.handle(data, addr, t)
            except Exception:  # never let one datagram stop the bridge
                self.stats.add("errors")
                log.exception("handling a datagram from %s", addr)
            if time.monotonic() - self._last_sweep > 1.0:
                self._sweep()

    def start(self) -> "Bridge":
        self._thread = threading.Thread(target=self.serve_forever, name="handprior-vmc", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        for s in list(self.senders.values()):
            self._work.put(("close", s))
        self._work.put(None)
        self._pusher.join(10.0)
        self.sock.close()
        self.out.close()

    # --- the receive path -----------------------------------------------------------------

    def handle(self, data: bytes, addr, t: float) -> None:
        self.stats.add("packets")
        try:
            packet = parse_packet(data)
        except ValueError:
            self.stats.add("malformed_packets")
            return
        s = self.senders.get(addr)
        if s is None:
            s = self.senders[addr] = _Sender(addr, t)
            self.stats.add("senders")
        s.last_seen = time.monotonic()
        if isinstance(packet, OscBundle):
            self._bundle(s, packet, data, t)
        else:
            self._message(s, packet, data, t)

    def _absorb(self, s: _Sender, msg: OscMessage) -> str | None:
        """Keep a bone or root value. Returns 'body', 'replaced' (a bone the bridge
        generates), 'root', 'bad', or None for any other address."""
        if msg.address not in (BONE, ROOT):
            return None
        v = transform_value(msg)
        if v is None:
            self.stats.add("bad_messages")
            return "bad"
        if msg.address == ROOT:
            s.root = v[1]
            return "root"
        s.bones[v[0]] = v[1]
        return "replaced" if v[0] in self.replaced else "body"

    def _bundle(self, s: _Sender, bundle: OscBundle, data: bytes, t: float) -> None:
        kinds = {id(m): self._absorb(s, m) for m in _messages(bundle)}
        body = "body" in kinds.values()
        with s.lock:
            hands, hand_frame, rest = s.hands, s.hand_frame, s.rest
        frame = s.frames
        if self.config.assistant:
            if body and hands is not None:
                self._send(self._generated_bundle(s, hands, rest), t)
        elif "bad" not in kinds.values() and (hands is None or not (body or "replaced" in kinds.values())):
            self._send(data, t)  # nothing to replace or drop: the datagram as it came
        else:
            written: set[str] = set()
            parts = self._rebuild(bundle, kinds, hands, written)
            if body and hands is not None:
                parts += [bone_dgram(name, self._position(s, name, rest), hands[name])
                          for name in self._order(hands) if name not in written]
            self._send(bundle_dgram(data[8:16], parts), t)
        if body:
            self._frame_done(s, frame, hands, hand_frame, t)

    def _rebuild(self, bundle: OscBundle, kinds: dict, hands, written: set) -> list[bytes]:
        """The bundle's elements, encoded: messages as they came, except bad ones
        (dropped) and generated bones (their own position, the generated rotation)."""
        out = []
        for c in bundle:
            if isinstance(c, OscBundle):
                out.append(bundle_dgram(c.dgram[8:16], self._rebuild(c, kinds, hands, written)))
                continue
            kind = kinds.get(id(c))
            if kind == "bad":
                continue
            if kind == "replaced" and hands is not None and c.params[0] in hands:
                name = c.params[0]
                out.append(bone_dgram(name, c.params[1:4], hands[name]))
                written.add(name)
            else:
                out.append(c.dgram)
        return out

    def _message(self, s: _Sender, msg: OscMessage, data: bytes, t: float) -> None:
        kind = self._absorb(s, msg)
        if kind == "bad":
            return
        forward = not self.config.assistant
        if kind == "body":
            s.open_frame = True
        elif kind == "replaced":
            with s.lock:
                have = s.hands is not None and msg.params[0] in s.hands
            forward = forward and not have  # the generated one goes out with the frame
        elif msg.address == TIME and s.open_frame:
            s.open_frame = False
            with s.lock:
                hands, hand_frame, rest = s.hands, s.hand_frame, s.rest
            if hands is not None:
                self._send(self._generated_bundle(s, hands, rest), t, count=False)
            self._frame_done(s, s.frames, hands, hand_frame, t)
        if forward:
            self._send(data, t)

    def _order(self, hands: dict) -> list[str]:
        return [b for b in FINGER_BONES + WRIST_BONES if b in hands]

    def _position(self, s: _Sender, name: str, rest: dict) -> tuple:
        v = s.bones.get(name)
        return v[:3] if v is not None else tuple(rest.get(name, (0.0, 0.0, 0.0)))

    def _generated_bundle(self, s: _Sender, hands: dict, rest: dict) -> bytes:
        return bundle_dgram(IMMEDIATELY_TAG, [bone_dgram(n, self._position(s, n, rest), hands[n]) for n in self._order(hands)])

    def _send(self, dgram: bytes, t: float, count: bool = True) -> None:
        try:
            self.out.sendto(dgram, self.config.send)
        except OSError:  # e.g. the receiver's port is closed (ICMP refused): keep going
            self.stats.add("send_errors")
            return
        if count:
            self.stats.add("forwarded")
            with self.stats._lock:
                self.stats.forward_ms.append((time.perf_counter() - t) * 1e3)

    def _frame_done(self, s: _Sender, frame: int, hands, hand_frame: int, t: float) -> None:
        s.frames += 1
        self.stats.add("frames")
        if hands is None:
            self.stats.add("frames_without_hands")
        else:
            self.stats.add("generated_frames")
            with self.stats._lock:
                self.stats.hand_lag_frames.append(frame - hand_frame)
        self._work.put(("frame", s, dict(s.bones), s.root, frame, t))

    def _sweep(self) -> None:
        self._last_sweep = now = time.monotonic()
        for addr, s in list(self.senders.items()):
            if now - s.last_seen > self.config.idle_timeout_s:
                del self.senders[addr]
                self._work.put(("close", s))

    # --- the generator path (its own thread) -------------------------------------------------

    def _push_loop(self) -> None:
        while True:
            item = self._work.get()
            if item is None:
                return
            try:
                if item[0] == "close":
                    self._close_link(item[1])
                else:
                    self._push(*item[1:])
            except Exception:
                self.stats.add("errors")
                log.exception("sending a frame to the hand generator")

    def _push(self, s: _Sender, bones: dict, root, frame: int, t: float) -> None:
        if s.fps is None:
            if self.config.fps is not None:
                s.fps = float(self.config.fps)
            else:
                s.times.append(t)
                s.backlog.append((bones, root, frame, t))
                if len(s.times) < self.config.fps_frames:
                    return
                s.fps = estimate_fps(s.times)
                log.info("sender %s streams at %.3g FPS", s.addr, s.fps)
                backlog, s.backlog = s.backlog, []
                for b in backlog:
                    self._push_one(s, *b)
                return
        self._push_one(s, bones, root, frame, t)

    def _push_one(self, s: _Sender, bones: dict, root, frame: int, t: float) -> None:
        from handprior_runtime.engine.session import SessionError

        # Only humanoid bones make the rig; other names are forwarded, never modelled.
        positions = {b: np.asarray(v[:3]) for b, v in bones.items() if b in _HUMANOID}
        link = s.link
        if link is None or not link.rig.matches(positions):
            link = self._open(s, positions)
            if link is None:
                self.stats.add("dropped_frames")
                return
        hips, q = rig_pose(link.rig, bones, root)
        try:
            ok = link.stream.push(hips, q)
        except SessionError as exc:
            self.stats.add("rejected_frames")
            log.warning("frame %d of %s refused: %s", frame, s.addr, exc)
            return
        if not ok:
            self.stats.add("dropped_frames")
            return
        link.frames[link.pushed] = (frame, t)
        link.pushed += 1

    def _open(self, s: _Sender, positions: dict) -> _Link | None:
        from handprior_runtime.engine.session import SessionError

        if s.failed_rig is not None and s.failed_rig.keys() == positions.keys():
            return None  # the same avatar that failed before: do not retry every frame
        self._close_link(s)
        try:
            rig = build_vmc_rig(positions)
            link_box: list[_Link] = []
            stream = self.source.open(rig, s.fps or 30.0, lambda first, r: self._on_hands(s, link_box, first, r))
        except (SessionError, ValueError, OSError, TimeoutError) as exc:
            s.failed_rig = positions
            log.warning("no hands for %s: %s", s.addr, exc)
            return None
        s.failed_rig = None
        link = _Link(stream, rig)
        link_box.append(link)
        rest = {b: tuple(rig.offsets[i]) for i, b in enumerate(rig.bones)}
        with s.lock:
            s.rest = rest
        s.link = link
        self.stats.add("sessions_opened")
        return link

    def _close_link(self, s: _Sender) -> None:
        link, s.link = s.link, None
        if link is not None:
            try:
                link.stream.close()
            except Exception as exc:
                log.debug("closing a hand session: %s", exc)

    def _on_hands(self, s: _Sender, link_box: list, first: int, rotations: np.ndarray) -> None:
        """The generator's thread: the newest frame's rotations become the sender's hands."""
        if not link_box or not len(rotations):
            return
        link = link_box[0]
        now = time.perf_counter()
        last = first + len(rotations) - 1
        lat = []
        frame = -1
        for k in range(first, last + 1):
            entry = link.frames.pop(k, None)
            if entry is not None:
                frame = entry[0]
                lat.append((now - entry[1]) * 1e3)
        with self.stats._lock:
            self.stats.hand_latency_ms.extend(lat)
        bones = link.stream.hand_bones
        q = rig_to_unity_quat(np.asarray(rotations[-1], dtype=np.float64))
        hands = {b: tuple(float(v) for v in q[i]) for i, b in enumerate(bones) if b in self.replaced}
        with s.lock:
            s.hands = hands
            s.hand_frame = frame


def _same_endpoint(a: tuple[str, int], b: tuple[str, int]) -> bool:
    if a[1] != b[1] or a[1] == 0:
        return False
    local = {"127.0.0.1", "localhost", "0.0.0.0", "::1", "::"}
    return a[0] == b[0] or (a[0] in local and b[0] in local)
