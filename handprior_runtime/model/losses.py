"""Training losses of the prior (paper 3.4) and the differentiable hand FK.

    L_total = L_rec + lambda_geo * L_geo + lambda_sym * L_sym

Units and scale. Hand joint positions come out of :func:`hand_joint_positions`
in cm (the data's unit), but L_geo and L_sym are computed on positions in
decimetres (cm / 10). The reason is balance against L_rec, which we take as
the *mean* absolute error over the 192 rotation entries (the paper's
per-frame 1-norm divided by the number of entries, so its scale does not
depend on the hand dimension): a typical finger error of a few cm would give
squared errors of ~10 cm^2, making 0.1 * L_geo dominate L_rec (~0.05-0.2) by
an order of magnitude and swamp the rotation supervision; in metres it would
vanish (~1e-3 m^2). In dm both geometric terms are of the order of L_rec for
errors of a few cm, so the paper's lambda_geo = 0.1 and lambda_sym = 0.2 act
as the regularisers they are meant to be. (Sum-over-entries L1 with cm
positions would have about the same ratio, within a factor of two.)
"""

from __future__ import annotations

import numpy as np
import torch

from handprior_runtime.core import rotations as rot
from handprior_runtime.core import skeleton as sk

LAMBDA_GEO = 0.1
LAMBDA_SYM = 0.2
POSITION_SCALE = 0.1  # cm -> dm inside L_geo and L_sym (see the module docstring)
# L_rec's norm. The paper's L1 makes x0_hat the per-entry conditional *median*
# given x_t, not the mean the DDPM/DDIM updates assume: where a minority of
# windows leave the history's pose (a pose change in 41% of test windows within
# 45 frames, most of them in different directions), the median stays, and the
# sampler all but never leaves (5% of the bundled prior's samples do; README,
# "Hands that hold one pose"). 'l2' (squared error) is the denoising objective the samplers are
# derived for. Scaled by L2_SCALE so that, at the typical 6D error of a trained
# prior (|d| ~ 0.05), its gradient 2 * L2_SCALE * d is L1's 1. 'l2-fingers':
# L2 on the finger joints, whose poses are the multimodal part, and the paper's
# L1 on the two wrists.
REC_NORMS = ("l1", "l2", "l2-fingers")
L2_SCALE = 10.0

HAND_FK_JOINTS = 21  # per hand: wrist, 15 finger joints, 5 fingertips (hand_subtree order)
# Indices into the 21 of the L_sym pairs: the wrist and the 5 fingertips.
DUAL_JOINTS = (0, 16, 17, 18, 19, 20)


class _HandFK:
    """Precomputed, vectorised hand FK structure for a skeleton (both hands at once)."""

    def __init__(self, skeleton: sk.Skeleton):
        hand_pos = {n: i for i, n in enumerate(sk.HAND_JOINTS)}
        rot_index, offsets, local_parents = [], [], None
        for side in sk.SIDES:
            members, lp = sk.hand_subtree(side, skeleton)
            if len(members) != HAND_FK_JOINTS:
                raise ValueError(f"{side} hand subtree has {len(members)} joints, expected {HAND_FK_JOINTS}")
            if local_parents is None:
                local_parents = lp
            elif lp != local_parents:
                raise ValueError("left and right hand subtrees differ in structure")
            names = [skeleton.names[j] for j in members]
            rot_index.append([hand_pos[n] if n in hand_pos else -1 for n in names])
            offsets.append(skeleton.offsets[members])
        rot_index = np.asarray(rot_index)  # (2, 21), -1 for the fingertips
        self.has_rot = rot_index[0] >= 0
        if not (rot_index[0, ~self.has_rot] == -1).all() or not (self.has_rot == (rot_index[1] >= 0)).all():
            raise ValueError("inconsistent hand joint sets")
        nrot = int(self.has_rot.sum())
        if not self.has_rot[:nrot].all():
            raise ValueError("rotating hand joints must precede the fingertips")
        self.rot_index = torch.as_tensor(rot_index[:, :nrot].reshape(-1))  # (2*16,) into HAND_JOINTS
        self.nrot = nrot
        self.offsets = torch.as_tensor(np.stack(offsets), dtype=torch.float64)  # (2, 21, 3) cm
        depth = [0] * HAND_FK_JOINTS
        for j in range(1, HAND_FK_JOINTS):
            depth[j] = depth[local_parents[j]] + 1
        # Per depth level >= 1: the children's joint indices and their parents'
        # slots within the previous level (a parent is always one level up).
        self.levels = []
        prev, order = [0], [0]
        for dlev in range(1, max(depth) + 1):
            ch = [j for j in range(HAND_FK_JOINTS) if depth[j] == dlev]
            rotating = bool(self.has_rot[ch].all())
            if not rotating and self.has_rot[ch].any():
                raise ValueError("a depth level mixes rotating joints and end points")
            slots = torch.tensor([prev.index(local_parents[j]) for j in ch])
            self.levels.append((torch.tensor(ch), slots, rotating))
            prev, order = ch, order + ch
        self.inverse_order = torch.as_tensor(np.argsort(order))

    def __call__(self, hands: torch.Tensor, wrist_pos: torch.Tensor) -> torch.Tensor:
        batch = hands.shape[:-2]
        dev = hands.device
        R = rot.r6d_to_matrix(hands.index_select(-2, self.rot_index.to(dev)))
        R = R.reshape(*batch, 2, self.nrot, 3, 3)  # wrist global, fingers local
        offsets = self.offsets.to(dev, hands.dtype)
        g_rot = R[..., 0:1, :, :]  # (..., 2, 1, 3, 3) global rotations of the previous level
        g_pos = wrist_pos[..., None, :]  # (..., 2, 1, 3)
        pos_levels = [g_pos]
        for ch, slots, rotating in self.levels:
            ch, slots = ch.to(dev), slots.to(dev)
            p_rot = g_rot.index_select(-3, slots)
            g_pos = g_pos.index_select(-2, slots) + (p_rot @ offsets[:, ch, :, None])[..., 0]
            pos_levels.append(g_pos)
            if rotating:
                g_rot = p_rot @ R.index_select(-3, ch)
        pos = torch.cat(pos_levels, dim=-2)  # (..., 2, 21, 3) in level order
        return pos.index_select(-2, self.inverse_order.to(dev))


_FK_CACHE: dict[tuple, _HandFK] = {}


def _hand_fk(skeleton: sk.Skeleton) -> _HandFK:
    key = (skeleton.names, skeleton.parents, np.ascontiguousarray(skeleton.offsets, dtype=np.float64).tobytes())
    fk = _FK_CACHE.get(key)
    if fk is None:
        if len(_FK_CACHE) > 64:
            _FK_CACHE.clear()
        fk = _FK_CACHE[key] = _HandFK(skeleton)
    return fk


def hand_joint_positions(hands: torch.Tensor, wrist_pos: torch.Tensor, skeleton: sk.Skeleton = sk.TEMPLATE) -> torch.Tensor:
    """Differentiable FK of both hands.

    hands: (..., 32, 6) or (..., 192) r6d in ``skeleton.HAND_JOINTS`` order (wrists
        GLOBAL in the facing-canonical frame, fingers local).
    wrist_pos: (..., 2, 3) wrist positions (left, right), cm, same frame.
    Returns (..., 2, 21, 3) positions in cm: per hand [wrist, 15 finger joints
    (thumb1..3, index1..3, middle, ring, pinky), 5 fingertips (thumb..pinky)],
    i.e. ``skeleton.hand_subtree(side)`` order.
    """
    if hands.shape[-1] != 6:
        hands = hands.reshape(*hands.shape[:-1], len(sk.HAND_JOINTS), 6)
    return _hand_fk(skeleton)(hands, wrist_pos.to(hands.dtype))


def _as_joints(x: torch.Tensor) -> torch.Tensor:
    return x if x.shape[-1] == 6 else x.reshape(*x.shape[:-1], -1, 6)


def joint_weights(wrist_weight: float = 1.0) -> torch.Tensor:
    """(32, 1) weights of the hand state's rotations in L_rec: the two wrists
    ``wrist_weight``, every finger joint 1."""
    w = torch.ones(len(sk.HAND_JOINTS), 1)
    w[list(sk.HAND_WRISTS)] = wrist_weight
    return w


def rec_loss(pred: torch.Tensor, target: torch.Tensor, wrist_weight: float = 1.0, norm: str = "l1") -> torch.Tensor:
    """L_rec: L1 (the paper's; ``norm='l2'``: L2_SCALE x squared error;
    'l2-fingers': that on the fingers, L1 on the wrists) on the 6D rotations +
    the same on their frame differences.

    pred, target: (B, L, 192) or (B, L, 32, 6). Mean over entries and frames
    (the frame differences cover the L-1 steps within the window); the wrists'
    entries count ``wrist_weight`` times (1: the paper's plain mean).
    """
    if norm not in REC_NORMS:
        raise ValueError(f"norm must be one of {', '.join(REC_NORMS)}, got {norm!r}")
    pred, target = _as_joints(pred), _as_joints(target)
    w = joint_weights(wrist_weight).to(pred) if wrist_weight != 1.0 else None

    squared = None if norm == "l1" else torch.ones(len(sk.HAND_JOINTS), 1, dtype=torch.bool, device=pred.device)
    if norm == "l2-fingers":
        squared[list(sk.HAND_WRISTS)] = False

    def norm_of(d: torch.Tensor) -> torch.Tensor:
        e = d.abs() if squared is None else torch.where(squared, L2_SCALE * d.pow(2), d.abs())
        return (e * w).mean() if w is not None else e.mean()

    err = norm_of(pred - target)
    if pred.shape[1] < 2:
        return err
    dp = pred[:, 1:] - pred[:, :-1]
    dt = target[:, 1:] - target[:, :-1]
    return err + norm_of(dp - dt)


def geo_loss(pred_pos: torch.Tensor, target_pos: torch.Tensor) -> torch.Tensor:
    """L_geo: mean squared L2 distance of the FK hand joints (inputs (..., 2, 21, 3) in cm, loss in dm^2)."""
    return ((pred_pos - target_pos) * POSITION_SCALE).pow(2).sum(-1).mean()


def _inter_hand_distance(pos: torch.Tensor) -> torch.Tensor:
    idx = torch.tensor(DUAL_JOINTS, device=pos.device)
    p = pos.index_select(-2, idx) * POSITION_SCALE  # (..., 2, 6, 3) dm
    diff = p[..., 0, :, :] - p[..., 1, :, :]
    return torch.sqrt(diff.pow(2).sum(-1) + 1e-12)  # (..., 6)


def sym_loss(pred_pos: torch.Tensor, target_pos: torch.Tensor) -> torch.Tensor:
    """L_sym: squared error of the left-right distances of the wrists and the 5
    fingertip pairs (inputs (..., 2, 21, 3) in cm, distances in dm)."""
    return (_inter_hand_distance(pred_pos) - _inter_hand_distance(target_pos)).pow(2).mean()


def prior_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    wrist_pos: torch.Tensor,
    lambda_geo: float = LAMBDA_GEO,
    lambda_sym: float = LAMBDA_SYM,
    target_pos: torch.Tensor | None = None,
    wrist_weight: float = 1.0,
    rec_norm: str = "l1",
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The composite loss.

    pred: (B, L, 192) x0_hat; target: (B, L, 192) or (B, L, 32, 6) ground truth;
    wrist_pos: (B, L, 2, 3) raw wrist positions (cm). ``target_pos`` may pass
    precomputed ground-truth FK positions (B, L, 2, 21, 3).
    Returns (total, {"rec", "geo", "sym"} detached terms).
    """
    pred = _as_joints(pred.float())
    target = _as_joints(target.float())
    wrist_pos = wrist_pos.float()
    l_rec = rec_loss(pred, target, wrist_weight, rec_norm)
    pred_pos = hand_joint_positions(pred, wrist_pos)
    if target_pos is None:
        with torch.no_grad():
            target_pos = hand_joint_positions(target, wrist_pos)
    l_geo = geo_loss(pred_pos, target_pos)
    l_sym = sym_loss(pred_pos, target_pos)
    total = l_rec + lambda_geo * l_geo + lambda_sym * l_sym
    return total, {"rec": l_rec.detach(), "geo": l_geo.detach(), "sym": l_sym.detach()}
