"""`handprior eval --captured`: generated hands against captured ones, on clips
whose fingers and wrists are known (a real Bandai-Namco body with its captured
wrists and generated fingers, written onto finger rigs as a studio would)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.retarget import load_motion
from handprior_runtime.core.skeleton import TEMPLATE
from handprior_runtime.data.dataset import make_synthetic_dataset
from handprior_runtime.engine.core import Engine, EngineConfig
from handprior_runtime.engine.session import SessionOptions
from handprior_runtime.eval.captured import (
    captured_markdown,
    compare_hands,
    evaluate_captured,
    find_captured_clips,
    flexion_agreement,
    forearm_twist_deg,
    hand_axis,
    identity_baseline,
)
from handprior_runtime.model.checkpoint import load_checkpoint



@pytest.fixture(scope="module")
def engine(tiny_checkpoint):
    return Engine(load_checkpoint(tiny_checkpoint), EngineConfig(backend="torch", max_wait_ms=0.0))


def test_finds_the_clips_with_fingers_and_says_why_others_are_skipped(captured_dir):
    clips, skipped = find_captured_clips(captured_dir)
    assert sorted(c.name for c in clips) == ["gripping", "waving"]
    assert [(s["file"].endswith("no_fingers.bvh"), "no finger joints" in s["why"]) for s in skipped] == [(True, True)]
    with pytest.raises(ValueError, match="no clip with captured fingers"):
        find_captured_clips(captured_dir / "no_fingers.bvh")


def test_the_metrics_on_the_capture_itself_and_on_the_rest_pose(captured_dir):
    clips, _ = find_captured_clips(captured_dir)
    clip = next(c for c in clips if c.name == "waving")
    own = compare_hands(clip, clip.motion.rotations)
    assert own["wrist_err_deg"] == pytest.approx(0.0, abs=1e-4) and own["finger_err_deg"] == pytest.approx(0.0, abs=1e-4)
    rest = compare_hands(clip, identity_baseline(clip))
    # The rest pose's error is the capture's own angle from the rest, joint by joint.
    w, f = clip.hand_index("right")
    angle = np.degrees(np.linalg.norm(rot.matrix_to_axis_angle(clip.motion.rotations[:, f]), axis=-1))
    assert rest["right_finger_err_deg"] == pytest.approx(angle.mean(), abs=1e-4)
    assert rest["wrist_err_deg"] > 5.0  # captured wrists, not straight ones
    flex = flexion_agreement(clip, clip.motion.rotations)
    moving = [h for h in flex.values() if h["moving"]]
    assert moving and all(h["corr"] == pytest.approx(1.0) for h in moving)


def test_the_wrist_error_splits_into_twist_and_swing(captured_dir):
    clips, _ = find_captured_clips(captured_dir)
    clip = next(c for c in clips if c.name == "waving")
    w, _ = clip.hand_index("right")
    axis = hand_axis(clip, "right")
    across = np.cross(axis, [0.0, 0.0, 1.0] if abs(axis[2]) < 0.9 else [1.0, 0.0, 0.0])
    across /= np.linalg.norm(across)
    for about, twist, swing in ((axis, 30.0, 0.0), (across, 0.0, 20.0)):
        R = clip.motion.rotations.copy()
        R[:, w] = R[:, w] @ rot.axis_angle_to_matrix(np.radians(twist + swing) * about)
        e = compare_hands(clip, R)
        assert e["right_wrist_err_deg"] == pytest.approx(twist + swing, abs=1e-3)
        assert e["right_wrist_twist_err_deg"] == pytest.approx(twist, abs=1e-3)
        assert e["right_wrist_swing_err_deg"] == pytest.approx(swing, abs=1e-3)
        assert e["left_wrist_twist_err_deg"] == pytest.approx(0.0, abs=1e-3)


def test_the_forearm_twist_reads_the_same_on_any_rig(shared_data, captured_dir):
    """The waving clip went onto a Mixamo-named rig with twist bones at 60 FPS
    (half of each forearm's twist in its twist bone); the forearm's twist and
    the wrist's twist about it read as the template clip's."""
    from handprior_runtime.data.synthetic_hands import synthesize_hands
    from handprior_runtime.eval.captured import on_template
    from handprior_runtime.eval.metrics import forearm_twist

    motion, _, _ = load_motion(shared_data / "dataset-2" / "data" / "dataset-2_wave-right-hand_normal_001.bvh")
    motion, _ = synthesize_hands(motion.slice(0, 150), content="wave-right-hand", seed=1)
    clip = next(c for c in find_captured_clips(captured_dir)[0] if c.name == "waving")
    read = forearm_twist_deg(clip, clip.motion.rotations)
    own = {side: forearm_twist(motion.rotations[:, TEMPLATE.index(f"{side}_wrist")]) for side in read}
    back = on_template(clip, clip.motion.rotations)
    for side in read:
        assert read[side].mean() == pytest.approx(own[side].mean(), abs=0.5)
        assert read[side].std() == pytest.approx(own[side].std(), abs=0.5)
        e = TEMPLATE.index(f"{side}_elbow")
        assert forearm_twist(back.rotations[:, e]).mean() == pytest.approx(forearm_twist(motion.rotations[:, e]).mean(), abs=0.5)
    # A turned forearm (the Bandai rig keeps the pronation there), so the comparison means something.
    assert max(abs(forearm_twist(motion.rotations[:, TEMPLATE.index(f"{s}_elbow")]).mean()) for s in read) > 10.0


def test_evaluation_report_per_clip_and_overall(captured_dir, engine, tmp_path):
    data = make_synthetic_dataset(tmp_path / "data", num_frames=200)
    # A build made with `--fist-curl 0.78`: the report's synthetic hands are that generator's.
    manifest = json.loads((data / "manifest.json").read_text())
    (data / "manifest.json").write_text(json.dumps({**manifest, "generator": {"fist_curl": 0.78}}))
    out = tmp_path / "eval"
    doc = evaluate_captured(engine, captured_dir, out, options=SessionOptions(steps=2, commit=45, seed=0),
                            data_dir=data, log=lambda _: None)
    assert doc["clips"] == 2 and len(doc["skipped"]) == 1
    assert doc["synthetic_fist_curl"] == 0.78
    assert doc["seconds"] == pytest.approx(10.0, abs=0.05)  # two clips of 5 s each
    rows = {r["clip"]: r for r in doc["per_clip"]}
    for r in rows.values():
        for method in ("model", "straight wrist / flat fingers", "training data mean pose"):
            assert np.isfinite([r[method]["wrist_err_deg"], r[method]["finger_err_deg"]]).all()
        for picture in (f"{r['clip']}.png", f"{r['clip']}_flexion.png"):
            assert (out / "captured" / picture).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert (out / "captured" / f"{r['clip']}.bvh").is_file()
    grip = rows["gripping"]["flexion"]
    assert not grip["left"]["moving"] and "corr" not in grip["left"] and grip["right"]["moving"]
    assert doc["overall"]["held_hands"] >= 1 and doc["overall"]["moving_hands"] >= 1
    md = (out / "captured.md").read_text()
    assert "2 clips, 10.0 s" in md and "held (gen std" in md and "(fist curl 0.78, as in the build)" in md and "![waving](captured/waving.png)" in md
    assert "![waving](captured/waving_flexion.png)" in md
    assert "## Where the wrist error lies" in md and doc["training_twist"]["left"]["std_deg"] > 0
    assert all(set(r["forearm_twist"]) == {"left", "right"} for r in rows.values())
    tw = rows["waving"]["forearm_twist"]["left"]  # also over the first and the last 1.5 s
    assert {"generated_first_deg", "generated_last_deg"} <= set(tw) and "(first / last 1.5 s)" in md
    assert md == captured_markdown(json.loads((out / "captured.json").read_text()))


def test_handprior_eval_captured_from_the_command_line(captured_dir, tiny_checkpoint, tmp_path, capsys):
    from handprior_runtime.cli import main

    out = tmp_path / "cli"
    assert main(["eval", "--model", str(tiny_checkpoint), "--captured", str(captured_dir), "--out", str(out),
                 "--steps", "2", "--no-plots"]) == 0
    assert "# Generated hands against captured ones" in capsys.readouterr().out
    assert json.loads((out / "captured.json").read_text())["clips"] == 2
    assert json.loads((out / "captured.json").read_text())["student"] is None  # the tiny prior has none
    # The bundled prior runs its bundled student, unless --student names another (here: none).
    for flag, want in (([], "default_student"), (["--student", "none"], None)):
        assert main(["eval", "--captured", str(captured_dir), "--out", str(out), "--no-plots", *flag]) == 0
        got = json.loads((out / "captured.json").read_text())["student"]
        assert (got is None) if want is None else want in got
    capsys.readouterr()
    assert main(["eval", "--model", str(tiny_checkpoint), "--captured", str(tmp_path / "nowhere"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nowhere" in err[0] and "no such folder" in err[0]
    assert main(["eval", "--model", str(tiny_checkpoint), "--out", str(out)]) == 2
    assert "--data DIR" in capsys.readouterr().err
