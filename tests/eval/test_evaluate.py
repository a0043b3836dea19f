"""`handprior eval` on real (tiny) data with a briefly trained model: the table,
the ablations, the sweep, the in-the-wild inputs and the caches (eval/evaluate.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from handprior_runtime.cli import build_parser, main
from handprior_runtime.core.bvh import parse_bvh
from handprior_runtime.core.retarget import detect_rig
from handprior_runtime.eval.evaluate import run_eval
from handprior_runtime.eval.settings import EvalSettings
from handprior_runtime.eval.sweep import SWEEP_CONFIGS
from handprior_runtime.model.checkpoint import load_checkpoint

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def eval_run(built_data, trained_tiny, tmp_path_factory):
    """One `handprior eval --quick --sweep --wild` run with tiny budgets."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("evalrun") / "eval"
    args = build_parser().parse_args([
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
    assert {(e["sampler"], e["steps"], e["guidance"], e["commit"]) for e in sweep} == set(SWEEP_CONFIGS)
    assert all(np.isfinite(e["metrics"]["fps"]) for e in sweep)
    assert (out / "sweep.md").read_text().count("\n| ") == 1 + len(SWEEP_CONFIGS)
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
    again = run_eval(trained_tiny, built_data, out, EvalSettings(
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
    doc = run_eval(tiny_checkpoint, d, tmp_path / "ev", EvalSettings(
        quick=True, seeds=2, steps=2, ae_steps=10, baselines=("mean",), device="cpu", plots=False),
        log=lambda msg: None)
    assert doc["data"]["hands"] == ["captured"] and doc["data"]["test_clips"] == ["clip02", "clip03"]
    assert set(doc["methods"]) == {"model", "mean", "ground_truth"}
    assert np.isfinite(doc["methods"]["model"]["mpjpe_cm"]) and doc["methods"]["mean"]["mpjpe_cm"] > 0


def test_eval_command_reports_a_missing_model(built_data, tmp_path, capsys):
    assert main(["eval", "--model", str(tmp_path / "nope"), "--data", str(built_data), "--out", str(tmp_path / "o"),
                 "--quick"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("handprior eval: error:") and "nope/config.json" in err
