"""Retargeting: template -> rig -> template round trips on rigs unlike the template."""

from __future__ import annotations

import json
from dataclasses import replace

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
    load_motion,
    measure_hinge,
    motion_to_bvh,
    resample,
    to_source,
    to_template,
)
from handprior_runtime.core.skeleton import HAND_JOINTS, TEMPLATE

from ..rigs import RIG_VARIANTS, mixamo_rig, smooth_template_motion, write_on_variant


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
    np.testing.assert_allclose(back.rotations[:, rotating], template.rotations[:, rotating], atol=1e-4)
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


# --- one motion, many rigs ---------------------------------------------------------


@pytest.fixture(scope="module")
def walk(shared_data):
    """Four seconds of a real Bandai-Namco walk on the template, with its
    captured wrists and generated fingers: the motion every rig variant carries."""
    from handprior_runtime.data.synthetic_hands import synthesize_hands

    motion, _, _ = load_motion(shared_data / "dataset-2" / "data" / "dataset-2_walk_normal_001.bvh")
    motion, _ = synthesize_hands(motion.slice(0, 120), seed=0)
    return motion


def _read_back(text: str, v) -> tuple[Motion, object]:
    data = parse_bvh(text, v.name)
    src = bvh_to_motion(data)
    rig_map = RigMap.from_mapping(v.rig_map()) if v.rig_map() else None
    rt = build_retargeter(src, rig_map or detect_rig(data.names))
    return resample(to_template(src, rt), 30.0), rt


def _geodesic_deg(A, B):
    return np.degrees(np.arccos(np.clip((np.einsum("...ij,...ij->...", A, B) - 1.0) / 2.0, -1.0, 1.0)))


@pytest.mark.parametrize("v", RIG_VARIANTS, ids=lambda v: v.name)
def test_the_same_motion_reads_the_same_on_every_rig(walk, v):
    text = format_bvh(write_on_variant(walk, v), precision=9)
    back, rt = _read_back(text, v)
    expected = resample(resample(walk, v.fps), 30.0)  # what the rig's frame rate leaves of the motion
    T = min(back.num_frames, expected.num_frames)
    assert T >= expected.num_frames - 1
    g, p = back.fk()
    g0, p0 = expected.fk()
    rotating = [j for j, n in enumerate(TEMPLATE.names) if not n.endswith("_tip") and (v.fingers or j < 22 or n.endswith("_wrist"))]
    assert _geodesic_deg(g[:T, rotating], g0[:T, rotating]).max() < 1e-3
    np.testing.assert_allclose(p[:T, :22], p0[:T, :22], atol=1e-3)  # cm, whatever the rig's units
    if v.rest in ("bandai", "other"):
        # Bones along X: the rest pose alone would roll the arms, legs and spine.
        assert {"left_collar", "right_collar", "spine1"} <= set(rt.rolls)


@pytest.mark.parametrize("v", RIG_VARIANTS, ids=lambda v: v.name)
def test_captured_hands_come_back_unchanged_through_every_rig(walk, v):
    """Read a clip through its rig and write its own wrists and fingers back:
    the channels are the ones it came with. Its wrists are Bandai-Namco's
    captured ones, so the identity must hold for rotations that mean something."""
    clip = write_on_variant(walk, v)
    src = bvh_to_motion(clip)
    rig_map = RigMap.from_mapping(v.rig_map()) if v.rig_map() else None
    rt = build_retargeter(src, rig_map or detect_rig(clip.names))
    on_template = to_template(src, rt)
    wrists = TEMPLATE.indices(["left_wrist", "right_wrist"])
    assert _geodesic_deg(on_template.rotations[:, wrists], np.eye(3)).mean() > 5.0  # no straight wrists here
    out = motion_to_bvh(to_source(on_template, src, rt, HAND_JOINTS), clip)
    hand = [i for i, n in enumerate(clip.names) if rt.mapping.get("left_wrist") == i or rt.mapping.get("right_wrist") == i
            or any(rt.mapping.get(t) == i for t in HAND_JOINTS)]
    assert len(hand) == (32 if v.fingers else 2)
    R_in, R_out = bvh_to_motion(clip).rotations[:, hand], bvh_to_motion(out).rotations[:, hand]
    assert _geodesic_deg(R_out, R_in).max() < 1e-4  # degrees: arccos resolution


def test_rig_maps_state_hinges_and_facing():
    m = RigMap.from_mapping({"joints": {"pelvis": "Hips"}, "hinges": {"left_elbow": [0, -2, 0]},
                             "facing": {"spine1": [0, 1, 0]}})
    assert m.hinges == {"left_elbow": (0.0, -1.0, 0.0)} and m.facing == {"spine1": (0.0, 1.0, 0.0)}
    with pytest.raises(RetargetError, match="hinges 'left_wrist' must be one of left_elbow"):
        RigMap.from_mapping({"joints": {"pelvis": "Hips"}, "hinges": {"left_wrist": [0, 1, 0]}})
    with pytest.raises(RetargetError, match="non-zero"):
        RigMap.from_mapping({"joints": {"pelvis": "Hips"}, "facing": {"neck": [0, 0, 0]}})


def test_a_limb_held_straight_tells_nothing_about_its_hinge():
    T = 40
    m = smooth_template_motion(T, seed=2, amplitude=0.0)
    mapping = {t: TEMPLATE.index(t) for t in TEMPLATE.names}
    g, p = m.fk()
    assert measure_hinge(g, p, mapping, "left_elbow") is None  # straight arm
    bend = rot.axis_angle_to_matrix(np.array([0.0, -1.0, 0.0]) * np.linspace(0.2, 1.2, T)[:, None])
    m.rotations[:, TEMPLATE.index("left_elbow")] = bend
    g, p = m.fk()
    np.testing.assert_allclose(measure_hinge(g, p, mapping, "left_elbow"), [0.0, -1.0, 0.0], atol=1e-9)


@pytest.fixture(scope="module")
def bundled_engine():
    import torch

    from handprior_runtime.engine.core import EngineConfig, load_engine

    torch.set_num_threads(1)
    return load_engine(None, EngineConfig(backend="torch", device="cpu"))


def test_the_same_motion_gets_the_same_hands_on_every_rig(walk, bundled_engine):
    """`handprior complete` with the bundled model and one seed, on the same
    motion written onto every rig variant: read back onto the template, the
    hands are the same (wrists in the facing frame, fingers local)."""
    from handprior_runtime.core.features import hand_state
    from handprior_runtime.engine.complete import complete_bvh_text
    from handprior_runtime.engine.session import SessionOptions

    opts = SessionOptions(steps=2, commit=45, seed=3)
    clip = walk.slice(0, 45)  # one window

    def hands(v) -> np.ndarray:
        out = complete_bvh_text(bundled_engine, format_bvh(write_on_variant(clip, v), precision=9), None, opts,
                                progress=False, joint_map=v.rig_map())
        back, _ = _read_back(out, v)
        return rot.r6d_to_matrix(hand_state(back).astype(np.float64))

    reference = {30.0: hands(RIG_VARIANTS[0])}
    for v in RIG_VARIANTS[1:]:
        if v.fps not in reference:  # the same rig at that frame rate: what resampling alone changes
            reference[v.fps] = hands(replace(RIG_VARIANTS[0], fps=v.fps))
        got = hands(v)
        for fps in {v.fps, 30.0}:
            ref = reference[fps]
            T = min(len(ref), len(got))
            err = _geodesic_deg(got[:T], ref[:T])
            fingers = np.delete(err, [0, 16], axis=1)
            if fps == v.fps or v.fps == 60.0:  # 60 FPS holds every 30 FPS frame exactly
                assert err.max() < 0.05, (v.name, fps, err.max())
            else:  # 24 FPS keeps the motion but not its 30 FPS frames
                assert fingers.mean() < 1.0 and err[:, [0, 16]].mean() < 6.0, (v.name, fingers.mean(), err[:, [0, 16]].mean())


def test_a_bandai_rig_in_a_z_up_world_reads_as_the_same_motion(real_bvh):
    """What Blender's BVH exporter writes for an imported Bandai clip (what the add-on
    sends): the same joint names in Blender's Z-up world, every offset, position and
    joint frame turned by (x, y, z) -> (x, -z, y). The bandai preset's stated hinge and
    facing axes hold in the original joint frames only; the clip's motion shows its own,
    and it must read as the same template motion (before: elbows 93-107 deg, hips 90 deg off)."""
    from handprior_runtime.core.bvh import read_bvh

    data = read_bvh(real_bvh)
    src = bvh_to_motion(data)
    C = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    turned = replace(data, joints=[replace(j, offset=C @ j.offset, end_site=None if j.end_site is None else C @ j.end_site)
                                   for j in data.joints])
    moved = Motion(bvh_to_motion(turned).skeleton, C @ src.rotations @ C.T, src.positions @ C.T, src.fps)
    z_up = bvh_to_motion(parse_bvh(format_bvh(motion_to_bvh(moved, turned))))
    a, b = to_template(src, build_retargeter(src)), to_template(z_up, build_retargeter(z_up))
    assert build_retargeter(z_up).rig.name == "bandai"
    assert _geodesic_deg(a.rotations[:, 1:], b.rotations[:, 1:]).max() < 0.01  # degrees; every joint but the root
    _, pa = a.fk()
    _, pb = b.fk()
    np.testing.assert_allclose(pa - pa[:, :1], pb - pb[:, :1], atol=1e-2)  # cm


def test_a_hand_twist_the_solver_holds_is_the_wrists_rest(real_bvh):
    """The Bandai-Namco solver holds every hand's roll about its bone at 5.4 deg
    (the X channel, 0.05 deg of spread in a clip): a rig constant, which the
    bandai preset states. On the template the wrists then twist about their
    forearms by about 0 (they read 5-6 deg before, and the model carried that
    onto every rig whose hand takes the twist), and the clip's own hands are
    written back channel for channel."""
    from handprior_runtime.core.bvh import read_bvh
    from handprior_runtime.eval.metrics import forearm_twist

    data = read_bvh(real_bvh)
    src = bvh_to_motion(data)
    x = data.rotations_deg()[:, [data.names.index("Hand_L"), data.names.index("Hand_R")], 1]
    assert np.abs(x - 5.4).max() < 0.5  # what the preset says of this rig
    rt = build_retargeter(src)
    template = to_template(src, rt)
    for side in ("left", "right"):
        twist = forearm_twist(template.rotations[:, TEMPLATE.index(f"{side}_wrist")])
        assert abs(twist.mean()) < 1.5, side
    plain = replace(rt.rig, held_twist={})
    unheld = to_template(src, build_retargeter(src, plain))
    assert forearm_twist(unheld.rotations[:, TEMPLATE.index("left_wrist")]).mean() > 4.0  # the constant, as motion
    back = motion_to_bvh(to_source(template, src, rt, HAND_JOINTS), data)
    hands = [data.names.index("Hand_L"), data.names.index("Hand_R")]
    assert _geodesic_deg(bvh_to_motion(back).rotations[:, hands], src.rotations[:, hands]).max() < 1e-4


def test_rig_maps_state_a_held_twist():
    m = RigMap.from_mapping({"joints": {"pelvis": "Hips"}, "held_twist": {"left_wrist": 5, "right_wrist": -3.5}})
    assert m.held_twist == {"left_wrist": 5.0, "right_wrist": -3.5}
    for bad in ({"left_elbow": 5}, {"left_wrist": "5"}, {"left_wrist": 120}, [5]):
        with pytest.raises(RetargetError, match="'held_twist' must be an object of left_wrist or right_wrist"):
            RigMap.from_mapping({"joints": {"pelvis": "Hips"}, "held_twist": bad})
