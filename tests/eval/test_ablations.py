"""The prior's ablations, trained with train_prior (eval/ablations.py)."""

from __future__ import annotations

import pytest

from handprior_runtime.eval.ablations import train_prior_variant
from handprior_runtime.model.checkpoint import load_checkpoint
from handprior_runtime.model.training import load_train_config

from .helpers import make_template_data_dir

pytestmark = pytest.mark.usefixtures("one_thread")


def test_prior_variant_training_applies_overrides_and_is_reused(tmp_path):
    d = make_template_data_dir(tmp_path / "data", clips=3, frames=100, test=1)
    out = tmp_path / "no-kcca"
    ckpt = train_prior_variant(d, out, "tiny", {"use_kcca": False}, steps=2, batch_size=8, device="cpu", num_threads=1)
    loaded = load_checkpoint(ckpt)
    assert loaded.config.use_kcca is False and loaded.meta["training"]["step"] == 2
    log = (out / "train_log.jsonl").read_text()
    again = train_prior_variant(d, out, "tiny", {"use_kcca": False}, steps=2, batch_size=8, device="cpu", num_threads=1)
    assert again == ckpt and (out / "train_log.jsonl").read_text() == log  # not retrained
    # A shorter budget than the run on disk: trained afresh at that budget.
    train_prior_variant(d, out, "tiny", {"use_kcca": False}, steps=1, batch_size=8, device="cpu", num_threads=1)
    assert load_checkpoint(ckpt).meta["training"]["step"] == 1
    # Another recipe in the same folder (here: another learning rate) is not resumed but trained afresh.
    train_prior_variant(d, out, "tiny", {"use_kcca": False}, steps=1, batch_size=8, lr=1e-3, device="cpu",
                        num_threads=1)
    assert load_train_config(out).lr == 1e-3 and load_checkpoint(ckpt).meta["training"]["lr"] == 1e-3
