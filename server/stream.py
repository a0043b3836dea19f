"""The ``/v1/stream`` websocket: one connection, any number of character sessions.

Per connection there are three tasks on the event loop:

* the receive loop decodes each message, validates it completely and acts on it
  in arrival order; accepted body frames, flushes and opens go to the engine
  through one worker thread shared by all connections (the numpy work of
  retargeting never blocks the loop). Frames that pile up for a session while
  the worker is busy are handed over as one engine call: under load this keeps
  the per-call overhead from limiting throughput (a window may then see a few
  more known future frames than frame-by-frame pushes would give it);
* the sender writes every outgoing message, in the order it was queued, so a
  session's replies and hand frames can never overtake each other;
* the reaper closes sessions idle for longer than ``idle_timeout_s``.

Opening a session (parsing the rig, preparing the retargeter) runs on a pool of
its own, so a large rig delays only its own client, never another session's
frames; messages over 64 KiB are decoded and validated off the event loop.
A session's controls (``open``'s ``controls``, ``set_controls``) are resolved on
that pool too (a new text prompt is embedded there), then applied by the worker
in order with the session's frames and acknowledged with ``controls_set``.

The engine calls ``on_frames`` from its own thread; the callback only hops onto
the loop (``call_soon_threadsafe``), where the frames are checked for order and
queued for sending.

Backpressure counts frames *in flight*: accepted from the client but not yet
written back to its socket (in the engine, or queued because the client reads
slowly). Past ``max_pending`` a frames message is refused whole with a
``backpressure`` error; nothing accepted before is lost.

Every reply counts against ``max_outgoing_bytes`` until it is written: hands,
pongs, errors, ``hello``. A client that stops reading while its replies pile up
past it is dropped: what was queued for it is freed, its sessions close, and the
socket is closed with code 1008 (aborted if the close cannot be written).

No non-finite number is sent: the session replaces a non-finite window by held
hands (``HandFrames.held``), reported here as a ``non_finite_output`` error.
"""

from __future__ import annotations

import asyncio
import functools
import itertools
import logging
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from fastapi import APIRouter, WebSocket
from starlette.responses import JSONResponse
from starlette.websockets import WebSocketDisconnect

from handprior_runtime.engine.controls import unchanged
from handprior_runtime.engine.frames import check_frames, check_order
from handprior_runtime.engine.session import HandFrames, RigSpec, SessionError

from . import protocol as P
from .deps import key_matches, presented_key
from .metrics import Metrics
from .settings import Settings

log = logging.getLogger("handprior.server")

router = APIRouter()

_SENTINEL_CLOSE = object()
_OFF_LOOP_BYTES = 64 << 10  # messages larger than this are decoded and validated on a thread
# What one queued reply costs beyond its bytes (the queue entry, the bytes object):
# counted so that a flood of tiny replies is bounded by memory, not by count.
_ENTRY_BYTES = 128
_CLOSE_GRACE_S = 5.0  # how long a dropped connection's close frame may wait for the client to read


@dataclass(eq=False)
class _Session:
    """Server-side state of one session (the engine's StreamSession is ``engine``)."""

    sid: str
    binary: bool  # encoding of its 'open' message: async replies use it
    f32: bool  # hands rotations as float32 bin
    max_pending: int
    engine: Any = None  # handprior_runtime.engine.session.StreamSession
    accepted: int = 0  # frames accepted (== engine next_frame)
    delivered: int = 0  # frames the engine has handed back
    sent: int = 0  # frames written to the socket
    dropped: int = 0  # frames handed back that could not be sent (never counted as sent)
    last_activity: float = field(default_factory=time.monotonic)
    closing: str | None = None  # close reason once a close has begun
    closing_since: float = 0.0
    last_delivery: float = 0.0  # when the engine last handed back frames
    flush_targets: list[tuple[int, bool]] = field(default_factory=list)  # (frame target, binary)
    done: bool = False  # finished: no more messages for it
    conn: Any = None  # its Connection
    num_joints: int = 0
    num_channels: int = 0
    bounds: Any = None  # the rig's FrameBounds (the physical range of its values)
    inbox: list = field(default_factory=list)  # engine work not yet handed to the worker, in order
    queued: bool = False  # in the hub's ready queue

    @property
    def in_flight(self) -> int:
        return self.accepted - self.sent - self.dropped


class Hub:
    """App-wide state of the websocket side: connections, the session count, draining."""

    def __init__(self, settings: Settings, metrics: Metrics) -> None:
        self.settings = settings
        self.metrics = metrics
        self.engine: Any = None
        self.connections: set[Connection] = set()
        self.out_bytes = 0  # replies queued over all connections (max_outgoing_bytes_total)
        self.sessions = 0
        self.draining = False
        self.worker: ThreadPoolExecutor | None = None
        self.rigs: ThreadPoolExecutor | None = None
        self._ids = itertools.count(1)
        self._groups = itertools.count(1)

    def start(self, engine: Any) -> None:
        self.engine = engine
        self.draining = False
        # One worker: frame pushes and flushes leave the event loop but keep their
        # arrival order. Rigs are built apart: a large one must not hold up frames.
        self.worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="handprior-ws")
        self.rigs = ThreadPoolExecutor(max_workers=2, thread_name_prefix="handprior-rig")
        self._ready: deque[_Session] = deque()
        self._wake = asyncio.Event()
        self._pump_task = asyncio.get_running_loop().create_task(self._pump())

    def submit(self, st: _Session, item: tuple) -> None:
        """Queue engine work for a session: ('frames', form, arrays, first), ('flush',) or
        ('controls', resolved controls, binary)."""
        st.inbox.append(item)
        if not st.queued:
            st.queued = True
            self._ready.append(st)
            self._wake.set()

    async def _pump(self) -> None:
        """Hand queued work to the worker. Whatever piles up while the worker is busy
        goes in the next round, consecutive frames of a session as one engine call
        (the per-call cost of retargeting dominates single frames)."""
        loop = asyncio.get_running_loop()
        while True:
            await self._wake.wait()
            self._wake.clear()
            while self._ready:
                batch = []
                while self._ready:
                    st = self._ready.popleft()
                    st.queued = False
                    items, st.inbox = st.inbox, []
                    if not st.done:
                        batch.append((st, _coalesce(items)))
                if batch:
                    await loop.run_in_executor(self.worker, _run_batch, loop, batch)

    def new_id(self) -> str:
        return f"s{next(self._ids)}"

    def new_group(self) -> str:
        """A connection's scheduling group: the engine shares the batch fairly among them."""
        return f"c{next(self._groups)}"

    def reserve(self) -> bool:
        if self.sessions >= self.settings.max_sessions:
            return False
        self.sessions += 1
        self.metrics.sessions.set(self.sessions)
        return True

    def release(self) -> None:
        self.sessions = max(0, self.sessions - 1)
        self.metrics.sessions.set(self.sessions)

    async def drain(self, reason: str = "server_shutdown", timeout: float | None = None) -> None:
        """Flush and close every session (with ``reason``), then close the sockets."""
        self.draining = True
        timeout = self.settings.shutdown_timeout_s if timeout is None else timeout
        conns = list(self.connections)
        if conns:
            await asyncio.gather(*(c.drain(reason, timeout) for c in conns), return_exceptions=True)

    def close(self) -> None:
        task = getattr(self, "_pump_task", None)
        if task is not None:
            task.cancel()
        for pool in (self.worker, self.rigs):
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=False)
        self.worker = self.rigs = None
        self.engine = None


def _parse(data: bytes | str) -> Any:
    return P.parse(P.decode(data))


def _coalesce(items: list[tuple]) -> list[tuple]:
    out: list[tuple] = []
    for item in items:
        prev = out[-1] if out else None
        if prev is not None and item[0] == "frames" and prev[0] == "frames" and prev[1] == item[1]:
            arrays = tuple(np.concatenate([a, b]) for a, b in zip(prev[2], item[2]))
            out[-1] = ("frames", prev[1], arrays, prev[3])
        else:
            out.append(item)
    return out


def _run_batch(loop: asyncio.AbstractEventLoop, batch: list[tuple[_Session, list[tuple]]]) -> None:
    """Worker thread: run each session's queued engine calls in order."""
    for st, items in batch:
        for item in items:
            if st.done:
                break
            try:
                if item[0] == "frames":
                    _, form, arrays, first = item
                    push = st.engine.push_quaternions if form == "quaternions" else st.engine.push_channels
                    push(*arrays, first)
                elif item[0] == "controls":  # resolved already; applied in order with the frames around it
                    ack = st.engine.set_controls(item[1])
                    loop.call_soon_threadsafe(st.conn._controls_set, st, ack, item[2])
                else:
                    st.engine.flush()
            except Exception as exc:  # noqa: BLE001 - reported to the client, the session ends
                if not isinstance(exc, SessionError):
                    log.exception("engine call failed for session %s", st.sid)
                loop.call_soon_threadsafe(st.conn._engine_failed, st, item, exc)
                break


@router.websocket("/v1/stream")
async def stream(websocket: WebSocket) -> None:
    hub: Hub = websocket.app.state.hub
    settings = hub.settings
    expected = settings.key
    if expected is not None and not key_matches(expected, presented_key(websocket, query=True)):
        hub.metrics.error("unauthorized")
        if "websocket.http.response" in websocket.scope.get("extensions", {}):
            await websocket.send_denial_response(JSONResponse(
                {"error": "unauthorized", "message": "a valid API key is required: 'Authorization: Bearer KEY', "
                                                     "'X-API-Key: KEY' or '?api_key=KEY'"},
                status_code=401, headers={"WWW-Authenticate": "Bearer"}))
        else:
            await websocket.close(code=1008, reason="a valid API key is required")
        return
    if hub.draining or hub.engine is None:
        # Accepted first: a close before the handshake completes is an HTTP 403, not a code.
        await websocket.accept()
        await websocket.close(code=P.CLOSE_TRY_LATER, reason="the server is not ready or is shutting down")
        return
    conn = Connection(websocket, hub)
    await conn.run()


class Connection:
    def __init__(self, ws: WebSocket, hub: Hub) -> None:
        self.ws = ws
        self.hub = hub
        self.settings = hub.settings
        self.metrics = hub.metrics
        self.loop = asyncio.get_running_loop()
        self.out: asyncio.Queue = asyncio.Queue()
        self._out_bytes = 0  # queued replies not yet written (max_outgoing_bytes); see out_bytes
        self.group = hub.new_group()
        self.sessions: dict[str, _Session] = {}
        self.closed_ids: dict[str, None] = {}  # recently closed ids (insertion-ordered, bounded)
        self.alive = True
        self.dropped = False  # dropped for not reading its replies
        self._closer: asyncio.Task | None = None
        self._sessions_gone = asyncio.Event()
        self._sessions_gone.set()
        self._sender: asyncio.Task | None = None

    @property
    def out_bytes(self) -> int:
        return self._out_bytes

    @out_bytes.setter
    def out_bytes(self, value: int) -> None:
        self.hub.out_bytes += value - self._out_bytes  # the hub's total follows every change
        self._out_bytes = value

    # --- lifecycle ------------------------------------------------------------------

    async def run(self) -> None:
        await self.ws.accept()
        self.hub.connections.add(self)
        self.metrics.connections.inc()
        self._sender = asyncio.create_task(self._send_loop())
        reaper = asyncio.create_task(self._reap_loop())
        try:
            await self._receive_loop()
        finally:
            self.alive = False
            reaper.cancel()
            self.hub.connections.discard(self)
            self.metrics.connections.dec()
            for st in list(self.sessions.values()):
                self._finish(st, "disconnected", notify=False)
            if self._sender is not None and not self._sender.done():
                self.out.put_nowait(_SENTINEL_CLOSE)
                try:
                    await asyncio.wait_for(self._sender, timeout=1.0)
                except (asyncio.TimeoutError, asyncio.CancelledError):
                    self._sender.cancel()
            try:
                await reaper
            except asyncio.CancelledError:
                pass
            if self._closer is not None:
                await self._closer  # bounded by _CLOSE_GRACE_S
            self.out_bytes = 0  # what is still queued goes with the connection

    async def drain(self, reason: str, timeout: float) -> None:
        for st in list(self.sessions.values()):
            if st.closing is None:
                self._begin_close(st, reason, flush=True)
        try:
            await asyncio.wait_for(self._sessions_gone.wait(), timeout=timeout)
        except asyncio.TimeoutError:
            for st in list(self.sessions.values()):
                self._finish(st, reason)
        self.out.put_nowait(_SENTINEL_CLOSE)
        if self._sender is not None:
            try:
                await asyncio.wait_for(asyncio.shield(self._sender), timeout=max(1.0, timeout))
            except (asyncio.TimeoutError, asyncio.CancelledError):
                pass

    async def _receive_loop(self) -> None:
        limit = self.settings.max_message_bytes
        while not self.dropped:
            try:
                message = await self.ws.receive()
            except (WebSocketDisconnect, RuntimeError):
                return
            if message["type"] == "websocket.disconnect" or self.dropped:
                return
            data = message.get("bytes")
            binary = data is not None
            if not binary:
                data = message.get("text")
                if data is None:
                    continue
            size = len(data) if binary else len(data.encode("utf-8", "surrogatepass"))
            if size > limit:
                self._error(binary, "message_too_large",
                            f"the message has {size} bytes; this server takes at most {limit} per message "
                            "(split frames across several messages)")
                continue
            try:
                if size > _OFF_LOOP_BYTES:  # decoding a large message must not hold up every other connection
                    msg = await asyncio.to_thread(_parse, data)
                else:
                    msg = _parse(data)
                await self._dispatch(msg, binary)
            except P.ProtocolError as exc:
                self._error(binary, exc.code, exc.message, **exc.extra)
            except Exception:  # a bug must not take the connection (or the server) down
                log.exception("internal error handling a websocket message")
                self._error(binary, "internal", "internal server error while handling the message "
                                                "(logged); the connection stays open")

    async def _send_loop(self) -> None:
        ws = self.ws
        try:
            while True:
                item = await self.out.get()
                if item is _SENTINEL_CLOSE:
                    try:
                        await ws.close(code=P.CLOSE_GOING_AWAY if self.hub.draining else P.CLOSE_NORMAL,
                                       reason="server shutting down" if self.hub.draining else "")
                    except Exception:
                        pass
                    return
                payload, st, count, size = item
                if callable(payload):  # built when its turn comes ('closed' reports what was sent)
                    payload = payload()
                if isinstance(payload, bytes):
                    await ws.send_bytes(payload)
                else:
                    await ws.send_text(payload)
                self.out_bytes -= size
                if count:
                    st.sent += count
                    self.metrics.add_sent(count)
        except Exception:
            # The peer went away; the receive loop sees the disconnect and cleans up.
            self.alive = False

    async def _reap_loop(self) -> None:
        idle = self.settings.idle_timeout_s
        period = max(0.05, min(1.0, idle / 4))
        close_grace = max(30.0, self.settings.shutdown_timeout_s)
        while True:
            await asyncio.sleep(period)
            now = time.monotonic()
            for st in list(self.sessions.values()):
                if st.closing is None and now - st.last_activity > idle:
                    self._begin_close(st, "idle_timeout", flush=True)
                elif st.closing is not None and now - max(st.closing_since, st.last_delivery) > close_grace:
                    # No frame came back for a long time while closing: the engine is stuck; give up.
                    log.error("session %s: no progress flushing %d frames; closing it", st.sid,
                              st.accepted - st.delivered)
                    self._finish(st, st.closing)

    # --- outgoing -----------------------------------------------------------------------

    def _queue(self, msg: dict | Callable[[], dict], binary: bool, st: _Session | None = None,
               count: int = 0) -> None:
        """Queue one reply (``msg`` may be a callable building it when its turn comes).
        ``count``: the hand frames it carries. Every reply counts against
        max_outgoing_bytes until written."""
        if not self.alive:
            if count:
                st.dropped += count
            return
        if callable(msg):
            payload: Any = lambda: P.encode(msg(), binary)  # noqa: E731
            size = 256
        else:
            try:
                payload = P.encode(msg, binary)
            except (TypeError, ValueError, OverflowError):
                log.exception("cannot encode a %r reply", msg.get("type"))
                self.metrics.error("internal")
                if count:
                    st.dropped += count
                return
            size = len(payload) + _ENTRY_BYTES
        self.out.put_nowait((payload, st, count, size))
        self.out_bytes += size
        if self.out_bytes > self.settings.max_outgoing_bytes:
            self._drop_slow_reader()
        elif self.hub.out_bytes > self.settings.max_outgoing_bytes_total:
            max(self.hub.connections, key=lambda c: c.out_bytes, default=self)._drop_slow_reader()

    def _drop_slow_reader(self) -> None:
        """The client lets its replies pile up: free them, close its sessions, close
        the socket (code 1008), and abort it if even the close cannot be written."""
        if self.dropped:
            return
        queued = self.out_bytes
        self.dropped = True
        self.alive = False
        log.warning("dropping a websocket connection that does not read: %d bytes of replies unread", queued)
        self.metrics.error("slow_reader")
        self.metrics.connections_dropped.labels(reason="slow_reader").inc()
        while not self.out.empty():
            self.out.get_nowait()
        self.out_bytes = 0
        for st in list(self.sessions.values()):
            self._finish(st, "slow_reader", notify=False)
        if self._sender is not None:
            self._sender.cancel()
        self._closer = asyncio.create_task(self._close_unread(queued))

    async def _close_unread(self, queued: int) -> None:
        reason = f"not reading: {queued} bytes of replies unread (max_outgoing_bytes)"
        try:
            await asyncio.wait_for(self.ws.close(code=P.CLOSE_SLOW_READER, reason=reason[:120]), _CLOSE_GRACE_S)
            return
        except Exception:  # noqa: BLE001 - timed out, or the peer is gone already
            pass
        abort = self.ws.scope.get("extensions", {}).get("handprior.abort", {}).get("abort")
        if abort is not None:
            abort()

    def _error(self, binary: bool, code: str, message: str, **extra: Any) -> None:
        self.metrics.error(code)
        msg = {"type": "error", "code": code, "message": message}
        msg.update({k: v for k, v in extra.items() if v is not None})
        self._queue(msg, binary)

    # --- dispatch ---------------------------------------------------------------------------

    async def _dispatch(self, msg: Any, binary: bool) -> None:
        if isinstance(msg, P.OpenMsg):
            await self._open(msg, binary)
            return
        if isinstance(msg, P.PingMsg):
            self._queue({"type": "pong", "id": msg.id, "server_time": time.time()}, binary)
            return
        if isinstance(msg, P.HelloMsg):
            self._queue(self._hello(), binary)
            return
        st = self._resolve(msg, binary)
        if st is None:
            return
        st.last_activity = time.monotonic()
        if isinstance(msg, P.FramesMsg):
            await self._frames(st, msg, binary)
        elif isinstance(msg, P.FlushMsg):
            self._flush(st, binary)
        elif isinstance(msg, P.CloseMsg):
            self._begin_close(st, "client", flush=msg.flush)
        elif isinstance(msg, P.SetControlsMsg):
            await self._set_controls(st, msg, binary)

    def _hello(self) -> dict:
        s = self.settings
        info = getattr(self.hub.engine, "model_info", {}) or {}
        from handprior_runtime import __version__

        return {"type": "hello", "protocol": P.PROTOCOL_VERSION, "server": f"handprior {__version__}",
                "model": str(info.get("name", "")),
                "limits": {"max_sessions": s.max_sessions, "max_message_bytes": s.max_message_bytes,
                           "max_pending_frames": s.max_pending_frames, "idle_timeout_s": s.idle_timeout_s,
                           "max_outgoing_bytes": s.max_outgoing_bytes},
                "sessions": list(self.sessions), "controls": info.get("controls", {"available": False})}

    # --- controls ---------------------------------------------------------------------------

    async def _set_controls(self, st: _Session, msg: P.SetControlsMsg, binary: bool) -> None:
        """Resolve the controls off the loop (a new prompt is embedded: the first one loads the
        text encoder), then queue them in order with the session's frames; the worker applies
        them and :meth:`_controls_set` acks. This connection's later messages wait for it, so
        they keep their order; a refusal changes nothing."""
        try:
            resolved = await self.loop.run_in_executor(self.hub.rigs, self.hub.engine.resolve_controls, msg.request())
        except SessionError as exc:
            exc = unchanged(exc)
            self._error(binary, exc.code, exc.message, session=st.sid, request="set_controls")
            return
        if st.done or st.closing is not None:
            self._error(binary, "closed", f"session {st.sid!r} closed before its controls could be set",
                        session=st.sid, request="set_controls")
            return
        self.hub.submit(st, ("controls", resolved, binary))

    def _controls_set(self, st: _Session, ack, binary: bool) -> None:  # loop thread
        if not st.done:
            self._queue(ack.to_message(st.sid), binary)

    def _resolve(self, msg: Any, binary: bool) -> _Session | None:
        kind = msg.type
        sid = msg.session
        if sid is None:
            live = [s for s in self.sessions.values()]
            if len(live) == 1:
                sid = live[0].sid
            elif not live:
                self._error(binary, "not_open", f"{kind!r} before any 'open': open a session first", request=kind)
                return None
            else:
                self._error(binary, "malformed", f"{kind!r} needs a 'session' id: {len(live)} sessions are open "
                                                 f"on this connection ({', '.join(self.sessions)})", request=kind)
                return None
        st = self.sessions.get(sid)
        if st is not None and st.closing is not None and kind != "close":
            self._error(binary, "closed", f"session {sid!r} is closing ({st.closing}); it takes no more messages",
                        session=sid, request=kind)
            return None
        if st is None:
            if sid in self.closed_ids:
                self._error(binary, "closed", f"session {sid!r} is closed", session=sid, request=kind)
            elif not self.sessions:
                self._error(binary, "not_open", f"{kind!r} for session {sid!r} before any 'open' on this "
                                                "connection: open it first", session=sid, request=kind)
            else:
                self._error(binary, "unknown_session", f"no session {sid!r} is open on this connection; open "
                                                       f"ones: {', '.join(self.sessions)}", session=sid,
                            request=kind)
        return st

    # --- open ---------------------------------------------------------------------------------

    async def _open(self, msg: P.OpenMsg, binary: bool) -> None:
        if self.hub.draining:
            self._error(binary, "server_shutdown", "the server is shutting down and opens no new sessions",
                        request="open", session=msg.session)
            return
        sid = msg.session
        if sid is not None and sid in self.sessions:
            self._error(binary, "duplicate_session", f"session {sid!r} is already open on this connection",
                        session=sid, request="open")
            return
        if msg.arrays == "f32" and not binary:
            self._error(binary, "bad_options", "arrays='f32' (binary float32 arrays) needs msgpack messages; "
                                               "JSON sessions use nested lists", session=sid, request="open")
            return
        limit = self.settings.max_pending_frames
        options = msg.session_options(max_pending=min(limit, msg.max_pending) if msg.max_pending else limit)
        try:
            options.validate(max_steps=self.settings.max_steps)
        except SessionError as exc:
            self._error(binary, exc.code, exc.message, session=sid, request="open")
            return
        rig = msg.rig
        spec = RigSpec(preset=rig.preset, joint_map=rig.joint_map, hierarchy=rig.hierarchy,
                       joints=None if rig.joints is None else [j.model_dump() for j in rig.joints])
        if not self.hub.reserve():
            self._error(binary, "too_many_sessions", f"the server already holds {self.hub.sessions} sessions, "
                                                     f"its limit (max_sessions={self.settings.max_sessions}); "
                                                     "close one or retry later", session=sid, request="open")
            return
        st = _Session(sid=sid or "", binary=binary, f32=msg.arrays == "f32", max_pending=options.max_pending)
        callback = self._frames_callback(st)
        try:
            # Its controls are resolved there too (off the loop: a prompt is embedded).
            engine_session = await self.loop.run_in_executor(
                self.hub.rigs, functools.partial(self.hub.engine.open_session, spec, options, callback, self.group,
                                                 controls=None if msg.controls is None else msg.controls.request()))
        except SessionError as exc:
            self.hub.release()
            self._error(binary, exc.code, exc.message, session=sid, request="open")
            return
        except Exception:
            self.hub.release()
            raise
        if not self.alive:
            self.hub.engine.close_session(engine_session.id)
            self.hub.release()
            return
        if sid is None:
            sid = engine_session.id
            while sid in self.sessions:
                sid = self.hub.new_id()
        st.sid = sid
        st.engine = engine_session
        st.conn = self
        st.num_joints = len(engine_session.joint_names)
        st.num_channels = sum(len(ch) for _, ch in engine_session.channel_layout)
        st.bounds = engine_session.frame_bounds
        self.sessions[sid] = st
        self.closed_ids.pop(sid, None)
        self._sessions_gone.clear()
        self.metrics.sessions_opened.inc()
        body = set(engine_session.joint_names)
        hand_joints = [dict(h, added=h["name"] not in body) for h in engine_session.hand_joints]
        layout = [[name, list(ch)] for name, ch in engine_session.channel_layout]
        self._queue({
            "type": "opened", "session": sid,
            "joints": list(engine_session.joint_names),
            "channels": layout,
            "num_channels": sum(len(ch) for _, ch in layout),
            "hand_joints": hand_joints,
            "options": {**{k: getattr(options, k) for k in P.STREAM_OPTIONS}, "arrays": msg.arrays},
            "max_pending": options.max_pending,
            "controls_available": bool(self.hub.engine.model_info.get("controls", {}).get("available")),
            "controls": None if engine_session.controls is None else engine_session.controls.describe(),
        }, binary)
        if self.hub.draining:  # shutdown began while the rig was being built
            self._begin_close(st, "server_shutdown", flush=False)
            return

    def _frames_callback(self, st: _Session) -> Callable[[HandFrames], None]:
        loop = self.loop

        def on_frames(hf: HandFrames) -> None:  # engine thread
            try:
                loop.call_soon_threadsafe(self._on_hands, st, hf)
            except RuntimeError:  # the loop is closed: the server is gone
                pass

        return on_frames

    # --- frames ---------------------------------------------------------------------------------

    async def _frames(self, st: _Session, msg: P.FramesMsg, binary: bool) -> None:
        """Validate everything here (so a refused message changes nothing and the reply
        is immediate), then queue the frames for the engine."""
        first = msg.first_frame

        def refuse(code: str, message: str, **extra: Any) -> None:
            self._error(binary, code, message, session=st.sid, request="frames",
                        first_frame=st.accepted if first is None else first, **extra)

        try:
            form, arrays = P.frames_from_message(msg, st.num_joints, st.num_channels)
        except P.ProtocolError as exc:
            refuse(exc.code, exc.message)
            return
        T = int(arrays[0].shape[0])
        try:  # the session's own checks, run here so a refusal is immediate and changes nothing
            check_frames(form, arrays, st.num_joints, st.num_channels, first_index=st.accepted, bounds=st.bounds)
            check_order(st.accepted, first)
        except SessionError as exc:
            extra = {"expected_frame": st.accepted} if exc.code == "out_of_order" else {}
            refuse(exc.code, f"session {st.sid!r}: {exc.message}", count=T, **extra)
            return
        if st.in_flight + T > st.max_pending:
            self._backpressure(st, binary, T, first)
            return
        self.hub.submit(st, ("frames", form, arrays, st.accepted))
        st.accepted += T
        self.metrics.add_received(T)

    def _engine_failed(self, st: _Session, item: tuple, exc: Exception) -> None:  # loop thread
        """An engine call failed after the server had accepted the work: the session's
        count can no longer be trusted, so it ends (with an error, then 'closed')."""
        if st.done:
            return
        code = exc.code if isinstance(exc, SessionError) else "internal"
        message = exc.message if isinstance(exc, SessionError) else "internal server error (logged)"
        extra = {"first_frame": item[3], "count": int(item[2][0].shape[0])} if item[0] == "frames" else {}
        self._error(st.binary, code, f"{message}; the session is closed", session=st.sid,
                    request={"frames": "frames", "controls": "set_controls"}.get(item[0], "flush"), **extra)
        self._finish(st, "error")

    def _backpressure(self, st: _Session, binary: bool, T: int, first: int | None) -> None:
        self._error(binary, "backpressure",
                    f"session {st.sid!r} has {st.in_flight} frames in flight (accepted, not yet sent back) and "
                    f"{T} more would pass its limit of {st.max_pending}; these {T} frames were refused (none "
                    "accepted): wait for hand frames to arrive, then resend them",
                    session=st.sid, request="frames", first_frame=st.accepted if first is None else first,
                    count=T, pending=st.in_flight, max_pending=st.max_pending)

    def _on_hands(self, st: _Session, hf: HandFrames) -> None:  # loop thread
        if st.done:
            return
        T = int(hf.rotations.shape[0])
        if hf.first_frame != st.delivered:
            # The engine promises order; say so loudly if that ever breaks.
            log.error("session %s: engine delivered frame %d, expected %d", st.sid, hf.first_frame, st.delivered)
            self.metrics.error("internal")
        st.delivered = hf.first_frame + T
        st.last_delivery = time.monotonic()
        for first, count in hf.held:
            self._error(st.binary, "non_finite_output",
                        f"session {st.sid!r}: the model's hands for frames {first}..{first + count - 1} were not "
                        "finite; those frames hold the last good hands and the session's history was reset (it "
                        "goes on with the next frames)", session=st.sid, request="frames", first_frame=first,
                        count=count, notice=True)
        if not np.isfinite(hf.rotations).all():  # the session guards this; never send one anyway
            log.error("session %s: non-finite hands reached the server; not sent", st.sid)
            self._error(st.binary, "internal", f"session {st.sid!r}: the hands of frames {hf.first_frame}.."
                        f"{hf.first_frame + T - 1} could not be sent (logged)", session=st.sid, request="frames",
                        first_frame=int(hf.first_frame), count=T)
            st.dropped += T
            self._check_flushes(st)
            return
        if st.f32:
            rotations: Any = hf.rotations.astype("<f4", copy=False).tobytes()
        else:
            rotations = hf.rotations.tolist()
        self._queue({"type": "hands", "session": st.sid, "first_frame": int(hf.first_frame), "count": T,
                     "rotations": rotations}, st.binary, st, T)
        self._check_flushes(st)

    # --- flush and close ----------------------------------------------------------------------------

    def _flush(self, st: _Session, binary: bool) -> None:
        self.hub.submit(st, ("flush",))
        st.flush_targets.append((st.accepted, binary))
        self._check_flushes(st)

    def _check_flushes(self, st: _Session) -> None:
        while st.flush_targets and st.delivered >= st.flush_targets[0][0]:
            target, binary = st.flush_targets.pop(0)
            self._queue({"type": "flushed", "session": st.sid, "next_frame": target}, binary)
        if st.closing is not None and st.delivered >= st.accepted:
            self._finish(st, st.closing)

    def _begin_close(self, st: _Session, reason: str, flush: bool) -> None:
        if st.closing is not None:
            return
        st.closing = reason
        st.closing_since = time.monotonic()
        if flush and st.delivered < st.accepted:
            self.hub.submit(st, ("flush",))
            self._check_flushes(st)  # finishes once every accepted frame is delivered
        else:
            self._finish(st, reason)

    def _finish(self, st: _Session, reason: str, notify: bool = True) -> None:
        if st.done:
            return
        st.done = True
        try:
            self.hub.engine.close_session(st.engine.id)
        except Exception:
            log.exception("closing engine session %s", st.sid)
        if self.sessions.get(st.sid) is st:
            del self.sessions[st.sid]
        self.closed_ids[st.sid] = None
        while len(self.closed_ids) > 1024:
            self.closed_ids.pop(next(iter(self.closed_ids)))
        self.hub.release()
        self.metrics.sessions_closed.labels(reason=reason).inc()
        if notify:
            # Built when it is written: every hands message before it has gone out (or failed) by then.
            self._queue(lambda: {"type": "closed", "session": st.sid, "reason": reason if reason in P.CLOSE_REASONS
                                 else "error", "frames_received": st.accepted, "frames_sent": st.sent}, st.binary)
        if not self.sessions:
            self._sessions_gone.set()
