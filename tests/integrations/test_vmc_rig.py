"""The VRM/Unity rig of the VMC bridge: coordinate conventions, the rig built from
what a sender sends, and the OSC encoding (python-osc's bytes)."""

from __future__ import annotations

import numpy as np
import pytest
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_message import OscMessage
from pythonosc.osc_message_builder import OscMessageBuilder
from scipy.spatial.transform import Rotation

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.kinematics import Motion
from handprior_runtime.core.retarget import to_template
from handprior_runtime.core.skeleton import TEMPLATE
from handprior_runtime.engine.session import RigSpec, build_rig
from handprior_runtime.integrations.vmc_bridge import (
    IMMEDIATELY_TAG,
    bone_dgram,
    bundle_dgram,
    estimate_fps,
    parse_packet,
    transform_value,
)
from handprior_runtime.integrations.vmc_rig import (
    DEFAULT_OFFSETS,
    FINGER_BONES,
    TEMPLATE_JOINT,
    build_vmc_rig,
    rig_pose,
    rig_to_unity_quat,
    template_to_vmc,
    unity_to_rig_quat,
)
from tests.rigs import smooth_template_motion


def test_unity_left_arm_raised_is_a_negative_z_turn():
    # In Unity the avatar faces +Z and its left arm points to -X in the T-pose; raising
    # it overhead turns (-1, 0, 0) to (0, 1, 0): -90 degrees about Z (scipy, x y z w).
    unity = Rotation.from_euler("z", -90, degrees=True)
    assert np.allclose(unity.apply([-1.0, 0, 0]), [0, 1, 0])
    # The template (left = +X) raises the same arm with +90 degrees about Z.
    template_q = rot.matrix_to_quat(rot.euler_to_matrix(np.radians([0.0, 0.0, 90.0]), "XYZ"))
    q = rig_to_unity_quat(template_q)
    assert np.allclose(Rotation.from_quat(q).as_matrix(), unity.as_matrix(), atol=1e-9)
    assert DEFAULT_OFFSETS["LeftUpperArm"][0] < 0 < DEFAULT_OFFSETS["RightUpperArm"][0]


def test_the_handedness_change_is_the_mirror_conjugation():
    rng = np.random.default_rng(0)
    q_unity = Rotation.random(50, random_state=1).as_quat()  # x y z w
    M = np.diag([-1.0, 1.0, 1.0])
    expected = M @ Rotation.from_quat(q_unity).as_matrix() @ M
    assert np.allclose(rot.quat_to_matrix(unity_to_rig_quat(q_unity)), expected, atol=1e-9)
    back = rig_to_unity_quat(unity_to_rig_quat(q_unity))
    assert np.allclose(back, q_unity)
    assert rng is not None


def test_rig_from_a_sender_without_upper_chest_or_fingers():
    sent = {b: DEFAULT_OFFSETS[b] * 1.1 for b in ("Hips", "Spine", "Chest", "Neck", "Head", "LeftShoulder",
                                                   "LeftUpperArm", "LeftLowerArm", "LeftHand", "RightShoulder",
                                                   "RightUpperArm", "RightLowerArm", "RightHand", "LeftUpperLeg",
                                                   "LeftLowerLeg", "LeftFoot", "RightUpperLeg", "RightLowerLeg",
                                                   "RightFoot")}
    rig = build_vmc_rig(sent)
    assert "UpperChest" not in rig.bones and set(FINGER_BONES) <= set(rig.bones)
    assert rig.bones[rig.parents[rig.index("Neck")]] == "Chest"
    assert rig.bones[rig.parents[rig.index("LeftShoulder")]] == "Chest"
    assert rig.joint_map["spine3"] == "Chest" and "spine2" not in rig.joint_map
    # Fingers the sender never sent: defaults scaled to its forearm (1.1x here).
    assert np.allclose(rig.offsets[rig.index("LeftIndexProximal")], DEFAULT_OFFSETS["LeftIndexProximal"] * 1.1)
    assert all(p < i for i, p in enumerate(rig.parents))
    assert rig.matches(sent) and not rig.matches({**sent, "LeftHand": sent["LeftHand"] * 1.5})
    with pytest.raises(ValueError, match="HumanBodyBones"):
        build_vmc_rig({"Hips": np.zeros(3), "Tail": np.zeros(3)})


def test_a_vmc_stream_retargets_back_to_the_template_it_came_from():
    m = smooth_template_motion(20, seed=3, amplitude=0.4)
    clip = template_to_vmc(m)
    rig = build_vmc_rig({b: clip.positions[0, i] for i, b in enumerate(clip.bones)})
    built = build_rig(RigSpec(joints=rig.joints(), joint_map=rig.joint_map))
    rt = built.retargeter
    assert rt.has_fingers
    R, P = [], []
    for k in range(m.num_frames):
        bones = {b: (*clip.positions[k, i], *clip.rotations[k, i]) for i, b in enumerate(clip.bones)}
        hips, q = rig_pose(rig, bones, root=None)
        R.append(rot.quat_to_matrix(q))
        pos = np.broadcast_to(built.data.offsets, (len(rig.bones), 3)).copy()
        pos[0] = hips
        P.append(pos)
    src = Motion(rt.source, np.array(R), np.array(P), m.fps)
    back = to_template(src, rt)
    # Every bone's orientation comes back, the forearms' twist and the hands' included.
    joints = [TEMPLATE.index(TEMPLATE_JOINT[b]) for b in clip.bones if b != "Hips"]
    g0, p0 = m.fk()
    g1, p1 = back.fk()
    assert np.abs(g1[:, joints] - g0[:, joints]).max() < 1e-6
    for side in ("left", "right"):
        e, w = TEMPLATE.index(f"{side}_elbow"), TEMPLATE.index(f"{side}_wrist")
        assert np.abs((p1[:, w] - p1[:, e]) - (p0[:, w] - p0[:, e])).max() < 1e-4
    # The retargeter squares the pelvis to the exact vertical (the template's spine
    # leans 0.1 rad): the same fixed rest alignment any rig gets, undone on the way back.
    assert np.abs(g1[:, 0] - g0[:, 0] @ rt.align[0].T).max() < 1e-6
    assert np.abs(p1[:, 0] - p0[:, 0]).max() < 1e-4  # cm, through metres and back


def test_root_transform_places_the_hips():
    rig = build_vmc_rig({b: DEFAULT_OFFSETS[b] for b in ("Hips", "LeftHand")})
    turn = Rotation.from_euler("y", 90, degrees=True).as_quat()
    bones = {"Hips": (0.0, 0.9, 0.0, 0.0, 0.0, 0.0, 1.0)}
    hips, q = rig_pose(rig, bones, root=(1.0, 0.0, 2.0, *turn))
    assert np.allclose(hips, [-1.0, 0.9, 2.0])  # mirrored X
    assert np.allclose(np.abs(q[0]), np.abs(unity_to_rig_quat(turn)))


def test_bone_messages_are_python_osc_bytes():
    b = OscMessageBuilder("/VMC/Ext/Bone/Pos")
    b.add_arg("LeftThumbProximal", "s")
    for v in (0.1, -0.2, 0.3, 0.0, 0.1, 0.0, 0.99):
        b.add_arg(v, "f")
    assert bone_dgram("LeftThumbProximal", (0.1, -0.2, 0.3), (0.0, 0.1, 0.0, 0.99)) == b.build().dgram
    other = OscMessage(bone_dgram("Hips", (0, 1, 0), (0, 0, 0, 1)))
    bundle = OscBundle(bundle_dgram(IMMEDIATELY_TAG, [b.build().dgram, other.dgram]))
    assert [m.params[0] for m in bundle] == ["LeftThumbProximal", "Hips"]


def test_transform_arguments_are_checked_as_the_spec_asks():
    good = OscMessage(bone_dgram("Hips", (0, 1, 0), (0, 0, 0, 1)))
    assert transform_value(good) == ("Hips", (0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0))
    few = OscMessageBuilder("/VMC/Ext/Bone/Pos")
    few.add_arg("Hips")
    few.add_arg(1.0, "f")
    assert transform_value(few.build()) is None
    ints = OscMessageBuilder("/VMC/Ext/Bone/Pos")
    ints.add_arg("Hips")
    for v in (0, 1, 0, 0, 0, 0, 1):
        ints.add_arg(v, "i")
    assert transform_value(ints.build()) is None
    nan = OscMessage(bone_dgram("Hips", (0, float("nan"), 0), (0, 0, 0, 1)))
    assert transform_value(nan) is None
    with pytest.raises(ValueError):
        parse_packet(b"#bundle\x00\x00\x00")
    with pytest.raises(ValueError):
        parse_packet(b"\xff\xfe not osc")


@pytest.mark.parametrize("rate", [24.0, 30.0, 60.0, 90.0])
def test_frame_rate_from_arrival_times(rate):
    rng = np.random.default_rng(0)
    times = np.cumsum(np.full(8, 1 / rate) + rng.normal(0, 0.002 / rate * 30, 8))
    assert estimate_fps(list(times)) == rate
    assert estimate_fps([0.0]) == 30.0
