"""The distilled student in the engine: ``auto`` runs it (one pass per entry), windows
on the student and on the prior share a tick and stay batch-invariant, controls and
untrained guidance scales go to the prior, and a student is only served beside the
prior it was distilled from."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch
import pytest

from handprior_runtime.core.bvh import read_bvh
from handprior_runtime.data.dataset import make_synthetic_dataset
from handprior_runtime.engine.controls import SessionControls
from handprior_runtime.engine.core import Engine, EngineConfig
from handprior_runtime.engine.session import RigSpec, SessionError, SessionOptions
from handprior_runtime.engine.student import StudentMismatch, load_student
from handprior_runtime.model import adapters as ad
from handprior_runtime.model import distillation as ds
from handprior_runtime.model.checkpoint import load_checkpoint, save_checkpoint
from handprior_runtime.model.network import HandPrior

from ..integrations.clips import body_clip

DISTIL = ds.DistillConfig(steps=2, teacher_steps=4, train_steps=2, batch_size=4, log_every=1, ckpt_every=2,
                          val_every=2, val_windows=4, threads=1, guidance_lo=1.0, guidance_hi=3.0)


@pytest.fixture(scope="module")
def student_dir(tiny_checkpoint, tmp_path_factory, one_thread):
    tmp = tmp_path_factory.mktemp("student")
    data = make_synthetic_dataset(tmp / "data", num_frames=300, seed=0)
    return ds.train_student(tiny_checkpoint, data, tmp / "run", DISTIL, progress=False).student_dir


@pytest.fixture(scope="module")
def text_adapter(tiny_checkpoint, tmp_path_factory):
    loaded = load_checkpoint(tiny_checkpoint)
    a = ad.ControlAdapter(ad.AdapterConfig.for_prior("text", loaded.model.config)).eval()
    return str(ad.save_adapter(tmp_path_factory.mktemp("ad") / "text", a, loaded.meta["checksum"]))


@pytest.fixture(scope="module")
def engine(tiny_checkpoint, student_dir, text_adapter, one_thread):
    return Engine(load_checkpoint(tiny_checkpoint), EngineConfig(backend="torch", max_wait_ms=0.0,
                                                                 student=str(student_dir), adapters=(text_adapter,)))


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    path = body_clip(tmp_path_factory.mktemp("clip"), 200, 20.0)
    return path.read_text(), read_bvh(path)


class _Counting:
    """The student's real backend, counting its rows per call."""

    def __init__(self, backend) -> None:
        self.backend, self.rows = backend, []

    def __getattr__(self, name):
        return getattr(self.backend, name)

    def denoise(self, x_t, t, cond, controls=None, guidance=None):
        self.rows.append(len(x_t))
        return self.backend.denoise(x_t, t, cond, controls, guidance)


def _stream(engine, clip, plans, T=90):
    """Sessions of the given (options, controls) fed in step (sharing ticks); their hands."""
    text, data = clip
    rig = RigSpec(hierarchy=text.split("MOTION")[0])
    sessions = []
    for k, (opts, controls) in enumerate(plans):
        got: list = []
        sessions.append((engine.open_session(rig, opts, got.append, controls=controls), got))
    for a in range(0, T, 15):
        for k, (s, _) in enumerate(sessions):
            s.push_channels(data.motion[a + 7 * k : a + 7 * k + 15])
        engine.run_until_idle()
    for s, _ in sessions:
        s.flush()
    engine.run_until_idle()
    for s, _ in sessions:
        engine.close_session(s.id)
    return [np.concatenate([f.rotations for f in got]) for _, got in sessions]


def test_auto_runs_the_student_one_pass_per_entry(engine, clip):
    counting = _Counting(engine.runner.student_backend)
    engine.runner.student_backend = counting
    try:
        auto, = _stream(engine, clip, [(SessionOptions(commit=45, seed=3), None)])
    finally:
        engine.runner.student_backend = counting.backend
    distilled, = _stream(engine, clip, [(SessionOptions(commit=45, seed=3, sampler="distilled"), None)])
    prior, = _stream(engine, clip, [(SessionOptions(commit=45, seed=3, sampler="ddim"), None)])
    np.testing.assert_array_equal(auto, distilled)
    assert np.abs(auto - prior).max() > 1e-4  # another model ran
    # 90 frames at commit 45 (then a flush): each window two single-branch passes, no null rows.
    assert counting.rows and set(counting.rows) == {1} and len(counting.rows) % 2 == 0
    assert engine.model_info["student"]["steps"] == 2


def test_student_and_prior_windows_share_ticks_and_stay_batch_invariant(engine, clip):
    text = SessionControls({}, "a prompt", 2.0, {"text": np.ones(ad.TEXT_EMBED_DIM, np.float32) / ad.TEXT_EMBED_DIM ** 0.5})
    alone, = _stream(engine, clip, [(SessionOptions(commit=15, seed=5), None)])
    crowd = _stream(engine, clip, [(SessionOptions(commit=15, seed=5), None),
                                   (SessionOptions(commit=15, seed=6, sampler="ddim", steps=3), None),
                                   (SessionOptions(commit=15, seed=7), text),
                                   (SessionOptions(commit=15, seed=8, guidance=2.5), None)])
    np.testing.assert_allclose(crowd[0], alone, atol=1e-5)
    # A controlled session runs on the prior (its adapters are trained for it): exactly as 'ddim'.
    ctl_auto, = _stream(engine, clip, [(SessionOptions(commit=15, seed=7), text)])
    ctl_ddim, = _stream(engine, clip, [(SessionOptions(commit=15, seed=7, sampler="ddim"), text)])
    np.testing.assert_allclose(ctl_auto, ctl_ddim, atol=1e-5)


def test_guidance_outside_the_trained_range(engine, clip):
    auto, = _stream(engine, clip, [(SessionOptions(commit=45, seed=2, guidance=5.0), None)])
    ddim, = _stream(engine, clip, [(SessionOptions(commit=45, seed=2, guidance=5.0, sampler="ddim"), None)])
    np.testing.assert_array_equal(auto, ddim)  # auto falls back to the prior
    with pytest.raises(SessionError, match=r"trained for guidance in \[1, 3\]") as e:
        _stream(engine, clip, [(SessionOptions(guidance=5.0, sampler="distilled"), None)])
    assert e.value.code == "bad_options"
    # The evaluation's second row (the student beside the prior) is left out, not an error.
    from handprior_runtime.eval.evaluate import _other_sampler

    assert _other_sampler(engine, SessionOptions(guidance=5.0, sampler="ddim")) is None
    assert _other_sampler(engine, SessionOptions(guidance=1.5, sampler="ddim"))[0] == "model_distilled"


def test_without_a_student(tiny_checkpoint, clip):
    engine = Engine(load_checkpoint(tiny_checkpoint), EngineConfig(backend="torch", max_wait_ms=0.0, student="none"))
    assert engine.student is None and engine.model_info["student"] is None
    with pytest.raises(SessionError, match="has none") as e:
        _stream(engine, clip, [(SessionOptions(sampler="distilled"), None)])
    assert e.value.code == "bad_options"
    auto, = _stream(engine, clip, [(SessionOptions(commit=45, seed=1), None)])
    ddim, = _stream(engine, clip, [(SessionOptions(commit=45, seed=1, sampler="ddim"), None)])
    np.testing.assert_array_equal(auto, ddim)


def test_a_student_is_served_only_beside_its_teacher(tiny_checkpoint, student_dir, tmp_path):
    other = tmp_path / "other"
    loaded = load_checkpoint(tiny_checkpoint)
    save_checkpoint(other, HandPrior("tiny"), loaded.stats, {})  # other (random) weights
    with pytest.raises(StudentMismatch, match="distilled from the prior"):
        load_student(load_checkpoint(other), str(student_dir))
    with pytest.raises(Exception, match="not a distilled student"):
        load_student(loaded, str(tiny_checkpoint))
    assert load_student(loaded, str(student_dir)).steps == 2


def test_the_bundled_student_belongs_to_the_bundled_prior():
    from handprior_runtime.engine.core import BUNDLED_MODEL
    from handprior_runtime.engine.student import BUNDLED_STUDENT

    assert (BUNDLED_STUDENT / "config.json").is_file(), "the package bundles a student"
    student = load_student(load_checkpoint(BUNDLED_MODEL))
    assert student is not None and student.steps <= 4 and student.fits(SessionOptions().guidance)


def test_a_stale_bundled_student_on_the_bundled_prior_names_the_command_that_redistils_it(tmp_path, monkeypatch):
    import json
    import shutil

    from handprior_runtime.engine import student as st
    from handprior_runtime.engine.core import BUNDLED_MODEL

    stale = tmp_path / "student"
    shutil.copytree(st.BUNDLED_STUDENT, stale)
    doc = json.loads((stale / "config.json").read_text())
    doc["meta"][ds.META_KEY]["teacher"] = "0" * 64  # distilled from an earlier prior
    (stale / "config.json").write_text(json.dumps(doc))
    monkeypatch.setattr(st, "BUNDLED_STUDENT", stale)
    with pytest.raises(StudentMismatch, match="the bundled student is stale") as err:
        load_student(load_checkpoint(BUNDLED_MODEL))
    assert st.REDISTIL_COMMAND in str(err.value)


def test_the_frame_filter_keeps_still_and_slow_hands_and_removes_frame_to_frame_noise():
    from handprior_runtime.engine.student import FRAME_FILTER, smooth_over_frames

    assert abs(sum(FRAME_FILTER) - 1.0) < 1e-9 and len(FRAME_FILTER) % 2 == 1
    L = 45
    still = torch.full((2, L, 192), 0.3)
    torch.testing.assert_close(smooth_over_frames(still), still)  # still hands, edges included
    ramp = torch.linspace(-1, 1, L)[None, :, None].expand(1, L, 4)
    torch.testing.assert_close(smooth_over_frames(ramp)[:, 1:-1], ramp[:, 1:-1])  # linear motion, inside
    alternating = (torch.arange(L) % 2 * 2.0 - 1.0)[None, :, None].expand(1, L, 4)
    assert smooth_over_frames(alternating)[:, 1:-1].abs().max() < 1e-6  # 15 Hz at 30 FPS: gone


def test_the_student_windows_are_its_filtered_prediction(engine):
    """What the runner takes as the student's x0 is its prediction through the frame filter."""
    from types import SimpleNamespace

    from handprior_runtime.engine.student import smooth_over_frames

    raw: list = []

    class Recording(_Counting):
        def denoise(self, x_t, t, cond, controls=None, guidance=None):
            raw.append(self.backend.denoise(x_t, t, cond, controls, guidance))
            return raw[-1]

    cfg = engine.loaded.config
    body = np.zeros((1, cfg.window_frames, cfg.num_body_joints, cfg.body_feat_dim), np.float32)
    hist = np.zeros((1, cfg.history_frames, 32, 6), np.float32)
    window = SimpleNamespace(cond=(engine.backend.encode(body, hist, np.ones(1, bool)), 0),
                             opts=SessionOptions(sampler="distilled"))
    student_backend = engine.runner.student_backend
    engine.runner.student_backend = Recording(student_backend)
    engine.runner._batches[True, False].key = None  # gather this window's condition
    try:
        got = engine.runner._student_x0([-1], [window], torch.randn(1, cfg.window_frames, cfg.hand_dim),
                                        torch.tensor([49]))
    finally:
        engine.runner.student_backend = student_backend
        engine.runner._batches[True, False].key = None
    torch.testing.assert_close(got, smooth_over_frames(raw[-1]))
    assert not torch.allclose(got, raw[-1])


@pytest.mark.parametrize("sampler", ["auto", "ddim"])
def test_history_weight_leaves_the_first_window_and_the_batch_alone(engine, clip, sampler):
    """A session's first window has no history to weigh: it is the same at any weight. Its
    later windows mix their cold start in (they differ from weight 1), the same alone as in a
    crowd of sessions with other weights and samplers."""
    base = SessionOptions(commit=15, seed=9, sampler=sampler, steps=3)
    plain, = _stream(engine, clip, [(base, None)])
    lively, = _stream(engine, clip, [(replace(base, history_weight=0.5), None)])
    crowd = _stream(engine, clip, [(replace(base, history_weight=0.5), None),
                                   (replace(base, seed=10), None),
                                   (replace(base, seed=11, history_weight=0.0, sampler="ddim"), None)])
    np.testing.assert_array_equal(lively[:15], plain[:15])
    assert np.abs(lively[15:] - plain[15:]).max() > 1e-4
    # A batch of three sums float32 products in another order than a batch of one, and the
    # stream carries each window's last bits into the next window's history.
    np.testing.assert_allclose(crowd[0], lively, atol=2e-4)
