"""A real `handprior serve` in a subprocess on a free loopback port, driven by the
real `websockets` client (and the handprior_client library and CLI)."""

from __future__ import annotations

import importlib.util
import json
import math
import signal

import httpx
import numpy as np
import pytest
import websockets

from handprior_runtime.core.bvh import BvhData, read_bvh, write_bvh

from .helpers import REPO, check_hands, identity_frames, open_msg, pack, recv, run, start_server, until
from .helpers import clip, header, model_dir  # noqa: F401  (fixtures)

MAX_PENDING = 90
MAX_MESSAGE = 64 * 1024
MAX_SESSIONS = 6


@pytest.fixture(scope="module")
def server(model_dir, tmp_path_factory):
    srv = start_server(tmp_path_factory.mktemp("live"), model_dir, env={
        "HANDPRIOR_MAX_SESSIONS": str(MAX_SESSIONS), "HANDPRIOR_MAX_PENDING_FRAMES": str(MAX_PENDING),
        "HANDPRIOR_MAX_MESSAGE_BYTES": str(MAX_MESSAGE)})
    yield srv
    srv.stop()
    assert "Traceback" not in srv.log_text(), srv.log_text()


def test_health_and_models_over_http(server):
    assert httpx.get(server.http + "/healthz").json() == {"status": "ok"}
    assert httpx.get(server.http + "/readyz").json()["ready"] is True
    assert httpx.get(server.http + "/v1/models").json()["models"][0]["parameters"] > 0
    assert "handprior_sessions" in httpx.get(server.http + "/metrics").text


def test_several_characters_on_one_connection(server, clip, header):
    """Three sessions (channels, quaternions, JSON) interleaved and pipelined."""
    J = len(clip.joints)
    N = 23

    async def main():
        async with websockets.connect(server.ws) as ws:
            await ws.send(pack(open_msg("a", header)))
            await ws.send(pack(open_msg("b", header, commit=7, seed=5)))
            await ws.send(json.dumps(open_msg("c", header, commit=3)))
            opened = [await recv(ws) for _ in range(3)]
            assert [o["type"] for o in opened] == ["opened"] * 3, opened
            assert [o["session"] for o in opened] == ["a", "b", "c"]
            root, rots = identity_frames(1, J)
            for i in range(N):  # all sent before reading anything back
                await ws.send(pack({"type": "frames", "session": "a", "first_frame": i,
                                    "channels": clip.motion[i].astype("<f4").tobytes()}))
                await ws.send(pack({"type": "frames", "session": "b", "root": root, "rotations": rots}))
                await ws.send(json.dumps({"type": "frames", "session": "c", "first_frame": i,
                                          "channels": [clip.motion[i].tolist()]}))
            for sid in "abc":
                await ws.send(pack({"type": "close", "session": sid}))
            msgs: list[dict] = []
            closed = {}
            while len(closed) < 3:
                m = await recv(ws)
                msgs.append(m)
                if m["type"] == "closed":
                    closed[m["session"]] = m
                assert m["type"] in ("hands", "closed"), m
            return msgs, closed

    msgs, closed = run(main())
    for sid in "abc":
        check_hands(msgs, sid, N)
        assert closed[sid]["reason"] == "client"
        assert closed[sid]["frames_received"] == closed[sid]["frames_sent"] == N
    # hands come before their session's 'closed'
    for sid in "abc":
        last_hands = max(k for k, m in enumerate(msgs) if m["type"] == "hands" and m["session"] == sid)
        assert last_hands < msgs.index(closed[sid])


def test_bad_input_gets_typed_errors_and_nothing_else_breaks(server, clip, header):
    J = len(clip.joints)
    C = clip.motion.shape[1]

    async def main():
        async with websockets.connect(server.ws) as ws:
            # a message before any open
            await ws.send(pack({"type": "frames", "session": "ok", "channels": [clip.motion[0].tolist()]}))
            e = await recv(ws)
            assert (e["type"], e["code"]) == ("error", "not_open"), e
            await ws.send(pack({"type": "flush"}))
            assert (await recv(ws))["code"] == "not_open"

            await ws.send(pack(open_msg("ok", header)))
            assert (await recv(ws))["type"] == "opened"
            sent = 0

            async def good(n: int = 1):
                nonlocal sent
                for _ in range(n):
                    await ws.send(pack({"type": "frames", "session": "ok", "first_frame": sent,
                                        "channels": [clip.motion[sent].tolist()]}))
                    sent += 1

            await good(3)
            others: list[dict] = []

            async def expect(code: str, payload, **fields) -> dict:
                await ws.send(payload)
                e = await until(ws, lambda m: m["type"] == "error", keep=others)
                assert e["code"] == code, e
                assert e["message"]
                for k, v in fields.items():
                    assert e.get(k) == v, (k, e)
                await good()  # the healthy session goes on
                return e

            await expect("malformed", b"\xc1\x00\xff")
            await expect("malformed", "{this is not json")
            await expect("malformed", pack([1, 2, 3]))
            await expect("unknown_type", pack({"type": "teleport"}))
            await expect("malformed", pack({"type": "frames", "session": "ok", "colour": "red"}))
            await expect("unknown_session", pack({"type": "frames", "session": "ghost",
                                                  "channels": [clip.motion[0].tolist()]}), session="ghost")
            root, rots = identity_frames(1, J - 1)
            await expect("wrong_joint_count", pack({"type": "frames", "session": "ok", "root": root,
                                                    "rotations": rots}), session="ok")
            await expect("wrong_joint_count", pack({"type": "frames", "session": "ok",
                                                    "channels": [[0.0] * (C + 2)]}))
            nan = clip.motion[0].copy()
            nan[5] = math.nan
            await expect("non_finite", pack({"type": "frames", "session": "ok", "channels": [nan.tolist()]}))
            inf_row = ", ".join(["Infinity"] + ["0"] * (C - 1))
            await expect("non_finite", '{"type": "frames", "session": "ok", "channels": [[%s]]}' % inf_row)
            root, rots = identity_frames(1, J)
            rots[0][3] = [0, 0, 0, 0]
            await expect("bad_frame", pack({"type": "frames", "session": "ok", "root": root, "rotations": rots}))
            await expect("bad_frame", pack({"type": "frames", "session": "ok", "channels": [[1.0], [1.0, 2.0]]}))
            e = await expect("out_of_order", pack({"type": "frames", "session": "ok", "first_frame": sent + 5,
                                                   "channels": [clip.motion[0].tolist()]}))
            assert e["expected_frame"] == sent - 1  # good() ran after the error was produced
            e = await expect("out_of_order", pack({"type": "frames", "session": "ok", "first_frame": 0,
                                                   "channels": [clip.motion[0].tolist()]}))
            big = np.zeros((MAX_MESSAGE // (4 * C) + 2, C)).astype("<f4").tobytes()  # just over the limit
            await expect("message_too_large", pack({"type": "frames", "session": "ok", "channels": big}))
            await expect("duplicate_session", pack(open_msg("ok", header)), session="ok")
            await expect("bad_rig", pack(open_msg("r", "HIERARCHY\nROOT only\n{\n OFFSET 0 0 0\n}\n")))
            await expect("bad_options", pack(open_msg("o", header, commit=0)))
            await expect("bad_options", pack(open_msg("o", header, steps=1000)))
            await expect("bad_control", pack({"type": "set_controls", "session": "ok", "attributes": {"happy": 1.0}}),
                         session="ok", request="set_controls")
            await expect("bad_control", pack(open_msg("bad", header, controls={"attributes": {"happy": 1.0}})),
                         session="bad", request="open")  # refused whole: nothing opens
            # open with initial controls: opened with them
            await ws.send(pack(open_msg("ctl", header, controls={"attributes": {"fist": 0.5}})))
            o = await until(ws, lambda m: m.get("session") == "ctl", keep=others)
            assert o["type"] == "opened" and o["controls"]["attributes"] == {"fist": 0.5}
            await ws.send(pack({"type": "close", "session": "ctl"}))
            assert (await until(ws, lambda m: m.get("session") == "ctl", keep=others))["type"] == "closed"
            await expect("closed", pack({"type": "frames", "session": "ctl", "channels": [clip.motion[0].tolist()]}))
            # several sessions open now? no: only "ok", so 'session' may be left out
            await ws.send(pack({"type": "frames", "first_frame": sent, "channels": [clip.motion[sent].tolist()]}))
            sent += 1
            await ws.send(pack({"type": "ping", "id": "x"}))
            assert (await until(ws, lambda m: m["type"] == "pong", keep=others))["id"] == "x"
            await ws.send(pack({"type": "close", "session": "ok"}))
            closed = await until(ws, lambda m: m["type"] == "closed", keep=others)
            assert closed["frames_sent"] == sent
            check_hands(others, "ok", sent)
            assert not [m for m in others if m["type"] == "error"]

    run(main(), timeout=120)
    # the server is still fine
    assert httpx.get(server.http + "/readyz").status_code == 200
    text = httpx.get(server.http + "/metrics").text
    assert 'handprior_errors_total{kind="non_finite"}' in text


def test_backpressure_refuses_and_loses_nothing(server, clip, header):
    """A session sending far faster than served is told so; what was accepted all comes back."""

    async def main():
        async with websockets.connect(server.ws) as ws:
            # Whole windows (commit 45) of 10 steps: frames arrive far faster than one window
            # is generated, yet the flush at close takes seconds, not the close grace of 30.
            await ws.send(pack(open_msg("fast", header, steps=10, commit=45)))
            opened = await recv(ws)
            assert opened["max_pending"] == MAX_PENDING
            for i in range(200):
                await ws.send(pack({"type": "frames", "session": "fast", "first_frame": i,
                                    "channels": clip.motion[i % len(clip.motion)].astype("<f4").tobytes()}))
            await ws.send(pack({"type": "close", "session": "fast"}))
            msgs = []
            while True:
                m = await recv(ws, timeout=60)
                msgs.append(m)
                if m["type"] == "closed":
                    return msgs

    msgs = run(main(), timeout=120)
    errors = [m for m in msgs if m["type"] == "error"]
    bp = [e for e in errors if e["code"] == "backpressure"]
    assert bp, "no backpressure at 200 frames against a limit of 60"
    assert {e["code"] for e in errors} <= {"backpressure", "out_of_order"}
    first = bp[0]
    assert first["pending"] + first["count"] > first["max_pending"] == MAX_PENDING
    accepted = msgs[-1]["frames_received"]
    assert accepted == first["first_frame"] >= MAX_PENDING - 1
    check_hands(msgs, "fast", accepted)


def test_session_limit(server, header):
    async def main():
        async with websockets.connect(server.ws) as a, websockets.connect(server.ws) as b:
            for k in range(MAX_SESSIONS):
                ws = a if k % 2 else b
                await ws.send(pack(open_msg(f"s{k}", header)))
                assert (await recv(ws))["type"] == "opened"
            await a.send(pack(open_msg("extra", header)))
            e = await recv(a)
            assert e["code"] == "too_many_sessions" and str(MAX_SESSIONS) in e["message"]
            await a.send(pack({"type": "close", "session": "s1"}))
            assert (await recv(a))["type"] == "closed"
            await a.send(pack(open_msg("extra", header)))
            assert (await recv(a))["type"] == "opened"
        # disconnecting frees the sessions
        async with websockets.connect(server.ws) as c:
            await c.send(pack(open_msg("after", header)))
            assert (await recv(c))["type"] == "opened"

    run(main())


def test_client_library_and_stream_cli(server, tmp_path, clip, header):
    from handprior_client import Client

    from handprior_runtime.cli import main as handprior_main

    def stream_main(argv):  # `handprior stream ...`
        return handprior_main(["stream"] + argv)

    short = tmp_path / "short.bvh"
    write_bvh(short, BvhData(clip.joints, clip.frame_time, clip.motion[:40]))
    out = tmp_path / "out.bvh"
    assert stream_main([str(short), "--url", server.ws, "-o", str(out), "--commit", "10", "--steps", "1"]) == 0
    done = read_bvh(out)
    assert done.num_frames == 40
    assert {"left_thumb1", "left_thumb3", "right_pinky3"} <= set(done.names)
    src = read_bvh(short)
    for j, joint in enumerate(src.joints):  # the body is untouched
        if not joint.name.startswith("Hand_"):
            np.testing.assert_allclose(src.motion[:, src.channel_slices()[j]],
                                       done.motion[:, done.channel_slices()[done.names.index(joint.name)]], atol=1e-4)

    async def lib():
        async with Client.connect(server.ws, encoding="json") as client:
            s = await client.open({"hierarchy": header}, commit=5, steps=1)
            await s.send_channels(clip.motion[:12])
            ack = await s.set_controls(attributes={"fist": 0.8})
            assert ack["type"] == "controls_set" and ack["controls"]["attributes"] == {"fist": 0.8}
            await s.flush()
            frames = []
            async for ev in s.events():
                if ev["type"] == "hands":
                    frames.append(ev["first_frame"])
                if ev["type"] == "flushed":
                    break
            assert ev["next_frame"] == 12 and frames[0] == 0
            assert not s.errors
            assert (await s.close())["reason"] == "client"
            assert await client.ping() < 5

    run(lib())


def test_short_load_loses_and_duplicates_nothing(server, real_bvh):
    report = _load(server, real_bvh, clients=4, seconds=3.0)
    assert report["lost"] == 0 and report["duplicated"] == 0
    assert all(r["in_order"] and not r["errors"] and r["closed"] == "client" for r in report["per_client"])


def _load(server, clip, clients: int, seconds: float) -> dict:
    """ws_load's clients streaming ``clip`` (the shared data's: the fixture skips without it)."""
    spec = importlib.util.spec_from_file_location("ws_load", REPO / "benchmarks" / "ws_load.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    report = run(mod.run_load(server.ws, clients, seconds, steps=2, clip=clip), timeout=seconds * 20 + 120)
    print(json.dumps({k: v for k, v in report.items() if k != "per_client"}))
    return report


@pytest.mark.slow
def test_load_16_clients_20_seconds(model_dir, tmp_path_factory, real_bvh):
    srv = start_server(tmp_path_factory.mktemp("load"), model_dir, env={"HANDPRIOR_MAX_SESSIONS": "32"})
    try:
        report = _load(srv, real_bvh, clients=16, seconds=20.0)
    finally:
        srv.stop()
    assert report["lost"] == 0 and report["duplicated"] == 0
    assert all(r["in_order"] and not r["errors"] for r in report["per_client"])


def test_idle_eviction_and_graceful_shutdown(model_dir, tmp_path_factory, clip, header):
    srv = start_server(tmp_path_factory.mktemp("idle"), model_dir, env={"HANDPRIOR_IDLE_TIMEOUT_S": "1"})

    async def idle():
        async with websockets.connect(srv.ws) as ws:
            await ws.send(pack(open_msg("sleepy", header, commit=45)))
            assert (await recv(ws))["type"] == "opened"
            for i in range(3):
                await ws.send(pack({"type": "frames", "channels": [clip.motion[i].tolist()]}))
            msgs = []
            closed = await until(ws, lambda m: m["type"] == "closed", timeout=10, keep=msgs)
            assert closed["reason"] == "idle_timeout"
            check_hands(msgs, "sleepy", 3)  # flushed before eviction

    async def shutdown():
        async with websockets.connect(srv.ws) as ws:
            await ws.send(pack(open_msg("last", header, commit=45)))
            assert (await recv(ws))["type"] == "opened"
            for i in range(20):
                await ws.send(pack({"type": "frames", "channels": [clip.motion[i].tolist()]}))
            await ws.send(pack({"type": "ping"}))
            await until(ws, lambda m: m["type"] == "pong")
            srv.proc.send_signal(signal.SIGTERM)
            msgs = []
            closed = await until(ws, lambda m: m["type"] == "closed", timeout=30, keep=msgs)
            assert closed["reason"] == "server_shutdown"
            check_hands(msgs, "last", 20)  # pending frames flushed, not dropped
            with pytest.raises(websockets.ConnectionClosed) as exc:
                await recv(ws)
            assert exc.value.rcvd is not None and exc.value.rcvd.code == 1001

    try:
        run(idle())
        run(shutdown())
        srv.proc.wait(30)
    finally:
        srv.stop()
    assert "Traceback" not in srv.log_text(), srv.log_text()


def test_api_key_on_a_real_server(model_dir, tmp_path_factory):
    srv = start_server(tmp_path_factory.mktemp("key"), model_dir,
                       env={"HANDPRIOR_API_KEY": "sesame"})

    async def main():
        with pytest.raises(websockets.InvalidStatus) as e:
            async with websockets.connect(srv.ws):
                pass
        assert e.value.response.status_code == 401
        async with websockets.connect(srv.ws, additional_headers={"Authorization": "Bearer sesame"}) as ws:
            await ws.send(pack({"type": "hello"}))
            assert (await recv(ws))["protocol"] == 1
        async with websockets.connect(srv.ws + "?api_key=sesame") as ws:
            await ws.send(pack({"type": "ping"}))
            assert (await recv(ws))["type"] == "pong"

    try:
        run(main())
        assert httpx.get(srv.http + "/v1/models").status_code == 401
        assert httpx.get(srv.http + "/v1/models", headers={"X-API-Key": "sesame"}).status_code == 200
        assert httpx.get(srv.http + "/healthz").status_code == 200
    finally:
        srv.stop()


@pytest.mark.requires_cuda
def test_load_on_cuda(model_dir, tmp_path_factory, real_bvh):
    srv = start_server(tmp_path_factory.mktemp("cuda"), model_dir,
                       env={"HANDPRIOR_DEVICE": "cuda", "HANDPRIOR_MAX_SESSIONS": "32"})
    try:
        report = _load(srv, real_bvh, clients=16, seconds=5.0)
    finally:
        srv.stop()
    assert report["lost"] == 0 and report["duplicated"] == 0
