"""Control adapters on the frozen prior: zero gates are the prior, rows are independent,
OFF rows are bit-exact, files refuse another prior."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from handprior_runtime.core.constants import HAND_DIM, L, P
from handprior_runtime.model import adapters as ad
from handprior_runtime.model.checkpoint import load_checkpoint
from handprior_runtime.model.network import HandPrior


@pytest.fixture(scope="module")
def prior():
    torch.manual_seed(0)
    model = HandPrior("tiny").eval()
    # Non-trivial AdaLN so every block matters.
    with torch.no_grad():
        model.modulation.weight.normal_(0, 0.02)
    return model


def _inputs(B: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    body = torch.randn(B, L, 22, 12, generator=g)
    hist = torch.randn(B, P, HAND_DIM, generator=g)
    x = torch.randn(B, L, HAND_DIM, generator=g)
    t = torch.randint(0, 50, (B,), generator=g)
    return body, hist, x, t


def _adapter(prior, kind="attribute", gates=0.0, seed=1):
    torch.manual_seed(seed)
    a = ad.ControlAdapter(ad.AdapterConfig.for_prior(kind, prior.config)).eval()
    with torch.no_grad():
        a.gamma.fill_(gates)
    return a


def _controls(cfg, B, seed=0):
    rng = np.random.default_rng(seed)
    rows = [ad.attribute_vector({"fist": float(rng.uniform()), "spread_left": float(rng.uniform())}, cfg) for _ in range(B)]
    return ad.ControlBatch.stack(rows, cfg.control_dim)


def test_layer_masks_follow_the_paper(prior):
    n = prior.config.num_layers
    assert ad.default_layers("attribute", n) == tuple(range(n - 2, n))
    assert ad.default_layers("text", n) == tuple(range(n))
    with pytest.raises(ad.ControlError):
        ad.default_layers("colour", n)


@torch.no_grad()
@pytest.mark.parametrize("kind", ["attribute", "text"])
def test_zero_gates_equal_the_prior_exactly(prior, kind):
    body, hist, x, t = _inputs(4)
    cond = prior.encode_condition(body, hist)
    a = _adapter(prior, kind, gates=0.0)
    # Large, random control weights: only the gate keeps them out.
    for p in a.parameters():
        if p is not a.gamma:
            p.normal_(0, 1.0)
    vec = torch.randn(4, a.config.control_dim)
    hook = a.bind(ad.ControlBatch(vec, torch.tensor([ad.ON, ad.ON, ad.NULL, ad.OFF])))
    assert torch.equal(prior.denoise(x, t, cond, adapter=hook), prior.denoise(x, t, cond))


@torch.no_grad()
def test_open_gates_change_only_controlled_rows(prior):
    body, hist, x, t = _inputs(4)
    cond = prior.encode_condition(body, hist)
    a = _adapter(prior, gates=0.7)
    ctl = _controls(a.config, 4)
    ctl.state[1] = ad.OFF
    out = prior.denoise(x, t, cond, adapter=a.bind(ctl))
    base = prior.denoise(x, t, cond)
    assert torch.equal(out[1], base[1])  # OFF: bit for bit the prior
    for i in (0, 2, 3):
        assert (out[i] - base[i]).abs().max() > 1e-4


@torch.no_grad()
def test_mixed_controls_are_batch_invariant(prior):
    """A row's output depends on its own control only, not on its batch mates'."""
    B = 5
    body, hist, x, t = _inputs(B, seed=3)
    a = _adapter(prior, gates=0.5)
    ctl = _controls(a.config, B, seed=4)
    ctl.state[torch.tensor([1, 3])] = torch.tensor([ad.OFF, ad.NULL])
    out = prior.denoise(x, t, prior.encode_condition(body, hist), adapter=a.bind(ctl))
    for i in range(B):
        s = slice(i, i + 1)
        solo = prior.denoise(x[s], t[s], prior.encode_condition(body[s], hist[s]),
                             adapter=a.bind(ad.ControlBatch(ctl.vectors[s], ctl.state[s])))
        torch.testing.assert_close(out[s], solo, rtol=0, atol=1e-5)
    # Changing the other rows' controls leaves row 0 alone.
    other = ad.ControlBatch(ctl.vectors.clone(), ctl.state.clone())
    other.vectors[1:] = torch.roll(other.vectors[1:], 1, 0)
    other.state[1:] = ad.ON
    out2 = prior.denoise(x, t, prior.encode_condition(body, hist), adapter=a.bind(other))
    torch.testing.assert_close(out2[0], out[0], rtol=0, atol=1e-5)


def test_combine_guidance_rule():
    g = torch.Generator().manual_seed(0)
    u, b, c = (torch.randn(3, 4, 2, generator=g) for _ in range(3))
    torch.testing.assert_close(ad.combine_guidance(u, b, c, 1.0, 1.0), c)
    torch.testing.assert_close(ad.combine_guidance(u, b, b, 2.0, 3.0), u + 2.0 * (b - u))  # no control effect
    torch.testing.assert_close(ad.combine_guidance(u, b, c, 1.5, 2.5), u + 1.5 * (b - u) + 2.5 * (c - b))
    s = torch.tensor([1.0, 2.0, 3.0])
    out = ad.combine_guidance(u, b, c, 1.0, s)
    for i in range(3):
        torch.testing.assert_close(out[i], b[i] + s[i] * (c[i] - b[i]))


@torch.no_grad()
def test_adapted_denoiser_off_rows_match_the_prior_with_body_guidance(prior):
    body, hist, x, t = _inputs(3, seed=5)
    cond, null = prior.encode_condition(body, hist), prior.null_condition(3)
    a = _adapter(prior, gates=0.6)
    ctl = _controls(a.config, 3)
    ctl.state[2] = ad.OFF
    fn = ad.adapted_denoiser(prior, cond, null, a, ctl, body_scale=1.5, control_scale=2.0)
    base = ad.adapted_denoiser(prior, cond, null, None, None, body_scale=1.5)
    out, ref = fn(x, t), base(x, t)
    torch.testing.assert_close(out[2], ref[2], rtol=0, atol=1e-5)
    assert (out[0] - ref[0]).abs().max() > 1e-4


def test_attribute_requests_are_validated(prior):
    cfg = ad.AdapterConfig.for_prior("attribute", prior.config)
    v = ad.attribute_vector({"fist": 0.8}, cfg)
    K = cfg.levels
    assert v.shape == (cfg.control_dim,)
    left, right = v[: K + 1], v[K + 1 : 2 * K + 2]
    assert left[K] == 1 and right[K] == 1 and np.isclose(left[:K].sum(), 1.0)
    assert v[2 * (K + 1):].sum() == 0  # spread absent
    for bad, msg in [({"grip": 0.5}, "unknown attribute"), ({"fist": 1.5}, "in \\[0, 1\\]"),
                     ({"fist": float("nan")}, "in \\[0, 1\\]"), ({"fist_middle": 0.2}, "unknown attribute"),
                     ({}, "at least one"), ({"fist": "tight"}, "number")]:
        with pytest.raises(ad.ControlError, match=msg):
            ad.attribute_vector(bad, cfg)


def test_save_load_round_trip_and_refuse_another_prior(prior, tiny_checkpoint, tmp_path):
    loaded = load_checkpoint(tiny_checkpoint)
    sha = loaded.meta["checksum"]
    a = _adapter(loaded.model, gates=0.3)
    out = ad.save_adapter(tmp_path / "ad", a, sha, meta={"note": "test"})
    size = sum(f.stat().st_size for f in out.iterdir())
    assert size < 1_000_000
    back = ad.load_adapter(out, sha)
    for k, v in a.state_dict().items():
        assert torch.equal(back.adapter.state_dict()[k], v)
    assert back.meta == {"note": "test"}
    with pytest.raises(ad.AdapterPriorMismatch, match="trained on the prior"):
        ad.load_adapter(out, "0" * 64)
    # A tampered weights file is refused too.
    doc = json.loads((out / ad.CONFIG_FILE).read_text())
    doc["sha256"] = "f" * 64
    (out / ad.CONFIG_FILE).write_text(json.dumps(doc))
    with pytest.raises(ad.AdapterError, match="sha256 mismatch"):
        ad.load_adapter(out, sha)
    with pytest.raises(ad.AdapterError, match="not found"):
        ad.load_adapter(tmp_path / "nothing", sha)
