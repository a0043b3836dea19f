"""Dataset loading and the prior trainer (dataset.py, train.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from handprior_runtime.core import skeleton as sk
from handprior_runtime.core.features import normalize_body
from handprior_runtime.data.dataset import (
    HandWindowDataset,
    batch_indices,
    collate,
    load_stats,
    make_synthetic_dataset,
)
from handprior_runtime.model.checkpoint import load_checkpoint
from handprior_runtime.model.network import CONFIGS
from handprior_runtime.model.training import (
    TrainConfig,
    load_train_config,
    lr_at,
    swap_fingers,
    train_prior,
    wrists_only,
)

REPO = Path(__file__).resolve().parents[2]
FAST = dict(config="tiny", val_batches=1, sample_eval_windows=0, log_every=1)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    return make_synthetic_dataset(tmp_path_factory.mktemp("data") / "d", num_frames=260, seed=0)


def test_dataset_items_and_batches(data_dir):
    ds = HandWindowDataset(data_dir, "train")
    test = HandWindowDataset(data_dir, "test")
    assert len(ds) > 0 and len(test) > 0
    item = ds[1]
    assert {k: tuple(v.shape) for k, v in item.items()} == {
        "body": (45, 22, 12),
        "body_raw_wrist": (45, 2, 3),
        "history": (10, 32, 6),
        "hands": (45, 32, 6),
    }
    assert all(v.dtype == torch.float32 for v in item.values())
    body = np.load(data_dir / "body.npy")
    hands = np.load(data_dir / "hands.npy")
    s = int(np.load(data_dir / "windows_train.npy")[1])
    stats = load_stats(data_dir)
    np.testing.assert_allclose(item["body"].numpy(), normalize_body(body[s + 10 : s + 55], stats), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(item["body"][..., 6:].numpy(), body[s + 10 : s + 55, :, 6:])  # rotations raw
    wi = [sk.BODY_JOINTS.index("left_wrist"), sk.BODY_JOINTS.index("right_wrist")]
    np.testing.assert_array_equal(item["body_raw_wrist"].numpy(), body[s + 10 : s + 55][:, wi, :3])
    np.testing.assert_array_equal(item["history"].numpy(), hands[s : s + 10])
    np.testing.assert_array_equal(item["hands"].numpy(), hands[s + 10 : s + 55])
    batch = ds.get_batch([0, 1, 2])
    ref = collate([ds[0], ds[1], ds[2]])
    for k in batch:
        assert torch.equal(batch[k], ref[k])
    with pytest.raises(ValueError):
        HandWindowDataset(data_dir, "val")


def test_batch_indices_sharded_and_stateless():
    a0 = [batch_indices(40, 8, s, seed=1, rank=0, world_size=2) for s in range(2)]
    a1 = [batch_indices(40, 8, s, seed=1, rank=1, world_size=2) for s in range(2)]
    epoch = np.concatenate(a0 + a1)
    assert len(set(epoch.tolist())) == 32  # disjoint within an epoch
    assert np.array_equal(batch_indices(40, 8, 1, seed=1, rank=1, world_size=2), a1[1])
    assert not np.array_equal(batch_indices(40, 8, 0, seed=2), batch_indices(40, 8, 0, seed=1))
    assert len(batch_indices(3, 8, 0, seed=0)) == 8  # tiny set: with replacement


def test_lr_schedule():
    assert lr_at(0, 1.0, 100, 10, 0.1) == pytest.approx(0.1)
    assert lr_at(9, 1.0, 100, 10, 0.1) == pytest.approx(1.0)
    assert lr_at(100, 1.0, 100, 10, 0.1) == pytest.approx(0.1)
    assert lr_at(30, 1.0, 100, 10, 0.1) > lr_at(60, 1.0, 100, 10, 0.1)


def _log(run: Path, kind="train"):
    return [json.loads(line) for line in (run / "train_log.jsonl").read_text().splitlines() if json.loads(line)["kind"] == kind]


def test_train_prior_writes_loadable_checkpoint_and_curve(data_dir, tmp_path):
    run = tmp_path / "run"
    config = TrainConfig(steps=6, batch_size=4, val_every=3, ckpt_every=3, **{**FAST, "sample_eval_windows": 2})
    res = train_prior(data_dir, run, config, extra={"licence": "test licence"}, progress=False)
    assert res.step == 6 and res.checkpoint_dir == run / "checkpoint" and res.best_dir == run / "best"
    assert (run / "loss_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    train, val = _log(run), _log(run, "val")
    assert [r["step"] for r in train] == list(range(1, 7))
    assert [r["step"] for r in val] == [3, 6]
    assert all(np.isfinite(r["loss"]) and r["windows_per_s"] > 0 for r in train)
    assert {"sample_l1", "sample_mpjpe_cm"} <= set(val[-1])
    for d in (res.checkpoint_dir, res.best_dir):
        loaded = load_checkpoint(d)
        assert loaded.meta["licence"] == "test licence" and loaded.config.latent_dim == 32
    assert load_checkpoint(res.checkpoint_dir).meta["training"]["step"] == 6
    # an existing run is not overwritten silently
    with pytest.raises(FileExistsError, match="resume"):
        train_prior(data_dir, run, config, progress=False)
    assert load_train_config(run) == config  # saved with the run


def test_resume_follows_the_uninterrupted_trajectory(data_dir, tmp_path):
    config = TrainConfig(steps=8, batch_size=4, val_every=100, ckpt_every=100, seed=3, **FAST)
    full = train_prior(data_dir, tmp_path / "full", config, progress=False)
    part = train_prior(data_dir, tmp_path / "part", config, stop_at=4, progress=False)
    assert part.step == 4
    assert [r["step"] for r in _log(tmp_path / "part")] == [1, 2, 3, 4]
    resumed = train_prior(data_dir, tmp_path / "part", resume=True, progress=False)  # with the saved config
    assert resumed.step == 8
    a = [r["loss"] for r in _log(tmp_path / "full")]
    b = [r["loss"] for r in _log(tmp_path / "part")]
    assert [r["step"] for r in _log(tmp_path / "part")] == list(range(1, 9))
    np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-6)
    wa = load_checkpoint(full.checkpoint_dir).model.state_dict()
    wb = load_checkpoint(resumed.checkpoint_dir).model.state_dict()
    for k in wa:
        torch.testing.assert_close(wb[k], wa[k], rtol=1e-4, atol=1e-5)
    # a different model config or learning rate cannot resume this run; more steps can
    deeper = replace(config, config=CONFIGS["tiny"].replace(num_layers=3))
    with pytest.raises(ValueError, match=r"train_config\.json: the run was started with config='tiny'.*cannot change it"):
        train_prior(data_dir, tmp_path / "part", deeper, resume=True, progress=False)
    with pytest.raises(ValueError, match=r"started with lr=0\.0003.*given lr=0\.001"):
        train_prior(data_dir, tmp_path / "part", replace(config, lr=1e-3), resume=True, progress=False)
    longer = train_prior(data_dir, tmp_path / "part", replace(config, steps=9, log_every=3), resume=True, progress=False)
    assert longer.step == 9 and load_train_config(tmp_path / "part").steps == 9


def test_cli_stop_at_keeps_the_schedule_of_steps_and_resumes(data_dir, tmp_path, capsys):
    from handprior_runtime.cli import main

    run = tmp_path / "run"
    argv = ["train", "prior", "--data", str(data_dir), "--out", str(run), "--config", "tiny", "--steps", "6",
            "--batch-size", "4", "--val-every", "100", "--ckpt-every", "100", "--val-batches", "1",
            "--sample-eval-windows", "0", "--log-every", "1", "--threads", "1"]
    assert main([*argv, "--stop-at", "3"]) == 0
    assert "trained to step 3" in capsys.readouterr().out
    assert [r["step"] for r in _log(run)] == [1, 2, 3]
    assert load_train_config(run).steps == 6
    assert main(["train", "prior", "--data", str(data_dir), "--out", str(run), "--resume"]) == 0
    assert [r["step"] for r in _log(run)] == list(range(1, 7))
    full = tmp_path / "full"  # the same run uninterrupted: the same learning rates, the 6-step schedule's
    assert main([*argv[:5], str(full), *argv[6:]]) == 0
    assert [r["lr"] for r in _log(run)] == pytest.approx([r["lr"] for r in _log(full)])
    assert main([*argv[:5], str(tmp_path / "other"), *argv[6:], "--stop-at", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--stop-at must be a step of 1 or more, got 0" in err and len(err.splitlines()) == 1


def test_ddp_two_gloo_processes(data_dir, tmp_path):
    run = tmp_path / "ddp"
    code = (
        "import sys; from handprior_runtime.model.training import train_prior; "
        "from handprior_runtime.model.training import TrainConfig; "
        "c = TrainConfig(config='tiny', steps=4, batch_size=4, val_every=2, ckpt_every=2, device='cpu', "
        "val_batches=1, sample_eval_windows=0, log_every=1); "
        "r = train_prior(sys.argv[1], sys.argv[2], c, progress=False); "
        "print('RANK_DONE', r.step)"
    )
    script = tmp_path / "ddp_main.py"
    script.write_text(code)
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")}
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(script), str(data_dir), str(run)],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert proc.stdout.count("RANK_DONE 4") == 2
    train = _log(run)
    assert [r["step"] for r in train] == [1, 2, 3, 4]  # rank 0 alone writes
    loaded = load_checkpoint(run / "checkpoint")
    assert loaded.meta["training"]["world_size"] == 2


def test_amp_is_cuda_only():
    from handprior_runtime.model.training import _resolve_amp

    cpu = torch.device("cpu")
    assert _resolve_amp("auto", cpu) is None and _resolve_amp("off", cpu) is None
    with pytest.raises(ValueError, match="CUDA"):
        _resolve_amp("bf16", cpu)


@pytest.mark.requires_cuda
@pytest.mark.parametrize("amp", ["auto", "fp16"])
def test_train_prior_on_cuda_with_amp(data_dir, tmp_path, amp):
    config = TrainConfig(steps=3, batch_size=4, val_every=3, ckpt_every=3, device="cuda", amp=amp, **FAST)
    res = train_prior(data_dir, tmp_path / amp, config, progress=False)
    assert res.step == 3 and np.isfinite(res.train_loss)
    loaded = load_checkpoint(res.checkpoint_dir)
    assert next(loaded.model.parameters()).device.type == "cpu"


def test_train_config_round_trips_through_json(tmp_path):
    for config in (TrainConfig(), TrainConfig(config=CONFIGS["tiny"].replace(use_kcca=False), lr=1e-3, threads=2)):
        doc = json.loads(json.dumps(config.to_json()))
        assert TrainConfig.from_json(doc) == config
    with pytest.raises(ValueError, match=r"x\.json: unknown TrainConfig field\(s\) learning_rate"):
        TrainConfig.from_json({"learning_rate": 1.0}, "x.json")


@pytest.mark.parametrize("bad, match", [
    (dict(steps=0), "steps must be >= 1"), (dict(config="huge"), "config must be one of paper, default, tiny"),
    (dict(amp="fp8"), "amp must be one of"), (dict(lr=0.0), "need lr > 0"), (dict(threads=0), "threads must be >= 1"),
])
def test_train_config_names_a_bad_field(bad, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig(**bad)


def test_training_refuses_a_folder_that_is_no_data_build(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such data directory"):
        train_prior(tmp_path / "none", tmp_path / "run", TrainConfig(**FAST), progress=False)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"empty: not a data directory written by `handprior data build` \(no body\.npy"):
        train_prior(tmp_path / "empty", tmp_path / "run", TrainConfig(**FAST), progress=False)
    assert not (tmp_path / "run").exists()


def test_init_starts_from_a_checkpoint_and_refuses_another_config(data_dir, tmp_path):
    first = train_prior(data_dir, tmp_path / "a", TrainConfig(steps=3, batch_size=4, **FAST), progress=False)
    # A learning rate too small to move anything: the fine-tune's weights are the init's.
    tuned = train_prior(data_dir, tmp_path / "b", TrainConfig(steps=1, batch_size=4, lr=1e-12, ema_decay=0.0,
                                                               init=str(first.checkpoint_dir), **FAST), progress=False)
    a = load_checkpoint(first.checkpoint_dir).model.state_dict()
    b = load_checkpoint(tuned.checkpoint_dir).model.state_dict()
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)
    assert load_checkpoint(tuned.checkpoint_dir).meta["training"]["init"] == str(first.checkpoint_dir)
    fresh = train_prior(data_dir, tmp_path / "c", TrainConfig(steps=1, batch_size=4, lr=1e-12, ema_decay=0.0, **FAST),
                        progress=False)
    c = load_checkpoint(fresh.checkpoint_dir).model.state_dict()
    assert not all(torch.allclose(a[k], c[k], atol=1e-6) for k in a)  # without init: the seed's weights
    other = replace(TrainConfig(steps=1, batch_size=4, init=str(first.checkpoint_dir), **FAST),
                    config=CONFIGS["tiny"].replace(num_layers=3))
    with pytest.raises(ValueError, match="num_layers"):
        train_prior(data_dir, tmp_path / "d", other, progress=False)
    # Training-only fields (here the null row's wrist frame) may differ from the init's.
    arm_aware = replace(TrainConfig(steps=1, batch_size=4, lr=1e-12, ema_decay=0.0, init=str(first.checkpoint_dir),
                                    **FAST), config=CONFIGS["tiny"].replace(null_wrist_frame="forearm", p_uncond=0.2))
    e = load_checkpoint(train_prior(data_dir, tmp_path / "e", arm_aware, progress=False).checkpoint_dir)
    assert e.config.null_wrist_frame == "forearm"
    assert all(torch.allclose(a[k], e.model.state_dict()[k], atol=1e-6) for k in a)
    # The flag sets the null row's wrist frame over the named config's.
    assert replace(arm_aware, null_wrist_frame="facing").prior_config.null_wrist_frame == "facing"
    assert TrainConfig(config="default").prior_config.null_wrist_frame == "forearm"
    # So does the wrist history's flag; left unset, the config's stands.
    assert replace(arm_aware, history_wrists=False).prior_config.history_wrists is False
    assert arm_aware.prior_config.history_wrists is True


def test_history_noise_changes_the_run_and_keeps_it_reproducible(data_dir, tmp_path):
    base = TrainConfig(steps=3, batch_size=4, **FAST)
    runs = [train_prior(data_dir, tmp_path / name, cfg, progress=False) for name, cfg in
            (("plain", base), ("noisy", replace(base, history_noise=0.1)), ("again", replace(base, history_noise=0.1)))]
    plain, noisy, again = ([r["loss"] for r in _log(tmp_path / n)] for n in ("plain", "noisy", "again"))
    assert noisy == again and noisy != plain
    assert all(r.step == 3 for r in runs)
    with pytest.raises(ValueError, match="history_noise"):
        TrainConfig(history_noise=-0.1)


def test_earlier_starts_stay_inside_the_clip(data_dir, tmp_path):
    ds = HandWindowDataset(data_dir, "train")  # no clips.json: one clip
    idx = np.arange(len(ds))
    earlier = ds.earlier_starts(idx, np.full(len(ds), 12))
    want = np.where(ds.starts >= 12, ds.starts - 12, -1)
    np.testing.assert_array_equal(earlier, want)
    assert (earlier == -1).any() and (earlier >= 0).any()
    # With clips.json, a window near the start of the second clip cannot reach into the first.
    built = tmp_path / "two"
    built.mkdir()
    for f in data_dir.iterdir():
        (built / f.name).symlink_to(f)
    n = np.load(data_dir / "body.npy").shape[0]
    (built / "clips.json").write_text(json.dumps([{"start": 0, "length": 100}, {"start": 100, "length": n - 100}]))
    two = HandWindowDataset(built, "train")
    i = int(np.flatnonzero(two.starts == 105)[0])
    assert two.earlier_starts([i], [5])[0] == 100 and two.earlier_starts([i], [6])[0] == -1
    assert two.frames_into_clip([i])[0] == 5 and two.frames_into_clip([0])[0] == 0


def test_own_history_is_the_models_prediction_for_the_earlier_window(data_dir):
    from handprior_runtime.model.network import HandPrior
    from handprior_runtime.model.training import one_pass, own_history, window_batch

    torch.manual_seed(0)
    model = HandPrior(CONFIGS["tiny"]).train()
    ds = HandWindowDataset(data_dir, "train")
    idx = np.arange(len(ds) - 6, len(ds))  # late windows: their earlier windows are in the clip
    b = window_batch(ds, idx, torch.device("cpu"))
    assert torch.equal(own_history(one_pass(model), ds, idx, b["history"], 0.0, torch.Generator().manual_seed(1), "cpu"), b["history"])
    out = own_history(one_pass(model), ds, idx, b["history"], 1.0, torch.Generator().manual_seed(1), "cpu")
    assert model.training  # put back in training mode
    # The same draws, in the order own_history makes them.
    g = torch.Generator().manual_seed(1)
    torch.rand(len(idx), generator=g)
    back = torch.randint(ds.P, ds.L + 1, (len(idx),), generator=g)
    noise = torch.randn(len(idx), ds.L, b["history"].shape[-1], generator=g)
    for r in range(len(idx)):
        c = int(back[r])
        prev = ds.batch_at(ds.starts[idx[r : r + 1]] - c)
        prev = {"body": prev["body"], "history": prev["history"].reshape(1, ds.P, -1)}
        with torch.no_grad():
            model.eval()
            t = torch.full((1,), model.config.diffusion_steps - 1)
            x0 = model(noise[r : r + 1], t, prev["body"], prev["history"], torch.ones(1, dtype=torch.bool),
                       torch.ones(1, dtype=torch.bool))
            model.train()
        torch.testing.assert_close(out[r], x0[0, c - ds.P : c], rtol=1e-4, atol=1e-5)
    # A window at its clip's first frame has no earlier window: its captured history stays.
    first = np.array([0])
    b0 = window_batch(ds, first, torch.device("cpu"))
    assert torch.equal(own_history(one_pass(model), ds, first, b0["history"], 1.0, torch.Generator().manual_seed(1), "cpu"),
                       b0["history"])


def test_rollout_history_is_a_stream_of_the_models_own_windows(data_dir):
    from handprior_runtime.model.network import HandPrior
    from handprior_runtime.model.training import one_pass, own_history, rollout_history, window_batch

    torch.manual_seed(0)
    model = HandPrior(CONFIGS["tiny"]).eval()
    predict = one_pass(model)
    ds = HandWindowDataset(data_dir, "train")
    idx = np.concatenate([[0], np.arange(len(ds) - 8, len(ds))])  # the first window has no room for a stream
    b = window_batch(ds, idx, torch.device("cpu"))
    windows = 3
    out = rollout_history(predict, ds, idx, b["history"], 1.0, windows, torch.Generator().manual_seed(2), "cpu")
    # The same draws, in the order rollout_history makes them, then each row's stream window by window.
    g = torch.Generator().manual_seed(2)
    torch.rand(len(idx), generator=g)
    commit = torch.randint(ds.P, ds.L + 1, (len(idx),), generator=g)
    depth = torch.randint(1, windows + 1, (len(idx),), generator=g)
    noise = torch.randn(windows, len(idx), ds.L, b["history"].shape[-1], generator=g)
    room = ds.frames_into_clip(idx)
    depths = []
    for r in range(len(idx)):
        c = int(commit[r])
        k = min(int(depth[r]), int(room[r]) // c)
        depths.append(k)
        if k == 0:
            torch.testing.assert_close(out[r], b["history"][r])
            continue
        start = ds.starts[idx[r]]
        history = ds.batch_at([start - k * c])["history"].reshape(1, ds.P, -1)
        for j in range(k):
            prev = ds.batch_at([start - (k - j) * c])
            x0 = predict(noise[windows - k + j, r : r + 1], {"body": prev["body"], "history": history})
            history = x0[:, c - ds.P : c]
        torch.testing.assert_close(out[r], history[0], rtol=1e-4, atol=1e-5)
    assert depths[0] == 0 and max(depths) > 1  # streams of several windows were checked
    none = rollout_history(predict, ds, idx, b["history"], 0.0, windows, torch.Generator().manual_seed(2), "cpu")
    assert torch.equal(none, b["history"])  # a fraction of 0 keeps every captured history
    # One window is own_history's, draw for draw.
    one = rollout_history(predict, ds, idx, b["history"], 1.0, 1, torch.Generator().manual_seed(2), "cpu")
    assert torch.equal(one, own_history(predict, ds, idx, b["history"], 1.0, torch.Generator().manual_seed(2), "cpu"))


def test_own_history_changes_the_run_and_keeps_it_reproducible(data_dir, tmp_path):
    base = TrainConfig(steps=3, batch_size=4, **FAST)
    for name, cfg in (("plain", base), ("own", replace(base, own_history=1.0)), ("again", replace(base, own_history=1.0))):
        train_prior(data_dir, tmp_path / name, cfg, progress=False)
    plain, own, again = ([r["loss"] for r in _log(tmp_path / n)] for n in ("plain", "own", "again"))
    assert own == again and own != plain
    with pytest.raises(ValueError, match="own_history"):
        TrainConfig(own_history=1.5)
    # A stream of several windows of its own is another history again, and reproducible too.
    for name in ("rollout", "rollout-again"):
        train_prior(data_dir, tmp_path / name, replace(base, own_history=1.0, history_windows=3), progress=False)
    rollout, rollout_again = ([r["loss"] for r in _log(tmp_path / n)] for n in ("rollout", "rollout-again"))
    assert rollout == rollout_again and rollout != own
    with pytest.raises(ValueError, match="history_windows"):
        TrainConfig(history_windows=0)


def test_swap_fingers_moves_history_and_window_fingers_together_and_keeps_the_wrists():
    B, P, L, D = 16, 3, 5, len(sk.HAND_JOINTS) * 6
    history, hands = torch.randn(B, P, D), torch.randn(B, L, D)
    same_h, same_w, none = swap_fingers(history, hands, 0.0, torch.Generator().manual_seed(0))
    assert torch.equal(same_h, history) and torch.equal(same_w, hands)  # a fraction of 0 swaps nothing
    assert not none.any()
    new_h, new_w, every = swap_fingers(history, hands, 1.0, torch.Generator().manual_seed(0))
    assert every.all()
    wrists = [j * 6 + k for j in sk.HAND_WRISTS for k in range(6)]
    fingers = [i for i in range(D) if i not in wrists]
    assert torch.equal(new_h[..., wrists], history[..., wrists]) and torch.equal(new_w[..., wrists], hands[..., wrists])
    for row in range(B):  # each row's history and window fingers are one other row's, the same one
        src = [r for r in range(B) if torch.equal(new_h[row][..., fingers], history[r][..., fingers])]
        assert len(src) == 1 and torch.equal(new_w[row][..., fingers], hands[src[0]][..., fingers])
    assert not torch.equal(new_h, history)
    again = swap_fingers(history, hands, 1.0, torch.Generator().manual_seed(0))
    assert torch.equal(again[0], new_h) and torch.equal(again[1], new_w)
    with pytest.raises(ValueError, match="finger_swap"):
        TrainConfig(finger_swap=-0.1)
    with pytest.raises(ValueError, match="finger_swap_loss"):
        TrainConfig(finger_swap_loss="fingers")


def test_wrists_only_trains_a_swapped_rows_wrists_and_every_other_rows_whole_hand():
    B, L, D = 4, 5, len(sk.HAND_JOINTS) * 6
    pred, target = torch.randn(B, L, D, requires_grad=True), torch.randn(B, L, D)
    rows = torch.tensor([True, False, True, False])
    (wrists_only(pred, target, rows) - target).abs().sum().backward()
    grad = pred.grad.unflatten(-1, (-1, 6))
    wrists = list(sk.HAND_WRISTS)
    fingers = [j for j in range(len(sk.HAND_JOINTS)) if j not in wrists]
    assert bool((grad[rows][:, :, fingers] == 0).all())  # another body's fingers teach nothing
    assert bool((grad[rows][:, :, wrists] != 0).all()) and bool((grad[~rows] != 0).all())


def test_training_the_null_alone_keeps_the_conditional_branch(data_dir, tmp_path):
    first = train_prior(data_dir, tmp_path / "a", TrainConfig(steps=2, batch_size=4, **FAST), progress=False)
    cfg = replace(TrainConfig(steps=3, batch_size=4, lr=1e-2, ema_decay=0.0, init=str(first.checkpoint_dir),
                              train_params="null", **FAST), config=CONFIGS["tiny"].replace(null_wrist_frame="forearm"))
    tuned = train_prior(data_dir, tmp_path / "b", cfg, progress=False)
    a = load_checkpoint(first.checkpoint_dir).model.state_dict()
    b = load_checkpoint(tuned.checkpoint_dir).model.state_dict()
    moved = {k for k in a if not torch.equal(a[k], b[k])}
    assert moved == {"null_body", "null_history"}
    with pytest.raises(ValueError, match="train_params"):
        TrainConfig(train_params="fingers")
