"""Torch and ONNX Runtime backends agree; the CUDA paths run where a GPU exists."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from handprior_runtime.engine.backends import OnnxBackend, TorchBackend
from handprior_runtime.model.checkpoint import load_checkpoint
from handprior_runtime.cli import main
from handprior_runtime.engine.core import Engine, EngineConfig
from handprior_runtime.engine.session import RigSpec, SessionOptions


def _inputs(cfg, B, seed=0):
    rng = np.random.default_rng(seed)
    body = rng.normal(size=(B, cfg.window_frames, cfg.num_body_joints, cfg.body_feat_dim)).astype(np.float32)
    hist = rng.normal(size=(B, cfg.history_frames, 32, 6)).astype(np.float32)
    has = np.array([True, False, True][:B])
    x = torch.from_numpy(rng.normal(size=(2 * B, cfg.window_frames, cfg.hand_dim)).astype(np.float32))
    t = torch.tensor([49, 20, 0, 7, 3, 30][: 2 * B])
    return body, hist, has, x, t


def test_torch_and_onnx_runtime_agree(tiny_checkpoint, tmp_path):
    loaded = load_checkpoint(tiny_checkpoint)
    tb = TorchBackend(loaded.model, torch.device("cpu"))
    ob = OnnxBackend(loaded.model, tmp_path / "onnx")
    body, hist, has, x, t = _inputs(loaded.config, 3)
    # Batch 3 (+3 null rows): not the batch size the graphs were exported with.
    tcond, ocond = tb.encode(body, hist, has), ob.encode(body, hist, has)
    rows = [2, 0, 1]  # out of order: the batch's rows are gathered, not just concatenated
    tc = tb.batch([(tcond, k) for k in rows], nulls=3)
    oc = ob.batch([(ocond, k) for k in rows], nulls=3)
    np.testing.assert_allclose(ob.denoise(x, t, oc).numpy(), tb.denoise(x, t, tc).numpy(), atol=1e-4)
    # Row k of a batch is row k of its condition: the same as a batch of that one row.
    one = tb.batch([(tcond, 2)], nulls=1)
    np.testing.assert_allclose(tb.denoise(x[[0, 3]], t[[0, 3]], one).numpy(), tb.denoise(x, t, tc).numpy()[[0, 3]],
                               atol=1e-5)


def test_export_command_writes_a_dynamic_batch_denoiser(tiny_checkpoint, tmp_path):
    import onnxruntime as ort

    out = tmp_path / "model.onnx"
    assert main(["export", "onnx", "--out", str(out), "--model", str(tiny_checkpoint)]) == 0
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    assert sess.get_inputs()[0].name == "x_t" and sess.get_inputs()[0].shape[0] == "batch"
    assert (tmp_path / "model.encoder.onnx").is_file()


def test_engine_backends_give_the_same_hands(tiny_checkpoint, real_bvh, tmp_path):
    text = real_bvh.read_text()
    outs = []
    for backend in ("torch", "onnx"):
        eng = Engine(load_checkpoint(tiny_checkpoint), EngineConfig(backend=backend, onnx_dir=str(tmp_path / "o")))
        got = []
        s = eng.open_session(RigSpec(preset="bandai", hierarchy=text.split("MOTION")[0]),
                             SessionOptions(commit=15, steps=3, seed=2), got.append)
        from handprior_runtime.core.bvh import parse_bvh

        s.push_channels(parse_bvh(text).motion[:60])
        s.flush()
        eng.run_until_idle()
        outs.append(np.concatenate([f.rotations for f in got]))
    np.testing.assert_allclose(outs[0], outs[1], atol=1e-3)


@pytest.mark.requires_cuda
@pytest.mark.parametrize("half", [False, True])
def test_cuda_engine_matches_cpu(tiny_checkpoint, real_bvh, half):
    text = real_bvh.read_text()
    from handprior_runtime.core.bvh import parse_bvh

    motion = parse_bvh(text).motion[:60]
    outs = []
    for device in ("cpu", "cuda"):
        eng = Engine(load_checkpoint(tiny_checkpoint), EngineConfig(backend="torch", device=device, half=half and device == "cuda"))
        got = []
        s = eng.open_session(RigSpec(preset="bandai", hierarchy=text.split("MOTION")[0]),
                             SessionOptions(commit=15, steps=3, seed=2), got.append)
        s.push_channels(motion)
        s.flush()
        eng.run_until_idle()
        outs.append(np.concatenate([f.rotations for f in got]))
    np.testing.assert_allclose(outs[1], outs[0], atol=2e-2 if half else 1e-3)
