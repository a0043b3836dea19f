"""Checkpoint save / load / verification (checkpoint.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from handprior_runtime.core import skeleton as sk
from handprior_runtime.model.checkpoint import (
    CheckpointError,
    load_checkpoint,
    read_checkpoint_config,
    save_checkpoint,
    sha256_file,
)
from handprior_runtime.model.network import CONFIGS, HandPrior


def _stats():
    rng = np.random.default_rng(0)
    return {"body_mean": rng.normal(size=(22, 12)).astype(np.float32), "body_std": np.ones((22, 12), np.float32), "fps": 30}


def _model():
    torch.manual_seed(0)
    m = HandPrior(CONFIGS["tiny"].replace(use_kcca=True)).eval()
    with torch.no_grad():
        m.modulation.weight.normal_(0, 0.02)
    return m


def _inputs():
    g = torch.Generator().manual_seed(0)
    return (
        torch.randn(2, 45, 192, generator=g),
        torch.tensor([3, 40]),
        torch.randn(2, 45, 22, 12, generator=g),
        torch.randn(2, 10, 192, generator=g),
        torch.tensor([True, False]),
    )


def test_round_trip_identical_outputs(tmp_path):
    m = _model()
    extra = {"licence": "CC BY-NC 4.0; trained on ... (attribution)", "training": {"step": 7}}
    d = save_checkpoint(tmp_path / "ckpt", m, _stats(), extra)
    assert sorted(p.name for p in d.iterdir()) == ["checksum", "config.json", "model.safetensors"]
    doc = read_checkpoint_config(d)
    digest = sha256_file(d / "model.safetensors")
    assert doc["sha256"] == digest
    assert (d / "checksum").read_text().split() == [digest, "model.safetensors"]
    assert doc["skeleton"] == sk.TEMPLATE.to_dict()
    assert set(load_file(str(d / "model.safetensors"))) == set(m.state_dict())

    loaded = load_checkpoint(d)
    assert not loaded.model.training
    assert loaded.config == m.config
    assert loaded.meta["licence"] == extra["licence"] and loaded.meta["training"] == {"step": 7}
    assert loaded.meta["skeleton"]["names"] == list(sk.TEMPLATE.names)
    np.testing.assert_array_equal(loaded.stats["body_mean"], _stats()["body_mean"])
    assert loaded.stats["fps"] == 30
    with torch.no_grad():
        assert torch.equal(loaded.model(*_inputs()), m(*_inputs()))
    # saving again over the same directory works (atomic replace)
    save_checkpoint(d, m, _stats(), extra)
    load_checkpoint(d)


def test_corrupted_weights_are_refused(tmp_path):
    d = save_checkpoint(tmp_path / "ckpt", _model(), _stats(), {})
    path = d / "model.safetensors"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"model\.safetensors.*sha256 mismatch"):
        load_checkpoint(d)


def test_inconsistent_or_missing_files_are_refused(tmp_path):
    with pytest.raises(CheckpointError, match="config.json"):
        load_checkpoint(tmp_path / "nothing")
    d = save_checkpoint(tmp_path / "ckpt", _model(), _stats(), {})
    (d / "checksum").write_text("0" * 64 + "  model.safetensors\n")
    with pytest.raises(CheckpointError, match="checksum"):
        load_checkpoint(d)
    d2 = save_checkpoint(tmp_path / "ckpt2", _model(), _stats(), {})
    doc = json.loads((d2 / "config.json").read_text())
    doc["config"]["latent_dim"] = 64  # weights no longer fit
    (d2 / "config.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="do not fit"):
        load_checkpoint(d2)
    (d2 / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match="model.safetensors"):
        load_checkpoint(d2)


def _edit_config(d, **changes):
    doc = json.loads((d / "config.json").read_text())
    doc["config"].update(changes)
    (d / "config.json").write_text(json.dumps(doc))


@pytest.mark.parametrize("field, value", [("latent_dim", "32"), ("use_kcca", 1), ("num_layers", 2.5),
                                          ("dropout", "0.1"), ("num_heads", True)])
def test_a_config_field_of_the_wrong_type_is_named(tmp_path, field, value):
    d = save_checkpoint(tmp_path / "ckpt", _model(), _stats(), {})
    _edit_config(d, **{field: value})
    with pytest.raises(CheckpointError, match=rf"config\.json: config field '{field}' must be"):
        load_checkpoint(d)


def test_unknown_or_inconsistent_config_fields_are_named(tmp_path):
    d = save_checkpoint(tmp_path / "ckpt", _model(), _stats(), {})
    _edit_config(d, latent_dimension=32)
    with pytest.raises(CheckpointError, match="unknown config field.*latent_dimension"):
        load_checkpoint(d)
    d = save_checkpoint(tmp_path / "ckpt2", _model(), _stats(), {})
    _edit_config(d, num_heads=3)  # right type, but 32 is not divisible by 3
    with pytest.raises(CheckpointError, match="invalid config.*divisible"):
        load_checkpoint(d)


def test_nan_weights_with_a_matching_checksum_are_a_broken_model(tmp_path):
    m = _model()
    with torch.no_grad():
        m.modulation.weight[0, 0] = float("nan")
    d = save_checkpoint(tmp_path / "ckpt", m, _stats(), {})  # checksummed as saved: the file is intact
    with pytest.raises(CheckpointError, match=r"model\.safetensors: 1 weight tensors hold NaN.*modulation\.weight.*broken"):
        load_checkpoint(d)


def test_non_finite_stats_are_a_broken_model(tmp_path):
    stats = _stats()
    stats["body_std"][3, 4] = 0.0
    d = save_checkpoint(tmp_path / "ckpt", _model(), stats, {})
    with pytest.raises(CheckpointError, match="body_std holds non-finite or non-positive"):
        load_checkpoint(d)
