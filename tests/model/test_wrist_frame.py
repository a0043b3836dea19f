"""The wrist and body-rotation representations inside the network (PriorConfig
``wrist_frame`` / ``body_rotations``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.features import body_features, facing_rotation, hand_state
from handprior_runtime.core.skeleton import BODY_JOINTS, HAND_JOINTS, TEMPLATE
from handprior_runtime.engine.backends import OnnxBackend, TorchBackend
from handprior_runtime.model.network import (
    CONFIGS,
    HandPrior,
    body_rotation_matrices,
    compose_chain,
    rotate_wrists,
    sample_condition_masks,
)

from ..rigs import smooth_template_motion

FOREARM = CONFIGS["tiny"].replace(wrist_frame="forearm", body_rotations="global")
ELBOWS = [BODY_JOINTS.index("left_elbow"), BODY_JOINTS.index("right_elbow")]


def _motion_features(T=45, seed=3):
    m = smooth_template_motion(T, seed=seed)
    body = torch.from_numpy(body_features(m)).double()
    hands = torch.from_numpy(hand_state(m)).double().reshape(1, T, -1)
    return m, body[None], hands


def test_chain_composition_gives_the_orientations_in_the_facing_frame():
    m, body, _ = _motion_features()
    g_rot, _ = m.fk()
    face_t = rot.transpose(facing_rotation(g_rot[:, 0]))
    expected = face_t[:, None] @ g_rot[:, TEMPLATE.indices(BODY_JOINTS)]
    got = compose_chain(body_rotation_matrices(body))[0].numpy()
    # The wrists' own body features hold the identity (they are the target), so
    # their "orientation" is the forearm's; every other joint is exact.
    keep = [j for j, n in enumerate(BODY_JOINTS) if not n.endswith("wrist")]
    np.testing.assert_allclose(got[:, keep], expected[:, keep], atol=1e-5)  # features are float32


def test_forearm_frame_is_the_template_wrist_rotation_and_round_trips():
    m, body, hands = _motion_features()
    basis = compose_chain(body_rotation_matrices(body))[:, :, ELBOWS]
    local = rotate_wrists(hands, basis, inverse=True).reshape(1, 45, 32, 6)
    for side, name in enumerate(("left_wrist", "right_wrist")):
        want = m.rotations[:, TEMPLATE.index(name)]
        got = rot.r6d_to_matrix(local[0, :, HAND_JOINTS.index(name)]).numpy()
        np.testing.assert_allclose(got, want, atol=1e-5)
    np.testing.assert_allclose(rotate_wrists(local.reshape(1, 45, -1), basis).numpy(), hands.numpy(), atol=1e-6)
    # Fingers are never touched.
    fingers = [i for i, n in enumerate(HAND_JOINTS) if not n.endswith("wrist")]
    np.testing.assert_array_equal(local[0, :, fingers].numpy(), hands.reshape(1, 45, 32, 6)[0, :, fingers].numpy())


def test_a_null_row_predicts_in_the_facing_frame():
    torch.manual_seed(0)
    model = HandPrior(FOREARM).eval()
    _, body, hands = _motion_features()
    body = body.float().expand(2, -1, -1, -1)
    cond = model.encode_condition(body, hands[:, :10].float().expand(2, -1, -1), keep=torch.tensor([True, False]))
    eye = torch.eye(3).expand(45, 2, 3, 3)
    assert not torch.allclose(cond.wrist_basis[0], eye, atol=1e-3)
    torch.testing.assert_close(cond.wrist_basis[1], eye)
    assert torch.allclose(model.null_condition(1).wrist_basis, torch.eye(3).expand(1, 45, 2, 3, 3))


@pytest.mark.parametrize("null_wrist_frame", ["facing", "forearm"])
def test_onnx_runs_the_forearm_frame_as_torch_does(tmp_path, null_wrist_frame):
    torch.manual_seed(1)
    model = HandPrior(FOREARM.replace(null_wrist_frame=null_wrist_frame)).eval()
    _, body, hands = _motion_features()
    body = body.float().numpy().repeat(2, axis=0)
    body[1] = np.flip(body[1], 0)  # another arm motion in row 1: the null rows partner rows 1 and 0
    hist = hands[:, :10].float().numpy().reshape(1, 10, 32, 6).repeat(2, axis=0)
    has = np.array([True, False])
    tb, ob = TorchBackend(model, torch.device("cpu")), OnnxBackend(model, tmp_path / "onnx")
    tc = tb.batch([(tb.encode(body, hist, has), k) for k in (1, 0)], nulls=2)
    oc = ob.batch([(ob.encode(body, hist, has), k) for k in (1, 0)], nulls=2)
    x = torch.randn(4, 45, 192)
    t = torch.tensor([40, 3, 40, 3])
    np.testing.assert_allclose(ob.denoise(x, t, oc).numpy(), tb.denoise(x, t, tc).numpy(), atol=1e-4)


ARM_AWARE = FOREARM.replace(null_wrist_frame="forearm")


def test_an_arm_aware_null_row_keeps_its_forearm_in_training_and_in_the_engine():
    torch.manual_seed(0)
    model = HandPrior(ARM_AWARE).eval()
    _, body, hands = _motion_features()
    body, hist = body.float().expand(2, -1, -1, -1), hands[:, :10].float().expand(2, -1, -1)
    cond = model.encode_condition(body, hist)
    # Training's dropped rows (keep False) are the null condition the samplers pair with each row.
    dropped = model.encode_condition(body, hist, keep=torch.tensor([False, False]))
    for name, a, b in zip(cond._fields, dropped, model.null_like(cond)):
        torch.testing.assert_close(a, b, msg=name)
    torch.testing.assert_close(dropped.wrist_basis, cond.wrist_basis)
    assert not torch.allclose(cond.wrist_basis, torch.eye(3).expand_as(cond.wrist_basis), atol=1e-3)
    # The engine's null rows take the forearms of the rows they partner, in torch and ONNX Runtime alike.
    b2 = body.numpy().copy()
    b2[1] = np.flip(b2[1], 0)  # another arm motion in row 1
    tb = TorchBackend(model, torch.device("cpu"))
    enc = tb.encode(b2, hist.numpy().reshape(2, 10, 32, 6), np.array([True, True]))
    both = tb.batch([(enc, 1), (enc, 0)], nulls=2)
    torch.testing.assert_close(both.wrist_basis[2:], both.wrist_basis[:2])
    torch.testing.assert_close(both.wrist_basis[2], enc.wrist_basis[1])


def test_a_model_without_wrist_history_reads_the_fingers_of_the_history_but_not_its_wrists(tmp_path):
    torch.manual_seed(2)
    model = HandPrior(FOREARM.replace(history_wrists=False)).eval()
    _, body, hands = _motion_features()
    body, hist = body.float(), hands[:, :10].float()
    wrists = [j for j in range(32) if HAND_JOINTS[j].endswith("wrist")]
    other_wrists = hist.reshape(1, 10, 32, 6).clone()
    other_wrists[:, :, wrists] = torch.flip(other_wrists[:, :, wrists], [1]) + 0.5
    other_fingers = hist.reshape(1, 10, 32, 6).clone()
    other_fingers[:, :, 5] += 0.5
    tokens = model.encode_condition(body, hist).history_tokens
    torch.testing.assert_close(model.encode_condition(body, other_wrists).history_tokens, tokens)
    assert not torch.allclose(model.encode_condition(body, other_fingers).history_tokens, tokens, atol=1e-4)
    # The model with wrist history does read them. ONNX Runtime hides them too: given other
    # wrists it denoises as torch does given the history's own.
    seeing = HandPrior(FOREARM).eval()
    seeing.load_state_dict(model.state_dict())
    assert not torch.allclose(seeing.encode_condition(body, other_wrists).history_tokens,
                              seeing.encode_condition(body, hist).history_tokens, atol=1e-4)
    tb, ob = TorchBackend(model, torch.device("cpu")), OnnxBackend(model, tmp_path / "onnx")
    b, has = body.numpy(), np.array([True])
    tc = tb.batch([(tb.encode(b, hist.numpy().reshape(1, 10, 32, 6), has), 0)], nulls=1)
    oc = ob.batch([(ob.encode(b, other_wrists.numpy(), has), 0)], nulls=1)
    x, t = torch.randn(2, 45, 192), torch.tensor([40, 40])
    np.testing.assert_allclose(ob.denoise(x, t, oc).numpy(), tb.denoise(x, t, tc).numpy(), atol=1e-4)


def test_a_null_that_keeps_the_history_partners_each_row_with_its_own_history(tmp_path):
    torch.manual_seed(3)
    model = HandPrior(FOREARM.replace(null_history=True)).eval()
    _, body, hands = _motion_features()
    body = body.float().expand(2, -1, -1, -1)
    hist = hands[:, :10].float().expand(2, -1, -1).clone()
    hist[1] = torch.flip(hist[1], [0]) + 0.3  # another history in row 1
    cond = model.encode_condition(body, hist)
    # Training's null rows that keep their history are the partners the samplers pair with each row.
    dropped = model.encode_condition(body, hist, keep=torch.tensor([False, False]), keep_history=torch.tensor([True, True]))
    for name, a, b in zip(cond._fields, dropped, model.null_like(cond)):
        torch.testing.assert_close(a, b, msg=name)
    torch.testing.assert_close(dropped.history_tokens, cond.history_tokens)
    assert not torch.allclose(dropped.hand_cond, cond.hand_cond, atol=1e-4)  # the body is dropped
    # A cold start's partner is the paper's null; the paper's null ignores any history.
    cold = model.encode_condition(body, hist, keep=torch.tensor([False, False]), keep_history=torch.tensor([False, False]))
    torch.testing.assert_close(cold.history_tokens, model.null_condition(2).history_tokens)
    paper = HandPrior(FOREARM).eval()
    paper.load_state_dict(model.state_dict())
    torch.testing.assert_close(paper.null_like(paper.encode_condition(body, hist)).history_tokens,
                               paper.null_condition(2).history_tokens)
    # Training draws all four kinds of row.
    keep, keep_h, _ = sample_condition_masks(model.config, 20000, torch.Generator().manual_seed(0))
    for k, h in ((True, True), (True, False), (False, True), (False, False)):
        assert ((keep == k) & (keep_h == h)).sum() > 500
    # The engine's null rows take the histories of the rows they partner, in torch and ONNX Runtime alike.
    tb, ob = TorchBackend(model, torch.device("cpu")), OnnxBackend(model, tmp_path / "onnx")
    b, h, has = body.numpy(), hist.numpy().reshape(2, 10, 32, 6), np.array([True, True])
    tc = tb.batch([(tb.encode(b, h, has), k) for k in (1, 0)], nulls=2)
    oc = ob.batch([(ob.encode(b, h, has), k) for k in (1, 0)], nulls=2)
    torch.testing.assert_close(tc.history_tokens[2:], tc.history_tokens[:2])
    x, t = torch.randn(4, 45, 192), torch.tensor([40, 3, 40, 3])
    np.testing.assert_allclose(ob.denoise(x, t, oc).numpy(), tb.denoise(x, t, tc).numpy(), atol=1e-4)
