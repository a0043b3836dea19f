"""Training losses and the differentiable hand FK (losses.py)."""

from __future__ import annotations

import pytest
import torch

from handprior_runtime.core import kinematics as kin
from handprior_runtime.core import rotations as rot
from handprior_runtime.core import skeleton as sk
from handprior_runtime.model.losses import (
    DUAL_JOINTS,
    LAMBDA_GEO,
    LAMBDA_SYM,
    L2_SCALE,
    geo_loss,
    hand_joint_positions,
    prior_loss,
    rec_loss,
    sym_loss,
)


def _random_pose(T=5, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    skel = sk.TEMPLATE
    local = rot.axis_angle_to_matrix(torch.randn(T, len(skel), 3, generator=g, dtype=dtype) * 0.7)
    pos = torch.as_tensor(skel.offsets, dtype=dtype).expand(T, -1, -1).clone()
    pos[:, 0] = torch.randn(T, 3, generator=g, dtype=dtype) * 10 + torch.tensor([0, 95.0, 0], dtype=dtype)
    g_rot, g_pos = kin.forward_kinematics(skel.parents, local, pos)
    hands = torch.stack(
        [rot.matrix_to_r6d(g_rot[:, skel.index(n)] if n.endswith("_wrist") else local[:, skel.index(n)]) for n in sk.HAND_JOINTS], 1
    )
    wrist = torch.stack([g_pos[:, skel.index("left_wrist")], g_pos[:, skel.index("right_wrist")]], 1)
    return hands, wrist, g_pos


def test_hand_fk_matches_full_skeleton_fk():
    hands, wrist, g_pos = _random_pose()
    out = hand_joint_positions(hands, wrist)
    assert out.shape == (5, 2, 21, 3)
    ref = torch.stack([g_pos[:, sk.hand_subtree(side)[0]] for side in sk.SIDES], 1)
    assert torch.allclose(out, ref, atol=1e-9)
    # flat (..., 192) input and extra batch dims
    out2 = hand_joint_positions(hands.reshape(1, 5, 192), wrist[None])
    assert out2.shape == (1, 5, 2, 21, 3) and torch.allclose(out2[0], out)
    # rest pose: fingertips at wrist + summed template offsets
    rest = torch.as_tensor(rot.identity_r6d((32,)), dtype=torch.float64)
    pos = hand_joint_positions(rest, torch.zeros(2, 3, dtype=torch.float64))
    members, _ = sk.hand_subtree("left")
    tip = sk.TEMPLATE.index("left_middle_tip")
    chain, j = [], tip
    while j != members[0]:
        chain.append(j)
        j = sk.TEMPLATE.parents[j]
    expected = sum(torch.as_tensor(sk.TEMPLATE.offsets[c]) for c in chain)
    assert torch.allclose(pos[0, members.index(tip)], expected)


def _pred_target(seed=0):
    hands, wrist, _ = _random_pose(T=2 * 6, seed=seed, dtype=torch.float32)
    target = hands.reshape(2, 6, 32, 6)
    wrist = wrist.reshape(2, 6, 2, 3)
    return target, wrist


def test_each_term_zero_on_ground_truth_positive_otherwise():
    target, wrist = _pred_target()
    pos = hand_joint_positions(target, wrist)
    assert rec_loss(target, target).item() == 0
    assert geo_loss(pos, pos).item() == 0
    assert sym_loss(pos, pos).item() == 0
    total, terms = prior_loss(target.reshape(2, 6, 192), target, wrist)
    assert total.item() == 0 and all(v.item() == 0 for v in terms.values())

    g = torch.Generator().manual_seed(5)
    pred = (target + 0.05 * torch.randn(target.shape, generator=g)).reshape(2, 6, 192).requires_grad_(True)
    total, terms = prior_loss(pred, target, wrist)
    assert all(v.item() > 0 for v in terms.values()), terms
    assert total.item() == pytest.approx((terms["rec"] + LAMBDA_GEO * terms["geo"] + LAMBDA_SYM * terms["sym"]).item(), rel=1e-6)
    total.backward()
    assert torch.isfinite(pred.grad).all() and pred.grad.abs().sum() > 0

    # the velocity part of L_rec sees a constant offset as zero, a frame jitter as non-zero
    off = target + 0.1
    assert rec_loss(off, target).item() == pytest.approx(0.1, abs=1e-6)


def test_l1_is_minimised_by_the_median_l2_by_the_mean():
    """Why --rec-norm l2 exists: 7 of 10 windows stay in the history's pose (0),
    3 change it (1). The best single x0 under L1 stays; under L2 it moves by the
    share that changes, the mean the DDPM/DDIM updates are derived for."""
    target = torch.zeros(10, 2, 32, 6)
    target[7:] = 1.0
    grid = torch.linspace(0.0, 1.0, 101)
    best = {norm: grid[int(torch.stack([rec_loss(torch.full_like(target, float(c)), target, norm=norm)
                                         for c in grid]).argmin())].item() for norm in ("l1", "l2")}
    assert best["l1"] == pytest.approx(0.0) and best["l2"] == pytest.approx(0.3)
    assert rec_loss(target + 0.05, target, norm="l2").item() == pytest.approx(L2_SCALE * 0.05**2, rel=1e-5)
    with pytest.raises(ValueError, match="norm must be one of l1, l2"):
        rec_loss(target, target, norm="huber")
    # l2-fingers: the fingers' error squared, the wrists' as L1
    from handprior_runtime.core import skeleton as sk
    wrist_off, finger_off = target.clone(), target.clone()
    wrist_off[..., sk.HAND_WRISTS[0], :] += 0.05
    finger_off[..., sk.HAND_JOINTS.index("left_index1"), :] += 0.05
    per_entry = 1 / 32  # one of the 32 joints is off
    assert rec_loss(wrist_off, target, norm="l2-fingers").item() == pytest.approx(0.05 * per_entry, rel=1e-5)
    assert rec_loss(finger_off, target, norm="l2-fingers").item() == pytest.approx(L2_SCALE * 0.05**2 * per_entry, rel=1e-5)


def test_wrist_weight_scales_the_wrists_error_alone():
    from handprior_runtime.core import skeleton as sk
    target, _ = _pred_target()
    finger = sk.HAND_JOINTS.index("left_index1")
    for joint, factor in ((sk.HAND_WRISTS[0], 5.0), (sk.HAND_WRISTS[1], 5.0), (finger, 1.0)):
        off = target.clone()
        off[..., joint, :] += 0.1 * torch.arange(6.0)  # one joint off, by the same amount in every frame
        plain, weighted = rec_loss(off, target).item(), rec_loss(off, target, wrist_weight=5.0).item()
        assert plain > 0 and weighted == pytest.approx(factor * plain, rel=1e-6)
    assert rec_loss(target, target, wrist_weight=5.0).item() == 0


def test_geometric_scale_and_dual_pairs():
    target, wrist = _pred_target()
    pos = hand_joint_positions(target, wrist)
    shifted = pos + torch.tensor([1.0, 0.0, 0.0])  # 1 cm everywhere
    assert geo_loss(shifted, pos).item() == pytest.approx(0.01, rel=1e-4)  # in dm^2
    assert sym_loss(shifted, pos).item() == pytest.approx(0.0, abs=1e-9)  # both hands moved together
    assert DUAL_JOINTS == (0, 16, 17, 18, 19, 20)
    names = [sk.TEMPLATE.names[sk.hand_subtree("left")[0][j]] for j in DUAL_JOINTS]
    assert names == ["left_wrist"] + [f"left_{f}_tip" for f in sk.FINGERS]
    # moving only the left fingertips changes the inter-hand distances
    moved = pos.clone()
    moved[..., 0, 16:, :] += torch.tensor([0.0, 3.0, 0.0])
    assert sym_loss(moved, pos).item() > 0
