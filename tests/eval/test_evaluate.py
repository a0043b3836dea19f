"""`handprior eval`: clip reconstruction, the streaming generation path, scoring,
in-the-wild inputs and the command on real (tiny) data with a briefly trained model."""

from __future__ import annotations

import argparse
import json
import shutil

import numpy as np
import pytest
import torch

from handprior_runtime.eval import baselines as BL
from handprior_runtime.eval import evaluate as E
from handprior_runtime.eval import metrics as M
from handprior_runtime.core import rotations as rot
from handprior_runtime.engine import samplers
from handprior_runtime.core.bvh import parse_bvh
from handprior_runtime.model.checkpoint import load_checkpoint
from handprior_runtime.engine.core import _window_seed
from handprior_runtime.core.features import apply_hands, body_features, hand_state, normalize_body
from handprior_runtime.model.network import Condition
from handprior_runtime.core.retarget import bvh_to_motion, build_retargeter, detect_rig, resample, to_source, to_template
from handprior_runtime.engine.session import SessionOptions, build_rig
from handprior_runtime.core.skeleton import BODY_JOINTS, HAND_JOINTS, LOWER_BODY_JOINTS, TEMPLATE

from ..rigs import smooth_template_motion
from .test_baselines import make_template_data_dir

BOW = ("active", "angry", "childish", "chimpira", "feminine", "giant")  # childish and giant hash to the test split


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def template_clips(tmp_path_factory):
    d = make_template_data_dir(tmp_path_factory.mktemp("ev") / "data", clips=4, frames=100, test=2)
    return d, E.select_clips(BL.load_clips(d, "test"), None, None)


@pytest.fixture(scope="module")
def engine(tiny_checkpoint):
    return E.make_engine(load_checkpoint(tiny_checkpoint), E.EvalSettings(device="cpu").resolved())


# --------------------------------------------------------------------------- clips


def test_motion_from_features_reproduces_the_features():
    m = smooth_template_motion(80, seed=4)  # walks and turns
    body = body_features(m)
    rebuilt, face, origin = E.motion_from_features(body)
    np.testing.assert_allclose(body_features(rebuilt), body, atol=2e-3)
    assert rebuilt.skeleton.names == TEMPLATE.names and face.shape == (80, 3, 3) and origin.shape == (80, 3)
    # The GT hand state applies to the rebuilt body unchanged (it is facing-frame relative).
    hands = hand_state(m)
    np.testing.assert_allclose(hand_state(apply_hands(rebuilt, hands)), hands, atol=1e-4)


def test_motion_from_features_on_built_data(built_data):
    for c in BL.load_clips(built_data)[:2]:
        rebuilt, _, _ = E.motion_from_features(np.asarray(c.body))
        np.testing.assert_allclose(body_features(rebuilt), c.body, atol=2e-3)


def test_select_clips_spreads_and_cuts(template_clips):
    d, _ = template_clips
    clips = BL.load_clips(d)
    sel = E.select_clips(clips, 2, 50)
    assert [c.name for c in sel] == ["clip00", "clip03"] and all(c.num_frames == 50 for c in sel)


def test_world_hand_positions_match_forward_kinematics(template_clips):
    _, clips = template_clips
    c = clips[0]
    m = apply_hands(c.motion, c.hands)
    np.testing.assert_allclose(E.world_hand_positions(c.hands, c), E._world_from_motion(m), atol=1e-3)


# --------------------------------------------------------------------------- the streaming path


def test_rig_round_trip_of_hand_quaternions(template_clips):
    _, clips = template_clips
    c = clips[0]
    rig = build_rig(E.template_rig_spec())
    inp = E._rig_input(c.motion, rig)
    full = apply_hands(c.motion, c.hands)
    with_hands = to_source(full, inp.on_rig, rig.retargeter, list(HAND_JOINTS))
    quats = rot.matrix_to_quat(with_hands.rotations[:, rig.hand_indices])
    np.testing.assert_allclose(E.rig_quats_to_hands(quats, rig, inp.on_rig), c.hands, atol=1e-4)


def test_generation_is_the_model_through_engine_sessions(engine, template_clips):
    """What the evaluator scores is exactly the prior's sample for the window
    (first window: cold start, commit 45), reached through sessions."""
    _, clips = template_clips
    opts = SessionOptions(commit=45, steps=4, guidance=1.5)
    preds, wall = E.generate(engine, clips, [3, 4], opts)
    assert wall > 0 and len(preds) == 2 and [p.shape for p in preds[0]] == [(c.num_frames, 32, 6) for c in clips]
    c, p = clips[0], preds[0][0]
    loaded = engine.loaded
    model = loaded.model
    # (features.normalize_body: what sessions apply, with the checkpoint's stats)
    body = torch.from_numpy(normalize_body(c.body[:45], loaded.stats)).float()[None]
    with torch.no_grad():
        cond = model.encode_condition(body, torch.zeros(1, 10, 192), keep_history=torch.tensor([False]))
        both = Condition.cat([cond, model.null_condition(1)])
        gen = torch.Generator().manual_seed(_window_seed(3, 0))
        x = torch.randn((1, 45, 192), generator=gen)
        x0 = samplers.sample(samplers.guided(lambda xt, t: model.denoise(xt, t, both), 1.5), x,
                             samplers.SamplerOptions("ddim", 4, 1.5), generator=gen)
    direct = M.orthonormalize(x0[0].reshape(45, 32, 6).numpy())
    assert M.root_error(direct, p[:45], c.body[:45]) < 0.05
    np.testing.assert_allclose(direct, p[:45], atol=1e-3)
    assert np.abs(preds[1][0] - p).max() > 1e-3  # another seed, another sample


def test_generation_with_short_commit_covers_every_frame(engine, template_clips):
    _, clips = template_clips
    preds, _ = E.generate(engine, clips, [0], SessionOptions(commit=5, steps=2))
    assert all(p.shape == (c.num_frames, 32, 6) and np.isfinite(p).all() for p, c in zip(preds[0], clips))
    assert not engine.sessions  # all closed


# --------------------------------------------------------------------------- scoring


def test_score_of_the_ground_truth_is_perfect(template_clips):
    d, clips = template_clips
    from handprior_runtime.eval.motion_embedding import MotionAE, clip_windows, embed_windows

    ae = MotionAE().eval()
    gt_emb = embed_windows(ae, np.concatenate([clip_windows(c.hands) for c in clips]))
    gt = [c.hands for c in clips]
    res = E.score([gt, gt], clips, ae, gt_emb)
    assert res["mpjpe_cm"] == pytest.approx(0.0, abs=1e-4) and res["root_err_deg"] == pytest.approx(0.0, abs=1e-2)
    assert res["fid"] == pytest.approx(0.0, abs=1e-6) and res["diversity"] == 0.0
    ref = E.score_ground_truth(clips, ae, gt_emb, np.concatenate([clip_windows(c.hands) for c in clips]))
    assert res["jerk"] == pytest.approx(ref["jerk"]) and ref["fid"] == pytest.approx(0.0, abs=1e-6)
    rest = [BL.RestPose().predict(c.body) for c in clips]
    worse = E.score([rest], clips, ae, gt_emb)
    assert worse["mpjpe_cm"] > 1.0 and worse["root_err_deg"] > 5.0 and worse["fid"] > 0.0


def test_score_flags_non_finite_output(template_clips):
    _, clips = template_clips
    from handprior_runtime.eval.motion_embedding import MotionAE

    bad = [c.hands.copy() for c in clips]
    bad[0][3, 2, 1] = np.nan
    res = E.score([bad], clips, MotionAE().eval(), np.zeros((4, 64)))
    assert res["finite"] is False and np.isnan(res["mpjpe_cm"])


def test_results_table_layout():
    rows = [("A", {"fid": 1.23456, "diversity": 0.5, "fps": 999.7, "mpjpe_cm": 1.0, "root_err_deg": 2.0, "jerk": 0.01}),
            ("B", {"fid": float("nan")})]
    table = E.results_table(rows, bold="A").splitlines()
    assert table[0] == "| Method | FID ↓ | Diversity ↑ | FPS ↑ | MPJPE (cm) ↓ | Root Err (deg) ↓ | Vel. Smooth. ↓ |"
    assert table[2] == "| **A** | 1.235 | 0.500 | 1000 | 1.000 | 2.000 | 0.0100 |"
    assert table[3] == "| B | – | – | – | – | – | – |"


def test_settings_defaults():
    q = E.EvalSettings(quick=True).resolved()
    assert (q.clips, q.seeds, q.max_frames, q.baseline_steps, q.threads) == (20, 2, 300, 30, 1)
    f = E.EvalSettings().resolved()
    assert (f.clips, f.seeds, f.baseline_steps) == (None, 3, 300)
    assert E.EvalSettings(quick=True, clips=5).resolved().clips == 5


# --------------------------------------------------------------------------- in the wild


def test_mixamo_bvh_is_another_rig_carrying_the_same_body(template_clips):
    _, clips = template_clips
    c = clips[0]
    data = parse_bvh(E.to_mixamo_bvh(c.motion, fps=24.0))
    assert data.fps == pytest.approx(24.0) and detect_rig(data.names).name == "mixamo"
    assert "mixamorig:HeadTop_End" in data.names and not any("Thumb" in n for n in data.names)
    src = bvh_to_motion(data)
    back = resample(to_template(src, build_retargeter(src, detect_rig(data.names))), 30.0)
    T = min(back.num_frames, c.num_frames)
    assert T >= c.num_frames - 2
    # Through a 24 FPS resample: positions agree to a few mm.
    np.testing.assert_allclose(body_features(back)[:T, :, :3], c.body[:T, :, :3], atol=1.0)


def test_upper_body_only_holds_the_legs():
    m = smooth_template_motion(10, seed=1)
    u = E.upper_body_only(m)
    legs = TEMPLATE.indices(LOWER_BODY_JOINTS)
    np.testing.assert_allclose(u.rotations[:, legs], np.broadcast_to(np.eye(3), (10, len(legs), 3, 3)))
    arms = TEMPLATE.indices(BODY_JOINTS[:14])
    np.testing.assert_allclose(u.rotations[:, arms], m.rotations[:, arms])


# --------------------------------------------------------------------------- the command on real data


@pytest.fixture(scope="module")
def built_data(shared_data, tmp_path_factory):
    from handprior_runtime.data.build import build_dataset

    src = tmp_path_factory.mktemp("bvh")
    for n in BOW:
        shutil.copy(shared_data / "dataset-1" / "data" / f"dataset-1_bow_{n}_001.bvh", src)
    out = tmp_path_factory.mktemp("evdata") / "data"
    build_dataset([src], out, synthetic_hands=True, mirror=False, progress=False)
    return out


@pytest.fixture(scope="module")
def trained_tiny(built_data, tmp_path_factory):
    from handprior_runtime.model.training import train_prior

    out = tmp_path_factory.mktemp("run") / "tiny"
    r = train_prior(built_data, out, config_name="tiny", steps=4, batch_size=16, device="cpu", val_every=4,
                    ckpt_every=4, sample_eval_windows=0, val_batches=1, num_threads=1, progress=False)
    return r.checkpoint_dir


def _parser():
    p = argparse.ArgumentParser(prog="handprior")
    E.register(p.add_subparsers(dest="command", required=True))
    return p


@pytest.fixture(scope="module")
def eval_run(built_data, trained_tiny, tmp_path_factory):
    """One `handprior eval --quick --sweep --wild` run with tiny budgets."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("evalrun") / "eval"
    args = _parser().parse_args([
        "eval", "--model", str(trained_tiny), "--data", str(built_data), "--out", str(out), "--quick",
        "--sweep", "--wild", "--seeds", "2", "--max-frames", "60", "--steps", "2",
        "--ae-steps", "15", "--regressor-steps", "5", "--baseline-steps", "2", "--device", "cpu",
    ])
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        rc = args.func(args)
    return rc, out, printed.getvalue()


def test_eval_command_writes_the_table(eval_run):
    rc, out, printed = eval_run
    assert rc == 0
    assert "| **Our AR-based prior** |" in printed and "In-the-wild" in printed
    doc = json.loads((out / "metrics.json").read_text())
    methods = doc["methods"]
    assert set(methods) == {"model", "rest", "mean", "nn", "regressor", "same-budget", "no-kcca", "no-lower-body",
                            "ground_truth"}
    assert doc["data"]["test_clips"] == ["dataset-1_bow_childish_001", "dataset-1_bow_giant_001"]
    assert doc["data"]["hands"] == ["synthetic"] and doc["motion_ae"]["source"] == "trained"
    m = methods["model"]
    for k in ("fid", "diversity", "fps", "mpjpe_cm", "root_err_deg", "jerk", "fps_single_stream"):
        assert m[k] is not None and np.isfinite(m[k]), k
    assert m["diversity"] > 0 and methods["regressor"]["diversity"] == 0.0 and methods["rest"]["fps"] > m["fps"]
    assert methods["ground_truth"]["mpjpe_cm"] == 0.0
    table = (out / "results.md").read_text()
    assert table.count("\n| ") == 10  # header + 9 methods
    assert "| Ours w/o KCCA (plain attention, 2 steps) |" in table
    for f in ("metrics.png", "diversity_seeds.png", "skeleton_strip.png"):
        assert (out / f).stat().st_size > 1000, f


def test_eval_trains_the_prior_variants_with_train_prior(eval_run):
    _, out, _ = eval_run
    for v, field, value in (("no-kcca", "use_kcca", False), ("no-lower-body", "use_lower_body", False),
                            ("same-budget", "use_kcca", True)):
        loaded = load_checkpoint(out / "ablations" / v / "checkpoint")
        assert getattr(loaded.config, field) is value and loaded.meta["training"]["step"] == 2


def test_eval_sweep_covers_samplers_guidance_and_commit(eval_run):
    _, out, _ = eval_run
    sweep = json.loads((out / "sweep.json").read_text())["entries"]
    assert {(e["sampler"], e["steps"], e["guidance"], e["commit"]) for e in sweep} == set(E.SWEEP_CONFIGS)
    assert all(np.isfinite(e["metrics"]["fps"]) for e in sweep)
    assert (out / "sweep.md").read_text().count("\n| ") == 1 + len(E.SWEEP_CONFIGS)
    assert (out / "sweep.png").stat().st_size > 1000


def test_eval_wild_inputs(eval_run):
    _, out, _ = eval_run
    wild = json.loads((out / "wild.json").read_text())
    for key in ("mixamo_bvh", "upper_body_only"):
        s = wild["summary"][key]
        assert s["clips"] == 2 and not s["any_nan"]
        for e in wild[key]:
            assert e["finite"] and np.isfinite(e["root_err_deg"]) and np.isfinite(e["jerk"])
            assert 0.0 <= e["within_limits"] <= 1.0 and np.isfinite(e["root_err_vs_clean_deg"])
    completed = sorted((out / "wild").glob("*.completed.bvh"))
    assert len(completed) == 2
    data = parse_bvh(completed[0].read_text())
    assert detect_rig(data.names).name == "mixamo" and any(n.endswith("index1") for n in data.names)  # hands added
    assert "Mixamo rig BVH" in (out / "wild.md").read_text()


def test_eval_reuses_its_caches(eval_run, built_data, trained_tiny):
    _, out, _ = eval_run
    again = E.run_eval(trained_tiny, built_data, out, E.EvalSettings(
        quick=True, seeds=1, max_frames=60, steps=2, ae_steps=15, regressor_steps=5, baseline_steps=2, device="cpu",
        baselines=("regressor", "no-kcca"), plots=False), log=lambda msg: None)
    assert again["motion_ae"]["source"].startswith("cached")
    assert again["methods"]["regressor"]["training"]["source"].startswith("cached")
    assert set(again["methods"]) == {"model", "regressor", "same-budget", "no-kcca", "ground_truth"}
    assert again["methods"]["model"]["diversity"] == 0.0  # one seed


def test_eval_on_captured_hands_needs_nothing_synthetic(template_clips, tiny_checkpoint, tmp_path):
    """A data directory whose hands are 'captured' (here: any hand rotations in
    the build layout) is evaluated the same way, against its own hands."""
    d, _ = template_clips
    doc = E.run_eval(tiny_checkpoint, d, tmp_path / "ev", E.EvalSettings(
        quick=True, seeds=2, steps=2, ae_steps=10, baselines=("mean",), device="cpu", plots=False),
        log=lambda msg: None)
    assert doc["data"]["hands"] == ["captured"] and doc["data"]["test_clips"] == ["clip02", "clip03"]
    assert set(doc["methods"]) == {"model", "mean", "ground_truth"}
    assert np.isfinite(doc["methods"]["model"]["mpjpe_cm"]) and doc["methods"]["mean"]["mpjpe_cm"] > 0


def test_eval_command_reports_a_missing_model(built_data, tmp_path, capsys):
    args = _parser().parse_args(["eval", "--model", str(tmp_path / "nope"), "--data", str(built_data),
                                 "--out", str(tmp_path / "o"), "--quick"])
    assert args.func(args) == 2
    assert "handprior eval: error:" in capsys.readouterr().err
