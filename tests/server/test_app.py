"""The app in process (Starlette TestClient over ASGI) with the real engine."""

from __future__ import annotations

import json

import msgpack
import numpy as np
import pytest

from handprior_runtime.core.bvh import BvhData, format_bvh, parse_bvh
from handprior_runtime.core.example_rigs import mixamo_rig
from handprior_runtime.engine.options import SessionOptions
from handprior_server import protocol as P
from handprior_server.app import create_app
from handprior_server.settings import Settings

from .helpers import TestClient, WebSocketDenialResponse, quiet_engine_factory
from .helpers import clip, header, model_dir  # noqa: F401  (fixtures)

MAX_FRAMES = 100
MAX_STEPS = 20  # the server's cap, below the trained schedule's 50


def short_clip(clip: BvhData, frames: int) -> BvhData:
    return BvhData(clip.joints, clip.frame_time, clip.motion[:frames])


@pytest.fixture(scope="module")
def client(model_dir):
    settings = Settings(model=model_dir, device="cpu", max_request_bytes=400_000, max_clip_frames=MAX_FRAMES,
                        max_sessions=4, max_steps=MAX_STEPS)
    with TestClient(create_app(settings, engine_factory=quiet_engine_factory)) as c:
        yield c


def test_health_ready_models(client):
    assert client.get("/healthz").json() == {"status": "ok"}
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json()["ready"] and r.json()["scheduler_running"]
    models = client.get("/v1/models").json()["models"]
    assert len(models) == 1
    m = models[0]
    assert m["parameters"] > 0 and "latent_dim" in m["config"] and m["licence"]
    assert m["compiled"]["prior"] == "none"  # the suite runs eagerly (conftest: HANDPRIOR_COMPILE=none)
    assert m["precision"] == "float32"  # and in float32 (conftest: HANDPRIOR_PRECISION)


def test_the_heap_of_startup_is_left_out_of_gc_passes(client):
    """A full GC pass over the model, torch and the app stalled everything 120-250 ms."""
    import gc

    assert gc.get_freeze_count() > 50_000


def test_openapi_documents_both_request_forms(client):
    schema = client.get("/openapi.json").json()
    op = schema["paths"]["/v1/complete"]["post"]
    assert set(op["requestBody"]["content"]) == {"text/plain", "application/json"}
    assert {"413", "422", "415"} <= set(op["responses"])
    assert "CompleteJsonRequest" in schema["components"]["schemas"]
    assert "RigIn" in schema["components"]["schemas"]
    assert "/healthz" in schema["paths"] and "/metrics" in schema["paths"]


def test_complete_bvh_text(client, clip):
    src = short_clip(clip, 40)
    r = client.post("/v1/complete?steps=2&seed=3", content=format_bvh(src), headers={"content-type": "text/plain"})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("text/plain")
    out = parse_bvh(r.text)
    assert out.num_frames == 40
    assert "left_thumb1" in out.names and "right_pinky3" in out.names
    # body channels come back unchanged
    for j, joint in enumerate(src.joints):
        if joint.name.startswith(("Hand_", "left_", "right_")):
            continue
        a = src.motion[:, src.channel_slices()[j]]
        b = out.motion[:, out.channel_slices()[out.names.index(joint.name)]]
        np.testing.assert_allclose(a, b, atol=1e-4)
    assert np.isfinite(out.motion).all()


def test_complete_json_channels_and_quaternions(client, clip, header):
    src = short_clip(clip, 20)
    body = {"rig": {"hierarchy": header}, "fps": clip.fps, "channels": src.motion.tolist(),
            "options": {"steps": 2, "commit": 10}}
    r = client.post("/v1/complete", json=body)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["frames"] == 20
    rot = np.asarray(out["rotations"])
    assert rot.shape == (20, len(out["hand_joints"]), 4)
    np.testing.assert_allclose(np.linalg.norm(rot, axis=-1), 1.0, atol=1e-4)
    J = len(clip.joints)
    q = np.zeros((5, J, 4))
    q[..., 0] = 1.0
    body = {"rig": {"hierarchy": header}, "root": [[0, 90, 0]] * 5, "rotations": q.tolist(),
            "options": {"steps": 1}}
    r = client.post("/v1/complete", json=body)
    assert r.status_code == 200, r.text
    assert r.json()["frames"] == 5


@pytest.mark.parametrize("case", ["bad_bvh", "steps", "query_type", "json_schema", "json_joints", "rig", "media"])
def test_complete_rejects_bad_input_with_422_or_415(client, clip, header, case):
    text = format_bvh(short_clip(clip, 10))
    if case == "bad_bvh":
        r = client.post("/v1/complete", content="HIERARCHY\nROOT x {", headers={"content-type": "text/plain"})
        code = "bad_bvh"
    elif case == "steps":
        r = client.post("/v1/complete?steps=0", content=text, headers={"content-type": "text/plain"})
        code = "bad_options"
    elif case == "query_type":
        r = client.post("/v1/complete?steps=many", content=text, headers={"content-type": "text/plain"})
        code = "invalid_request"
    elif case == "json_schema":
        r = client.post("/v1/complete", json={"rig": {}, "frames": 3})
        code = "invalid_request"
    elif case == "json_joints":
        q = np.zeros((2, 3, 4))
        q[..., 0] = 1
        r = client.post("/v1/complete", json={"rig": {"hierarchy": header}, "root": [[0, 0, 0]] * 2,
                                              "rotations": q.tolist()})
        code = "wrong_joint_count"
    elif case == "rig":
        r = client.post("/v1/complete", json={"rig": {"joints": [{"name": "a", "offset": [0, 0, 0]}]},
                                              "channels": [[0.0] * 6]})
        code = "bad_rig"
    else:
        r = client.post("/v1/complete", content=text, headers={"content-type": "image/png"})
        assert r.status_code == 415 and r.json()["error"] == "unsupported_media_type"
        return
    assert r.status_code == 422, r.text
    assert r.json()["error"] == code and r.json()["message"]


def test_complete_size_and_length_limits(client, clip):
    too_long = format_bvh(short_clip(clip, MAX_FRAMES + 1))
    r = client.post("/v1/complete", content=too_long, headers={"content-type": "text/plain"})
    assert r.status_code == 413 and r.json()["error"] == "clip_too_long"
    r = client.post("/v1/complete", content=b"x" * 400_001, headers={"content-type": "text/plain"})
    assert r.status_code == 413 and r.json()["error"] == "request_too_large"
    r = client.post("/v1/complete", json={"rig": {"hierarchy": "x"}, "channels": [[0.0]] * (MAX_FRAMES + 1)})
    assert r.status_code == 413 and r.json()["error"] == "clip_too_long"


def test_websocket_in_process_json_and_msgpack(client, clip, header):
    with client.websocket_connect("/v1/stream") as ws:
        ws.send_text(json.dumps({"type": "open", "session": "j", "rig": {"hierarchy": header}, "steps": 1,
                                 "commit": 5}))
        opened = json.loads(ws.receive_text())
        P.SERVER_MESSAGE.validate_python(opened)
        assert opened["type"] == "opened" and opened["num_channels"] == clip.motion.shape[1]
        ws.send_bytes(msgpack.packb({"type": "open", "session": "m", "rig": {"hierarchy": header}, "steps": 1,
                                     "commit": 5, "arrays": "f32"}))
        assert msgpack.unpackb(ws.receive_bytes())["type"] == "opened"
        for i in range(5):
            ws.send_text(json.dumps({"type": "frames", "session": "j", "first_frame": i,
                                     "channels": [clip.motion[i].tolist()]}))
        for i in range(5):
            ws.send_bytes(msgpack.packb({"type": "frames", "session": "m",
                                         "channels": clip.motion[i].astype("<f4").tobytes()}))
        got = {}
        while len(got) < 2:
            raw = ws.receive()
            msg = json.loads(raw["text"]) if raw.get("text") is not None else msgpack.unpackb(raw["bytes"])
            assert msg["type"] == "hands", msg
            P.SERVER_MESSAGE.validate_python(msg)
            got[msg["session"]] = msg
        assert got["j"]["first_frame"] == 0 and got["j"]["count"] == 5
        f32 = np.frombuffer(got["m"]["rotations"], "<f4").reshape(5, -1, 4)
        nested = np.asarray(got["j"]["rotations"])
        assert f32.shape == nested.shape == (5, len(opened["hand_joints"]), 4)
        np.testing.assert_allclose(np.linalg.norm(f32, axis=-1), 1.0, atol=1e-4)
        ws.send_text(json.dumps({"type": "close", "session": "j"}))
        assert json.loads(ws.receive_text())["type"] == "closed"


def test_options_reach_the_session_and_the_step_cap_is_the_settings(client, clip, header):
    with client.websocket_connect("/v1/stream") as ws:
        ws.send_text(json.dumps({"type": "open", "session": "e", "rig": {"hierarchy": header}, "steps": MAX_STEPS,
                                 "eta": 0.5, "blend": 0, "sampler": "ddim", "history_weight": 0.5}))
        opened = json.loads(ws.receive_text())
        assert opened["type"] == "opened", opened
        assert opened["options"]["eta"] == 0.5 and opened["options"]["blend"] == 0
        assert opened["options"]["history_weight"] == 0.5
        assert opened["options"]["steps"] == MAX_STEPS and opened["options"]["guidance"] == SessionOptions().guidance
        for bad, words in ((dict(steps=MAX_STEPS + 1), f"[1, {MAX_STEPS}]"), (dict(eta=2.0), "eta"),
                           (dict(blend=-1), "blend"), (dict(history_weight=2.5), "history_weight")):
            ws.send_text(json.dumps({"type": "open", "session": "x", "rig": {"hierarchy": header}, **bad}))
            err = json.loads(ws.receive_text())
            assert err["type"] == "error" and err["code"] == "bad_options" and words in err["message"], err
    text = format_bvh(short_clip(clip, 10))
    r = client.post(f"/v1/complete?steps={MAX_STEPS + 1}", content=text, headers={"content-type": "text/plain"})
    assert r.status_code == 422 and r.json()["error"] == "bad_options" and f"[1, {MAX_STEPS}]" in r.json()["message"]
    r = client.post("/v1/complete", json={"rig": {"hierarchy": header}, "channels": clip.motion[:5].tolist(),
                                          "options": {"steps": 1, "eta": 3.0}})
    assert r.status_code == 422 and r.json()["error"] == "bad_options" and "eta" in r.json()["message"]
    r = client.post("/v1/complete?history_weight=-1", content=text, headers={"content-type": "text/plain"})
    assert r.status_code == 422 and r.json()["error"] == "bad_options" and "history_weight" in r.json()["message"]
    r = client.post("/v1/complete?history_weight=0.5&steps=1&sampler=ddim", content=text,
                    headers={"content-type": "text/plain"})
    assert r.status_code == 200, r.text


def test_metrics_after_work(client):
    # Its own work (no shared data needed): a refused BVH, then a small completion on a rig built in code.
    assert client.post("/v1/complete", content="HIERARCHY\nROOT x {", headers={"content-type": "text/plain"}
                       ).status_code == 422
    rig = mixamo_rig()
    r = client.post("/v1/complete", json={"rig": {"hierarchy": format_bvh(rig)}, "fps": 24,
                                          "channels": np.zeros((5, rig.motion.shape[1])).tolist(),
                                          "options": {"steps": 1}})
    assert r.status_code == 200, r.text
    text = client.get("/metrics").text
    assert "handprior_batch_size_count" in text and "handprior_window_latency_seconds_bucket" in text
    assert "handprior_frames_per_second" in text and "handprior_queue_depth" in text
    assert 'handprior_errors_total{kind="bad_bvh"}' in text
    count = [line for line in text.splitlines() if line.startswith("handprior_batch_size_count")]
    assert float(count[0].split()[1]) > 0


@pytest.fixture(scope="module")
def keyed(model_dir):
    settings = Settings(model=model_dir, device="cpu", api_key="k3y")
    with TestClient(create_app(settings, engine_factory=quiet_engine_factory)) as c:
        yield c


def test_api_key_guards_rest_and_websocket(keyed):
    assert keyed.get("/healthz").status_code == 200
    assert keyed.get("/readyz").status_code == 200
    r = keyed.get("/v1/models")
    assert r.status_code == 401 and r.json()["error"] == "unauthorized"
    assert keyed.get("/v1/models", headers={"Authorization": "Bearer wrong"}).status_code == 401
    assert keyed.get("/v1/models", headers={"Authorization": "Bearer k3y"}).status_code == 200
    assert keyed.get("/v1/models", headers={"X-API-Key": "k3y"}).status_code == 200
    assert keyed.get("/metrics").status_code == 401
    assert keyed.post("/v1/complete", content="x").status_code == 401
    with pytest.raises(WebSocketDenialResponse):
        with keyed.websocket_connect("/v1/stream"):
            pass
    for kwargs in ({"headers": {"X-API-Key": "k3y"}}, {"url": "/v1/stream?api_key=k3y"}):
        url = kwargs.pop("url", "/v1/stream")
        with keyed.websocket_connect(url, **kwargs) as ws:
            ws.send_text(json.dumps({"type": "ping", "id": 1}))
            assert json.loads(ws.receive_text())["type"] == "pong"
    schema = keyed.get("/openapi.json").json()
    assert schema["paths"]["/v1/models"]["get"].get("security")
