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


@pytest.fixture(scope="package")
def captured_dir(shared_data, tmp_path_factory):
    """Two 'captured' clips on rigs with fingers (Mixamo names with twist bones
    at 60 FPS; template names at 30 FPS, its left hand held still as in a
    grip), and a clip without fingers that must be skipped."""
    from handprior_runtime.core.bvh import format_bvh
    from handprior_runtime.core.retarget import load_motion
    from handprior_runtime.core.skeleton import TEMPLATE, hand_rot_joints
    from handprior_runtime.data.synthetic_hands import synthesize_hands

    from ..rigs import RIG_VARIANTS, write_on_variant

    d = tmp_path_factory.mktemp("captured")
    motion, _, _ = load_motion(shared_data / "dataset-2" / "data" / "dataset-2_wave-right-hand_normal_001.bvh")
    motion, _ = synthesize_hands(motion.slice(0, 150), content="wave-right-hand", seed=1)
    held = motion.slice(0, 150)
    held.rotations = held.rotations.copy()
    left = TEMPLATE.indices(hand_rot_joints("left")[1:])
    held.rotations[:, left] = held.rotations[:1, left]  # the left hand grips: no finger moves
    (d / "waving.bvh").write_text(format_bvh(write_on_variant(motion, RIG_VARIANTS[4]), precision=8))
    (d / "gripping.bvh").write_text(format_bvh(write_on_variant(held, RIG_VARIANTS[0]), precision=8))
    (d / "no_fingers.bvh").write_text(format_bvh(write_on_variant(motion, RIG_VARIANTS[1]), precision=8))
    return d
