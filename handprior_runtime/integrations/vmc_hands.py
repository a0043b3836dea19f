"""Where the VMC bridge gets its hands: a session on an in-process engine, or on a
running ``handprior serve`` over its websocket. Both take one body frame at a time
(hips translation + local quaternions of a :class:`VmcRig`) and call
``on_hands(first_frame, rotations)`` with (T, H, 4) w, x, y, z local rotations of
``hand_bones`` as windows finish, on their own thread."""

from __future__ import annotations

import asyncio
import logging
import threading
from typing import Callable, Protocol

import numpy as np

from handprior_runtime.integrations.vmc_rig import VmcRig

log = logging.getLogger("handprior.vmc")

OnHands = Callable[[int, np.ndarray], None]


class HandStream(Protocol):
    hand_bones: tuple[str, ...]  # the bones ``on_hands`` rotations cover, in order

    def push(self, root: np.ndarray, rotations: np.ndarray) -> bool:
        """One body frame; False if it was dropped (the generator is behind)."""

    def close(self) -> None: ...


class HandSource(Protocol):
    def open(self, rig: VmcRig, fps: float, on_hands: OnHands) -> HandStream: ...

    def close(self) -> None: ...


class LocalHands:
    """Sessions on an engine in this process (started here, shut down by :meth:`close`)."""

    def __init__(self, engine, options) -> None:
        self.engine = engine
        self.options = options  # handprior_runtime.engine.session.SessionOptions (fps replaced per stream)
        engine.start()

    def open(self, rig: VmcRig, fps: float, on_hands: OnHands) -> HandStream:
        from dataclasses import replace

        from handprior_runtime.engine.session import RigSpec

        spec = rig.spec()
        session = self.engine.open_session(RigSpec(joints=spec["joints"], joint_map=spec["joint_map"]),
                                           replace(self.options, fps=fps),
                                           lambda f: on_hands(f.first_frame, f.rotations))
        return _LocalStream(self.engine, session)

    def close(self) -> None:
        self.engine.shutdown(flush=False)


class _LocalStream:
    def __init__(self, engine, session) -> None:
        self.engine, self.session = engine, session
        self.hand_bones = tuple(h["name"] for h in session.hand_joints)

    def push(self, root: np.ndarray, rotations: np.ndarray) -> bool:
        from handprior_runtime.engine.session import SessionError

        try:
            self.session.push_quaternions(root[None], rotations[None])
        except SessionError as exc:
            if exc.code in ("backpressure", "closed"):
                return False
            raise
        return True

    def close(self) -> None:
        self.engine.close_session(self.session.id)


class RemoteHands:
    """Sessions on a running server, one websocket for all streams, driven by an
    asyncio loop on a thread of its own."""

    def __init__(self, url: str, options, api_key: str | None = None, timeout: float = 30.0) -> None:
        from handprior_client import Client

        self.options, self.timeout = options, timeout
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="handprior-vmc-ws", daemon=True)
        self._thread.start()
        try:
            self.client = self._call(_connect(Client, url, api_key))
        except BaseException:
            self._stop_loop()
            raise

    def _call(self, coro):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(self.timeout)

    def open(self, rig: VmcRig, fps: float, on_hands: OnHands) -> HandStream:
        o = self.options
        session = self._call(self.client.open(rig.spec(), fps=fps, commit=o.commit, steps=o.steps,
                                              guidance=o.guidance, seed=o.seed, sampler=o.sampler))
        return _RemoteStream(self, session, on_hands)

    def close(self) -> None:
        try:
            self._call(self.client.close())
        except Exception as exc:  # the connection may already be gone
            log.debug("closing the websocket: %s", exc)
        self._stop_loop()

    def _stop_loop(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(5.0)
        if not self._thread.is_alive():
            self.loop.close()


async def _connect(client_cls, url: str, api_key: str | None):
    return await client_cls.connect(url, api_key=api_key)


class _RemoteStream:
    def __init__(self, owner: RemoteHands, session, on_hands: OnHands) -> None:
        self.owner, self.session = owner, session
        self.hand_bones = tuple(h["name"] for h in session.hand_joints)
        self._queued = 0  # frames handed to the loop, not yet sent
        self._lock = threading.Lock()
        self._queue: asyncio.Queue = asyncio.Queue()
        loop = owner.loop
        self._tasks = [asyncio.run_coroutine_threadsafe(self._send_loop(), loop),
                       asyncio.run_coroutine_threadsafe(self._read_loop(on_hands), loop)]

    async def _send_loop(self) -> None:
        # One sender keeps the frames in order (first_frame is checked by the server).
        while True:
            item = await self._queue.get()
            if item is None:
                return
            with self._lock:
                self._queued -= 1
            await self.session.send_frames(*item)

    async def _read_loop(self, on_hands: OnHands) -> None:
        async for hands in self.session.hands(raise_errors=False):
            on_hands(hands.first_frame, hands.rotations)
        for err in self.session.errors:
            log.warning("server: %s", err)

    def push(self, root: np.ndarray, rotations: np.ndarray) -> bool:
        with self._lock:
            if self.session.closed is not None or self.session.in_flight + self._queued + 1 > self.session.max_pending:
                return False
            self._queued += 1
        self.owner.loop.call_soon_threadsafe(self._queue.put_nowait, (root[None], rotations[None]))
        return True

    def close(self) -> None:
        self.owner.loop.call_soon_threadsafe(self._queue.put_nowait, None)
        try:
            self.owner._call(self.session.close(flush=False))
        except Exception as exc:
            log.debug("closing the session: %s", exc)
        for t in self._tasks:
            t.cancel()
