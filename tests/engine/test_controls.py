"""Per-session controls in the batched engine, on a real (untrained) tiny prior with
adapters whose gates are open: mixed controls share one denoiser call and stay
batch-invariant, sessions without controls are the prior exactly, new controls apply
from the next window, bad controls are refused and change nothing."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from handprior_runtime.core.bvh import read_bvh
from handprior_runtime.engine.control_adapters import load_controls
from handprior_runtime.engine.controls import ControlRequest, SessionControls, parse_attribute_flags
from handprior_runtime.engine.core import Engine, EngineConfig
from handprior_runtime.engine.session import RigSpec, SessionError, SessionOptions
from handprior_runtime.model import adapters as ad
from handprior_runtime.model.checkpoint import load_checkpoint


def _open_adapter(prior, kind: str, seed: int) -> ad.ControlAdapter:
    """An adapter with open gates and weights large enough that a control visibly moves the hands."""
    torch.manual_seed(seed)
    a = ad.ControlAdapter(ad.AdapterConfig.for_prior(kind, prior.config)).eval()
    with torch.no_grad():
        for p in a.parameters():
            p.normal_(0, 0.3)
        a.gamma.fill_(0.8)
    return a


@pytest.fixture(scope="module")
def adapter_dirs(tiny_checkpoint, tmp_path_factory):
    loaded = load_checkpoint(tiny_checkpoint)
    out = tmp_path_factory.mktemp("adapters")
    return tuple(str(ad.save_adapter(out / kind, _open_adapter(loaded.model, kind, seed), loaded.meta["checksum"]))
                 for seed, kind in enumerate(ad.KINDS))


@pytest.fixture(scope="module")
def engine(tiny_checkpoint, adapter_dirs, one_thread):
    return Engine(load_checkpoint(tiny_checkpoint), EngineConfig(backend="torch", max_wait_ms=0.0, adapters=adapter_dirs))


@pytest.fixture(scope="module")
def clip(real_bvh):
    return read_bvh(real_bvh)


@pytest.fixture(scope="module")
def rig(real_bvh):
    return RigSpec(preset="bandai", hierarchy=real_bvh.read_text().split("MOTION")[0])


def _text(engine, seed: int, guidance: float = 2.0) -> SessionControls:
    """A text control with a given embedding (the engine's input after the text encoder)."""
    v = np.random.default_rng(seed).normal(size=ad.TEXT_EMBED_DIM).astype(np.float32)
    return SessionControls({}, f"prompt {seed}", guidance, {"text": v / np.linalg.norm(v)})


def _stream(engine, rig, clip, plans, T=90, offset=0):
    """Sessions with the given (seed, controls) side by side, fed in step so their windows share
    batches; returns each session's hands (T, H, 4)."""
    sessions = []
    for seed, controls in plans:
        got: list = []
        s = engine.open_session(rig, SessionOptions(commit=15, steps=3, seed=seed), got.append, controls=controls)
        sessions.append((s, got))
    for a in range(0, T, 15):
        for k, (s, _) in enumerate(sessions):
            lo = a + offset + 11 * k
            s.push_channels(clip.motion[lo : lo + 15])
        engine.run_until_idle()
    for s, _ in sessions:
        engine.close_session(s.id)
    return [np.concatenate([f.rotations for f in got]) for _, got in sessions]


def test_mixed_controls_in_one_batch_are_batch_invariant(engine, rig, clip):
    body_guidance = SessionOptions().guidance
    fist = engine.resolve_controls(ControlRequest({"fist": 0.9}, guidance=body_guidance))  # no body-only row
    both = SessionControls({"spread_left": 0.2}, "prompt 7", 3.0,
                           {**engine.resolve_controls(ControlRequest({"spread_left": 0.2})).vectors,
                            **_text(engine, 7).vectors})
    plans = [(5, fist), (6, _text(engine, 1)), (7, both), (8, None)]
    calls_before = len(engine.stats()["batch_sizes"])
    crowd = _stream(engine, rig, clip, plans)
    assert max(engine.stats()["batch_sizes"][calls_before:] or [0]) == len(plans)  # they did share calls
    for k, plan in enumerate(plans):
        alone = _stream(engine, rig, clip, [plan], offset=11 * k)[0]
        np.testing.assert_allclose(crowd[k], alone, atol=1e-4)
    # The other sessions' controls changed: session 0's hands did not.
    swapped = _stream(engine, rig, clip, [(5, fist), (6, None), (7, _text(engine, 2)), (8, both)])
    np.testing.assert_allclose(swapped[0], crowd[0], atol=1e-4)
    # ... while the controls themselves do change a session's hands.
    plain = _stream(engine, rig, clip, [(5, None)])[0]
    assert np.abs(plain - crowd[0]).max() > 1e-3
    assert np.abs(swapped[2] - crowd[2]).max() > 1e-3


def test_without_controls_the_adapters_cost_nothing_and_change_nothing(tiny_checkpoint, engine, rig, clip):
    bare = Engine(load_checkpoint(tiny_checkpoint), EngineConfig(backend="torch", max_wait_ms=0.0, adapters=()))
    assert not bare.model_info["controls"]["available"]
    plans = [(3, None), (4, None)]
    np.testing.assert_array_equal(np.stack(_stream(engine, rig, clip, plans)), np.stack(_stream(bare, rig, clip, plans)))


def test_new_controls_apply_from_the_next_window(engine, rig, clip):
    def run(switch: bool):
        got: list = []
        s = engine.open_session(rig, SessionOptions(commit=15, steps=3, seed=9), got.append)
        s.push_channels(clip.motion[:30])
        engine.run_until_idle()
        ack = engine.set_controls(s.id, ControlRequest({"fist": 1.0}) if switch else None)
        s.push_channels(clip.motion[30:75])
        engine.run_until_idle()
        engine.close_session(s.id)
        return ack, np.concatenate([f.rotations for f in got])

    ack, controlled = run(True)
    _, plain = run(False)
    assert (ack.window, ack.first_frame) == (2, 30)  # windows 0 and 1 (frames 0-29) were done
    assert ack.controls.describe() == {"attributes": {"fist": 1.0}, "text": None, "guidance": 2.0}
    np.testing.assert_array_equal(controlled[:30], plain[:30])  # earlier windows untouched
    assert np.abs(controlled[30:] - plain[30:]).max() > 1e-3


def test_controls_taken_back_before_the_next_window_change_nothing(engine, rig, clip):
    # A switch eases the next window off its history (CONTROL_SWITCH_HISTORY_WEIGHT);
    # controls set and set back before that window are no switch.
    def run(*controls):
        got: list = []
        s = engine.open_session(rig, SessionOptions(commit=15, steps=3, seed=9), got.append)
        s.push_channels(clip.motion[:30])
        engine.run_until_idle()
        for c in controls:
            engine.set_controls(s.id, c)
        s.push_channels(clip.motion[30:75])
        engine.run_until_idle()
        engine.close_session(s.id)
        return np.concatenate([f.rotations for f in got])

    plain = run()
    np.testing.assert_array_equal(run(ControlRequest({"fist": 1.0}), None), plain)
    np.testing.assert_array_equal(run(None), plain)


def test_a_window_in_flight_keeps_its_controls(engine, rig, clip):
    got: list = []
    s = engine.open_session(rig, SessionOptions(commit=15, steps=3, seed=4), got.append)
    s.push_channels(clip.motion[:15])  # window 0 is submitted, not yet run
    ack = engine.set_controls(s.id, ControlRequest({"fist": 0.0}))
    assert (ack.window, ack.first_frame) == (1, 15)
    engine.run_until_idle()
    engine.close_session(s.id)
    plain = _stream(engine, rig, clip, [(4, None)], T=15)[0]
    np.testing.assert_array_equal(np.concatenate([f.rotations for f in got]), plain)


@pytest.mark.parametrize("request_,code,words", [
    (ControlRequest({"grip": 0.5}), "bad_control", "unknown attribute 'grip'"),
    (ControlRequest({"fist": 1.5}), "bad_control", "in [0, 1]"),
    (ControlRequest({"fist_middle": 0.5}), "bad_control", "unknown attribute"),
    (ControlRequest({"fist": 0.5}, guidance=25.0), "bad_control", "control guidance must be a number in [0, 20]"),
    (ControlRequest(text="   "), "bad_control", "empty"),
    (ControlRequest(text="wave " * 60), "bad_control", "at most 200"),
])
def test_bad_controls_are_refused_and_change_nothing(engine, rig, clip, request_, code, words):
    got: list = []
    s = engine.open_session(rig, SessionOptions(commit=15, steps=3, seed=1), got.append, controls=ControlRequest({"fist": 0.2}))
    before = s.controls
    with pytest.raises(SessionError) as err:
        engine.set_controls(s.id, request_)
    assert err.value.code == code and words in err.value.message and "controls are unchanged" in err.value.message
    assert s.controls is before
    s.push_channels(clip.motion[:15])  # the session goes on
    engine.run_until_idle()
    assert sum(len(f.rotations) for f in got) == 15
    with pytest.raises(SessionError, match="unknown attribute"):  # and a bad open opens nothing
        engine.open_session(rig, SessionOptions(), got.append, controls=ControlRequest({"grip": 0.5}))
    engine.close_session(s.id)


def test_a_kind_without_an_adapter_is_unavailable(tiny_checkpoint, adapter_dirs):
    eng = Engine(load_checkpoint(tiny_checkpoint), EngineConfig(backend="torch", adapters=adapter_dirs[:1]))
    info = eng.model_info["controls"]
    assert info["attribute"]["available"] and not info["text"]["available"]
    assert set(info["attribute"]["attributes"]) == {"fist", "spread"}
    with pytest.raises(SessionError) as err:
        eng.resolve_controls(ControlRequest(text="waving with an open hand"))
    assert err.value.code == "control_unavailable" and "no text adapter" in err.value.message


def test_adapters_of_another_prior_are_refused(tiny_checkpoint, tmp_path):
    loaded = load_checkpoint(tiny_checkpoint)
    other = ad.save_adapter(tmp_path / "other", _open_adapter(loaded.model, "attribute", 0), "0" * 64)
    with pytest.raises(ad.AdapterPriorMismatch, match="trained on the prior with weights sha256 0000"):
        Engine(loaded, EngineConfig(backend="torch", adapters=(str(other),)))
    # The bundled adapters belong to the bundled prior: on another one they do not apply.
    controls = load_controls(loaded.meta["checksum"])
    assert not controls.any_available and "belong to the bundled prior" in controls.unavailable["attribute"]


def test_the_onnx_backend_says_controls_need_torch(tiny_checkpoint, adapter_dirs, tmp_path):
    eng = Engine(load_checkpoint(tiny_checkpoint), EngineConfig(backend="onnx", onnx_dir=str(tmp_path / "o"),
                                                                adapters=adapter_dirs))
    assert "need the torch backend" in eng.model_info["controls"]["attribute"]["reason"]
    with pytest.raises(SessionError) as err:
        eng.resolve_controls(ControlRequest({"fist": 0.5}))
    assert err.value.code == "control_unavailable" and "torch backend" in err.value.message


def test_attribute_flags_parse():
    assert parse_attribute_flags(["fist=0.8", " spread_left = 0.2"]) == {"fist": 0.8, "spread_left": 0.2}
    for bad in ("fist", "=0.3", "fist=tight"):
        with pytest.raises(SessionError, match="NAME=LEVEL|must be a number"):
            parse_attribute_flags([bad])


def test_the_control_guidance_defaults_per_kind(engine):
    from handprior_runtime.engine.controls import DEFAULT_CONTROL_GUIDANCE

    # Measured (README "Control"): attributes track their level best at 2, prompts keep real hands at 1.5.
    assert DEFAULT_CONTROL_GUIDANCE == {"attribute": 2.0, "text": 1.5}
    assert ControlRequest({"fist": 0.5}).checked_guidance() == 2.0
    assert engine.resolve_controls(ControlRequest({"fist": 0.5})).guidance == 2.0
    assert ControlRequest(text="waves").checked_guidance() == 1.5
    assert ControlRequest({"fist": 0.5}, text="waves").checked_guidance() == 1.5  # a prompt takes text's
    assert ControlRequest(text="waves", guidance=3.0).checked_guidance() == 3.0
    assert engine.model_info["controls"]["guidance"]["default"] == DEFAULT_CONTROL_GUIDANCE


@pytest.mark.requires_cuda
def test_controlled_sessions_on_cuda_match_the_cpu(tiny_checkpoint, adapter_dirs, rig, clip):
    outs = []
    for device in ("cpu", "cuda"):
        eng = Engine(load_checkpoint(tiny_checkpoint), EngineConfig(backend="torch", device=device, max_wait_ms=0.0,
                                                                    adapters=adapter_dirs))
        outs.append(np.stack(_stream(eng, rig, clip, [(1, eng.resolve_controls(ControlRequest({"fist": 0.9}))),
                                                      (2, None)])))
    np.testing.assert_allclose(outs[1], outs[0], atol=1e-3)


def test_stale_bundled_adapters_on_the_bundled_prior_are_refused_with_the_retrain_commands(tmp_path, monkeypatch):
    """The prior was replaced and the bundled adapters were not retrained: the engine refuses
    to start, naming the command that retrains and re-bundles each, trained as it was."""
    import json
    import shutil

    from handprior_runtime.engine import control_adapters as ca
    from handprior_runtime.model.checkpoint import read_checkpoint_config

    for d in ca.bundled_adapter_dirs():
        shutil.copytree(d, tmp_path / d.name)
        doc = json.loads((tmp_path / d.name / ad.CONFIG_FILE).read_text())
        doc["prior_sha256"] = "0" * 64  # trained on an earlier prior
        (tmp_path / d.name / ad.CONFIG_FILE).write_text(json.dumps(doc))
    monkeypatch.setattr(ca, "BUNDLED_ADAPTERS", tmp_path)
    bundled_sha = read_checkpoint_config(ca.BUNDLED_PRIOR)["sha256"]
    with pytest.raises(ad.AdapterPriorMismatch) as err:
        load_controls(bundled_sha)
    msg = str(err.value)
    assert "trained on another prior" in msg and f"than the bundled prior ({bundled_sha})" in msg
    for d in ca.bundled_adapter_dirs():
        kind = d.name
        train = json.loads((d / ad.CONFIG_FILE).read_text())["meta"]["train"]
        command = ca.retrain_command(kind, train)
        assert command in msg and f"default_adapters/{kind}/" in command
        for k, v in train.items():  # its own recipe, where it differs from the defaults
            if v != getattr(ca.AdapterTrainConfig(), k, v) and not isinstance(v, bool):
                assert f"--{k.replace('_', '-')} {v}" in command


@pytest.mark.parametrize("controlled", [False, True])
def test_windows_guided_at_1_skip_the_null_row_and_get_the_same_x0(engine, controlled):
    """Guidance 1 gives x_u weight 0: the call leaves those windows' null rows out
    (engine/guided_call.py) and each window's x0 is what the full layout gives."""
    from handprior_runtime.engine import control_batch, guided_call, samplers

    cfg, backend = engine.loaded.config, engine.backend
    rng = np.random.default_rng(4)
    B = 5
    enc = backend.encode(rng.normal(size=(B, cfg.window_frames, cfg.num_body_joints, cfg.body_feat_dim)).astype(np.float32),
                         rng.normal(size=(B, cfg.history_frames, 32, 6)).astype(np.float32), np.ones(B, bool))
    conds = [(enc, k) for k in range(B)]
    guidance = [1.0, 1.5, 1.0, 2.0, 1.0]
    fist = engine.resolve_controls(ControlRequest({"fist": 0.9}, guidance=2.0))
    controls = [fist, None, _text(engine, 3, 1.5), _text(engine, 5, 1.0), None] if controlled else [None] * B
    x = torch.from_numpy(rng.normal(size=(B, cfg.window_frames, cfg.hand_dim)).astype(np.float32))
    t = torch.tensor([30, 30, 10, 49, 0])

    call = guided_call.plan(backend, conds, controls, guidance)
    body_rows = 0 if call.controls is None else len(call.controls.body_rows)
    assert call.nulls == 2 and call.cond.batch_size == B + body_rows + 2  # the two windows at 1.5 and 2
    got = call.denoise(backend, x, t)

    g = torch.tensor(guidance)
    full = control_batch.plan(backend, controls, guidance)  # every window with its null row
    if full is None:
        want = samplers.combine_guidance(backend.denoise(torch.cat([x, x]), torch.cat([t, t]), backend.batch(conds, nulls=B)), g)
    else:
        rows = backend.batch(conds + [conds[k] for k in full.body_rows], nulls=B)
        want = full.denoise(backend, x, t, rows, g)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
