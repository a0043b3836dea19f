"""A small asyncio client for handprior's ``/v1/stream`` websocket.

    async with Client.connect("ws://127.0.0.1:8000/v1/stream") as client:
        session = await client.open(rig={"hierarchy": bvh_header}, fps=30, commit=15)
        await session.send_channels(values)            # (T, C) BVH channel values
        async for hands in session.hands():            # HandFrames(first_frame, rotations (T, H, 4))
            ...

Controls (attribute levels, a text prompt, their guidance scale) go with the
``open`` or any time later; they apply from the session's next window::

    session = await client.open(rig=..., controls={"attributes": {"fist": 0.8}})
    ack = await session.set_controls(text="waving with an open hand")   # {"window": 3, "first_frame": 45, ...}

Messages are msgpack with float32 binary arrays (``encoding="json"`` for
debugging). Sends never wait for replies, only for room: a session keeps at most
``max_pending`` frames in flight (the server's limit from the ``opened`` reply),
so it is never refused with ``backpressure``. docs/protocol.md is the reference.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import os
from dataclasses import dataclass
from typing import Any, AsyncIterator

import msgpack
import numpy as np
import websockets

from handprior_runtime.engine.options import DEFAULTS

__all__ = ["Client", "Session", "HandFrames", "HandpriorError"]


class HandpriorError(Exception):
    """An ``error`` reply: ``code`` (e.g. 'bad_rig', 'backpressure') and ``message``."""

    def __init__(self, payload: dict) -> None:
        self.payload = payload
        self.code = str(payload.get("code", "unknown"))
        self.message = str(payload.get("message", ""))
        super().__init__(f"{self.code}: {self.message}")


@dataclass
class HandFrames:
    first_frame: int
    rotations: np.ndarray  # (T, H, 4) float32 wxyz, H = len(session.hand_joints)


def _f32(a: Any) -> bytes:
    return np.ascontiguousarray(a, dtype="<f4").tobytes()


class Session:
    """One character. Created by :meth:`Client.open`."""

    def __init__(self, client: "Client", opened: dict) -> None:
        self.client = client
        self.id: str = opened["session"]
        self.joints: list[str] = opened["joints"]
        self.channels: list[tuple[str, list[str]]] = [tuple(c) for c in opened["channels"]]
        self.num_channels: int = opened["num_channels"]
        self.hand_joints: list[dict] = opened["hand_joints"]
        self.options: dict = opened["options"]
        self.max_pending: int = opened["max_pending"]
        self.controls: dict | None = opened.get("controls")  # the session's controls (None: none)
        self.opened = opened
        self.sent = 0  # frames sent
        self.received = 0  # hand frames received
        self.closed: dict | None = None  # the 'closed' message once it came
        self.errors: list[HandpriorError] = []
        self._events: asyncio.Queue = asyncio.Queue()
        self._room = asyncio.Event()
        self._room.set()
        self._control_acks: list[asyncio.Future] = []  # set_controls calls waiting for their reply, in order

    @property
    def in_flight(self) -> int:
        return self.sent - self.received

    # --- sending -------------------------------------------------------------------------

    async def _wait_room(self, count: int) -> None:
        if count > self.max_pending:
            raise ValueError(f"{count} frames in one message exceed the session's max_pending={self.max_pending}")
        while self.in_flight + count > self.max_pending:
            if self.closed is not None:
                raise HandpriorError({"code": "closed", "message": f"session {self.id} is closed"})
            self._room.clear()
            await self._room.wait()

    async def send_frames(self, root: Any, rotations: Any, first_frame: int | None = None) -> None:
        """Body frames as root translation (T, 3) + local quaternions (T, J, 4) wxyz in ``self.joints`` order."""
        root = np.asarray(root, dtype=np.float64).reshape(-1, 3)
        rotations = np.asarray(rotations, dtype=np.float64)
        T = root.shape[0]
        await self._wait_room(T)
        msg = {"type": "frames", "session": self.id, "first_frame": self.sent if first_frame is None else first_frame}
        if self.client.binary:
            msg.update(root=_f32(root), rotations=_f32(rotations))
        else:
            msg.update(root=root.tolist(), rotations=rotations.tolist())
        self.sent += T
        await self.client._send(msg)

    async def send_channels(self, values: Any, first_frame: int | None = None) -> None:
        """Body frames as the rig's BVH channel values (T, C), in ``self.channels`` order."""
        values = np.asarray(values, dtype=np.float64)
        if values.ndim == 1:
            values = values[None]
        T = values.shape[0]
        await self._wait_room(T)
        msg = {"type": "frames", "session": self.id, "first_frame": self.sent if first_frame is None else first_frame}
        if self.client.binary and values.shape[1] == self.num_channels:
            msg["channels"] = _f32(values)
        else:
            msg["channels"] = values.tolist()
        self.sent += T
        await self.client._send(msg)

    async def set_controls(self, attributes: dict[str, float] | None = None, text: str | None = None,
                           guidance: float | None = None, wait: bool = True, timeout: float = 60.0) -> dict | None:
        """New controls from the session's next window on: attribute levels in [0, 1] (e.g.
        ``{"fist": 0.8, "spread_left": 0.2}``), a text prompt, or both, with their control guidance
        scale (None: the server's default); nothing given switches control off. With ``wait``,
        returns the server's ``controls_set`` reply (``window``, ``first_frame``, ``controls``)
        or raises :class:`HandpriorError` (``bad_control``, ``control_unavailable``; the session
        goes on with its controls unchanged)."""
        msg = {"type": "set_controls", "session": self.id, "attributes": attributes, "text": text,
               "guidance": guidance}
        fut = asyncio.get_running_loop().create_future()
        self._control_acks.append(fut)
        await self.client._send(msg)
        if not wait:
            return None
        reply = await asyncio.wait_for(fut, timeout)
        self.controls = reply.get("controls")
        return reply

    async def flush(self) -> None:
        """Ask for every pending frame now; a ``flushed`` event follows the last of them."""
        await self.client._send({"type": "flush", "session": self.id})

    async def close(self, flush: bool = True, wait: bool = True) -> dict | None:
        """Close (after delivering pending frames unless ``flush=False``); with ``wait``,
        return the ``closed`` message (hand frames before it stay readable)."""
        if self.closed is None:
            await self.client._send({"type": "close", "session": self.id, "flush": flush})
        if not wait:
            return None
        while self.closed is None:
            await self._closed_event()
        return self.closed

    async def _closed_event(self) -> None:
        self._room.clear()
        await self._room.wait()

    # --- receiving --------------------------------------------------------------------------

    async def events(self) -> AsyncIterator[dict]:
        """Every message for this session (hands, flushed, closed, error), in order; ends after 'closed'."""
        while True:
            msg = await self._events.get()
            if msg is None:
                return
            yield msg
            if msg.get("type") == "closed":
                return

    async def hands(self, raise_errors: bool = True) -> AsyncIterator[HandFrames]:
        """Hand frames in order until the session is closed. Error events raise
        :class:`HandpriorError` unless ``raise_errors`` is False. Two kinds never raise
        here, as the stream goes on after them: a refused ``set_controls`` (it is
        :meth:`set_controls`' to report) and a notice (``"notice": true``, e.g.
        ``non_finite_output``: some frames were held); both are kept in :attr:`errors`."""
        async for msg in self.events():
            kind = msg.get("type")
            if kind == "hands":
                yield HandFrames(int(msg["first_frame"]), msg["_array"])
            elif kind == "error" and raise_errors and msg.get("request") != "set_controls" and not msg.get("notice"):
                raise HandpriorError(msg)

    def _deliver(self, msg: dict) -> None:
        kind = msg.get("type")
        if kind == "hands":
            H = len(self.hand_joints)
            count = int(msg["count"])
            rot = msg["rotations"]
            if isinstance(rot, (bytes, bytearray)):
                arr = np.frombuffer(rot, dtype="<f4").reshape(count, H, 4)
            else:
                arr = np.asarray(rot, dtype=np.float32).reshape(count, H, 4)
            msg["_array"] = arr
            self.received += count
        elif kind == "closed":
            self.closed = msg
            for fut in self._control_acks:
                if not fut.done():
                    fut.set_exception(HandpriorError({"code": "closed", "message": f"session {self.id} closed"}))
            self._control_acks.clear()
        elif kind == "controls_set" or (kind == "error" and msg.get("request") == "set_controls"):
            if self._control_acks:
                fut = self._control_acks.pop(0)
                if not fut.done():
                    fut.set_result(msg) if kind == "controls_set" else fut.set_exception(HandpriorError(msg))
            if kind == "error":
                self.errors.append(HandpriorError(msg))
        elif kind == "error":
            self.errors.append(HandpriorError(msg))
        self._events.put_nowait(msg)
        self._room.set()


class Client:
    """One websocket connection carrying any number of sessions."""

    def __init__(self, ws: Any, encoding: str = "msgpack") -> None:
        if encoding not in ("msgpack", "json"):
            raise ValueError("encoding must be 'msgpack' or 'json'")
        self.ws = ws
        self.binary = encoding == "msgpack"
        self.sessions: dict[str, Session] = {}
        self.errors: asyncio.Queue = asyncio.Queue()  # errors naming no open session
        self._pending_opens: dict[str, asyncio.Future] = {}
        self._pongs: dict[Any, asyncio.Future] = {}
        self._ids = itertools.count(1)
        self._prefix = os.urandom(3).hex()
        self._reader = asyncio.create_task(self._read_loop())
        self._lock = asyncio.Lock()

    @classmethod
    def connect(cls, url: str, api_key: str | None = None, encoding: str = "msgpack", **kwargs: Any) -> "_Connect":
        """``async with Client.connect(url) as client`` (or ``client = await Client.connect(url)``)."""
        return _Connect(cls, url, api_key, encoding, kwargs)

    async def _send(self, msg: dict) -> None:
        payload = msgpack.packb(msg, use_bin_type=True) if self.binary else json.dumps(msg)
        await self.ws.send(payload)

    async def open(self, rig: dict, *, fps: float = DEFAULTS.fps, commit: int = DEFAULTS.commit,
                   steps: int = DEFAULTS.steps, guidance: float = DEFAULTS.guidance,
                   history_weight: float = DEFAULTS.history_weight, eta: float = DEFAULTS.eta,
                   seed: int = DEFAULTS.seed, sampler: str = DEFAULTS.sampler, blend: int = DEFAULTS.blend,
                   session: str | None = None, max_pending: int | None = None, controls: dict | None = None,
                   timeout: float = 60.0) -> Session:
        """Open a session; raises :class:`HandpriorError` if the server refuses it (also for
        bad ``controls``: ``{"attributes": {...}, "text": "...", "guidance": 2.0}``, see
        :meth:`Session.set_controls`). The options' defaults and ranges are
        ``handprior_runtime.engine.options.SessionOptions``'."""
        sid = session or f"c{self._prefix}-{next(self._ids)}"
        msg = {"type": "open", "session": sid, "rig": rig, "fps": float(fps), "commit": commit, "steps": steps,
               "guidance": float(guidance), "history_weight": float(history_weight), "eta": float(eta),
               "seed": seed, "sampler": sampler, "blend": blend,
               "arrays": "f32" if self.binary else "nested"}
        if max_pending is not None:
            msg["max_pending"] = max_pending
        if controls is not None:
            msg["controls"] = controls
        fut = asyncio.get_running_loop().create_future()
        self._pending_opens[sid] = fut
        try:
            await self._send(msg)
            return await asyncio.wait_for(fut, timeout)
        finally:
            self._pending_opens.pop(sid, None)

    async def ping(self, timeout: float = 10.0) -> float:
        """Round-trip time in seconds."""
        loop = asyncio.get_running_loop()
        pid = next(self._ids)
        fut = loop.create_future()
        self._pongs[pid] = fut
        t0 = loop.time()
        await self._send({"type": "ping", "id": pid})
        try:
            await asyncio.wait_for(fut, timeout)
        finally:
            self._pongs.pop(pid, None)
        return loop.time() - t0

    async def send_raw(self, payload: bytes | str) -> None:
        """Send a payload as is (for tests of the server's error handling)."""
        await self.ws.send(payload)

    async def close(self) -> None:
        await self.ws.close()
        self._reader.cancel()
        try:
            await self._reader
        except (asyncio.CancelledError, Exception):
            pass

    async def _read_loop(self) -> None:
        try:
            async for payload in self.ws:
                msg = msgpack.unpackb(payload, raw=False) if isinstance(payload, bytes) else json.loads(payload)
                self._route(msg)
        except websockets.ConnectionClosed:
            pass
        finally:
            closed = {"type": "closed", "reason": "disconnected"}
            for fut in self._pending_opens.values():
                if not fut.done():
                    fut.set_exception(HandpriorError({"code": "disconnected", "message": "connection closed"}))
            for s in self.sessions.values():
                if s.closed is None:
                    s.closed = dict(closed, session=s.id)
                    s._events.put_nowait(None)
                    s._room.set()

    def _route(self, msg: dict) -> None:
        kind = msg.get("type")
        sid = msg.get("session")
        if kind == "opened" and sid in self._pending_opens:
            s = Session(self, msg)
            self.sessions[sid] = s
            fut = self._pending_opens[sid]
            if not fut.done():
                fut.set_result(s)
            return
        if kind == "error" and msg.get("request") == "open" and sid in self._pending_opens and sid not in self.sessions:
            fut = self._pending_opens[sid]
            if not fut.done():
                fut.set_exception(HandpriorError(msg))
            return
        if kind == "pong":
            fut = self._pongs.get(msg.get("id"))
            if fut is not None and not fut.done():
                fut.set_result(msg)
            return
        s = self.sessions.get(sid) if sid is not None else None
        if s is not None:
            s._deliver(msg)
        else:
            self.errors.put_nowait(msg)


class _Connect:
    def __init__(self, cls, url, api_key, encoding, kwargs) -> None:
        self.cls, self.url, self.api_key, self.encoding, self.kwargs = cls, url, api_key, encoding, kwargs
        self.client: Client | None = None

    async def _make(self) -> Client:
        kwargs = dict(self.kwargs)
        kwargs.setdefault("max_size", 64 * 1024 * 1024)
        if self.api_key:
            kwargs["additional_headers"] = {**dict(kwargs.get("additional_headers") or {}),
                                            "Authorization": f"Bearer {self.api_key}"}
        ws = await websockets.connect(self.url, **kwargs)
        return self.cls(ws, self.encoding)

    def __await__(self):
        return self._make().__await__()

    async def __aenter__(self) -> Client:
        self.client = await self._make()
        return self.client

    async def __aexit__(self, *exc) -> None:
        if self.client is not None:
            await self.client.close()
