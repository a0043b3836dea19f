"""Tests for handprior_runtime.core.bvh: round trips, helpers, add_joint, and error reporting."""

from __future__ import annotations

import pickle
import time
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from handprior_runtime.core.bvh import (
    BvhData,
    BvhError,
    BvhJoint,
    add_joint,
    format_bvh,
    parse_bvh,
    read_bvh,
    write_bvh,
)

pytestmark = pytest.mark.filterwarnings("error")

REAL_BVH = (Path(__file__).resolve().parents[2].parent / "shared" / "data" / "bandai-namco"
            / "dataset-1" / "data" / "dataset-1_bow_active_001.bvh")
BANDAI_NAMES = [
    "joint_Root", "Hips", "Spine", "Chest", "Neck", "Head", "Shoulder_L", "UpperArm_L",
    "LowerArm_L", "Hand_L", "Shoulder_R", "UpperArm_R", "LowerArm_R", "Hand_R", "UpperLeg_L",
    "LowerLeg_L", "Foot_L", "Toes_L", "UpperLeg_R", "LowerLeg_R", "Foot_R", "Toes_R",
]
POS6 = ("Xposition", "Yposition", "Zposition")
ROT_ZXY = ("Zrotation", "Xrotation", "Yrotation")


def assert_same(a: BvhData, b: BvhData, motion_atol: float) -> None:
    assert a.names == b.names
    np.testing.assert_array_equal(a.parents, b.parents)
    assert [j.channels for j in a.joints] == [j.channels for j in b.joints]
    np.testing.assert_allclose(a.offsets, b.offsets, rtol=0, atol=motion_atol)
    for ja, jb in zip(a.joints, b.joints):
        assert (ja.end_site is None) == (jb.end_site is None)
        if ja.end_site is not None:
            np.testing.assert_allclose(ja.end_site, jb.end_site, rtol=0, atol=motion_atol)
    assert b.frame_time == pytest.approx(a.frame_time, rel=1e-7)
    assert a.motion.shape == b.motion.shape
    np.testing.assert_allclose(a.motion, b.motion, rtol=0, atol=motion_atol)


@pytest.fixture(scope="module")
def real() -> BvhData:
    if not REAL_BVH.is_file():
        pytest.skip(f"Bandai-Namco sample not found at {REAL_BVH}")
    return read_bvh(REAL_BVH)


def test_real_file_contents(real: BvhData) -> None:
    assert len(real.joints) == 22
    assert real.names == BANDAI_NAMES
    assert real.fps == pytest.approx(30.0, rel=1e-5)
    assert all(real.rotation_order(j) == "ZXY" for j in range(22))
    assert real.motion.shape == (real.num_frames, 132) and real.num_frames > 0
    assert real.parents[0] == -1 and all(0 <= p < i for i, p in enumerate(real.parents[1:], 1))
    # The replace convention: child joints' position channels repeat their offsets.
    np.testing.assert_allclose(real.positions()[:, 2], np.broadcast_to(real.offsets[2], (real.num_frames, 3)),
                               atol=1e-3)


def test_real_file_round_trip(real: BvhData, tmp_path: Path) -> None:
    out = tmp_path / "copy.bvh"
    write_bvh(out, real)
    text = out.read_text(encoding="utf-8")
    assert "\nFrame Time:\t0.0333333\n" in text and "\n\tJOINT Hips\n" in text
    back = read_bvh(out)
    assert_same(real, back, motion_atol=1e-6)
    np.testing.assert_allclose(back.motion, real.motion, rtol=1e-6, atol=0)


def synthetic(num_frames: int = 5) -> BvhData:
    joints = [
        BvhJoint("mixamorig:Hips", -1, [0, 90, 0], POS6 + ("Xrotation", "Yrotation", "Zrotation")),
        BvhJoint("mixamorig:Spine", 0, [0, 10.5, 0.25], ("Yrotation", "Zrotation", "Xrotation")),
        BvhJoint("mixamorig:Null", 1, [0, 3, 0], ()),
        BvhJoint("mixamorig:LeftHand", 2, [7, 0, -1e-5], ROT_ZXY, end_site=[2, 0, 0]),
        BvhJoint("mixamorig:Head", 1, [0, 12, 1],
                 ("Zrotation", "Xposition", "Yrotation", "Yposition", "Xrotation", "Zposition")),
        BvhJoint("mixamorig:LeftUpLeg", 0, [9, -4, 0], ("Xrotation",), end_site=[0, -40, 0]),
        BvhJoint("Prop", -1, [100, 0, 0], (), end_site=[0, 0, 1]),  # a second, static root
    ]
    rng = np.random.default_rng(7)
    motion = rng.normal(scale=60.0, size=(num_frames, 6 + 3 + 0 + 3 + 6 + 1))
    motion[:, ::4] *= 1e-6  # tiny values must keep their relative accuracy
    motion[:1, 0] = 1234.5678912
    return BvhData(joints, 1 / 24, motion)


def test_synthetic_round_trip() -> None:
    data = synthetic()
    text = format_bvh(data)
    back = parse_bvh(text)
    assert_same(data, back, motion_atol=1e-6)
    np.testing.assert_allclose(back.motion, data.motion, rtol=5e-6, atol=0)
    assert back.frame_time == pytest.approx(1 / 24, rel=1e-12)
    assert back.parents.tolist() == [-1, 0, 1, 2, 1, 0, -1]
    assert [back.rotation_order(j) for j in range(7)] == ["XYZ", "YZX", "", "ZXY", "ZYX", "X", ""]
    assert "CHANNELS 0\n" in text and text.count("End Site") == 3
    coarse = parse_bvh(format_bvh(data, precision=3))
    np.testing.assert_allclose(coarse.motion, data.motion, rtol=0, atol=1e-3)


def test_zero_frames_round_trip() -> None:
    data = synthetic(num_frames=0)
    back = parse_bvh(format_bvh(data))
    assert back.motion.shape == (0, 19) and back.num_frames == 0


def test_messy_whitespace_and_encoding(tmp_path: Path) -> None:
    text = ("HIERARCHY\r\nROOT\tmixamorig:Hips {\r\n OFFSET 0\r\n  0 0 CHANNELS 6 XPOSITION yposition"
            "  Zposition Zrotation\r\n Xrotation Yrotation\r\njoint A{ offset 1 2 3 channels 3"
            " Yrotation Zrotation Xrotation End\r\n Site { OFFSET 0 1 0 }}\r\n}\r\nMOTION\r\n"
            "Frames:2\r\nFrame Time: 0.04\r\n" + "1 2 3 4 5 6 7 8 9\r\n" * 2 + "\r\n  \r\n")
    path = tmp_path / "messy.bvh"
    path.write_bytes(b"\xef\xbb\xbf" + text.encode("utf-8"))
    data = read_bvh(path)
    assert data.names == ["mixamorig:Hips", "A"]
    assert data.joints[0].channels == POS6 + ROT_ZXY
    assert data.rotation_order(1) == "YZX"
    np.testing.assert_array_equal(data.joints[1].end_site, [0, 1, 0])
    np.testing.assert_array_equal(data.motion, np.tile(np.arange(1.0, 10.0), (2, 1)))
    assert data.fps == pytest.approx(25.0)


def test_positions_rotations_with_motion() -> None:
    data = synthetic()
    rot, pos = data.rotations_deg(), data.positions()
    assert rot.shape == pos.shape == (5, 7, 3)
    m = data.motion
    np.testing.assert_array_equal(rot[:, 1], m[:, 6:9])  # YZX angles, in channel order
    np.testing.assert_array_equal(pos[:, 0], m[:, 0:3])
    # Head channels: Zrot Xpos Yrot Ypos Xrot Zpos at columns 12..17.
    np.testing.assert_array_equal(pos[:, 4], m[:, [13, 15, 17]])
    np.testing.assert_array_equal(rot[:, 4], m[:, [12, 14, 16]])
    np.testing.assert_array_equal(rot[:, 5], np.stack([m[:, 18], 0 * m[:, 18], 0 * m[:, 18]], -1))
    np.testing.assert_array_equal(pos[:, 2], np.broadcast_to(data.offsets[2], (5, 3)))
    assert not rot[:, [2, 6]].any()
    again = data.with_motion(rot, pos)
    np.testing.assert_array_equal(again.motion, m)
    assert again.names == data.names and again.joints[0] is not data.joints[0]
    short = data.with_motion(rot[:2] + 1.0, pos[:2])
    assert short.num_frames == 2
    # Slots a joint has no rotation channel for are dropped, so they read back as zero.
    np.testing.assert_array_equal(short.rotations_deg(), (rot[:2] + 1.0) * _has_rot_slot(data))
    with pytest.raises(ValueError):
        data.with_motion(rot[:, :3], pos[:, :3])


def _has_rot_slot(data: BvhData) -> np.ndarray:
    mask = np.zeros((len(data.joints), 3))
    for j in range(len(data.joints)):
        mask[j, : len(data.rotation_order(j))] = 1
    return mask


def test_add_joint_keeps_columns_and_order() -> None:
    data = synthetic()
    out = add_joint(data, "mixamorig:LeftHandIndex1", parent=1, offset=[1, 0, 0], end_site=[0.5, 0, 0])
    # Spine's subtree is Null, LeftHand, Head (indices 2-4), so the new joint lands at 5.
    assert out.names == data.names[:5] + ["mixamorig:LeftHandIndex1"] + data.names[5:]
    assert out.parents.tolist() == [-1, 0, 1, 2, 1, 1, 0, -1]
    old_slices, new_slices = data.channel_slices(), out.channel_slices()
    for old_j, new_j in zip(range(7), [0, 1, 2, 3, 4, 6, 7]):
        np.testing.assert_array_equal(out.motion[:, new_slices[new_j]], data.motion[:, old_slices[old_j]])
    assert out.motion.shape == (5, 22) and not out.motion[:, new_slices[5]].any()
    assert out.rotation_order(5) == "ZXY"
    assert_same(out, parse_bvh(format_bvh(out)), motion_atol=1e-6)
    assert len(data.joints) == 7  # input untouched

    nested = add_joint(out, "Tip", parent=5, offset=[1, 0, 0], channels=POS6)
    assert nested.names[6] == "Tip" and nested.parents[6] == 5
    np.testing.assert_array_equal(nested.positions()[:, 6], np.broadcast_to([1.0, 0, 0], (5, 3)))
    root = add_joint(data, "Extra", parent=-1, offset=[0, 0, 0], channels=())
    assert root.names[-1] == "Extra" and root.parents[-1] == -1
    with pytest.raises(ValueError):
        add_joint(data, "mixamorig:Spine", parent=0, offset=[0, 0, 0])
    with pytest.raises(ValueError):
        add_joint(data, "New", parent=7, offset=[0, 0, 0])


def test_joint_validation() -> None:
    with pytest.raises(ValueError):
        BvhJoint("bad name", -1, [0, 0, 0])
    with pytest.raises(ValueError):
        BvhJoint("a", -1, [0, 0, 0], ("Xrotation", "xrotation"))
    with pytest.raises(ValueError):
        BvhJoint("a", -1, [0, np.nan, 0])
    assert BvhJoint("a", -1, (1, 2, 3), ["zROTATION"]).channels == ("Zrotation",)


def test_bvhdata_rejects_non_depth_first_order() -> None:
    joints = [BvhJoint("R", -1, [0, 0, 0]), BvhJoint("A", 0, [0, 0, 0]),
              BvhJoint("B", 0, [0, 0, 0]), BvhJoint("A1", 1, [0, 0, 0])]
    with pytest.raises(ValueError, match="depth-first"):
        BvhData(joints, 0.1, np.zeros((1, 0)))


def test_large_file_reads_fast() -> None:
    joints = [BvhJoint(f"j{i}", i - 1, [1, 2, 3], POS6 + ROT_ZXY) for i in range(22)]
    data = BvhData(joints, 1 / 30, np.random.default_rng(0).normal(scale=50, size=(10_000, 132)))
    text = format_bvh(data)
    start = time.perf_counter()
    back = parse_bvh(text)
    assert time.perf_counter() - start < 1.0
    np.testing.assert_allclose(back.motion, data.motion, rtol=0, atol=1e-6)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(min_value=-1e6, max_value=1e6, allow_nan=False), min_size=1, max_size=12),
       st.integers(min_value=1, max_value=9))
def test_number_format_accuracy(values: list[float], precision: int) -> None:
    joints = [BvhJoint("a", -1, [0, 0, 0], POS6 + ROT_ZXY), BvhJoint("b", 0, [0, 0, 0], POS6 + ROT_ZXY)]
    motion = np.zeros((1, 12))
    motion[0, : len(values)] = values
    back = parse_bvh(format_bvh(BvhData(joints, 0.01, motion), precision)).motion
    err = np.abs(back - motion)
    assert (err <= 0.5 * 10.0 ** -precision * (1 + 1e-9) + 1e-12 * np.abs(motion)).all()
    assert (err <= 0.5 * 10.0 ** (1 - precision) * np.abs(motion) * (1 + 1e-9)).all()


# ---------------------------------------------------------------- malformed input

BASE = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT mixamorig:Spine
  {
    OFFSET 0 10 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 5 0
    }
  }
  JOINT LeftUpLeg
  {
    OFFSET 5 -5 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 -20 0
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.0333333
0 90 0 1 2 3 4 5 6 7 8 9
0 91 0 1 2 3 4 5 6 7 8 9
0 92 0 1 2 3 4 5 6 7 8 9
""".split("\n")  # line n of the file is BASE[n - 1]


def edit(line: int, new: str) -> Callable[[list[str]], list[str]]:
    return lambda lines: lines[: line - 1] + [new] + lines[line:]


def delete(line: int) -> Callable[[list[str]], list[str]]:
    return lambda lines: lines[: line - 1] + lines[line:]


MALFORMED = [
    # id, mutation, expected line, message fragment
    ("truncated", delete(30), 30, "truncated: expected 3 frames, found 2"),
    ("extra_frame", lambda ls: ls[:30] + ["0 93 0 1 2 3 4 5 6 7 8 9"] + ls[30:], 31, "expected 3 frames"),
    ("row_too_short", edit(29, "0 91 0 1 2 3 4 5 6 7 8"), 29, "expected 12 values per frame, found 11"),
    ("row_too_long", edit(28, "0 91 0 1 2 3 4 5 6 7 8 9 10"), 28, "found 13"),
    ("channels_count_too_big", edit(9, "    CHANNELS 4 Zrotation Xrotation Yrotation"), 9, "'CHANNELS 4'"),
    ("channels_count_too_small", edit(18, "    CHANNELS 2 Zrotation Xrotation Yrotation"), 18, "more channel"),
    ("unknown_channel", edit(18, "    CHANNELS 3 Zrotation Wrotation Yrotation"), 18, "unknown channel 'Wrotation'"),
    ("duplicate_channel", edit(9, "    CHANNELS 3 Zrotation Zrotation Yrotation"), 9, "twice"),
    ("motion_not_numeric", edit(29, "0 91 0 1 2 abc 4 5 6 7 8 9"), 29, "found 'abc'"),
    ("motion_nan", edit(30, "0 91 0 1 2 3 4 nan 6 7 8 9"), 30, "finite"),
    ("motion_inf", edit(28, "0 91 0 1 2 3 4 5 6 7 8 -inf"), 28, "finite"),
    ("offset_not_numeric", edit(17, "    OFFSET 1.0 abc 2"), 17, "found 'OFFSET 1.0 abc 2'"),
    ("offset_nan", edit(8, "    OFFSET 0 nan 0"), 8, "3 finite numbers"),
    ("offset_missing", delete(8), 8, "expected 'OFFSET' in joint 'mixamorig:Spine', found 'CHANNELS'"),
    ("missing_open_brace", delete(16), 16, "expected '{' after joint 'LeftUpLeg'"),
    ("missing_close_brace", delete(14), 24, "unbalanced braces"),
    ("extra_close_brace", lambda ls: ls[:24] + ["}"] + ls[24:], 25, "unbalanced braces"),
    ("glued_braces_extra", edit(24, "}}"), 24, "unbalanced braces"),
    ("frame_time_zero", edit(27, "Frame Time: 0"), 27, "positive number"),
    ("frame_time_negative", edit(27, "Frame Time: -0.03"), 27, "positive number"),
    ("frame_time_text", edit(27, "Frame Time: fast"), 27, "positive number"),
    ("frames_not_integer", edit(26, "Frames: 3.5"), 26, "non-negative integer"),
    ("duplicate_joint", edit(15, "  JOINT mixamorig:Spine"), 15, "duplicate joint name"),
    ("no_hierarchy", edit(1, "HIERARCHI"), 1, "expected 'HIERARCHY'"),
    ("no_motion", lambda ls: ls[:24], 24, "expected 'MOTION'"),
    ("zero_joints", lambda ls: ls[:1] + ls[24:], 2, "no joints"),
    ("bad_end_site", edit(19, "    End Sight"), 19, "expected 'End Site'"),
    ("stray_token", edit(19, "    Ending"), 19, "found 'Ending'"),
]


@pytest.mark.parametrize("mutate, line, fragment", [m[1:] for m in MALFORMED], ids=[m[0] for m in MALFORMED])
def test_malformed_input(tmp_path: Path, mutate: Callable[[list[str]], list[str]], line: int,
                         fragment: str) -> None:
    path = tmp_path / "broken_walk.bvh"
    path.write_text("\n".join(mutate(list(BASE))), encoding="utf-8")
    with pytest.raises(BvhError) as info:
        read_bvh(path)
    err = info.value
    assert isinstance(err, ValueError)
    assert err.line == line and err.path == str(path)
    assert "broken_walk.bvh" in str(err) and f" line {line}: " in str(err)
    assert fragment in str(err)
    assert str(pickle.loads(pickle.dumps(err))) == str(err)


def test_base_fixture_is_valid() -> None:
    data = parse_bvh("\n".join(BASE))
    assert data.names == ["Hips", "mixamorig:Spine", "LeftUpLeg"] and data.motion.shape == (3, 12)


def test_empty_and_string_errors(tmp_path: Path) -> None:
    with pytest.raises(BvhError, match=r"^<string> line 1: empty file"):
        parse_bvh("  \n\n")
    path = tmp_path / "latin.bvh"
    path.write_bytes("\n".join(BASE).replace("LeftUpLeg", "Läg").encode("latin-1"))
    with pytest.raises(BvhError, match=r"latin\.bvh line 15: not valid UTF-8"):
        read_bvh(path)
