"""Captions from the data's own labels and recorded hand segments; user caption files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from handprior_runtime.core import rotations as rot
from handprior_runtime.core import skeleton as sk
from handprior_runtime.data import captions as cap
from handprior_runtime.data.dataset import make_synthetic_dataset


@pytest.fixture()
def data_dir(tmp_path):
    d = make_synthetic_dataset(tmp_path / "data", num_frames=300, seed=0)
    segs = [
        {"start": 0, "end": 100, "side": "both", "pose": "fist", "gesture": "punch",
         "caption": "punches with both hands clenched in fists", "tightness": 0.9},
        {"start": 100, "end": 200, "side": "right", "pose": "open", "gesture": "wave",
         "caption": "waves the right hand with the fingers spread open", "tightness": 0.1},
        {"start": 100, "end": 200, "side": "left", "pose": "relaxed", "gesture": "idle",
         "caption": "stands with the left hand relaxed", "tightness": 0.3},
    ]
    clips = [
        {"name": "set_wave_angry_001", "start": 0, "length": 200, "split": "train", "mirrored": False,
         "hands": "synthetic", "content": "wave-right-hand", "style": "angry", "segments": segs},
        {"name": "captured_002", "start": 200, "length": 100, "split": "train", "mirrored": False,
         "hands": "captured", "content": None, "style": None, "segments": []},
    ]
    (d / "clips.json").write_text(json.dumps(clips))
    return d


def test_captions_join_labels_and_recorded_hand_behaviour(data_dir):
    c = cap.window_captions(data_dir, np.array([0, 100, 40]), 10, 45)
    assert c[0] == "punches with both hands clenched in fists; wave right hand, angry"
    assert c[1] == ("waves the right hand with the fingers spread open, and stands with the left hand relaxed; "
                    "wave right hand, angry")
    assert c[2].startswith("punches")  # frames 50..95 lie in the punch segment


def test_window_gestures_are_the_recorded_segments_covering_half_a_window(data_dir):
    got = cap.window_gestures(data_dir, np.array([0, 70, 90, 150, 210]), 45)
    assert got[0] == {"punch"}
    assert got[1] == {"punch"}  # frames 70..114: 30 in the punch, 15 in the wave and the idle hand
    assert got[2] == {"wave", "idle"}  # frames 90..134: 10 in the punch, 35 in the other two
    assert got[3] == {"wave", "idle"}
    assert got[4] == frozenset()  # a clip without segments


def test_clips_without_segments_are_described_by_the_attribute_functions(data_dir):
    (c,) = cap.window_captions(data_dir, np.array([210]), 10, 45)
    words = ("clenched in a fist", "curled", "relaxed", "open")
    assert any(w in c for w in words) and ("both hands" in c or "the left hand" in c)
    assert ";" not in c  # no labels on that clip


def _curled(deg: float, spread_deg: float = 0.0, frames: int = 4) -> np.ndarray:
    """(T, 32, 6) hands, every finger joint (thumbs aside) bent ``deg`` about the palm's
    side axis and the proximal joints fanned ``spread_deg`` (as tests/data/test_attributes.py)."""
    aa = np.zeros((frames, len(sk.HAND_JOINTS), 3))
    for j, name in enumerate(sk.HAND_JOINTS):
        if name.endswith("_wrist") or "thumb" in name:
            continue
        aa[:, j, 2] = np.deg2rad(deg) * (-1 if name.startswith("left") else 1)
        if name.endswith("1"):
            fan = {"index": 1.5, "middle": 0.5, "ring": -0.5, "pinky": -1.5}[name.split("_")[1][:-1]]
            aa[:, j, 1] += np.deg2rad(spread_deg) * fan
    return rot.matrix_to_r6d(rot.axis_angle_to_matrix(aa)).astype(np.float32)


def test_hand_state_words_follow_the_measured_hands():
    assert cap.hand_state_words(_curled(0.0)) == ["open", "open"]
    assert cap.hand_state_words(_curled(0.0, spread_deg=15.0)) == ["open, fingers spread"] * 2
    assert cap.hand_state_words(_curled(85.0)) == ["clenched in a fist"] * 2
    mixed = np.concatenate([_curled(85.0)[:, :16], _curled(0.0)[:, 16:]], axis=1)  # left fist, right flat
    assert cap.hand_state_words(mixed) == ["clenched in a fist", "open"]
    batch = np.stack([_curled(0.0), _curled(85.0), mixed])
    assert [[cap.STATE_WORDS[c] for c in row] for row in cap.hand_state_classes(batch)] == [
        cap.hand_state_words(w) for w in batch]


def test_every_window_also_has_a_caption_of_its_behaviour_and_of_its_measured_hands(data_dir):
    hands = np.load(data_dir / "hands.npy")
    starts = np.array([0, 100, 210, 211, 212])
    variants = cap.window_caption_variants(data_dir, starts, 10, 45)
    assert [v[0] for v in variants] == cap.window_captions(data_dir, starts, 10, 45)
    assert all(len(v) == cap.VARIANTS for v in variants)
    assert variants[0][1] == "punches with both hands clenched in fists"  # the labels left out
    for s, (_, _, state) in zip(starts, variants):
        words = cap.hand_state_words(hands[s + 10 : s + 55])
        assert state == cap.hand_state_phrase(words, phrasing=int(s) + 10)
    # windows one frame apart word the same hands differently
    fists = ["clenched in a fist"] * 2
    assert len({cap.hand_state_phrase(fists, phrasing=k) for k in range(3)}) == 3
    phrase = cap.hand_state_phrase(["clenched in a fist", "clenched in a fist"], phrasing=1)
    assert phrase == "both hands balled into a tight fist"


def test_user_captions_override_and_are_validated(data_dir, tmp_path):
    f = tmp_path / "user.jsonl"
    f.write_text(json.dumps({"clip": "set_wave_angry_001", "start": 100, "end": 200, "text": "  a big  friendly wave "}) + "\n\n")
    user = cap.load_user_captions(f, data_dir)
    assert user == [cap.UserCaption("set_wave_angry_001", 100, 200, "a big friendly wave")]
    c = cap.window_captions(data_dir, np.array([100, 0]), 10, 45, user_captions=user)
    assert c[0] == "a big friendly wave" and c[1].startswith("punches")
    assert cap.window_caption_variants(data_dir, np.array([100]), 10, 45, user_captions=user) == [
        ("a big friendly wave",) * cap.VARIANTS]
    bad = [
        ("not json", "not valid JSON"),
        (json.dumps({"clip": "nope", "start": 0, "end": 5, "text": "x"}), "no clip named"),
        (json.dumps({"clip": "captured_002", "start": 50, "end": 150, "text": "x"}), "outside clip"),
        (json.dumps({"clip": "captured_002", "start": 5, "end": 5, "text": "x"}), "outside clip"),
        (json.dumps({"clip": "captured_002", "start": 0, "end": 5, "text": "  "}), "non-empty"),
        (json.dumps({"clip": "captured_002", "start": 0.5, "end": 5, "text": "x"}), "integer"),
        (json.dumps({"clip": "captured_002", "start": 0, "end": 5}), "missing text"),
        (json.dumps({"clip": "captured_002", "start": 0, "end": 5, "text": "x" * 300}), "at most"),
        (json.dumps({"clip": "captured_002", "start": 0, "end": 5, "text": "x", "who": 1}), "unknown field"),
    ]
    for line, msg in bad:
        f.write_text(line + "\n")
        with pytest.raises(cap.CaptionError, match=msg) as e:
            cap.load_user_captions(f, data_dir)
        assert f"{f}:1" in str(e.value)
    with pytest.raises(cap.CaptionError, match="no such caption file"):
        cap.load_user_captions(tmp_path / "none.jsonl", data_dir)
