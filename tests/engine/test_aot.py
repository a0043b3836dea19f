"""Compiled denoisers (engine/aot.py): a package equals the eager denoiser, is built once per
model and machine, and every way it can be missing or broken leaves an engine that runs eagerly.

Each build is a real AOTInductor compile of the 'tiny' model (10-30 s on two cores); the
conftest gives the suite a package cache of its own."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from handprior_runtime.engine import aot
from handprior_runtime.engine.core import Engine, EngineConfig
from handprior_runtime.model.checkpoint import load_checkpoint, save_checkpoint
from handprior_runtime.model.network import HandPrior, get_config

from .streaming import stream_hands

pytestmark = pytest.mark.skipif(aot.compiler() is None, reason="needs a C++ compiler")


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("HANDPRIOR_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache" / "aot"


def _call(model: HandPrior, batch: int, seed: int = 0):
    """Arguments of one denoiser call of ``batch`` rows, a condition of real encoder outputs."""
    g = torch.Generator().manual_seed(seed)
    cfg = model.config
    body = torch.randn(batch, cfg.window_frames, cfg.num_body_joints, cfg.body_feat_dim, generator=g)
    hist = torch.randn(batch, cfg.history_frames, cfg.hand_dim, generator=g)
    with torch.no_grad():
        cond = model.encode_condition(body, hist, keep_history=torch.arange(batch) % 2 == 0)
    x = torch.randn(batch, cfg.window_frames, cfg.hand_dim, generator=g)
    t = torch.randint(0, cfg.diffusion_steps, (batch,), generator=g)
    guidance = torch.linspace(1.0, 3.0, batch) if cfg.guidance_input else None
    return x, t, cond, guidance


@pytest.mark.parametrize("guided", [False, True], ids=["prior", "student"])
def test_a_package_equals_the_eager_denoiser_at_every_batch_and_is_built_once(cache, guided):
    torch.manual_seed(0)
    model = HandPrior(get_config("tiny").replace(guidance_input=guided)).eval()
    compiled = aot.ensure(model, checksum=f"test-{guided}")
    assert compiled.path.parent == cache and compiled.path.is_file()
    for batch in (1, 3, 8):  # one traced batch (2) serves every batch size
        x, t, cond, g = _call(model, batch, seed=batch)
        with torch.inference_mode():
            want = model.denoise(x, t, cond, guidance=g)
            got = compiled(x, t, cond, guidance=g)
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-4)
    # A non-contiguous input (a transposed view) gives the same answer, not garbage.
    x, t, cond, g = _call(model, 4, seed=9)
    x_view = x.transpose(0, 1).contiguous().transpose(0, 1)
    with torch.inference_mode():
        torch.testing.assert_close(compiled(x_view, t, cond, guidance=g), model.denoise(x, t, cond, guidance=g),
                                   atol=1e-5, rtol=1e-4)
    # A second process (here: call) finds the package instead of building it again.
    stamp = compiled.path.stat().st_mtime_ns
    again = aot.ensure(model, checksum=f"test-{guided}")
    assert again.path == compiled.path and compiled.path.stat().st_mtime_ns == stamp
    # The condition encoder's package: the same condition, history dropped where asked.
    encoder = aot.ensure(model, checksum=f"test-{guided}", part="encoder")
    assert encoder.path != compiled.path
    g = torch.Generator().manual_seed(5)
    cfg = model.config
    for batch in (1, 5):
        body = torch.randn(batch, cfg.window_frames, cfg.num_body_joints, cfg.body_feat_dim, generator=g)
        hist = torch.randn(batch, cfg.history_frames, 32, 6, generator=g)
        keep_h = torch.arange(batch) % 2 == 1
        with torch.inference_mode():
            want, got = model.encode_condition(body, hist, keep_history=keep_h), encoder(body, hist, keep_history=keep_h)
        for name, a, b in zip(want._fields, got, want):
            torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4, msg=lambda m, name=name: f"{name}: {m}")


def test_the_package_key_names_the_weights_the_model_kind_and_the_threads():
    paths = {aot.package_path("a", False, 2), aot.package_path("b", False, 2), aot.package_path("a", True, 2),
             aot.package_path("a", False, 1)}
    assert len(paths) == 4
    assert aot.package_path("a", False, 2) == aot.package_path("a", False, 2)


def test_an_engine_streams_the_same_hands_compiled_or_not(cache, tiny_checkpoint, real_bvh):
    text = real_bvh.read_text()
    eager = Engine(load_checkpoint(tiny_checkpoint), EngineConfig(backend="torch", student="none"))
    built = Engine(load_checkpoint(tiny_checkpoint), EngineConfig(backend="torch", student="none", compile="aot"))
    assert eager.compiled() == {"prior": "none"} and built.compiled() == {"prior": "aot"}
    assert isinstance(built.backend._encode, aot.CompiledEncoder) and not isinstance(eager.backend._encode,
                                                                                     aot.CompiledEncoder)
    # A later engine in 'cached' mode loads the package 'aot' built.
    cached = Engine(load_checkpoint(tiny_checkpoint), EngineConfig(backend="torch", student="none", compile="cached"))
    assert cached.compiled() == {"prior": "aot"}
    want = stream_hands(eager, text)
    np.testing.assert_allclose(stream_hands(cached, text), want, atol=1e-4)


def test_a_broken_package_is_removed_and_the_engine_runs_eagerly(cache, tiny_checkpoint):
    loaded = load_checkpoint(tiny_checkpoint)
    path = aot.package_path(loaded.meta["checksum"], guided=False)
    path.parent.mkdir(parents=True)
    path.write_bytes(b"PK\x03\x04 not a package")
    engine = Engine(loaded, EngineConfig(backend="torch", student="none", compile="cached"))
    assert engine.compiled() == {"prior": "none"}
    assert not path.exists()


def test_aot_without_a_compiler_is_a_clear_error_and_cached_runs_eagerly(cache, tiny_checkpoint, tmp_path,
                                                                         monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))  # no c++, g++ or clang++ anywhere on it
    monkeypatch.delenv("CXX", raising=False)
    with pytest.raises(aot.AotUnavailable, match="no C\\+\\+ compiler"):
        Engine(load_checkpoint(tiny_checkpoint), EngineConfig(backend="torch", student="none", compile="aot"))
    engine = Engine(load_checkpoint(tiny_checkpoint), EngineConfig(backend="torch", student="none", compile="auto"))
    assert engine.compiled() == {"prior": "none"} and engine.backend._building is None


def test_auto_builds_in_the_background_and_switches_between_calls(cache, tmp_path):
    torch.manual_seed(1)
    model = HandPrior("tiny")
    std = np.ones((22, 12), np.float32)
    save_checkpoint(tmp_path / "m", model, {"body_mean": np.zeros((22, 12), np.float32), "body_std": std},
                    {"licence": "test only"})
    engine = Engine(load_checkpoint(tmp_path / "m"), EngineConfig(backend="torch", student="none", compile="auto"))
    backend = engine.backend
    assert backend.compiled == "none" and backend._building.process is None  # nothing runs before the engine does
    engine.start()
    assert backend._building.process is not None  # serving eagerly meanwhile
    x, t, cond, _ = _call(backend.model, 2)
    want = backend.denoise(x, t, cond)
    deadline = time.monotonic() + 300
    while backend.compiled != "aot" and time.monotonic() < deadline:
        assert backend._building is not None, "the background build failed"
        time.sleep(1.0)
        got = backend.denoise(x, t, cond)  # the switch happens at a call
    assert backend.compiled == "aot" and engine.compiled() == {"prior": "aot"}
    assert isinstance(backend._encode, aot.CompiledEncoder)  # built by the same background process
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-4)
    engine.shutdown()


def test_auto_with_a_cache_it_cannot_write_serves_eagerly(tiny_checkpoint, tmp_path, monkeypatch):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("HANDPRIOR_CACHE_DIR", str(blocker / "cache"))  # mkdir under a file fails
    engine = Engine(load_checkpoint(tiny_checkpoint), EngineConfig(backend="torch", student="none", compile="auto"))
    engine.start()  # where the background build would begin
    try:
        assert engine.running and engine.compiled() == {"prior": "none"}
        x, t, cond, _ = _call(engine.backend.model, 2)
        assert engine.backend.denoise(x, t, cond).shape == x.shape
    finally:
        engine.shutdown()


def test_the_compile_command_builds_what_a_cached_engine_then_runs(cache, tiny_checkpoint, capsys):
    from handprior_runtime.cli import main

    threads = torch.get_num_threads()
    assert main(["compile", "--model", str(tiny_checkpoint), "--no-student", "--threads", str(threads)]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert [ln.split(":")[0] for ln in lines] == ["prior denoiser", "prior encoder"]
    assert all(str(cache) in ln and f"{threads} threads" in ln for ln in lines)
    engine = Engine(load_checkpoint(tiny_checkpoint), EngineConfig(backend="torch", student="none", compile="cached"))
    assert engine.compiled() == {"prior": "aot"} and isinstance(engine.backend._encode, aot.CompiledEncoder)
