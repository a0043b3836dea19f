"""`handprior eval --controllability` on real (tiny) data, a briefly trained prior and
adapters for it: the tables, the plot, the end-to-end row, and the adapters loaded
with every control off giving exactly the prior's hands."""

from __future__ import annotations

import contextlib
import io
import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from handprior_runtime.cli import main
from handprior_runtime.data import attributes as attr
from handprior_runtime.engine.controls import DEFAULT_CONTROL_GUIDANCE
from handprior_runtime.engine.options import SessionOptions
from handprior_runtime.model import adapters as ad
from handprior_runtime.model import text_encoder
from handprior_runtime.model.adapter_training import AdapterTrainConfig, train_adapter
from handprior_runtime.model.checkpoint import load_checkpoint

pytestmark = pytest.mark.usefixtures("one_thread")
KINDS = ("attribute", "text") if text_encoder.available() else ("attribute",)


@pytest.fixture(scope="module")
def adapters(trained_tiny, tmp_path_factory):
    """Adapters for the trained tiny prior with open gates (untrained: only the plumbing is under test)."""
    loaded = load_checkpoint(trained_tiny)
    out = tmp_path_factory.mktemp("adapters")
    dirs = []
    for kind in KINDS:
        torch.manual_seed(1)
        a = ad.ControlAdapter(ad.AdapterConfig.for_prior(kind, loaded.config)).eval()
        with torch.no_grad():
            a.gamma.fill_(0.5)
        cal = {n: attr.AttributeCalibration(n, 0.0, 0.5) for n in attr.ATTRIBUTES} if kind == "attribute" else None
        dirs.append(str(ad.save_adapter(out / kind, a, loaded.meta["checksum"], cal)))
    return dirs


@pytest.fixture(scope="module")
def e2e_run(trained_tiny, built_data, tmp_path_factory):
    if "text" not in KINDS:
        return None
    out = tmp_path_factory.mktemp("e2e") / "run"
    cfg = AdapterTrainConfig(steps=4, batch_size=4, fraction=1.0, clusters=2, log_every=2, ckpt_every=4,
                             end_to_end=True)
    train_adapter(trained_tiny, built_data, "text", out, cfg, progress=False)
    return str(out)


# A request naming a gesture the tiny data has (its clips bow): it runs again on the test bodies that bow.
BOWING = ("fist 0.2 while bowing", {"attributes": {"fist": 0.2}}, (0.0, 0.5), ("bow",))


@pytest.fixture(scope="module")
def stage_run(trained_tiny, built_data, adapters, e2e_run, tmp_path_factory):
    from handprior_runtime.eval import control_stage

    out = tmp_path_factory.mktemp("ctlrun") / "eval"
    flags = ["eval", "--model", str(trained_tiny), "--data", str(built_data), "--out", str(out), "--quick",
             "--baselines", "none", "--seeds", "2", "--max-frames", "60", "--steps", "2", "--ae-steps", "15",
             "--device", "cpu", "--controllability", "--control-windows", "3", "--control-rollout", "1", "--adapters", ",".join(adapters)]
    if e2e_run:
        flags += ["--end-to-end", e2e_run]
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(io.StringIO()) as printed:
        mp.setattr(control_stage, "QUALITY_CONTROLS", control_stage.QUALITY_CONTROLS + (BOWING,))
        rc = main(flags)  # `handprior eval` itself, flags and all
    return rc, out, printed.getvalue()


def test_the_stage_writes_its_tables_and_plot(stage_run):
    rc, out, printed = stage_run
    assert rc == 0 and "# Control adapters" in printed
    doc = json.loads((out / "controllability.json").read_text())
    assert doc == json.loads((out / "metrics.json").read_text())["controllability"]
    fist = [r for r in doc["attribute"] if r["attribute"] == "fist"]
    body, default = SessionOptions().guidance, DEFAULT_CONTROL_GUIDANCE["attribute"]
    assert [r["settings"]["control_scale"] for r in fist] == sorted({1.0, body, default})  # 1, the body's, the default
    assert all(len(r["measured_mean"]) == 5 and r["windows"] == 3 for r in fist)
    assert (out / "controllability_fist.png").stat().st_size > 1000
    md = (out / "controllability.md").read_text()
    assert "| Spearman, level means |" in md and "| prior alone |" in md
    if "text" in KINDS:
        assert "| **Ours (text adapter on the frozen prior)** |" in md and "| Ours (end-to-end" in md
        assert 0.0 <= doc["text_end_to_end"]["adapter_match_rate"] <= 1.0 and doc["text_end_to_end"]["step"] == 4


def test_adapters_loaded_and_off_are_the_prior_and_controls_are_scored(stage_run):
    _, out, _ = stage_run
    doc = json.loads((out / "controllability.json").read_text())
    q = doc["quality"]
    assert doc["off_max_abs_difference"] == 0.0
    assert doc["sampler"]["sampler"] == "ddim"  # every row on the sampler controlled windows run on
    bare, off = q["prior, no adapter loaded"], q["prior, adapters loaded, control off"]
    for k in ("fid", "jerk", "mpjpe_cm", "root_err_deg", "diversity"):
        assert off[k] == bare[k], k
    assert off["fid_vs_prior"] == 1.0 and off["within_10pct"]
    controlled = [k for k in q if k.startswith("control ") and "bodies" not in q[k]]
    assert "control fist 0.8" in controlled and len(controlled) == 2 * len(KINDS) + 1
    for k in controlled:
        assert np.isfinite(q[k]["fid"]) and np.isfinite(q[k]["jerk_vs_prior"])
    assert q["control fist 0.8"]["fid"] != bare["fid"]  # the gates are open: a control changes the hands
    assert q["control fist 0.8"]["matched_band"] == [0.7, 0.9] and bare["matched_band"] == [0.0, 1.0]
    assert np.isfinite(bare["fid_matched"]) and bare["matched_windows"] > 2
    if "text" in KINDS:  # the end-to-end model is scored too
        assert {"end-to-end model, no control", "end-to-end model, text: waves with the fingers spread open"} <= set(q)
        wave = q["control text: waves with the fingers spread open"]
        # Compared with the data's waving open hands, and with its open hands of any gesture too.
        assert wave["matched_gestures"] == ["wave"] and wave["band_only_windows"] >= wave["matched_windows"]
        assert q["control fist 0.8"]["matched_gestures"] == [] and "fid_band_only" not in q["control fist 0.8"]


def test_no_fitting_adapter_is_a_clear_error(trained_tiny, built_data, tmp_path):
    from handprior_runtime.eval.evaluate import run_eval
    from handprior_runtime.eval.settings import EvalSettings

    st = EvalSettings(quick=True, baselines=(), seeds=1, max_frames=60, steps=1, ae_steps=5, device="cpu",
                      controllability=True, plots=False)
    with pytest.raises(ValueError, match="no control adapter fits this prior"):
        run_eval(trained_tiny, built_data, tmp_path / "e", st)
    with pytest.raises(Exception, match="control guidance"):
        replace(st, control_guidance=-1.0)


def test_a_gesture_request_is_also_held_against_the_prior_on_bodies_with_that_gesture(stage_run, built_data):
    from handprior_runtime.data.captions import clips_with_gestures

    _, out, _ = stage_run
    q = json.loads((out / "controllability.json").read_text())["quality"]
    bowing = sorted(clips_with_gestures(built_data, ("bow",), "test"))
    assert bowing and not clips_with_gestures(built_data, ("no such gesture",), "test")
    where = [k for k in q if "bodies" in q[k]]
    prior = next(k for k in where if k.startswith("prior on "))
    control = next(k for k in where if k.startswith("control fist 0.2 while bowing, on "))
    assert 1 <= q[prior]["bodies"] == q[control]["bodies"] <= len(bowing)
    assert q[control]["reference"] == prior and q[control]["matched_gestures"] == ["bow"]
    assert q[prior]["within_10pct"] is None and isinstance(q[control]["within_10pct"], bool)
    # Its ratios are to the prior's hands on the same bodies, against the same real windows.
    assert q[control]["prior_fid_matched"] == q[prior]["fid_matched"]
    assert q[control]["fid_matched_vs_prior"] == pytest.approx(q[control]["fid_matched"] / q[prior]["fid_matched"])
    assert q[control]["jerk_vs_prior"] == pytest.approx(q[control]["jerk"] / q[prior]["jerk"])
    assert control in (out / "controllability.md").read_text()
