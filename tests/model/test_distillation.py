"""Distillation: the student starts as its teacher, its targets are the teacher's
steps, the condition encoder stays frozen, a run resumes on the same path, and a
second stage distils a student."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from handprior_runtime.data.dataset import HandWindowDataset, make_synthetic_dataset
from handprior_runtime.model import distillation as ds
from handprior_runtime.model.checkpoint import load_checkpoint
from handprior_runtime.model.network import Condition, with_wrists
from handprior_runtime.model.training import window_batch

CFG = ds.DistillConfig(steps=2, teacher_steps=4, train_steps=6, batch_size=4, log_every=2, ckpt_every=3, val_every=3,
                       val_windows=4, threads=1, lr=1e-3)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return make_synthetic_dataset(tmp_path_factory.mktemp("data") / "d", num_frames=300, seed=0)


def _cond(model, B: int, seed: int = 0) -> tuple[Condition, Condition]:
    g = torch.Generator().manual_seed(seed)
    body = torch.randn(B, model.L, 22, 12, generator=g)
    hist = torch.randn(B, model.P, 192, generator=g) * 0.3
    return model.encode_condition(body, hist), model.null_condition(B)


def _train_losses(run: ds.DistillResult) -> list[float]:
    """The logged training losses of a distillation run, in step order."""
    records = [json.loads(line) for line in (run.out_dir / ds.LOG_FILE).read_text().splitlines()]
    return [r["loss"] for r in records if r["kind"] == "train"]


def test_a_new_student_is_its_teachers_conditional_branch(tiny_checkpoint):
    teacher = load_checkpoint(tiny_checkpoint).model
    student = ds.make_student(teacher).eval()
    cond, _ = _cond(teacher, 3)
    x = torch.randn(3, teacher.L, 192)
    t = torch.tensor([3, 20, 49])
    with torch.no_grad():
        want = teacher.denoise(x, t, cond)
        got = student.denoise(x, t, cond, guidance=torch.tensor([1.0, 2.0, 3.0]))
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    with pytest.raises(ValueError, match="guidance"):
        student.denoise(x, t, cond)
    with pytest.raises(ValueError, match="guidance"):
        teacher.denoise(x, t, cond, guidance=torch.ones(3))


def test_the_target_makes_one_student_step_land_where_the_teachers_steps_do(tiny_checkpoint):
    """A student predicting exactly the target reproduces the teacher's r steps in one."""
    loaded = load_checkpoint(tiny_checkpoint)
    teacher = ds.Teacher(loaded.model, [0, 7, 14, 21, 28, 35, 42, 49], "sha", "sha")
    steps = 2
    cond, null = _cond(loaded.model, 2)
    w = torch.tensor([1.5, 2.5])
    student_sched = ds.schedule_over(ds.student_timesteps(teacher.timesteps, steps))
    assert student_sched.timesteps.tolist() == [21, 49]
    tsched = teacher.schedule
    for entry in (1, 0):
        j = (entry + 1) * 4 - 1
        x_t = torch.randn(2, loaded.model.L, 192)
        e = torch.full((2,), entry)
        with torch.no_grad():
            target = ds.teacher_targets(teacher, cond, null, x_t, e, w, steps)
            z = x_t
            for n in range(4):  # the teacher's own four guided DDIM steps
                k = torch.full((2,), j - n)
                x0 = teacher.x0(z, tsched.timesteps[k], cond, null, w)
                z = x0 if j - n == 0 else tsched.ddim_step(z, k, x0)
        landed = target if entry == 0 else student_sched.ddim_step(x_t, e, target)
        torch.testing.assert_close(landed, z, rtol=1e-4, atol=1e-4)


def test_distillation_freezes_the_encoder_records_its_teacher_and_resumes(tiny_checkpoint, data_dir, tmp_path, one_thread):
    teacher = load_checkpoint(tiny_checkpoint)
    full = ds.train_student(tiny_checkpoint, data_dir, tmp_path / "full", CFG, progress=False)
    student = load_checkpoint(full.student_dir)
    assert student.config.guidance_input and student.config.replace(guidance_input=False) == teacher.config
    assert ds.encoders_match(student.model, teacher.model)
    rec = student.meta[ds.META_KEY]
    assert rec["teacher"] == teacher.meta["checksum"] == rec["distilled_from"]
    assert rec["timesteps"] == ds.student_timesteps(rec["teacher_timesteps"], 2) and len(rec["timesteps"]) == 2
    assert rec["validation"]["student_teacher_l1"] >= 0 and student.meta["licence"] == "test only"
    # The denoiser did learn (the guidance embedding left zero).
    assert student.model.g_mlp.fc2.weight.abs().sum() > 0
    log = [json.loads(line) for line in (tmp_path / "full" / ds.LOG_FILE).read_text().splitlines()]
    assert [r["step"] for r in log if r["kind"] == "train"] == [2, 4, 6]
    assert (tmp_path / "full" / ds.CURVE_FILE).stat().st_size > 1000

    part = ds.train_student(tiny_checkpoint, data_dir, tmp_path / "part", CFG, stop_at=3, progress=False)
    assert part.step == 3
    with pytest.raises(FileExistsError, match="already holds"):
        ds.train_student(tiny_checkpoint, data_dir, tmp_path / "part", CFG, progress=False)
    resumed = ds.train_student(tiny_checkpoint, data_dir, tmp_path / "part", None, resume=True, progress=False)
    assert resumed.step == 6
    a = load_file(str(full.student_dir / "model.safetensors"))
    b = load_file(str(resumed.student_dir / "model.safetensors"))
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=1e-5)


def test_resume_with_more_train_steps_extends_the_run_keeping_its_config(tiny_checkpoint, data_dir, tmp_path, one_thread):
    from handprior_runtime.cli import main

    run = tmp_path / "run"
    ds.train_student(tiny_checkpoint, data_dir, run, CFG, progress=False)
    argv = ["train", "student", "--teacher", str(tiny_checkpoint), "--data", str(data_dir), "--out", str(run),
            "--resume", "--quiet"]
    assert main([*argv, "--train-steps", "8"]) == 0
    log = [json.loads(line) for line in (run / ds.LOG_FILE).read_text().splitlines()]
    assert [r["step"] for r in log if r["kind"] == "train"] == [2, 4, 6, 8]
    assert ds.saved_config(run) == replace(CFG, train_steps=8)  # the rest of the run's config kept
    assert main(argv) == 0  # nothing given: the saved config, already finished
    assert ds.saved_config(run) == replace(CFG, train_steps=8)


def test_a_second_stage_distils_the_student_and_names_the_prior(tiny_checkpoint, data_dir, tmp_path, one_thread):
    first = ds.train_student(tiny_checkpoint, data_dir, tmp_path / "s2", ds.DistillConfig(
        **{**CFG.__dict__, "steps": 2, "train_steps": 2}), progress=False)
    second = ds.train_student(first.student_dir, data_dir, tmp_path / "s1", ds.DistillConfig(
        **{**CFG.__dict__, "steps": 1, "train_steps": 2}), progress=False)
    rec = load_checkpoint(second.student_dir).meta[ds.META_KEY]
    assert rec["teacher"] == load_checkpoint(tiny_checkpoint).meta["checksum"]
    assert rec["distilled_from"] == load_checkpoint(first.student_dir).meta["checksum"]
    assert rec["teacher_timesteps"] == load_checkpoint(first.student_dir).meta[ds.META_KEY]["timesteps"]
    assert rec["timesteps"] == [49]
    with pytest.raises(ValueError, match="guidance"):  # a student teacher only knows its own range
        ds.train_student(first.student_dir, data_dir, tmp_path / "bad", ds.DistillConfig(
            **{**CFG.__dict__, "steps": 1, "guidance_hi": 9.0}), progress=False)
    with pytest.raises(ValueError, match="divide"):
        ds.train_student(tiny_checkpoint, data_dir, tmp_path / "bad2", ds.DistillConfig(
            **{**CFG.__dict__, "steps": 3}), progress=False)


def test_cli_errors_are_one_line(tiny_checkpoint, tmp_path, capsys):
    p = argparse.ArgumentParser()
    ds.add_student_arguments(p)
    args = p.parse_args(["--teacher", str(tiny_checkpoint), "--data", str(tmp_path / "missing"), "--out",
                         str(tmp_path / "o"), "--steps", "2", "--teacher-steps", "4", "--quiet"])
    assert ds.run_student_command(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("handprior train student: error:")


def test_the_derivative_terms_penalise_jitter_more_than_an_offset():
    target = torch.zeros(2, 45, 192)
    offset = target + 0.1  # the same mean squared error, smooth over frames
    jitter = target + 0.1 * torch.where(torch.arange(45) % 2 == 0, 1.0, -1.0)[None, :, None]
    assert ds.distillation_loss(offset, target) == pytest.approx(float(ds.distillation_loss(jitter, target)))
    assert ds.distillation_loss(offset, target, 1.0) == pytest.approx(0.01)
    assert ds.distillation_loss(jitter, target, 1.0) > 50 * ds.distillation_loss(offset, target, 1.0)


def test_a_run_can_start_from_an_earlier_student(tiny_checkpoint, data_dir, tmp_path, one_thread):
    first = ds.train_student(tiny_checkpoint, data_dir, tmp_path / "a", ds.DistillConfig(
        **{**CFG.__dict__, "train_steps": 2}), progress=False)
    again = ds.train_student(tiny_checkpoint, data_dir, tmp_path / "b", ds.DistillConfig(
        **{**CFG.__dict__, "train_steps": 2, "init": str(first.student_dir), "derivative_weight": 1.0}), progress=False)
    assert load_checkpoint(again.student_dir).meta[ds.META_KEY]["train"]["init"] == str(first.student_dir)
    with pytest.raises(ValueError, match="not a student"):
        ds.train_student(tiny_checkpoint, data_dir, tmp_path / "c", ds.DistillConfig(
            **{**CFG.__dict__, "init": str(tiny_checkpoint)}), progress=False)


def test_a_student_of_an_earlier_teacher_takes_the_fine_tuned_teachers_encoder(tiny_checkpoint, data_dir, tmp_path,
                                                                               one_thread):
    from handprior_runtime.model.checkpoint import save_checkpoint

    first = ds.train_student(tiny_checkpoint, data_dir, tmp_path / "a", ds.DistillConfig(
        **{**CFG.__dict__, "train_steps": 2}), progress=False)
    tuned = load_checkpoint(tiny_checkpoint)  # the teacher, "fine-tuned": its encoder moved, its CFG null changed
    name = tuned.model.encoder_parameter_names()[0]
    with torch.no_grad():
        dict(tuned.model.named_parameters())[name].add_(0.01)
    tuned.model.config = tuned.model.config.replace(null_wrist_frame="forearm")
    save_checkpoint(tmp_path / "tuned", tuned.model, tuned.stats, {k: v for k, v in tuned.meta.items() if k != "skeleton"})
    cfg = ds.DistillConfig(**{**CFG.__dict__, "train_steps": 2, "init": str(first.student_dir)})
    with pytest.raises(ValueError, match="--adopt-encoder"):
        ds.train_student(tmp_path / "tuned", data_dir, tmp_path / "b", cfg, progress=False)
    again = ds.train_student(tmp_path / "tuned", data_dir, tmp_path / "c", ds.DistillConfig(
        **{**cfg.__dict__, "adopt_encoder": True}), progress=False)
    student, teacher = load_checkpoint(again.student_dir).model, load_checkpoint(tmp_path / "tuned").model
    assert ds.encoders_match(student, teacher) and not ds.encoders_match(load_checkpoint(first.student_dir).model, teacher)
    assert student.config == teacher.config.replace(guidance_input=True)


def test_own_history_feeds_the_students_own_prediction(tiny_checkpoint, data_dir, tmp_path, one_thread):
    teacher, _ = ds.load_teacher(tiny_checkpoint, 4, torch.device("cpu"))
    student = ds.Teacher(ds.make_student(teacher.model).eval(), ds.student_timesteps(teacher.timesteps, 1), "", "")
    predict = ds.student_history(student)
    b = window_batch(HandWindowDataset(data_dir, "train"), np.arange(3), torch.device("cpu"))
    noise = torch.randn(3, student.model.L, 192, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        x0 = predict(noise, b)
        cond = student.model.encode_condition(b["body"], b["history"])
        one = student.model.denoise(noise, torch.full((3,), student.timesteps[-1]), cond,
                                    guidance=torch.full((3,), 1.5))
    torch.testing.assert_close(x0, one)  # one entry: the student's single pass at the default guidance
    runs = {name: ds.train_student(tiny_checkpoint, data_dir, tmp_path / name, ds.DistillConfig(
        **{**CFG.__dict__, "train_steps": 2, "log_every": 1, "own_history": x, "history_windows": n}), progress=False)
        for name, x, n in (("plain", 0.0, 1), ("own", 1.0, 1), ("again", 1.0, 1), ("streams", 1.0, 3))}
    losses = {n: _train_losses(r) for n, r in runs.items()}
    assert losses["own"] == losses["again"] and losses["own"] != losses["plain"]
    assert losses["streams"] not in (losses["own"], losses["plain"])  # streams of several windows (rollout_history)
    with pytest.raises(ValueError, match="own_history"):
        ds.DistillConfig(own_history=1.5)
    with pytest.raises(ValueError, match="history_windows"):
        ds.DistillConfig(history_windows=0)


def test_the_wrist_data_term_sees_the_wrists_alone_and_pulls_toward_the_capture(tiny_checkpoint, data_dir, tmp_path,
                                                                               one_thread):
    from handprior_runtime.core import skeleton as sk

    hands = torch.zeros(2, 45, 192)
    fingers_off = hands.clone()
    fingers_off.unflatten(-1, (-1, 6))[:, :, 1:16] += 1.0  # every left finger joint moved, no wrist
    assert float(ds.wrist_mse(fingers_off, hands)) == 0.0
    wrist_off = hands.clone()
    wrist_off.unflatten(-1, (-1, 6))[:, :, sk.HAND_WRISTS[1]] += 0.2  # the right wrist: half of the wrists' entries
    assert float(ds.wrist_mse(wrist_off, hands)) == pytest.approx(0.5 * 0.04)
    runs = {w: ds.train_student(tiny_checkpoint, data_dir, tmp_path / f"w{w}", ds.DistillConfig(
        **{**CFG.__dict__, "train_steps": 2, "log_every": 1, "wrist_data_weight": w}), progress=False) for w in (0.0, 1.0)}
    losses = {w: _train_losses(r) for w, r in runs.items()}
    assert all(a > b for a, b in zip(losses[1.0], losses[0.0]))  # the same windows, one more term
    with pytest.raises(ValueError, match="wrist_data_weight"):
        ds.DistillConfig(wrist_data_weight=-1.0)


def test_a_wrist_teacher_gives_the_wrists_targets_and_the_teacher_the_fingers(tiny_checkpoint, data_dir, tmp_path,
                                                                               one_thread):
    from handprior_runtime.core import skeleton as sk
    from handprior_runtime.model.checkpoint import save_checkpoint
    from handprior_runtime.model.network import HandPrior

    fingers, wrists = torch.zeros(2, 45, 192), torch.ones(2, 45, 192)
    mixed = with_wrists(fingers, wrists).unflatten(-1, (-1, 6))
    is_wrist = torch.zeros(32, dtype=torch.bool)
    is_wrist[list(sk.HAND_WRISTS)] = True
    assert bool((mixed[:, :, is_wrist] == 1).all()) and bool((mixed[:, :, ~is_wrist] == 0).all())

    torch.manual_seed(1)  # another prior of the same sampler: its wrists differ from the teacher's
    other = tmp_path / "other"
    loaded = load_checkpoint(tiny_checkpoint)
    save_checkpoint(other, HandPrior("tiny"), loaded.stats, {"licence": "test only", "attribution": "random weights"})
    cfg = {**CFG.__dict__, "train_steps": 2, "log_every": 1}
    runs = {name: ds.train_student(tiny_checkpoint, data_dir, tmp_path / name, ds.DistillConfig(**{**cfg, "wrist_teacher": w}),
                                   progress=False) for name, w in (("one", ""), ("two", str(other)))}
    assert _train_losses(runs["one"]) != _train_losses(runs["two"])
    meta = load_checkpoint(runs["two"].student_dir).meta[ds.META_KEY]
    assert meta["wrists_from"] == load_checkpoint(other).meta["checksum"]
    assert meta["teacher"] == loaded.meta["checksum"]  # the engine still serves it beside its teacher
    assert "wrists_from" not in load_checkpoint(runs["one"].student_dir).meta[ds.META_KEY]
    # An earlier student of the student's own entries gives its one pass; other entries are refused.
    from_student = ds.train_student(tiny_checkpoint, data_dir, tmp_path / "from-student", ds.DistillConfig(
        **{**cfg, "wrist_teacher": str(runs["one"].student_dir)}), progress=False)
    assert _train_losses(from_student) != _train_losses(runs["one"])
    with pytest.raises(ValueError, match="sampler entries"):
        ds.train_student(tiny_checkpoint, data_dir, tmp_path / "bad", ds.DistillConfig(
            **{**cfg, "steps": 1, "wrist_teacher": str(runs["one"].student_dir)}), progress=False)


def test_the_wrist_teacher_can_see_the_captured_fingers_whatever_the_students_history_holds(tiny_checkpoint, data_dir,
                                                                                           tmp_path, one_thread):
    from handprior_runtime.model.checkpoint import save_checkpoint
    from handprior_runtime.model.network import HandPrior

    torch.manual_seed(1)
    other = tmp_path / "other"
    save_checkpoint(other, HandPrior("tiny"), load_checkpoint(tiny_checkpoint).stats,
                    {"licence": "test only", "attribution": "random weights"})
    cfg = {**CFG.__dict__, "train_steps": 2, "log_every": 1, "wrist_teacher": str(other)}

    def losses(name: str, **kw) -> list[float]:
        return _train_losses(ds.train_student(tiny_checkpoint, data_dir, tmp_path / name,
                                              ds.DistillConfig(**{**cfg, **kw}), progress=False))

    # With the captured history in every window the two are the same run ...
    stream = losses("stream")
    assert stream == losses("captured", wrist_history="captured")
    # ... and with other fingers in the student's history they part.
    swapped = losses("swap", finger_swap=1.0)
    assert swapped != stream
    assert swapped != losses("swap-captured", finger_swap=1.0, wrist_history="captured")
    with pytest.raises(ValueError, match="wrist_teacher"):
        ds.DistillConfig(wrist_history="captured")
    with pytest.raises(ValueError, match="wrist_history"):
        ds.DistillConfig(wrist_history="future", wrist_teacher=str(other))
    with pytest.raises(ValueError, match="finger_swap"):
        ds.DistillConfig(finger_swap=1.5)
