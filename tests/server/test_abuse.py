"""Hostile and careless clients against a real `handprior serve` on loopback
(issue 12): nothing poisons a session, one client cannot stall or bloat the
server, counts are honest. Rigs are built in code, so nothing here needs the
shared data."""

from __future__ import annotations

import asyncio
import json
import math
import shutil
import signal
import socket
import time

import httpx
import numpy as np
import pytest
import torch
import websockets

from handprior_runtime.core.bvh import BvhData, format_bvh
from handprior_runtime.core.example_rigs import mixamo_rig
from handprior_runtime.model.checkpoint import load_checkpoint, save_checkpoint

from .helpers import (
    RawWebsocket,
    flood_pings,
    rig_with_extra_joints,
    check_hands,
    identity_frames,
    metric,
    open_msg,
    pack,
    recv,
    run,
    start_server,
    until,
)
from .helpers import model_dir  # noqa: F401  (fixture)

MAX_OUTGOING = 1 << 20


@pytest.fixture(scope="module")
def rig() -> BvhData:
    return mixamo_rig(fps=30.0)  # metres: 5 km is 5000 rig units


@pytest.fixture(scope="module")
def hierarchy(rig) -> str:
    return format_bvh(rig)


@pytest.fixture(scope="module")
def server(model_dir, tmp_path_factory):
    srv = start_server(tmp_path_factory.mktemp("abuse"), model_dir, env={
        "HANDPRIOR_MAX_OUTGOING_BYTES": str(MAX_OUTGOING), "HANDPRIOR_MAX_CONCURRENT_COMPLETIONS": "1",
        "HANDPRIOR_MAX_QUEUED_COMPLETIONS": "1", "HANDPRIOR_HEADER_TIMEOUT_S": "1", "HANDPRIOR_MAX_SESSIONS": "24"})
    yield srv
    srv.stop()
    assert "Traceback" not in srv.log_text(), srv.log_text()


def _row(rig: BvhData) -> list[float]:
    return [0.0] * rig.motion.shape[1]


async def _stream(ws, sid: str, rig: BvhData, frames: int, in_flight: int = 10, root_x=None) -> list[dict]:
    """Send ``frames`` channel frames keeping at most ``in_flight`` unanswered, then
    close; return every message up to and including 'closed'."""
    msgs: list[dict] = []
    answered = sent = 0
    while True:
        while sent < frames and sent - answered < in_flight:
            row = _row(rig)
            if root_x is not None:
                row[0] = root_x(sent)
            await ws.send(pack({"type": "frames", "session": sid, "first_frame": sent, "channels": [row]}))
            sent += 1
        if sent == frames:
            await ws.send(pack({"type": "close", "session": sid}))
            msgs.append(await until(ws, lambda m: m["type"] == "closed" and m["session"] == sid, keep=msgs))
            return msgs
        m = await recv(ws)
        msgs.append(m)
        if m["type"] == "hands" and m["session"] == sid:
            answered += m["count"]


async def _one_stream(server, sid: str, rig: BvhData, hierarchy: str, frames: int) -> list[dict]:
    """A well-behaved character on its own connection (see _stream)."""
    async with websockets.connect(server.ws) as ws:
        await ws.send(pack(open_msg(sid, hierarchy)))
        assert (await recv(ws))["type"] == "opened"
        return await _stream(ws, sid, rig, frames)


def _hands_finite(msgs: list[dict]) -> None:
    for m in msgs:
        if m["type"] == "hands":
            assert np.isfinite(np.asarray(m["rotations"], dtype=np.float64)).all(), m


# --- 1. absurd values --------------------------------------------------------------------


def test_absurd_values_are_refused_naming_the_column_and_the_session_goes_on(server, rig, hierarchy):
    J = len(rig.joints)

    async def main():
        async with websockets.connect(server.ws) as ws:
            await ws.send(json.dumps(open_msg("a", hierarchy)))  # JSON: non-finite hands could not be encoded
            assert (await recv(ws))["type"] == "opened"
            others: list[dict] = []

            async def refused(payload, code: str, *words: str) -> None:
                await ws.send(payload)
                e = await until(ws, lambda m: m["type"] == "error", keep=others)
                assert e["code"] == code and all(w in e["message"] for w in words), e

            for column, value, words in ((0, 1e30, ("channel 0", "Xposition", "5000 rig units")),
                                         (2, -1e39, ("channel 2", "Zposition")),
                                         (5, 1e308, ("channel 5", "Yrotation", "3600 degrees"))):
                row = _row(rig)
                row[column] = value
                await refused(json.dumps({"type": "frames", "session": "a", "channels": [row]}), "bad_frame", *words)
            root, rots = identity_frames(1, J)
            root[0][1] = 1e39
            await refused(pack({"type": "frames", "session": "a", "root": root, "rotations": rots}), "bad_frame",
                          "root y")
            root, rots = identity_frames(1, J)
            rots[0][2] = [1e200, 0.0, 0.0, 0.0]
            await refused(pack({"type": "frames", "session": "a", "root": root, "rotations": rots}), "bad_frame",
                          "joint 2", "unit length")
            # Booleans are not channel values, in either encoding.
            zeros = ", 0" * (rig.motion.shape[1] - 1)
            await refused('{"type": "frames", "session": "a", "channels": [[true%s]]}' % zeros, "malformed",
                          "channels.0.0")
            await refused(pack({"type": "frames", "session": "a", "channels": [[True] + _row(rig)[1:]]}),
                          "malformed", "channels")
            # Nothing of those was accepted: the stream starts at frame 0 and loses nothing.
            msgs = await _stream(ws, "a", rig, 12)
            return others + msgs

    msgs = run(main())
    closed = msgs[-1]
    check_hands(msgs, "a", 12)
    _hands_finite(msgs)
    sent = sum(m["count"] for m in msgs if m["type"] == "hands")
    assert closed["frames_received"] == closed["frames_sent"] == sent == 12
    # REST: the same check, a JSON 422 (it was a plain-text 500).
    row = _row(rig)
    row[0] = 1e30
    r = httpx.post(server.http + "/v1/complete", json={"rig": {"hierarchy": hierarchy}, "channels": [row] * 3})
    assert r.status_code == 422 and r.json()["error"] == "bad_frame" and "Xposition" in r.json()["message"], r.text


# --- 1. the output guard (a model that does give NaN) --------------------------------------


@pytest.fixture(scope="module")
def poison_model(model_dir, tmp_path_factory) -> str:
    """The test model, except that the pelvis' sideways velocity is multiplied by 1e30
    on its way into the body encoder: still bodies get finite hands, moving ones NaN."""
    loaded = load_checkpoint(model_dir)
    with torch.no_grad():
        loaded.model.body_full.fc1.weight[:, 3] *= 1e30  # feature 3 of joint 0 (pelvis): velocity x
    stats = {k: np.array(v, np.float32) for k, v in loaded.stats.items()}
    stats["body_mean"][0, 3], stats["body_std"][0, 3] = 0.0, 1.0  # so zero velocity stays exactly zero
    d = tmp_path_factory.mktemp("poison") / "poison_model"
    save_checkpoint(d, loaded.model, stats, {"licence": "test only", "attribution": "none"})
    yield str(d)
    shutil.rmtree(d, ignore_errors=True)


def test_non_finite_output_is_held_reported_and_the_session_recovers(poison_model, tmp_path, rig, hierarchy):
    srv = start_server(tmp_path, poison_model)

    async def main():
        async with websockets.connect(srv.ws) as ws:
            await ws.send(json.dumps(open_msg("p", hierarchy, commit=5)))
            assert (await recv(ws))["type"] == "opened"
            msgs: list[dict] = []
            for phase, x in ((range(0, 20), lambda i: 0.05 * i), (range(20, 40), lambda i: 0.05 * 19)):
                for i in phase:  # moving sideways, then standing still where it stopped
                    row = _row(rig)
                    row[0] = x(i)
                    await ws.send(json.dumps({"type": "frames", "session": "p", "first_frame": i, "channels": [row]}))
                await ws.send(json.dumps({"type": "flush", "session": "p"}))
                await until(ws, lambda m: m["type"] == "flushed", keep=msgs)
            await ws.send(json.dumps({"type": "close", "session": "p"}))
            msgs.append(await until(ws, lambda m: m["type"] == "closed", keep=msgs))
            return msgs

    try:
        msgs = run(main())
        replaced = metric(srv, "handprior_windows_replaced_total")
    finally:
        srv.stop()
    check_hands(msgs, "p", 40)
    _hands_finite(msgs)  # over JSON: a NaN would not even have been encodable
    held = [m for m in msgs if m["type"] == "error"]
    assert held and {m["code"] for m in held} == {"non_finite_output"}, held
    frames = sorted(f for m in held for f in range(m["first_frame"], m["first_frame"] + m["count"]))
    assert frames == list(range(20)), frames  # the moving frames, reported; the still ones recovered
    for e in held:  # each report comes before the hands that carry its frames
        first_hands = next(k for k, m in enumerate(msgs) if m["type"] == "hands"
                           and m["first_frame"] <= e["first_frame"] < m["first_frame"] + m["count"])
        assert msgs.index(e) < first_hands
    assert msgs[-1]["frames_sent"] == msgs[-1]["frames_received"] == 40
    assert held[0].get("notice") is True
    assert replaced >= 4


def test_the_python_client_reads_on_through_a_held_window(poison_model, tmp_path, rig, hierarchy):
    """A notice (non_finite_output) is kept in Session.errors; hands() goes on to the end."""
    from handprior_client import Client

    srv = start_server(tmp_path, poison_model)

    async def main():
        async with Client.connect(srv.ws) as client:
            s = await client.open({"hierarchy": hierarchy}, commit=5)
            rows = []
            for i in range(40):
                row = _row(rig)
                row[0] = 0.05 * min(i, 19)
                rows.append(row)
            await s.send_channels(np.array(rows))
            await s.flush()
            got = 0
            async for h in s.hands():
                got += len(h.rotations)
                if got >= 40:
                    break
            await s.close()
            return got, [e.code for e in s.errors]

    try:
        got, codes = run(main())
    finally:
        srv.stop()
    assert got == 40
    assert codes and set(codes) == {"non_finite_output"}


# --- 2. a huge rig ---------------------------------------------------------------------------


def test_a_huge_rig_is_refused_at_once_and_other_streams_go_on(server, rig, hierarchy):
    huge = rig_with_extra_joints(rig, 6000)  # the 10,000-joint rig, scaled to the message limit
    at_cap = rig_with_extra_joints(rig, 512 - len(rig.joints))

    async def abuser():
        async with websockets.connect(server.ws) as ws:
            await ws.send(pack(open_msg("huge", huge)))
            e = await recv(ws)
            assert e["code"] == "bad_rig" and "at most 512" in e["message"], e
            await ws.send(pack(open_msg("cap", at_cap)))
            assert (await recv(ws))["type"] == "opened"

    async def main():
        return (await asyncio.gather(_one_stream(server, "steady", rig, hierarchy, 30), abuser()))[0]

    msgs = run(main())
    check_hands(msgs, "steady", 30)
    # The HIERARCHY text itself is capped too (REST takes bodies far larger than a websocket message).
    padded = hierarchy.replace("HIERARCHY", "HIERARCHY" + " " * (1 << 20), 1)
    r = httpx.post(server.http + "/v1/complete", json={"rig": {"hierarchy": padded}, "channels": [_row(rig)]},
                   timeout=30)
    assert r.status_code == 422 and r.json()["error"] == "bad_rig" and "characters" in r.json()["message"], r.text


# --- 3. a client that stops reading ----------------------------------------------------------


def test_a_client_that_stops_reading_is_dropped_and_memory_stays_bounded(server, hierarchy):
    rss_before = metric(server, "process_resident_memory_bytes")
    drops_before = metric(server, "handprior_connections_dropped_total", reason="slow_reader")
    comes_back, never_reads = RawWebsocket(server.ws), RawWebsocket(server.ws)
    try:
        sent = [flood_pings(ws, hierarchy) for ws in (comes_back, never_reads)]
        # It stopped taking pings because the server dropped it, not because pings ran out.
        assert all(n < 2000 for n in sent), sent
        msgs, code = comes_back.read_until_closed()
        assert code == 1008, (code, len(msgs))  # the close frame got through once it read again
        pongs = [m for m in msgs if m["type"] == "pong"]
        assert len(pongs) < sent[0]  # what was queued beyond the bound was freed, not sent
        # The one that never reads is aborted after the close grace; its session is closed either way.
        deadline = time.monotonic() + 20
        while metric(server, "handprior_connections") > 0 and time.monotonic() < deadline:
            time.sleep(0.2)
        assert metric(server, "handprior_connections") == 0
        assert metric(server, "handprior_connections_dropped_total", reason="slow_reader") == drops_before + 2
        assert metric(server, "handprior_sessions_closed_total", reason="slow_reader") >= 2
        assert metric(server, "handprior_sessions") == 0
        grown = metric(server, "process_resident_memory_bytes") - rss_before
        assert grown < 100e6, f"RSS grew by {grown / 1e6:.0f} MB after {sum(sent) * 0.1:.0f} MB of pings"
    finally:
        comes_back.close()
        never_reads.close()


def test_many_slow_readers_are_bounded_by_the_total(model_dir, tmp_path, hierarchy):
    """Three clients that never read, each under the per-connection bound, together over
    max_outgoing_bytes_total: the one with the most unread is dropped each time, and the
    server goes on (a new client still streams)."""
    srv = start_server(tmp_path, model_dir, env={"HANDPRIOR_MAX_OUTGOING_BYTES": str(64 << 20),
                                                 "HANDPRIOR_MAX_OUTGOING_BYTES_TOTAL": str(MAX_OUTGOING)})
    flooders = [RawWebsocket(srv.ws) for _ in range(3)]
    try:
        sent = [flood_pings(ws, hierarchy, limit=400) for ws in flooders]
        deadline = time.monotonic() + 20
        while metric(srv, "handprior_connections_dropped_total", reason="slow_reader") < 2 \
                and time.monotonic() < deadline:
            time.sleep(0.2)
        # 3 x 400 pings of 100 kB would be 120 MB queued: at most the total is, and the
        # connections holding it are dropped, though none reached its own bound.
        assert metric(srv, "handprior_connections_dropped_total", reason="slow_reader") >= 2, sent

        async def steady():
            async with websockets.connect(srv.ws) as ws:
                await ws.send(json.dumps(open_msg("after", hierarchy, commit=5)))
                assert (await recv(ws))["type"] == "opened"
                await ws.send(json.dumps({"type": "ping", "id": 1}))
                return await until(ws, lambda m: m["type"] == "pong")

        assert run(steady())["id"] == 1
    finally:
        for ws in flooders:
            ws.close()
        srv.stop()


# --- 4. REST clients that give up --------------------------------------------------------------


def test_rest_completions_are_bounded_and_cancelled_when_the_client_goes(server, rig, hierarchy):
    # One running and one waiting (the server's limits); each would take many seconds: the prior's
    # 50-step DDPM (the default sampler would run the 1-pass student, done in about a second).
    body = {"rig": {"hierarchy": hierarchy}, "channels": [_row(rig)] * 450,
            "options": {"sampler": "ddpm", "steps": 50, "commit": 5}}
    cancelled_before = metric(server, "handprior_completions_total", outcome="cancelled")

    async def main():
        async with httpx.AsyncClient(base_url=server.http) as client:
            async def give_up_after(seconds: float):
                with pytest.raises(httpx.ReadTimeout):
                    await client.post("/v1/complete", json=body, timeout=httpx.Timeout(30, read=seconds))

            first = asyncio.create_task(give_up_after(1.5))
            second = asyncio.create_task(give_up_after(1.5))
            await asyncio.sleep(0.7)
            third = await client.post("/v1/complete", json=body, timeout=10)
            await asyncio.gather(first, second)
            return third

    third = run(main())
    assert third.status_code == 503 and third.json()["error"] == "busy", third.text
    assert int(third.headers["retry-after"]) > 0
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and (
            metric(server, "handprior_completions_total", outcome="cancelled") < cancelled_before + 2
            or metric(server, "handprior_running_windows") + metric(server, "handprior_queue_depth") > 0):
        time.sleep(0.2)
    assert metric(server, "handprior_completions_total", outcome="cancelled") == cancelled_before + 2
    assert metric(server, "handprior_running_windows") == metric(server, "handprior_queue_depth") == 0
    r = httpx.post(server.http + "/v1/complete", json=dict(body, channels=[_row(rig)] * 5,
                                                           options={"steps": 1}), timeout=30)
    assert r.status_code == 200, r.text  # the lane is free again


# --- 5. session churn ---------------------------------------------------------------------------


def test_churn_leaves_no_windows_behind_and_costs_the_others_nothing(server, rig, hierarchy):
    cancelled_before = metric(server, "handprior_windows_cancelled_total")

    async def churner():
        for k in range(12):
            ws = await websockets.connect(server.ws)
            # The prior's 40 steps (80 passes a window): its windows are still running when it goes.
            await ws.send(pack(open_msg(f"churn{k}", hierarchy, steps=40, sampler="ddim")))
            assert (await recv(ws))["type"] == "opened"
            for i in range(12):
                await ws.send(pack({"type": "frames", "channels": [_row(rig)]}))
            await asyncio.sleep(0.1)  # its windows are running now
            ws.transport.abort()  # gone without a close

    async def main():
        return (await asyncio.gather(_one_stream(server, "canary", rig, hierarchy, 60), churner()))[0]

    msgs = run(main(), timeout=120)
    check_hands(msgs, "canary", 60)
    assert msgs[-1]["frames_sent"] == 60
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and (metric(server, "handprior_sessions") > 0 or
                                           metric(server, "handprior_running_windows") > 0):
        time.sleep(0.2)
    # The churner's sessions and their windows left at once: nothing is computed for nobody.
    assert metric(server, "handprior_sessions") == 0
    assert metric(server, "handprior_running_windows") == metric(server, "handprior_queue_depth") == 0
    assert metric(server, "handprior_windows_cancelled_total") > cancelled_before


# --- 8. slow-loris ---------------------------------------------------------------------------------


@pytest.mark.parametrize("trickle", [b"", b"X-Slow: y\r\n"])
def test_slow_loris_sockets_are_timed_out(server, trickle):
    """A client that never finishes its headers (sending nothing, or a header line now
    and then) is answered 408 and closed after header_timeout_s (1 s here)."""
    with socket.create_connection(("127.0.0.1", server.port)) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: loris\r\n" if trickle else b"")
        sock.settimeout(0.25)
        got, closed = b"", False
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and not closed:
            try:
                data = sock.recv(4096)
                got += data
                closed = not data
            except socket.timeout:
                pass
            except ConnectionResetError:
                closed = True
            if trickle and not closed:
                try:
                    sock.sendall(trickle)
                except OSError:
                    closed = True
        assert closed, "the server kept a socket that never finished its headers"
        assert got.startswith(b"HTTP/1.1 408"), got[:80]
    assert httpx.get(server.http + "/healthz").status_code == 200


# --- 7. shutdown ------------------------------------------------------------------------------------


def test_shutdown_flushes_what_it_can_says_what_it_sent_and_turns_new_connections_away(model_dir, tmp_path, rig,
                                                                                     hierarchy):
    srv = start_server(tmp_path, model_dir, env={"HANDPRIOR_SHUTDOWN_TIMEOUT_S": "2"})

    async def main():
        async with websockets.connect(srv.ws) as ws:
            # Many slow windows pending: more than two seconds of work.
            await ws.send(pack(open_msg("flood", hierarchy, steps=50, commit=5)))
            assert (await recv(ws))["type"] == "opened"
            for i in range(90):
                await ws.send(pack({"type": "frames", "session": "flood", "first_frame": i, "channels": [_row(rig)]}))
            msgs: list[dict] = [await until(ws, lambda m: m["type"] == "hands")]
            srv.proc.send_signal(signal.SIGTERM)
            code = None
            for _ in range(40):  # while the server drains, a new connection is accepted, then closed with 1013
                await asyncio.sleep(0.05)
                try:
                    async with websockets.connect(srv.ws, open_timeout=2) as late:
                        await late.recv()
                except websockets.ConnectionClosed as exc:
                    code = exc.rcvd.code if exc.rcvd else None
                    if code == 1013:
                        break  # (1001: it came in just before the drain began, and was drained)
                except (OSError, websockets.InvalidHandshake):
                    continue
            closed = await until(ws, lambda m: m["type"] == "closed", timeout=30, keep=msgs)
            with pytest.raises(websockets.ConnectionClosed) as exc:
                await recv(ws)
            return msgs, closed, code, exc.value.rcvd.code if exc.value.rcvd else None

    try:
        msgs, closed, late_code, final_code = run(main())
        srv.proc.wait(30)
    finally:
        srv.stop()
    assert late_code == 1013
    assert closed["reason"] == "server_shutdown" and closed["frames_received"] == 90
    sent = [f for m in msgs if m["type"] == "hands" for f in range(m["first_frame"], m["first_frame"] + m["count"])]
    assert sent == list(range(len(sent)))  # in order, once each
    assert closed["frames_sent"] == len(sent) <= 90  # what was really sent; the rest was dropped at the timeout
    assert final_code == 1001
    assert "Traceback" not in srv.log_text(), srv.log_text()


def test_json_never_carries_a_non_finite_number():
    """The encoder refuses NaN outright (allow_nan=False): the guards above are what keep
    it from ever being asked to."""
    from handprior_server import protocol as P

    with pytest.raises(ValueError):
        P.encode({"type": "hands", "rotations": [[[math.nan, 0, 0, 0]]]}, binary=False)


def test_an_abandoned_completion_frees_its_clip_without_a_gc_pass():
    """A cancelled completion's exception, its task and the lane's frame formed a cycle
    holding the whole clip until a full GC pass, which a busy server runs rarely:
    abandoned REST completions piled up (the chaos benchmark's RSS climbed steadily)."""
    import gc
    import weakref

    from server.rest import CompletionLane, _ClientGone

    class Gone:  # a request whose client has left
        async def is_disconnected(self) -> bool:
            return True

    class Clip:  # stands for the arrays and session a completion holds
        pass

    clip_ref = None

    def work(cancel):
        nonlocal clip_ref
        clip = Clip()
        clip_ref = weakref.ref(clip)
        while not cancel.wait(0.01):
            pass
        raise _ClientGone()

    async def main() -> None:
        lane = CompletionLane(running=1, waiting=0)
        lane.POLL_S = 0.01
        with pytest.raises(_ClientGone):
            await lane.run(Gone(), work)

    gc.disable()
    try:
        asyncio.run(main())
        assert clip_ref is not None and clip_ref() is None, "the abandoned clip is still held"
    finally:
        gc.enable()
