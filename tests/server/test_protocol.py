"""Protocol models, codecs and settings: no engine, no server."""

from __future__ import annotations

import json
import math

import msgpack
import numpy as np
import pytest

from handprior_server import protocol as P
from handprior_server.settings import Settings, is_loopback


def test_msgpack_and_json_decode_to_the_same_message():
    msg = {"type": "frames", "session": "a", "first_frame": 3, "root": [[0.0, 1.0, 2.0]],
           "rotations": [[[1.0, 0.0, 0.0, 0.0]]]}
    a = P.parse(P.decode(msgpack.packb(msg)))
    b = P.parse(P.decode(json.dumps(msg)))
    assert a == b and isinstance(a, P.FramesMsg) and a.first_frame == 3


@pytest.mark.parametrize("payload", [b"\xc1", b"\x92\x01", "{not json", "[1, 2]", "42", b"\x93\x01\x02\x03"])
def test_undecodable_or_non_map_is_malformed(payload):
    with pytest.raises(P.ProtocolError) as e:
        P.parse(P.decode(payload))
    assert e.value.code == "malformed" and e.value.message


def test_unknown_type_and_missing_type():
    with pytest.raises(P.ProtocolError) as e:
        P.parse({"type": "teleport"})
    assert e.value.code == "unknown_type" and "teleport" in e.value.message
    with pytest.raises(P.ProtocolError) as e:
        P.parse({"session": "a"})
    assert e.value.code == "malformed"


def test_schema_violations_name_the_field():
    with pytest.raises(P.ProtocolError) as e:
        P.parse({"type": "open", "rig": {"hierarchy": "x"}, "commit": "many"})
    assert e.value.code == "malformed" and "commit" in e.value.message
    with pytest.raises(P.ProtocolError) as e:
        P.parse({"type": "frames", "session": "a", "bogus": 1})
    assert "bogus" in e.value.message
    with pytest.raises(P.ProtocolError):
        P.parse({"type": "open", "session": "has space", "rig": {}})


def test_binary_arrays_are_msgpack_only():
    # A JSON string where a binary array may stand is not silently taken as bytes.
    with pytest.raises(P.ProtocolError):
        P.parse(P.decode(json.dumps({"type": "frames", "channels": "AAAA"})))
    m = P.parse(P.decode(msgpack.packb({"type": "frames", "channels": np.zeros(6, "<f4").tobytes()},
                                       use_bin_type=True)))
    form, (values,) = P.frames_from_message(m, 2, 3)
    assert form == "channels" and values.shape == (2, 3)


def test_frames_shapes():
    m = P.FramesMsg(type="frames", root=[[0, 0, 0], [1, 1, 1]], rotations=[[[1, 0, 0, 0]] * 5] * 2)
    form, (root, rots) = P.frames_from_message(m, 5, 0)
    assert form == "quaternions" and root.shape == (2, 3) and rots.shape == (2, 5, 4)
    # binary: T from root, J from the rotation count
    m = P.FramesMsg(type="frames", root=np.zeros(6, "<f4").tobytes(), rotations=np.zeros(2 * 7 * 4, "<f4").tobytes())
    _, (root, rots) = P.frames_from_message(m, 7, 0)
    assert rots.shape == (2, 7, 4)
    bad = [
        P.FramesMsg(type="frames", root=[[0, 0, 0]], rotations=[[[1, 0, 0]]]),  # 3-component quaternion
        P.FramesMsg(type="frames", root=[[0, 0, 0]], rotations=[[[1, 0, 0, 0]], [[1, 0, 0, 0]]]),  # T mismatch
        P.FramesMsg(type="frames", root=[[0, 0, 0]], rotations=[[[1, 0, 0, 0], [1, 0]]]),  # ragged
        P.FramesMsg(type="frames", root=[[0, 0, 0]]),  # no rotations
        P.FramesMsg(type="frames"),
        P.FramesMsg(type="frames", channels=[[1.0]], root=[[0, 0, 0]]),  # both forms
        P.FramesMsg(type="frames", channels=[]),
        P.FramesMsg(type="frames", channels=b"abc"),  # not whole float32s
    ]
    for m in bad:
        with pytest.raises(P.ProtocolError) as e:
            P.frames_from_message(m, 1, 3)
        assert e.value.code in ("bad_frame", "wrong_joint_count"), m


def test_nan_passes_the_codec_for_the_engine_to_refuse():
    # JSON's NaN literal and msgpack floats both carry NaN; the engine reports 'non_finite'.
    m = P.parse(P.decode('{"type":"frames","channels":[[NaN, 1.0]]}'))
    _, (values,) = P.frames_from_message(m, 0, 2)
    assert math.isnan(values[0, 0])


def test_encode_round_trip_and_reply_models():
    hands = {"type": "hands", "session": "a", "first_frame": 0, "count": 1,
             "rotations": np.ones((1, 2, 4), np.float32)}
    back = msgpack.unpackb(P.encode(hands, binary=True))
    assert back["rotations"] == [[[1.0] * 4] * 2]
    assert json.loads(P.encode(hands, binary=False))["count"] == 1
    P.SERVER_MESSAGE.validate_python(back)
    with pytest.raises(ValueError):
        P.encode({"x": float("nan")}, binary=False)  # JSON replies never carry NaN


def test_every_error_code_is_documented():
    from pathlib import Path

    text = (Path(P.__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    for code in P.ERROR_CODES:
        assert f"`{code}`" in text, code
    for kind in P.CLIENT_TYPES:
        assert f'"type": "{kind}"' in text, kind


def test_every_options_model_derives_from_the_one_options_model():
    """The websocket 'open', both REST request forms, the Python client and the
    docs take each option's default from engine.options.SessionOptions."""
    import inspect
    import re
    from pathlib import Path

    from handprior_client import Client
    from handprior_runtime.engine import options as O
    from handprior_server import rest

    for name in P.STREAM_OPTIONS:
        assert P.OpenMsg.model_fields[name].default == O.default(name), name
    for model in (rest.CompleteOptions, rest.CompleteQuery):
        for name in rest.CLIP_OPTIONS:
            want = O.BATCH_COMMIT if name == "commit" else O.default(name)
            assert model.model_fields[name].default == want, (model, name)
    assert rest.CompleteJsonRequest.model_fields["fps"].default == O.DEFAULTS.fps
    params = inspect.signature(Client.open).parameters
    for name in P.STREAM_OPTIONS:
        assert params[name].default == O.default(name), name
    # Every stream option is in docs/protocol.md's 'open' table, with its default.
    text = (Path(P.__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    for name in P.STREAM_OPTIONS:
        row = re.search(rf"^\| `{name}` \| [^|]+ \| ([^|]+) \|", text, re.MULTILINE)
        assert row, name
        documented = row.group(1).strip().strip('`"')
        assert documented == str(O.default(name)) or float(documented) == O.default(name), (name, documented)


def test_open_options_are_checked_by_the_engine_rules():
    # Types are the schema's (malformed); ranges are SessionOptions.validate's (bad_options).
    ok = P.parse({"type": "open", "rig": {"hierarchy": "x"}, "eta": 0.25, "blend": 3})
    opts = ok.session_options(max_pending=100)
    assert (opts.eta, opts.blend, opts.max_pending, opts.commit) == (0.25, 3, 100, 15)
    with pytest.raises(P.ProtocolError) as e:
        P.parse({"type": "open", "rig": {"hierarchy": "x"}, "sampler": "euler"})
    assert e.value.code == "malformed" and "sampler" in e.value.message
    from handprior_runtime.engine.session import SessionError

    with pytest.raises(SessionError) as err:
        P.parse({"type": "open", "rig": {"hierarchy": "x"}, "commit": 0}).session_options(100).validate()
    assert err.value.code == "bad_options" and "commit" in err.value.message


def test_the_step_cap_setting_cannot_pass_the_trained_schedule():
    from pydantic import ValidationError

    from handprior_runtime.core.constants import DIFFUSION_STEPS

    assert Settings().max_steps == DIFFUSION_STEPS
    with pytest.raises(ValidationError):
        Settings(max_steps=DIFFUSION_STEPS + 1)


def test_settings_from_environment(monkeypatch):
    monkeypatch.setenv("HANDPRIOR_MAX_SESSIONS", "7")
    monkeypatch.setenv("HANDPRIOR_API_KEY", "s3cret")
    monkeypatch.setenv("HANDPRIOR_DEVICE", "cpu")
    s = Settings()
    assert s.max_sessions == 7 and s.key == "s3cret" and s.device == "cpu"
    assert "s3cret" not in repr(s)
    assert Settings(max_sessions=3).max_sessions == 3  # explicit (CLI) beats the environment
    monkeypatch.setenv("HANDPRIOR_API_KEY", "")
    assert Settings().key is None


def test_public_bind_needs_a_key_or_explicit_consent(monkeypatch):
    monkeypatch.delenv("HANDPRIOR_API_KEY", raising=False)
    monkeypatch.delenv("HANDPRIOR_ALLOW_PUBLIC", raising=False)
    Settings(host="127.0.0.1").check_bind()
    Settings(host="::1").check_bind()
    Settings(host="localhost").check_bind()
    with pytest.raises(ValueError, match="API key"):
        Settings(host="0.0.0.0").check_bind()
    Settings(host="0.0.0.0", api_key="k").check_bind()
    Settings(host="0.0.0.0", allow_public=True).check_bind()
    monkeypatch.setenv("HANDPRIOR_ALLOW_PUBLIC", "1")
    Settings(host="0.0.0.0").check_bind()
    assert is_loopback("127.0.0.2") and not is_loopback("10.0.0.1") and not is_loopback("example.org")


def test_serve_cli_refuses_public_bind_without_key(monkeypatch, capsys):
    from handprior_runtime.cli import main

    monkeypatch.delenv("HANDPRIOR_API_KEY", raising=False)
    monkeypatch.delenv("HANDPRIOR_ALLOW_PUBLIC", raising=False)
    assert main(["serve", "--host", "0.0.0.0"]) == 2
    assert "API key" in capsys.readouterr().err


def test_dockerfile_runs_the_documented_commands(monkeypatch, capsys):
    """Docker cannot run here: check that its steps are the README's install command
    and a `handprior serve` command line that this CLI accepts, and that it is refused
    without a key as documented."""
    from pathlib import Path

    from handprior_runtime.cli import main

    text = (Path(__file__).resolve().parents[2] / "Dockerfile").read_text()
    steps = [line for line in text.splitlines() if line and not line.startswith("#")]
    assert "RUN pip install --no-cache-dir ." in steps
    cmd = json.loads(next(s for s in steps if s.startswith("CMD "))[4:])
    assert cmd[:2] == ["handprior", "serve"] and "0.0.0.0" in cmd
    monkeypatch.delenv("HANDPRIOR_API_KEY", raising=False)
    monkeypatch.delenv("HANDPRIOR_ALLOW_PUBLIC", raising=False)
    assert main(cmd[1:]) == 2  # refused: no key
    assert "HANDPRIOR_API_KEY" in capsys.readouterr().err


def test_serve_cli_names_a_missing_model(capsys):
    from handprior_runtime.cli import main

    assert main(["serve", "--model", "/nonexistent/model"]) == 2
    assert "/nonexistent/model" in capsys.readouterr().err
