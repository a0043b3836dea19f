"""Streaming sessions and the batched engine, on a real (untrained) model."""

from __future__ import annotations

import numpy as np
import pytest

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.bvh import parse_bvh, read_bvh
from handprior_runtime.model.checkpoint import load_checkpoint
from handprior_runtime.engine.core import Engine, EngineConfig
from handprior_runtime.engine.session import RigSpec, SessionError, SessionOptions


@pytest.fixture(scope="module")
def engine(tiny_checkpoint):
    return Engine(load_checkpoint(tiny_checkpoint), EngineConfig(backend="torch", max_wait_ms=0.0))


@pytest.fixture(scope="module")
def clip(real_bvh):
    return read_bvh(real_bvh)


def _open(engine, clip_text, **opts):
    got = []
    s = engine.open_session(RigSpec(preset="bandai", hierarchy=clip_text.split("MOTION")[0]),
                            SessionOptions(**opts), got.append)
    return s, got


@pytest.fixture(scope="module")
def clip_text(real_bvh):
    return real_bvh.read_text()


@pytest.mark.parametrize("commit,chunk", [(45, 7), (15, 1), (15, 40), (7, 13)])
def test_one_output_per_input_frame_in_order(engine, clip, clip_text, commit, chunk):
    s, got = _open(engine, clip_text, commit=commit, steps=2, seed=1)
    T = 100
    for a in range(0, T, chunk):
        s.push_channels(clip.motion[a : min(T, a + chunk)], first_frame=a)
        engine.run_until_idle()
    s.flush()
    engine.run_until_idle()
    frames = np.concatenate([np.arange(f.first_frame, f.first_frame + len(f.rotations)) for f in got])
    np.testing.assert_array_equal(frames, np.arange(T))  # in order, none dropped or duplicated
    q = np.concatenate([f.rotations for f in got])
    assert q.shape == (T, len(s.hand_joints), 4) and np.isfinite(q).all()
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-5)
    engine.close_session(s.id)


def _run(engine, clip, clip_text, seed, others=0, T=90):
    s, got = _open(engine, clip_text, commit=15, steps=3, seed=seed)
    extra = [_open(engine, clip_text, commit=15, steps=3, seed=100 + k)[0] for k in range(others)]
    for a in range(0, T, 15):
        s.push_channels(clip.motion[a : a + 15])
        for k, e in enumerate(extra):  # other characters, other bodies, sharing batches
            e.push_channels(clip.motion[a + 20 + k : a + 35 + k])
        engine.run_until_idle()
    for sess in [s, *extra]:
        engine.close_session(sess.id)
    return np.concatenate([f.rotations for f in got])


def test_output_does_not_depend_on_batch_company(engine, clip, clip_text):
    alone = _run(engine, clip, clip_text, seed=5)
    crowded = _run(engine, clip, clip_text, seed=5, others=3)
    np.testing.assert_allclose(crowded, alone, atol=1e-4)
    other_seed = _run(engine, clip, clip_text, seed=6)
    assert np.abs(other_seed - alone).max() > 1e-3


@pytest.mark.parametrize("fps,frames,chunk", [(24.0, 77, 77), (24.0, 78, 7), (60.0, 120, 7), (60.0, 121, 1)])
def test_other_frame_rates_get_one_output_per_frame(engine, clip, clip_text, fps, frames, chunk):
    # Chunks drained one by one leave no window to answer the input frames after
    # the last model frame: the flush must answer them itself.
    s, got = _open(engine, clip_text, commit=15, steps=2, fps=fps)
    for a in range(0, frames, chunk):
        s.push_channels(clip.motion[a : min(frames, a + chunk)])
        engine.run_until_idle()
    s.flush()
    engine.run_until_idle()
    index = np.concatenate([np.arange(f.first_frame, f.first_frame + len(f.rotations)) for f in got])
    np.testing.assert_array_equal(index, np.arange(frames))
    assert s.idle
    engine.close_session(s.id)


def test_quaternion_input_matches_channel_input(engine):
    from handprior_runtime.core.bvh import format_bvh
    from handprior_runtime.core.retarget import bvh_to_motion, motion_to_bvh

    from ..rigs import mixamo_rig

    rig = mixamo_rig(fingers=False)
    src = bvh_to_motion(rig)
    T = 40
    R = rot.axis_angle_to_matrix(0.3 * np.sin(np.linspace(0, 3, T))[:, None, None] * np.ones((1, len(rig.joints), 3)))
    pos = np.broadcast_to(src.skeleton.offsets, (T, len(rig.joints), 3)).copy()
    pos[:, 0] += np.linspace(0, 1, T)[:, None] * [0.0, 0.0, 1.0]
    from handprior_runtime.core.kinematics import Motion

    clip = motion_to_bvh(Motion(src.skeleton, R, pos, 30.0), rig)
    spec = RigSpec(preset="mixamo", hierarchy=format_bvh(clip).split("MOTION")[0])
    outs = []
    for form in ("channels", "quaternions"):
        got = []
        s = engine.open_session(spec, SessionOptions(commit=15, steps=2, seed=3), got.append)
        if form == "channels":
            s.push_channels(clip.motion)
        else:
            s.push_quaternions(pos[:, 0], rot.matrix_to_quat(R))
        s.flush()
        engine.run_until_idle()
        engine.close_session(s.id)
        outs.append(np.concatenate([f.rotations for f in got]))
    np.testing.assert_allclose(outs[0], outs[1], atol=1e-4)


@pytest.mark.parametrize(
    "mutate,code",
    [
        (lambda v: v[:, :-1], "wrong_joint_count"),
        (lambda v: np.where(np.arange(v.shape[1]) == 4, np.nan, v), "non_finite"),
        (lambda v: np.where(np.arange(v.shape[1]) == 4, np.inf, v), "non_finite"),
        (lambda v: v[0], "bad_frame"),
    ],
)
def test_bad_frames_are_refused_and_nothing_is_accepted(engine, clip, clip_text, mutate, code):
    s, _ = _open(engine, clip_text, commit=15, steps=2)
    s.push_channels(clip.motion[:5])
    with pytest.raises(SessionError) as err:
        s.push_channels(mutate(clip.motion[5:10]))
    assert err.value.code == code
    assert s.next_frame == 5  # the bad message took nothing
    s.push_channels(clip.motion[5:10])  # the session is still usable
    assert s.next_frame == 10
    engine.close_session(s.id)


def test_out_of_order_and_backpressure(engine, clip, clip_text):
    s, _ = _open(engine, clip_text, commit=45, steps=2, max_pending=60)
    s.push_channels(clip.motion[:10], first_frame=0)
    with pytest.raises(SessionError) as err:
        s.push_channels(clip.motion[10:20], first_frame=12)
    assert err.value.code == "out_of_order" and "expected frame 10" in err.value.message
    s.push_channels(clip.motion[10:40], first_frame=10)
    with pytest.raises(SessionError) as err:
        s.push_channels(clip.motion[40:80])
    assert err.value.code == "backpressure"
    assert s.next_frame == 40
    engine.close_session(s.id)


@pytest.mark.parametrize("bad", [dict(commit=0), dict(commit=46), dict(steps=0), dict(guidance=float("nan")), dict(fps=0.0)])
def test_bad_options_are_refused(engine, clip_text, bad):
    with pytest.raises(SessionError) as err:
        _open(engine, clip_text, **bad)
    assert err.value.code == "bad_options"


def test_complete_clip_keeps_body_channels_and_adds_hands(engine, clip, clip_text):
    out = parse_bvh(engine.complete_clip(clip_text, "bandai", SessionOptions(steps=2, commit=45)))
    assert out.num_frames == clip.num_frames
    assert len(out.joints) == len(clip.joints) + 30
    src = clip.channel_slices()
    dst = out.channel_slices()
    for j, joint in enumerate(clip.joints):
        cols = dst[out.names.index(joint.name)]
        if joint.name in ("Hand_L", "Hand_R"):
            np.testing.assert_allclose(out.motion[:, cols][:, :3], clip.motion[:, src[j]][:, :3], atol=1e-4)
        else:
            np.testing.assert_allclose(out.motion[:, cols], clip.motion[:, src[j]], atol=1e-4)


def test_closing_a_session_releases_its_engine_slot(engine, clip_text):
    s, _ = _open(engine, clip_text, commit=15, steps=2)
    assert s.id in engine.sessions
    s.close()
    assert s.id not in engine.sessions
    with pytest.raises(SessionError) as err:
        s.flush()
    assert err.value.code == "closed"
    engine.close_session(s.id)  # closing again is harmless


def test_eta_is_a_session_option(engine, clip, clip_text):
    def hands(**opts):
        s, got = _open(engine, clip_text, commit=15, steps=3, seed=4, **opts)
        s.push_channels(clip.motion[:30])
        s.flush()
        engine.run_until_idle()
        engine.close_session(s.id)
        return np.concatenate([f.rotations for f in got])

    deterministic, stochastic = hands(eta=0.0), hands(eta=1.0)
    assert np.abs(stochastic - deterministic).max() > 1e-3  # eta reaches the sampler
    np.testing.assert_allclose(hands(eta=1.0), stochastic, atol=1e-5)  # and its noise is the seed's


def test_a_flush_answers_frames_only_once_their_window_is_generated(engine, clip, clip_text):
    # Frames that arrive while a window is in flight are converted only when the
    # next window is due: the flush must wait for that window, not hold the last hands.
    s, got = _open(engine, clip_text, commit=15, steps=2)
    s.push_channels(clip.motion[:15])  # a window is due and submitted
    s.push_channels(clip.motion[15:30])  # arrives while it is in flight
    s.flush()
    engine.run_until_idle()
    assert [(f.first_frame, len(f.rotations)) for f in got] == [(0, 15), (15, 15)]
    engine.close_session(s.id)
