"""`handprior data build` / `data preview` on real and made-up rigs."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from handprior_runtime.core.bvh import format_bvh
from handprior_runtime.cli import main
from handprior_runtime.data.build import SPAN, build_dataset, build_fist_curl
from handprior_runtime.data.dataset import DATA_FORMAT
from handprior_runtime.model.licence import model_metadata
from handprior_runtime.core.features import hand_state
from handprior_runtime.core.retarget import (
    build_retargeter,
    bvh_to_motion,
    detect_rig,
    motion_to_bvh,
    to_source,
)
from handprior_runtime.core.skeleton import TEMPLATE

from ..rigs import mixamo_rig, smooth_template_motion


@pytest.fixture
def bandai_dir(shared_data, tmp_path):
    src = shared_data / "dataset-2" / "data"
    picked = sorted(src.glob("dataset-2_wave-right-hand_*.bvh"))[:3] + sorted(src.glob("dataset-2_run_*.bvh"))[:2]
    d = tmp_path / "bvh"
    d.mkdir()
    for p in picked:
        shutil.copy(p, d)  # a test-local copy of five files, never committed
    return d


def test_build_with_synthetic_hands_writes_mappable_arrays(bandai_dir, tmp_path):
    out = tmp_path / "data"
    m = build_dataset([bandai_dir], out, synthetic_hands=True, progress=False)
    body = np.load(out / "body.npy", mmap_mode="r")
    hands = np.load(out / "hands.npy", mmap_mode="r")
    assert body.shape[1:] == (22, 12) and hands.shape[1:] == (32, 6) and len(body) == len(hands) == m["frames"]
    assert m["clips_with_mirrors"] == 2 * m["clips"] and m["hours_total"] == pytest.approx(2 * m["hours_source"], rel=1e-3)
    assert "SYNTHETIC" in m["hands_note"] and m["hands"] == ["synthetic"]
    clips = json.loads((out / "clips.json").read_text())
    by_source = {}
    for c in clips:
        by_source.setdefault(c["source"], set()).add(c["split"])
        assert c["segments"], "the generator's choices are recorded per segment"
    assert all(len(s) == 1 for s in by_source.values()), "a mirror lands in its original's split"
    for split in ("train", "test"):
        starts = np.load(out / f"windows_{split}.npy")
        for s in starts:  # no window crosses a clip boundary
            clip = next(c for c in clips if c["start"] <= s < c["start"] + c["length"])
            assert s + SPAN <= clip["start"] + clip["length"]
    stats = json.loads((out / "stats.json").read_text())
    assert np.isfinite(np.array(stats["body_std"])).all()


def _finger_rig_clip(seed: int, frames: int = 80):
    """(template motion, the same motion as a clip on a Mixamo rig with fingers)."""
    rig = mixamo_rig(fingers=True)
    template = smooth_template_motion(frames, seed=seed, amplitude=0.3)
    src = bvh_to_motion(rig)
    rest = src.__class__(src.skeleton, np.broadcast_to(np.eye(3), (frames, len(rig.joints), 3, 3)).copy(),
                         np.broadcast_to(src.skeleton.offsets, (frames, len(rig.joints), 3)).copy(), 30.0)
    rt = build_retargeter(rest, detect_rig(rig.names))
    clip = motion_to_bvh(to_source(template, rest, rt, TEMPLATE.names), rig)
    clip.frame_time = 1 / 30
    return template, clip


def test_real_finger_rig_gives_its_own_finger_rotations(tmp_path):
    template, clip = _finger_rig_clip(seed=11)
    d = tmp_path / "fingers"
    d.mkdir()
    (d / "studio_take_001.bvh").write_text(format_bvh(clip, precision=8))
    out = tmp_path / "data"
    m = build_dataset([d], out, mirror=False, progress=False)
    assert m["hands"] == ["captured"]
    np.testing.assert_allclose(np.load(out / "hands.npy"), hand_state(template), atol=2e-3)


def test_bad_files_stop_the_build_or_are_skipped_and_reported(bandai_dir, tmp_path, capsys):
    bad = bandai_dir / "broken.bvh"
    bad.write_text("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 abc\n}\n")
    assert main(["data", "build", "--bvh", str(bandai_dir), "--out", str(tmp_path / "a"), "--synthetic-hands"]) == 2
    err = capsys.readouterr().err
    assert "broken.bvh line 4" in err and "--skip-bad" in err
    assert main(["data", "build", "--bvh", str(bandai_dir), "--out", str(tmp_path / "b"), "--synthetic-hands", "--skip-bad"]) == 0
    m = json.loads((tmp_path / "b" / "manifest.json").read_text())
    assert any("broken.bvh" in s["file"] for s in m["skipped"])


def test_fist_curl_reaches_the_generator_and_the_manifest(bandai_dir, tmp_path, capsys):
    assert main(["data", "build", "--bvh", str(bandai_dir), "--out", str(tmp_path / "f"), "--synthetic-hands",
                 "--fist-curl", "0.2"]) == 2
    assert "fist curl must be in (0.3, 1], got 0.2" in capsys.readouterr().err
    out = {}
    for c in (1.0, 0.78):
        m = build_dataset([bandai_dir], tmp_path / f"c{c}", synthetic_hands=True, mirror=False, progress=False, fist_curl=c)
        assert m["generator"] == {"fist_curl": c}
        # A model trained on the build says so in its metadata.
        assert model_metadata(tmp_path / f"c{c}")["dataset"]["generator"] == {"fist_curl": c}
        assert build_fist_curl(tmp_path / f"c{c}") == c
        out[c] = np.load(tmp_path / f"c{c}" / "hands.npy")
    assert out[1.0].shape == out[0.78].shape and not np.allclose(out[1.0], out[0.78])


def test_a_build_of_another_format_is_refused_by_training_and_evaluation(bandai_dir, tmp_path, capsys):
    # A format-1 build has the same array shapes, but elbows without the
    # forearm's twist: a model trained on it would be fed features it never saw;
    # a format-2 one keeps the Bandai solver's hand roll in its wrists.
    d = tmp_path / "old"
    build_dataset([bandai_dir], d, synthetic_hands=True, mirror=False, progress=False)
    assert model_metadata(d)["dataset"]["format"] == DATA_FORMAT
    manifest = json.loads((d / "manifest.json").read_text())
    for old, why in (("handprior-data/1", "forearm twist"), ("handprior-data/2", "5.4-degree hand roll")):
        (d / "manifest.json").write_text(json.dumps({**manifest, "format": old}))
        for argv in (["train", "prior", "--data", str(d), "--out", str(tmp_path / "run"), "--steps", "1"],
                     ["eval", "--data", str(d), "--out", str(tmp_path / "eval"), "--quick", "--baselines", "none"]):
            assert main(argv) == 2
            err = capsys.readouterr().err.strip()
            assert f"'{old}'" in err and why in err and "rebuild" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "run" / "checkpoint").exists()


def test_a_rig_without_fingers_needs_synthetic_hands(bandai_dir, tmp_path, capsys):
    assert main(["data", "build", "--bvh", str(bandai_dir), "--out", str(tmp_path / "c")]) == 2
    assert "--synthetic-hands" in capsys.readouterr().err


def test_preview_draws_a_png(real_bvh, tmp_path):
    out = tmp_path / "p.png"
    assert main(["data", "preview", str(real_bvh), "--out", str(out), "--frames", "3"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 5000


def test_captured_wrists_survive_the_build(bandai_dir, tmp_path):
    """The wrist targets of a build are Bandai-Namco's captured Hand_L / Hand_R:
    written back onto each clip's own rig from hands.npy, they are its channels."""
    from handprior_runtime.core import rotations as rot
    from handprior_runtime.core.bvh import read_bvh
    from handprior_runtime.core.features import apply_hands
    from handprior_runtime.core.retarget import load_motion

    out = tmp_path / "data"
    m = build_dataset([bandai_dir], out, synthetic_hands=True, mirror=False, progress=False)
    assert m["parts"] == {"body": "captured", "wrists": {"captured": m["clips"]}, "fingers": {"synthetic": m["clips"]}}
    assert m["hands_note"].startswith("Body motion is captured. Wrist rotations are captured")
    assert "Finger rotations are SYNTHETIC" in m["hands_note"]
    hands = np.load(out / "hands.npy")
    for c in json.loads((out / "clips.json").read_text()):
        assert (c["wrists"], c["fingers"]) == ("captured", "synthetic")
        data = read_bvh(c["source"])
        motion, rt, _ = load_motion(c["source"])  # 30 FPS already: frames line up with the file's
        stored = apply_hands(motion, hands[c["start"] : c["start"] + c["length"]])
        back = bvh_to_motion(data)
        written = to_source(stored, back, rt, ["left_wrist", "right_wrist"])
        for name in ("Hand_L", "Hand_R"):
            j = data.names.index(name)
            captured, kept = back.rotations[:, j], written.rotations[:, j]
            err = np.degrees(np.linalg.norm(rot.matrix_to_axis_angle(rot.transpose(captured) @ kept), axis=-1))
            assert err.max() < 0.05, (c["name"], name, err.max())  # float32 storage
            moving = np.degrees(np.linalg.norm(rot.matrix_to_axis_angle(captured), axis=-1))
            assert moving.max() > 5.0  # the capture's wrists do turn


def test_a_rig_with_fingers_keeps_them_even_when_others_need_synthetic_ones(bandai_dir, tmp_path):
    template, clip = _finger_rig_clip(seed=5)
    (bandai_dir / "studio_take_002.bvh").write_text(format_bvh(clip, precision=8))
    out = tmp_path / "mixed"
    m = build_dataset([bandai_dir], out, synthetic_hands=True, mirror=False, progress=False, rig="auto")
    clips = {c["name"]: c for c in json.loads((out / "clips.json").read_text())}
    assert (clips["studio_take_002"]["wrists"], clips["studio_take_002"]["fingers"]) == ("captured", "captured")
    assert m["parts"]["fingers"] == {"captured": 1, "synthetic": m["clips"] - 1}
    assert "Finger rotations are captured in 1 clips and SYNTHETIC in" in m["hands_note"]
    c = clips["studio_take_002"]
    got = np.load(out / "hands.npy")[c["start"] : c["start"] + c["length"]]
    expected = hand_state(template)
    np.testing.assert_allclose(got[:, 1:16], expected[:, 1:16], atol=2e-3)  # the left fingers, as captured
