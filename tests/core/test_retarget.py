"""Retargeting: template -> rig -> template round trips on rigs unlike the template."""

from __future__ import annotations

import json

import numpy as np
import pytest

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.bvh import format_bvh, parse_bvh
from handprior_runtime.core.kinematics import Motion
from handprior_runtime.core.retarget import (
    RetargetError,
    RigMap,
    add_template_hands,
    build_retargeter,
    bvh_to_motion,
    detect_rig,
    forearm_twist_to_wrist,
    load_motion,
    motion_to_bvh,
    resample,
    to_source,
    to_template,
)
from handprior_runtime.core.skeleton import HAND_JOINTS, TEMPLATE

from ..rigs import mixamo_rig, smooth_template_motion


def _rig_clip(rig, frames):
    src = bvh_to_motion(rig)
    return Motion(src.skeleton, np.broadcast_to(np.eye(3), (frames, len(src.skeleton), 3, 3)).copy(),
                  np.broadcast_to(src.skeleton.offsets, (frames, len(src.skeleton), 3)).copy(), 24.0)


@pytest.mark.parametrize("fingers", [True, False])
def test_template_rig_template_round_trip_on_mixamo_rig(fingers):
    rig = mixamo_rig(fingers=fingers)
    template = smooth_template_motion(60, seed=3)
    assert detect_rig(rig.names).name == "mixamo"
    rest = _rig_clip(rig, 60)
    rt = build_retargeter(rest, detect_rig(rig.names))
    if not fingers:
        rig, rt = add_template_hands(rig, rt)
        rest = _rig_clip(rig, 60)
    on_rig = to_source(template, rest, rt, TEMPLATE.names)
    # Through a real BVH file in between.
    text = format_bvh(motion_to_bvh(on_rig, rig), precision=9)
    back_src = bvh_to_motion(parse_bvh(text, "mixamo.bvh"))
    rt_back = build_retargeter(back_src, detect_rig(back_src.skeleton.names))
    back = to_template(back_src, rt_back)
    rotating = [j for j, n in enumerate(TEMPLATE.names) if not n.endswith("_tip")]
    # The template keeps a forearm's twist in its wrist (retarget docstring).
    expected = forearm_twist_to_wrist(template.rotations)
    np.testing.assert_allclose(back.rotations[:, rotating], expected[:, rotating], atol=1e-4)
    np.testing.assert_allclose(back.positions[:, 0], template.positions[:, 0], atol=1e-3)


def test_real_clip_gets_hands_on_its_own_skeleton(real_bvh):
    motion, rt, data = load_motion(real_bvh)
    rng = np.random.default_rng(0)
    hands = TEMPLATE.indices(HAND_JOINTS)
    motion.rotations[:, hands] = rot.axis_angle_to_matrix(rng.normal(scale=0.3, size=(motion.num_frames, 32, 3)))
    rig, rt2 = add_template_hands(data, rt)
    assert len(rig.joints) == len(data.joints) + 30
    out = motion_to_bvh(to_source(motion, bvh_to_motion(rig), rt2, HAND_JOINTS), rig)
    # Every body channel is unchanged (the wrists' rotations are hand output).
    slices = out.channel_slices()
    for j, joint in enumerate(data.joints):
        cols = slices[out.names.index(joint.name)]
        if joint.name in ("Hand_L", "Hand_R"):
            cols = slice(cols.start, cols.start + 3)  # positions only
        np.testing.assert_allclose(out.motion[:, cols], rig.motion[:, cols], atol=1e-9)
    again, _, _ = load_motion_from(out)
    np.testing.assert_allclose(again.rotations[:, hands], motion.rotations[:, hands], atol=1e-4)


def load_motion_from(data):
    src = bvh_to_motion(data)
    rt = build_retargeter(src, detect_rig(data.names))
    return to_template(src, rt), rt, data


def test_real_clip_faces_forward_and_stands_up(real_bvh):
    motion, rt, _ = load_motion(real_bvh)
    assert rt.rig.name == "bandai"
    _, pos = motion.fk()
    head, foot = TEMPLATE.index("head"), TEMPLATE.index("left_foot")
    assert pos[0, head, 1] - pos[0, foot, 1] > 140  # Y up, cm
    lw, rw = pos[0, TEMPLATE.index("left_wrist")], pos[0, TEMPLATE.index("right_wrist")]
    pelvis_x = motion.rotations[0, 0][:, 0]  # pelvis' left axis must point from right to left hip
    assert np.dot(lw - rw, pelvis_x) > 0


def test_unknown_rig_names_the_missing_joints():
    rig = mixamo_rig()
    for j in rig.joints:
        j.name = j.name.replace("mixamorig:", "xx_").replace("Arm", "Limb")
    with pytest.raises(RetargetError, match="left_shoulder"):
        detect_rig(rig.names)


def test_user_json_map(tmp_path):
    path = tmp_path / "map.json"
    path.write_text(json.dumps({"pelvis": "Hips", "nonsense": "x"}))
    with pytest.raises(RetargetError, match="'nonsense' is not a template joint"):
        RigMap.from_json(path)
    path.write_text(json.dumps({"joints": {"pelvis": ["Root", "Hips"], "left_wrist": "Hand_L"}}))
    m = RigMap.from_json(path)
    assert m.joints["pelvis"] == ("Root", "Hips")


def test_resample_slerps_to_30_fps():
    m = smooth_template_motion(49, seed=1)
    m.fps = 24.0
    out = resample(m, 30.0)
    assert out.num_frames == 61 and out.fps == 30.0
    # Frame 5 at 30 FPS is t = 1/6 s = frame 4 at 24 FPS exactly.
    np.testing.assert_allclose(out.rotations[5], m.rotations[4], atol=1e-9)
    np.testing.assert_allclose(out.positions[5], m.positions[4], atol=1e-9)
    assert np.allclose(np.linalg.det(out.rotations), 1.0)


def test_joints_with_one_rotation_channel_read_and_write():
    from handprior_runtime.core.bvh import parse_bvh

    text = """HIERARCHY
ROOT Root
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Knee
  {
    OFFSET 0 -40 0
    CHANNELS 1 Xrotation
    End Site
    {
      OFFSET 0 -40 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.0333333
0 90 0 10 20 30 45
0 90 0 0 0 0 -30
"""
    data = parse_bvh(text, "hinge.bvh")
    m = bvh_to_motion(data)
    np.testing.assert_allclose(m.rotations[:, 1], rot.euler_to_matrix(np.radians([[45.0, 0, 0], [-30.0, 0, 0]]), "XYZ"), atol=1e-12)
    back = motion_to_bvh(m, data)
    np.testing.assert_allclose(back.motion, data.motion, atol=1e-9)
