"""Example rigs built in code: skeletons unlike the template, for tests and
the in-the-wild evaluation (Mixamo joint names, metres, Z up, an A-pose zero
pose, an extra joint the template lacks)."""

from __future__ import annotations

import numpy as np

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.bvh import BvhData, BvhJoint
from handprior_runtime.core.kinematics import Motion
from handprior_runtime.core.skeleton import FINGERS, TEMPLATE

_MIXAMO_BODY = {
    "pelvis": "Hips", "spine1": "Spine", "spine2": "Spine1", "spine3": "Spine2", "neck": "Neck", "head": "Head",
    "left_collar": "LeftShoulder", "left_shoulder": "LeftArm", "left_elbow": "LeftForeArm", "left_wrist": "LeftHand",
    "right_collar": "RightShoulder", "right_shoulder": "RightArm", "right_elbow": "RightForeArm", "right_wrist": "RightHand",
    "left_hip": "LeftUpLeg", "left_knee": "LeftLeg", "left_ankle": "LeftFoot", "left_foot": "LeftToeBase",
    "right_hip": "RightUpLeg", "right_knee": "RightLeg", "right_ankle": "RightFoot", "right_foot": "RightToeBase",
}
_F = {"thumb": "Thumb", "index": "Index", "middle": "Middle", "ring": "Ring", "pinky": "Pinky"}


def mixamo_name(t: str) -> str:
    if t in _MIXAMO_BODY:
        return "mixamorig:" + _MIXAMO_BODY[t]
    side, rest = t.split("_", 1)
    finger = rest.rstrip("123").replace("_tip", "")
    seg = "4" if rest.endswith("_tip") else rest[-1]
    return f"mixamorig:{side.title()}Hand{_F[finger]}{seg}"


def mixamo_rig(fingers: bool = True, units: float = 0.01, z_up: bool = True, a_pose_deg: float = 40.0,
               fps: float = 24.0) -> BvhData:
    """A Mixamo-named rig (0 frames) in metres, Z-up, whose zero pose is an
    A-pose (arms lowered), with an extra HeadTop_End joint the template lacks."""
    world = rot.euler_to_matrix(np.radians([90.0, 0.0, 0.0]), "XYZ") if z_up else np.eye(3)
    _, rest = Motion.rest(TEMPLATE, 1).fk()
    rest = rest[0].copy()
    for side, sign in (("left", 1.0), ("right", -1.0)):
        # Lower each arm about the shoulder: an A-pose rest.
        R = rot.euler_to_matrix(np.radians([0.0, 0.0, -sign * a_pose_deg]), "XYZ")
        pivot = rest[TEMPLATE.index(f"{side}_shoulder")]
        for j, n in enumerate(TEMPLATE.names):
            if n.startswith(side) and j not in TEMPLATE.indices([f"{side}_collar", f"{side}_shoulder"]) and not any(
                k in n for k in ("hip", "knee", "ankle", "foot")
            ):
                rest[j] = pivot + R @ (rest[j] - pivot)
    keep = [j for j, n in enumerate(TEMPLATE.names) if fingers or not any(f in n for f in FINGERS)]
    keep = set(j for j in keep if not n_is_tip(TEMPLATE.names[j]))

    def dfs(j):  # BVH needs depth-first order; the template lists hands last
        yield j
        for c in TEMPLATE.children(j):
            if c in keep:
                yield from dfs(c)

    keep = list(dfs(0))
    joints = []
    for j in keep:
        p = TEMPLATE.parents[j]
        offset = world @ (rest[j] - (rest[p] if p >= 0 else 0)) * units
        name = TEMPLATE.names[j]
        tip = None
        if fingers and name.endswith("3") and any(f in name for f in FINGERS):
            tip_j = TEMPLATE.index(name[:-1] + "_tip")
            tip = world @ (rest[tip_j] - rest[j]) * units
        chans = ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation") if p < 0 else (
            "Zrotation", "Xrotation", "Yrotation")
        joints.append(BvhJoint(mixamo_name(name), keep.index(p) if p >= 0 else -1, offset, chans, tip))
    head = [i for i, jt in enumerate(joints) if jt.name == "mixamorig:Head"][0]
    joints.insert(head + 1, BvhJoint("mixamorig:HeadTop_End", head, world @ np.array([0, 18.0, 0]) * units, (), np.zeros(3)))
    for jt in joints[head + 2 :]:
        if jt.parent > head:
            jt.parent += 1
    n_ch = sum(len(j.channels) for j in joints)
    return BvhData(joints, 1 / fps, np.zeros((0, n_ch)))


def n_is_tip(name: str) -> bool:
    return name.endswith("_tip")
