"""Adapter training: the prior stays frozen, the adapter learns, resume follows the same path."""

from __future__ import annotations

import argparse
import json

import pytest
import torch
from safetensors.torch import load_file

from handprior_runtime.data.dataset import make_synthetic_dataset
from handprior_runtime.model import adapters as ad
from handprior_runtime.model import text_encoder
from handprior_runtime.model.adapter_training import (
    AdapterTrainConfig, prior_fingerprint, register_adapter, train_adapter)
from handprior_runtime.model.checkpoint import load_checkpoint

CFG = AdapterTrainConfig(steps=6, batch_size=4, fraction=1.0, clusters=2, log_every=2, ckpt_every=3, lr=1e-2)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = make_synthetic_dataset(tmp_path_factory.mktemp("data") / "d", num_frames=300, seed=0)
    clips = [
        {"name": f"clip{i}", "start": i * 100, "length": 100, "split": "train", "mirrored": False, "hands": "synthetic",
         "content": "wave-right-hand", "style": "happy",
         "segments": [{"start": 0, "end": 100, "side": "both", "pose": p, "gesture": "wave",
                       "caption": f"waves both hands with {p}", "tightness": 0.5}]}
        for i, p in enumerate(["a clenched fist", "the fingers spread open", "relaxed fingers"])
    ]
    (d / "clips.json").write_text(json.dumps(clips))
    return d


def test_prior_is_frozen_and_adapter_learns(tiny_checkpoint, data_dir, tmp_path, one_thread):
    before = (tiny_checkpoint / "model.safetensors").read_bytes()
    fp = prior_fingerprint(load_checkpoint(tiny_checkpoint).model)
    res = train_adapter(tiny_checkpoint, data_dir, "attribute", tmp_path / "run", CFG, progress=False)
    assert (tiny_checkpoint / "model.safetensors").read_bytes() == before
    loaded = load_checkpoint(tiny_checkpoint)
    assert prior_fingerprint(loaded.model) == fp
    a = ad.load_adapter(res.adapter_dir, loaded.meta["checksum"])
    assert a.config.layers == (0, 1)  # tiny prior: 2 layers, the last two
    assert (a.adapter.gamma.abs() > 0).all()  # the gates opened
    assert set(a.calibration) == {"fist", "spread"}
    assert (tmp_path / "run" / "loss_curve.png").stat().st_size > 1000
    log = [json.loads(l) for l in (tmp_path / "run" / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [2, 4, 6]
    with pytest.raises(FileExistsError, match="already holds"):
        train_adapter(tiny_checkpoint, data_dir, "attribute", tmp_path / "run", CFG, progress=False)


def test_resume_reproduces_the_uninterrupted_run(tiny_checkpoint, data_dir, tmp_path, one_thread):
    full = train_adapter(tiny_checkpoint, data_dir, "attribute", tmp_path / "full", CFG, progress=False)
    part = train_adapter(tiny_checkpoint, data_dir, "attribute", tmp_path / "part", CFG, stop_at=3, progress=False)
    assert part.step == 3
    resumed = train_adapter(tiny_checkpoint, data_dir, "attribute", tmp_path / "part", None, resume=True, progress=False)
    assert resumed.step == 6
    a = load_file(str(full.adapter_dir / ad.WEIGHTS_FILE))
    b = load_file(str(resumed.adapter_dir / ad.WEIGHTS_FILE))
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=1e-6)


@pytest.mark.skipif(not text_encoder.available(), reason="the text extra (handprior[text]) is not installed")
def test_text_adapter_trains_on_captions(tiny_checkpoint, data_dir, tmp_path, one_thread):
    res = train_adapter(tiny_checkpoint, data_dir, "text", tmp_path / "text", CFG, progress=False)
    a = ad.load_adapter(res.adapter_dir, load_checkpoint(tiny_checkpoint).meta["checksum"])
    # each clip's full caption, its behaviour alone and the hand states measured on its windows
    assert a.config.kind == "text" and a.config.layers == (0, 1) and a.meta["captions"] > 6


def test_cli_parser_and_readable_errors(tiny_checkpoint, tmp_path, capsys):
    parser = argparse.ArgumentParser()
    register_adapter(parser.add_subparsers())
    args = parser.parse_args(["adapter", "--prior", str(tiny_checkpoint), "--data", str(tmp_path / "none"),
                              "--control", "attribute", "--out", str(tmp_path / "o"), "--steps", "3"])
    assert args.steps == 3
    assert args.func(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("handprior train adapter: error:") and "\n" not in err


def test_end_to_end_trains_a_fresh_prior_with_the_adapter(tiny_checkpoint, data_dir, tmp_path, one_thread):
    """The paper's "Ours (end-to-end)" baseline: same architecture, from scratch, same subset."""
    from dataclasses import replace

    cfg = replace(CFG, end_to_end=True)
    res = train_adapter(tiny_checkpoint, data_dir, "attribute", tmp_path / "e2e", cfg, progress=False)
    e2e = load_checkpoint(tmp_path / "e2e" / "prior")
    given = load_checkpoint(tiny_checkpoint)
    assert e2e.config == given.config and prior_fingerprint(e2e.model) != prior_fingerprint(given.model)
    a = ad.load_adapter(res.adapter_dir, e2e.meta["checksum"])  # made for the fresh prior ...
    with pytest.raises(ad.AdapterPriorMismatch):  # ... not for the one whose architecture it borrowed
        ad.load_adapter(res.adapter_dir, given.meta["checksum"])
    assert a.meta["train"]["end_to_end"] is True
    # Resume restores the fresh prior's weights too: the same end point as the run above.
    train_adapter(tiny_checkpoint, data_dir, "attribute", tmp_path / "part", cfg, stop_at=3, progress=False)
    train_adapter(tiny_checkpoint, data_dir, "attribute", tmp_path / "part", None, resume=True, progress=False)
    a_full = load_file(str(tmp_path / "e2e" / "prior" / "model.safetensors"))
    a_part = load_file(str(tmp_path / "part" / "prior" / "model.safetensors"))
    for k in a_full:
        torch.testing.assert_close(a_full[k], a_part[k], rtol=0, atol=1e-5)


def test_cli_end_to_end_flag_is_a_switch(tiny_checkpoint, tmp_path):
    parser = argparse.ArgumentParser()
    register_adapter(parser.add_subparsers())
    base = ["adapter", "--prior", str(tiny_checkpoint), "--data", "d", "--control", "text", "--out", "o"]
    assert parser.parse_args(base + ["--end-to-end"]).end_to_end is True
    assert parser.parse_args(base).end_to_end is None  # not given: the config's default (False)


def test_balanced_draw_gives_each_hand_state_its_share(tmp_path):
    import numpy as np

    from handprior_runtime.core import rotations as rot
    from handprior_runtime.core import skeleton as sk
    from handprior_runtime.data.captions import STATE_WORDS, hand_state_classes
    from handprior_runtime.data.dataset import HandWindowDataset
    from handprior_runtime.model.adapter_training import _batch, _draw_weights

    d = make_synthetic_dataset(tmp_path / "d", num_frames=300, seed=0)
    # fists for the first 60 frames, flat hands for the next 90, relaxed ones after
    curl = np.where(np.arange(300) < 60, 85.0, np.where(np.arange(300) < 150, 0.0, 25.0))
    aa = np.zeros((300, len(sk.HAND_JOINTS), 3))
    for j, name in enumerate(sk.HAND_JOINTS):
        if not (name.endswith("_wrist") or "thumb" in name):
            aa[:, j, 2] = np.deg2rad(curl) * (-1 if name.startswith("left") else 1)
    np.save(d / "hands.npy", rot.matrix_to_r6d(rot.axis_angle_to_matrix(aa)).astype(np.float32))
    ds = HandWindowDataset(d, "train", 10, 45)
    positions = np.arange(len(ds))
    codes = hand_state_classes(ds.get_batch(positions)["hands"])
    cls = codes[:, 0] * len(STATE_WORDS) + codes[:, 1]
    assert _draw_weights(ds, positions, 0.0) is None  # uniform: the epoch permutation
    full = _draw_weights(ds, positions, 1.0)
    shares = [full[cls == k].sum() for k in np.unique(cls)]
    assert len(shares) >= 3
    np.testing.assert_allclose(shares, 1 / len(shares))  # every class drawn as often
    half = _draw_weights(ds, positions, 0.5)
    counts = np.bincount(cls)[cls]
    order = np.argsort(-counts, kind="stable")
    assert half.sum() == pytest.approx(1.0) and (np.diff(half[order]) >= -1e-12).all()  # rarer, likelier
    c = AdapterTrainConfig(batch_size=8)
    np.testing.assert_array_equal(_batch(positions, half, c, 5), _batch(positions, half, c, 5))  # stateless: resumable
    assert not np.array_equal(_batch(positions, half, c, 5), _batch(positions, half, c, 6))
