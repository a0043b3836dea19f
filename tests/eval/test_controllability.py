"""Controllability measurement runs end to end on a real (tiny) prior and adapter."""

from __future__ import annotations

import math

import pytest
import torch

from handprior_runtime.data import attributes as attr
from handprior_runtime.data.dataset import make_synthetic_dataset
from handprior_runtime.engine.options import SessionOptions
from handprior_runtime.eval import controllability as ctl
from handprior_runtime.model import adapters as ad
from handprior_runtime.model import text_encoder
from handprior_runtime.model.checkpoint import load_checkpoint

OPTS = SessionOptions(steps=2, guidance=1.5)


@pytest.fixture(scope="module")
def setup(tiny_checkpoint, tmp_path_factory):
    data = make_synthetic_dataset(tmp_path_factory.mktemp("d") / "d", num_frames=300, seed=1)
    loaded = load_checkpoint(tiny_checkpoint)
    return loaded, data


def _loaded_adapter(loaded, kind, gate):
    torch.manual_seed(0)
    a = ad.ControlAdapter(ad.AdapterConfig.for_prior(kind, loaded.config)).eval()
    with torch.no_grad():
        a.gamma.fill_(gate)
    cal = {n: attr.AttributeCalibration.fit(n, torch.rand(100).numpy() * 0.6) for n in attr.ATTRIBUTES}
    return ad.LoadedAdapter(a, a.config, loaded.meta["checksum"], cal if kind == "attribute" else {})


def test_closed_gates_measure_the_prior_at_every_level(setup, one_thread, tmp_path):
    loaded, data = setup
    res = ctl.attribute_controllability(loaded.model, _loaded_adapter(loaded, "attribute", 0.0), data,
                                        num_windows=4, opts=OPTS, rollout=1)
    assert len(res.measured_mean) == len(ctl.DEFAULT_LEVELS) and res.windows >= 2
    for m in res.measured_mean:  # zero gates: the adapter is the prior, whatever the level
        assert m == pytest.approx(res.prior_mean, abs=1e-6)
    assert math.isnan(res.spearman_levels)  # no relation to rank
    ctl.plot_attribute_controllability(res, tmp_path / "c.png")
    assert (tmp_path / "c.png").stat().st_size > 1000
    ctl.write_report(res, tmp_path / "c.json")


def test_open_gates_move_the_measurement(setup, one_thread):
    loaded, data = setup
    res = ctl.attribute_controllability(loaded.model, _loaded_adapter(loaded, "attribute", 3.0), data,
                                        num_windows=4, opts=OPTS, rollout=1)
    assert max(abs(m - res.prior_mean) for m in res.measured_mean) > 1e-3
    assert -1.0 <= res.spearman_samples <= 1.0


@pytest.mark.skipif(not text_encoder.available(), reason="the text extra (handprior[text]) is not installed")
def test_text_match_rate_with_closed_gates_equals_the_prior(setup, one_thread):
    loaded, data = setup
    res = ctl.text_controllability(loaded.model, _loaded_adapter(loaded, "text", 0.0), data, num_windows=4, opts=OPTS, rollout=1)
    assert res.adapter_match_rate == res.prior_match_rate
    assert set(res.prompts) == set(ctl.TEXT_PROMPTS)
