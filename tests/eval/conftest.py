"""Fixtures shared by the evaluation tests: tiny template clips, an engine over
the tiny checkpoint, a small real data build and a briefly trained model."""

from __future__ import annotations

import shutil

import pytest

from handprior_runtime.eval import baselines as BL
from handprior_runtime.eval.clips import select_clips
from handprior_runtime.eval.generate import make_engine
from handprior_runtime.eval.settings import EvalSettings
from handprior_runtime.model.checkpoint import load_checkpoint

from .helpers import make_template_data_dir

BOW = ("active", "angry", "childish", "chimpira", "feminine", "giant")  # childish and giant hash to the test split


@pytest.fixture(scope="package")
def template_clips(tmp_path_factory):
    d = make_template_data_dir(tmp_path_factory.mktemp("ev") / "data", clips=4, frames=100, test=2)
    return d, select_clips(BL.load_clips(d, "test"), None, None)


@pytest.fixture(scope="module")
def engine(tiny_checkpoint):
    return make_engine(load_checkpoint(tiny_checkpoint), EvalSettings(device="cpu").resolved())


@pytest.fixture(scope="package")
def built_data(shared_data, tmp_path_factory):
    from handprior_runtime.data.build import build_dataset

    src = tmp_path_factory.mktemp("bvh")
    for n in BOW:
        shutil.copy(shared_data / "dataset-1" / "data" / f"dataset-1_bow_{n}_001.bvh", src)
    out = tmp_path_factory.mktemp("evdata") / "data"
    build_dataset([src], out, synthetic_hands=True, mirror=False, progress=False)
    return out


@pytest.fixture(scope="package")
def trained_tiny(built_data, tmp_path_factory):
    from handprior_runtime.model.training import TrainConfig, train_prior

    out = tmp_path_factory.mktemp("run") / "tiny"
    config = TrainConfig(config="tiny", steps=4, batch_size=16, device="cpu", val_every=4, ckpt_every=4,
                         sample_eval_windows=0, val_batches=1, threads=1)
    r = train_prior(built_data, out, config, progress=False)
    return r.checkpoint_dir
