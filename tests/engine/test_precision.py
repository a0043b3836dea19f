"""bfloat16 engines (engine/precision.py): chosen where the CPU has native bf16, giving the
hands of a float32 engine within a fraction of a degree, compiled or eager, through the
engine and the server; float16 on a CPU and unknown names are clear errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from handprior_runtime.engine import aot, precision
from handprior_runtime.engine.core import BUNDLED_MODEL, Engine, EngineConfig
from handprior_runtime.model.checkpoint import load_checkpoint
from handprior_runtime.model.network import HandPrior, get_config

from .streaming import stream_hands

from ..server.helpers import TestClient, quiet_engine_factory
from ..server.helpers import clip, model_dir  # noqa: F401  (fixtures)

CPU = torch.device("cpu")


def test_auto_is_bfloat16_exactly_where_the_cpu_has_native_bf16(monkeypatch):
    assert precision.resolve("float32", CPU) == torch.float32
    assert precision.resolve("bfloat16", CPU) == torch.bfloat16
    for native in (True, False):
        monkeypatch.setattr(precision, "cpu_has_native_bf16", lambda native=native: native)
        assert precision.resolve("auto", CPU) == (torch.bfloat16 if native else torch.float32)
    monkeypatch.setattr(precision, "cpu_has_native_bf16", lambda: True)
    assert precision.resolve("auto", torch.device("cuda")) == torch.float32  # CUDA is not measured here
    with pytest.raises(ValueError, match="float16 runs on CUDA only"):
        precision.resolve("float16", CPU)
    with pytest.raises(ValueError, match="precision must be one of auto, float32, bfloat16, float16, got 'fp8'"):
        precision.resolve("fp8", CPU)
    assert [precision.name_of(precision.dtype_of(n)) for n in precision.PRECISIONS[1:]] == list(precision.PRECISIONS[1:])


def _angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles between (..., 4) unit quaternions (a hand frame's rotations)."""
    dot = np.abs(np.sum(a.astype(np.float64) * b.astype(np.float64), axis=-1))
    return np.degrees(2.0 * np.arccos(np.clip(dot, 0.0, 1.0)))


def test_a_bfloat16_engine_streams_the_float32_hands_within_a_degree(real_bvh):
    # The bundled prior: a random network's hands are chaotic in its inputs (the tiny
    # model's move by a degree on average), a trained one's are not.
    text = real_bvh.read_text()
    loaded = load_checkpoint(BUNDLED_MODEL)
    ref = Engine(loaded, EngineConfig(backend="torch", student="none"))
    bf = Engine(loaded, EngineConfig(backend="torch", student="none", precision="bfloat16"))
    assert ref.model_info["precision"] == "float32" and bf.model_info["precision"] == "bfloat16"
    assert bf.backend.model.in_proj.weight.dtype == torch.bfloat16
    # The loaded checkpoint is copied, not cast in place: the float32 engine beside it is unchanged.
    assert loaded.model.in_proj.weight.dtype == torch.float32
    want, got = stream_hands(ref, text, 90), stream_hands(bf, text, 90)
    assert got.dtype == want.dtype and got.shape == want.shape
    assert want.shape[-1] == 4  # quaternions
    err = _angles_deg(got, want)
    assert err.mean() < 0.3 and err.max() < 3.0, (err.mean(), err.max())
    assert err.max() > 0  # really computed in bfloat16, not float32 again


@pytest.mark.skipif(aot.compiler() is None, reason="needs a C++ compiler")
def test_a_bfloat16_package_has_its_own_key_and_equals_the_bfloat16_denoiser(tmp_path, monkeypatch):
    monkeypatch.setenv("HANDPRIOR_CACHE_DIR", str(tmp_path / "cache"))
    assert aot.package_path("a", True, 2, dtype=torch.bfloat16) != aot.package_path("a", True, 2)
    torch.manual_seed(0)
    model = HandPrior(get_config("tiny").replace(guidance_input=True)).eval().to(torch.bfloat16)
    compiled = aot.ensure(model, checksum="test-bf16")
    assert "bfloat16" in compiled.path.name
    cfg, g = model.config, torch.Generator().manual_seed(3)
    B = 5
    body = torch.randn(B, cfg.window_frames, cfg.num_body_joints, cfg.body_feat_dim, generator=g).bfloat16()
    hist = torch.randn(B, cfg.history_frames, cfg.hand_dim, generator=g).bfloat16()
    x = torch.randn(B, cfg.window_frames, cfg.hand_dim, generator=g).bfloat16()
    t, guidance = torch.randint(0, cfg.diffusion_steps, (B,), generator=g), torch.linspace(1.0, 3.0, B)
    with torch.inference_mode():
        cond = model.encode_condition(body, hist)
        want, got = model.denoise(x, t, cond, guidance=guidance), compiled(x, t, cond, guidance=guidance)
    assert got.dtype == torch.bfloat16
    # bfloat16 keeps 8 bits of mantissa: fused kernels round differently, by a few of its steps.
    torch.testing.assert_close(got.float(), want.float(), atol=0.05, rtol=0.05)
    assert float((got.float() - want.float()).abs().mean()) < 0.01


def test_the_server_reports_and_runs_its_precision(model_dir, clip):
    from handprior_runtime.core.bvh import BvhData, format_bvh
    from handprior_server.app import create_app
    from handprior_server.settings import Settings

    settings = Settings(model=model_dir, device="cpu", precision="bfloat16", max_clip_frames=100)
    with TestClient(create_app(settings, engine_factory=quiet_engine_factory)) as c:
        assert c.get("/v1/models").json()["models"][0]["precision"] == "bfloat16"
        short = BvhData(clip.joints, clip.frame_time, clip.motion[:60])
        r = c.post("/v1/complete?steps=2&seed=3", content=format_bvh(short), headers={"content-type": "text/plain"})
        assert r.status_code == 200, r.text
        assert "MOTION" in r.text
