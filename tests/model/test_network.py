"""The body-hand prior network (model.py)."""

from __future__ import annotations

import pytest
import torch
from torch.nn.attention import SDPBackend, sdpa_kernel
from torch.utils.flop_counter import FlopCounterMode

from handprior_runtime.model import network as M
from handprior_runtime.model.losses import prior_loss
from handprior_runtime.model.network import (
    CONFIGS,
    KCCA,
    Condition,
    ConditionEncoder,
    DenoiseStep,
    HandPrior,
    PriorConfig,
    count_parameters,
    denoiser_flops,
    hold_future,
    sample_condition_masks,
)

TINY = CONFIGS["tiny"]


def _inputs(B=3, seed=0, cfg=TINY):
    g = torch.Generator().manual_seed(seed)
    body = torch.randn(B, cfg.window_frames, 22, 12, generator=g)
    hist = torch.randn(B, cfg.history_frames, 192, generator=g)
    x_t = torch.randn(B, cfg.window_frames, 192, generator=g)
    t = torch.randint(0, 50, (B,), generator=g)
    return body, hist, x_t, t


def _model(cfg=TINY, seed=0) -> HandPrior:
    torch.manual_seed(seed)
    m = HandPrior(cfg).eval()
    # AdaLN starts at zero (identity); give it weights so the tests exercise it.
    with torch.no_grad():
        m.modulation.weight.normal_(0, 0.02)
    return m


def test_constants_and_configs():
    assert (M.P, M.L) == (10, 45)
    assert set(CONFIGS) >= {"paper", "default", "tiny"}
    assert CONFIGS["paper"].latent_dim == 256 and CONFIGS["paper"].num_layers == 4 and CONFIGS["paper"].num_heads == 4
    for cfg in CONFIGS.values():
        assert PriorConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError):
        PriorConfig(latent_dim=30, num_heads=4)
    with pytest.raises(ValueError):
        PriorConfig.from_dict({**TINY.to_dict(), "bogus": 1})
    assert count_parameters(HandPrior("paper")) > count_parameters(HandPrior("default")) > count_parameters(HandPrior("tiny"))


@pytest.mark.parametrize("use_kcca", [True, False])
@pytest.mark.parametrize("use_lower_body", [True, False])
def test_shapes(use_kcca, use_lower_body):
    cfg = TINY.replace(use_kcca=use_kcca, use_lower_body=use_lower_body)
    m = _model(cfg)
    body, hist, x_t, t = _inputs(cfg=cfg)
    B, d, N, H, dh = 3, cfg.latent_dim, cfg.num_layers, cfg.num_heads, cfg.head_dim
    with torch.no_grad():
        cond = m.encode_condition(body, hist)
        assert cond.hand_cond.shape == (B, 45, d)
        assert cond.history_tokens.shape == (B, 10, d)
        G, Mm = (5, 45) if use_kcca else (1, 6 * 45)
        assert cond.cross_k.shape == cond.cross_v.shape == (N, B, H, G, Mm, dh)
        assert cond.gate_root.shape == (N, B, 45, cfg.gate_hidden if use_kcca else 0)
        x0, gates = m.denoise(x_t, t, cond, return_gates=True)
        assert x0.shape == (B, 45, 192)
        assert len(gates) == N
        if use_kcca:
            assert all(a.shape == (B, 45, 5) for a in gates)
        else:
            assert all(a is None for a in gates)
        out = m(x_t, t, body, hist, torch.ones(B, dtype=torch.bool))
        assert out.shape == (B, 45, 192) and torch.isfinite(out).all()
        # history as (B, P, 32, 6) is accepted too
        assert torch.equal(m.encode_condition(body, hist.view(B, 10, 32, 6)).history_tokens, cond.history_tokens)


def test_lower_body_ablation_ignores_legs():
    m = _model(TINY.replace(use_lower_body=False))
    body, hist, x_t, t = _inputs()
    body2 = body.clone()
    body2[:, :, 14:] += 3.0  # leg joints only
    with torch.no_grad():
        assert torch.equal(m(x_t, t, body, hist, torch.ones(3, dtype=torch.bool)), m(x_t, t, body2, hist, torch.ones(3, dtype=torch.bool)))
    m_full = _model(TINY)
    with torch.no_grad():
        assert not torch.allclose(m_full(x_t, t, body, hist, torch.ones(3, dtype=torch.bool)), m_full(x_t, t, body2, hist, torch.ones(3, dtype=torch.bool)))


def test_kcca_gate_sums_to_one_and_follows_root_token():
    m = _model()
    body, hist, x_t, t = _inputs()
    with torch.no_grad():
        cond = m.encode_condition(body, hist)
        _, gates = m.denoise(x_t, t, cond, return_gates=True)
        for a in gates:
            assert torch.allclose(a.sum(-1), torch.ones(a.shape[:-1]), atol=1e-6)
            assert (a > 0).all()
        # Change only the root (pelvis) features: keep every other condition
        # tensor of the first window and swap in the root token's gate input.
        body2 = body.clone()
        body2[:, :, 0] += 2.0
        cond2 = m.encode_condition(body2, hist)
        hybrid = cond._replace(gate_root=cond2.gate_root)
        _, gates2 = m.denoise(x_t, t, hybrid, return_gates=True)
        assert not torch.allclose(gates[0], gates2[0], atol=1e-5)

    # The KCCA module alone: same query, different root token -> different alpha.
    kcca = KCCA(TINY)
    x = torch.randn(2, 45, TINY.latent_dim)
    chain = torch.randn(2, 5, 45, TINY.latent_dim)
    _, _, groot = kcca.project_memory(chain)
    chain_b = chain.clone()
    chain_b[:, 0] += 1.0
    _, _, groot_b = kcca.project_memory(chain_b)
    a1, a2 = kcca.gate_weights(x, groot), kcca.gate_weights(x, groot_b)
    assert torch.allclose(a1.sum(-1), torch.ones(2, 45), atol=1e-6)
    assert not torch.allclose(a1, a2, atol=1e-5)
    # ... and changing a non-root level leaves the gate alone.
    chain_c = chain.clone()
    chain_c[:, 3] += 1.0
    assert torch.equal(kcca.gate_weights(x, kcca.project_memory(chain_c)[2]), a1)


def test_kcca_attends_over_window_per_level():
    """Attention(Q_n, c_k) is a real attention over the L tokens of level k."""
    kcca = KCCA(TINY)
    x = torch.randn(1, 45, TINY.latent_dim)
    chain = torch.randn(1, 5, 45, TINY.latent_dim)
    k, v, g = kcca.project_memory(chain)
    out, _ = kcca(x, k, v, g)
    chain2 = chain.clone()
    chain2[:, 2, 30] += 1.0  # one frame of the shoulder level
    k2, v2, g2 = kcca.project_memory(chain2)
    out2, _ = kcca(x, k2, v2, g2)
    assert not torch.allclose(out[:, 0], out2[:, 0], atol=1e-6)  # frame 0 sees frame 30 of that level


def test_kcca_is_the_papers_sum_of_gated_level_attentions():
    """The fused form (one softmax per level over one 5L-key matmul) is exactly
    h = sum_k alpha_k Attention(Q, c_k) with five separate attentions."""
    torch.manual_seed(0)
    kcca = KCCA(TINY).double()
    B, L, d = 3, 45, TINY.latent_dim
    x = torch.randn(B, L, d, dtype=torch.float64)
    k, v, g = kcca.project_memory(torch.randn(B, 5, L, d, dtype=torch.float64))
    out, alpha = kcca(x, k, v, g)
    q = kcca.q(x).view(B, L, kcca.h, kcca.dh).transpose(1, 2)
    levels = [torch.softmax(q @ k[:, :, i].transpose(-1, -2) * kcca.dh**-0.5, -1) @ v[:, :, i] for i in range(5)]
    h = sum(alpha[:, None, :, i, None] * levels[i] for i in range(5))
    torch.testing.assert_close(out, kcca.out(h.transpose(1, 2).reshape(B, L, d)), rtol=0, atol=1e-12)


def test_null_condition_ignores_body_and_history():
    m = _model()
    body, hist, x_t, t = _inputs()
    body2, hist2, _, _ = _inputs(seed=1)
    off = torch.zeros(3, dtype=torch.bool)
    on = torch.ones(3, dtype=torch.bool)
    with torch.no_grad():
        a = m(x_t, t, body, hist, off)
        b = m(x_t, t, body2, hist2, off)
        assert torch.equal(a, b)
        null = m.null_condition(3)
        assert torch.equal(m.denoise(x_t, t, null), a)
        assert not torch.allclose(m(x_t, t, body, hist, on), m(x_t, t, body2, hist2, on))
        # history dropped alone (cold start): independent of history, not of body
        c = m(x_t, t, body, hist, on, history_mask=off)
        assert torch.equal(c, m(x_t, t, body, hist2, on, history_mask=off))
        assert not torch.allclose(c, m(x_t, t, body2, hist, on, history_mask=off))
        # mixed mask: rows are independent
        mixed = torch.tensor([True, False, True])
        y = m(x_t, t, body, hist, mixed)
        assert torch.allclose(y[0], m(x_t, t, body, hist, on)[0], atol=1e-6)
        assert torch.allclose(y[1], a[1], atol=1e-6)


def test_split_equals_forward_and_export_modules():
    for cfg in (TINY, TINY.replace(use_kcca=False)):
        m = _model(cfg)
        body, hist, x_t, t = _inputs(cfg=cfg)
        mask = torch.tensor([True, False, True])
        hmask = torch.tensor([True, True, False])
        with torch.no_grad():
            ref = m(x_t, t, body, hist, mask, hmask)
            cond = m.encode_condition(body, hist, mask, hmask)
            assert torch.equal(m.denoise(x_t, t, cond), ref)
            parts = ConditionEncoder(m)(body, hist, mask, hmask)
            assert isinstance(parts, tuple) and len(parts) == len(Condition._fields)
            assert torch.equal(DenoiseStep(m)(x_t, t, *parts), ref)


def test_condition_batching_helpers():
    m = _model()
    body, hist, x_t, t = _inputs()
    with torch.no_grad():
        cond = m.encode_condition(body, hist)
        null = m.null_condition(3)
        both = Condition.cat([cond, null])
        assert both.batch_size == 6
        y = m.denoise(torch.cat([x_t, x_t]), torch.cat([t, t]), both)
        assert torch.allclose(y[:3], m.denoise(x_t, t, cond), atol=1e-5)
        assert torch.allclose(y[3:], m.denoise(x_t, t, null), atol=1e-5)
        rep = cond.repeat(2)
        y2 = m.denoise(x_t.repeat_interleave(2, 0), t.repeat_interleave(2, 0), rep)
        assert torch.allclose(y2[::2], m.denoise(x_t, t, cond), atol=1e-5)


def test_last_block_shortcut_matches_full_block():
    """The last block skips the history tokens' outputs; that must not change the result."""
    m = _model()
    body, hist, x_t, t = _inputs()
    cfg = m.config
    with torch.no_grad():
        cond = m.encode_condition(body, hist)
        ref = m.denoise(x_t, t, cond)
        args = t.float()[:, None] * m.t_freqs
        temb = torch.nn.functional.silu(m.t_mlp(torch.cat([torch.sin(args), torch.cos(args)], -1)))
        mod = m.modulation(temb).view(x_t.shape[0], -1, cfg.latent_dim)
        h = torch.cat([cond.history_tokens, m.in_proj(x_t) + cond.hand_cond], 1)
        for i, blk in enumerate(m.blocks):  # every block in full
            h, _ = blk(h, mod[:, i * 9 : (i + 1) * 9], cond.cross_k[i], cond.cross_v[i], cond.gate_root[i], last=False)
        h = m.final_norm(h[:, cfg.history_frames :]) * (1 + mod[:, -1][:, None]) + mod[:, -2][:, None]
        full = m.out_proj(h)
    assert torch.allclose(full, ref, atol=1e-5)


def test_hold_future_and_condition_masks():
    body = torch.arange(4 * 45, dtype=torch.float32).view(4, 45, 1, 1).expand(4, 45, 22, 12).clone()
    known = torch.tensor([45, 1, 10, 44])
    out = hold_future(body, known)
    assert torch.equal(out[0], body[0])
    assert (out[1] == body[1, 0]).all()
    assert torch.equal(out[2, :10], body[2, :10]) and (out[2, 10:] == body[2, 9]).all()
    assert torch.equal(out[3, :44], body[3, :44]) and (out[3, 44] == body[3, 43]).all()
    cfg = TINY.replace(p_uncond=0.1, p_drop_history=0.1, p_truncate_future=0.3)
    keep, keep_h, kn = sample_condition_masks(cfg, 20000, torch.Generator().manual_seed(0))
    assert abs((~keep).float().mean() - 0.1) < 0.01
    assert not (keep_h & ~keep).any()
    assert abs((keep & ~keep_h).float().mean() - 0.9 * 0.1) < 0.01
    assert kn.min() >= 1 and kn.max() <= 45
    assert abs((kn < 45).float().mean() - 0.3 * 44 / 45) < 0.015


def test_every_parameter_gets_a_gradient():
    """DDP runs with find_unused_parameters=False: every parameter must be used."""
    for cfg in (TINY, TINY.replace(use_kcca=False)):
        m = _model(cfg).train()
        body, hist, x_t, t = _inputs(cfg=cfg)
        m(x_t, t, body, hist, torch.tensor([True, False, True]), torch.tensor([True, True, False])).square().mean().backward()
        missing = [n for n, p in m.named_parameters() if p.grad is None]
        assert not missing


@pytest.mark.parametrize("name", ["tiny", "default"])
@pytest.mark.parametrize("use_kcca", [True, False])
def test_denoiser_flops_matches_flop_counter(name, use_kcca):
    cfg = CONFIGS[name].replace(use_kcca=use_kcca)
    m = HandPrior(cfg).eval()
    body, hist, x_t, t = _inputs(B=2, cfg=cfg)
    with torch.no_grad():
        cond = m.encode_condition(body, hist)
        # The math SDPA backend decomposes into matmuls the counter sees.
        with sdpa_kernel(SDPBackend.MATH), FlopCounterMode(display=False) as fc:
            m.denoise(x_t, t, cond)
    counted = fc.get_total_flops()
    analytic = denoiser_flops(cfg, batch=2)
    assert abs(analytic - counted) / counted < 0.2
    assert denoiser_flops(cfg, batch=4) == 2 * analytic


def test_tiny_model_overfits_one_batch():
    torch.manual_seed(0)
    cfg = TINY
    m = HandPrior(cfg).train()
    from handprior_runtime.core import rotations as rot

    g = torch.Generator().manual_seed(0)
    B = 4
    body = torch.randn(B, 45, 22, 12, generator=g)
    hist = torch.randn(B, 10, 192, generator=g)
    # smooth hand motion: a random pose per window plus a slow drift
    drift = torch.linspace(0, 1, 45)[None, :, None, None] * torch.randn(B, 1, 32, 3, generator=g) * 0.3
    aa = torch.randn(B, 1, 32, 3, generator=g) * 0.5 + drift
    x0 = rot.matrix_to_r6d(rot.axis_angle_to_matrix(aa)).reshape(B, 45, 192)
    wrist = torch.randn(B, 45, 2, 3, generator=g) * 20
    t = torch.randint(0, 10, (B,), generator=g)
    x_t = x0 + 0.1 * torch.randn(B, 45, 192, generator=g)
    keep = torch.ones(B, dtype=torch.bool)
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    first = None
    for _ in range(150):
        loss, _ = prior_loss(m(x_t, t, body, hist, keep), x0, wrist)
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < first / 10, (first, loss.item())


def test_half_precision_model_runs():
    """The engine may cast the whole model to half precision (on CUDA); bf16 on CPU checks the dtype plumbing."""
    m = _model()
    body, hist, x_t, t = _inputs()
    with torch.no_grad():
        ref = m(x_t, t, body, hist, torch.ones(3, dtype=torch.bool))
        h = m.to(torch.bfloat16)
        cond = h.encode_condition(body.bfloat16(), hist.bfloat16())
        out = h.denoise(x_t.bfloat16(), t, cond)
        null = h.null_condition(3)
        assert out.dtype == torch.bfloat16 and null.hand_cond.dtype == torch.bfloat16
        assert (out.float() - ref).abs().max() < 0.1 * ref.abs().max()
