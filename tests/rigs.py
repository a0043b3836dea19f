"""Test rigs built in code: other studios' skeletons the project must accept."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.bvh import BvhData, BvhJoint
from handprior_runtime.core.example_rigs import mixamo_name, mixamo_rig  # noqa: F401  (re-exported for tests)
from handprior_runtime.core.kinematics import Motion
from handprior_runtime.core.retarget import PRESETS
from handprior_runtime.core.skeleton import TEMPLATE


def smooth_template_motion(frames: int, seed: int = 0, amplitude: float = 0.5) -> Motion:
    """A template clip with smooth random rotations on every joint (hands and
    the forearms' twist too)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 2 * np.pi, frames)[:, None, None]
    phase = rng.uniform(0, 2 * np.pi, (1, len(TEMPLATE), 3))
    freq = rng.uniform(0.5, 2.0, (1, len(TEMPLATE), 3))
    aa = amplitude * np.sin(freq * t + phase)
    m = Motion.rest(TEMPLATE, frames)
    m.rotations[:] = rot.axis_angle_to_matrix(aa)
    m.positions[:, 0] = np.stack([30 * np.sin(t[:, 0, 0]), 95 + 3 * np.cos(2 * t[:, 0, 0]), 100 * t[:, 0, 0]], -1)
    return m


# --- one motion on many rigs -----------------------------------------------------
#
# A rig variant is the template skeleton re-expressed the way another studio
# would: its own joint names, its own joint frames (the rig's *truth*: each
# joint's global orientation when the character stands in the template's
# T-pose), a rest pose built from those frames, its own world axes, units and
# frame rate, and joints the template lacks. The truth is chosen here, apart
# from the retargeter, so reading a clip back through the retargeter has to
# rediscover it.

_X, _Y, _Z = np.eye(3)
_T_POS = Motion.rest(TEMPLATE, 1).fk()[1][0]  # template T-pose joint positions, cm


def _side(name: str) -> float:
    return -1.0 if name.startswith("right") else 1.0


def _bone(t: str) -> np.ndarray:
    """The T-pose direction a template joint's frame X points along (toward
    its child; end joints continue their parent's bone)."""
    j = TEMPLATE.index(t)
    special = {"pelvis": "spine1", "spine3": "neck", "left_wrist": "left_middle1", "right_wrist": "right_middle1"}
    kids = [TEMPLATE.names[c] for c in TEMPLATE.children(j)]
    child = special.get(t, kids[0] if kids else None)
    d = _T_POS[TEMPLATE.index(child)] - _T_POS[j] if child else _T_POS[j] - _T_POS[TEMPLATE.parents[j]]
    return d / np.linalg.norm(d)


def _part(t: str) -> str:
    if any(f in t for f in ("thumb", "index", "middle", "ring", "pinky", "wrist")):
        return "hand"
    if any(k in t for k in ("collar", "shoulder", "elbow")):
        return "arm"
    if any(k in t for k in ("hip", "knee", "ankle", "foot")):
        return "leg"
    return "spine" if t != "pelvis" else "pelvis"


# Bones-along-X conventions, as (axis of the frame after X, reference direction
# per body part; the right side's sign) -- Bandai-Namco's, measured on its data:
# elbows bend about -Y, knees about +Y, spine faces +Y, hips +Z; right-side X
# points from child to parent.
BANDAI_FRAMES = {"secondary": 1, "flip_right_x": True,
                 "refs": {"pelvis": -_X, "spine": _Z, "arm": _Y, "hand": _Y, "leg": _X},
                 "right_refs": {"arm": -_Y, "hand": -_Y, "leg": _X}}
# Another studio's: Z is the secondary axis and every reference differs.
OTHER_FRAMES = {"secondary": 2, "flip_right_x": False,
                "refs": {"pelvis": _Z, "spine": -_X, "arm": _Z, "hand": _Z, "leg": -_Z},
                "right_refs": {"arm": -_Z, "hand": -_Z, "leg": -_Z}}


def _frame(t: str, conv: dict, bone: np.ndarray | None = None) -> np.ndarray:
    right = t.startswith("right")
    x = (_bone(t) if bone is None else bone) * (-1.0 if right and conv["flip_right_x"] else 1.0)
    part = _part(t)
    ref = (conv["right_refs"] if right else conv["refs"]).get(part, conv["refs"].get(part))
    if abs(ref @ x) > 0.9:  # e.g. the pelvis' up bone against an up reference
        ref = np.cross(ref, _Y)
    return rot.frame_from_two_vectors(x, ref, primary_axis=0, secondary_axis=conv["secondary"])


def _a_pose_lift(t: str, degrees: float) -> np.ndarray:
    """T-pose orientation of a joint of an A-pose rig whose zero-pose frames are
    the world's: lowered arm joints are lifted back about the forward axis."""
    arm = t.split("_", 1)[-1] in ("elbow", "wrist") or _part(t) == "hand" or t.endswith("_shoulder")
    if not arm:
        return np.eye(3)
    return rot.axis_angle_to_matrix(_Z * np.radians(_side(t) * degrees))


@dataclass(frozen=True)
class RigVariant:
    """How a studio's rig differs from the template (see the section comment)."""

    name: str
    naming: str = "template"  # "template" | "mixamo" | "bandai" | "custom"
    rest: str = "T"  # "T" | "A" (arms lowered 40 degrees) | "bandai" | "other" (bones along +X)
    z_up: bool = False
    units: float = 1.0  # rig units per cm
    fps: float = 30.0
    fingers: bool = True
    twist_bones: bool = False  # a twist bone above each hand, carrying half the forearm's twist
    extra_leaf: bool = False  # a HeadTop_End joint the template lacks
    order: str = "ZXY"  # Euler order of every rotation channel

    def joint_name(self, t: str) -> str:
        if self.naming == "template":
            return t
        if self.naming == "mixamo":
            return mixamo_name(t)
        if self.naming == "bandai":
            return _BANDAI_NAMES.get(t, t)
        return "chr_" + "".join(w.title() for w in t.split("_"))

    def rig_map(self) -> dict | None:
        """The user's JSON joint map for a custom-named rig (None: a preset fits)."""
        if self.naming != "custom":
            return None
        kept = [t for t in TEMPLATE.names if not t.endswith("_tip") and (self.fingers or _part(t) != "hand" or t.endswith("_wrist"))]
        return {"joints": {t: self.joint_name(t) for t in kept}}

    @property
    def world(self) -> np.ndarray:
        """W: the rig's world -> the template's (Y up)."""
        return rot.rotation_between(_Z, _Y) if self.z_up else np.eye(3)

    def truth(self, t: str) -> np.ndarray:
        """The rig joint's global orientation in the template's T-pose (template world)."""
        if self.rest == "T":
            return self.world
        if self.rest == "A":
            return _a_pose_lift(t, 40.0) @ self.world
        if t.endswith("_wrist") and not self.fingers:
            forearm = self.truth(t.replace("wrist", "elbow"))  # a hand bone continues its forearm
            if self.naming != "bandai":
                return forearm
            # ... turned about it by the preset's held twist, as the Bandai solver's hands are.
            held = np.radians(PRESETS["bandai"].held_twist[t]) * np.sign(_bone(t)[0])
            return rot.axis_angle_to_matrix(_bone(t) * held) @ forearm
        if (_part(t) == "hand" and not t.endswith("_wrist")) or t.endswith(("_ankle", "_foot")):
            # Fingers and feet: the parent's frame swung onto the joint's bone; a
            # finger's last segment keeps its parent's (a rig whose fingertips are
            # End Sites says no more).
            parent = self.truth(TEMPLATE.names[TEMPLATE.parents[TEMPLATE.index(t)]])
            if t.endswith("3"):
                return parent
            return rot.rotation_between(parent[:, 0], _bone(t) * np.sign(parent[:, 0] @ _bone(t))) @ parent
        bone = None
        if self.naming == "bandai" and t == "spine1":  # no spine2: its bone runs to the chest
            bone = _T_POS[TEMPLATE.index("spine3")] - _T_POS[TEMPLATE.index("spine1")]
            bone = bone / np.linalg.norm(bone)
        return _frame(t, BANDAI_FRAMES if self.rest == "bandai" else OTHER_FRAMES, bone)


_BANDAI_NAMES = {
    "pelvis": "Hips", "spine1": "Spine", "spine3": "Chest", "neck": "Neck", "head": "Head",
    **{f"{s}_{k}": f"{v}_{s[0].upper()}" for s in ("left", "right") for k, v in (
        ("collar", "Shoulder"), ("shoulder", "UpperArm"), ("elbow", "LowerArm"), ("wrist", "Hand"),
        ("hip", "UpperLeg"), ("knee", "LowerLeg"), ("ankle", "Foot"), ("foot", "Toes"))},
}


def _variant_joints(v: RigVariant) -> list[tuple[str, str | None, str]]:
    """(rig joint, parent rig joint, kind) depth-first; kind is a template joint
    name, 'twist:<side>' or 'leaf'. Bandai names have no spine2."""
    keep = {t for t in TEMPLATE.names if not t.endswith("_tip") and (v.fingers or _part(t) != "hand" or t.endswith("_wrist"))}
    if v.naming == "bandai":
        keep.discard("spine2")
    out: list[tuple[str, str | None, str]] = []

    def walk(j: int, parent: str | None) -> None:
        t = TEMPLATE.names[j]
        if t not in keep:
            for c in TEMPLATE.children(j):
                walk(c, parent)
            return
        name = v.joint_name(t)
        if v.twist_bones and t.endswith("_wrist"):
            twist = v.joint_name(t.replace("wrist", "elbow")) + "Twist"
            out.append((twist, parent, f"twist:{t.split('_')[0]}"))
            parent = twist
        out.append((name, parent, t))
        if v.extra_leaf and t == "head":
            out.append(("HeadTop_End", name, "leaf"))
        for c in TEMPLATE.children(j):
            walk(c, name)

    walk(0, None)
    return out


def _truth_of(v: RigVariant, kind: str, parent_kind: str | None) -> np.ndarray:
    if kind.startswith("twist:"):
        return v.truth(kind[6:] + "_elbow")
    if kind == "leaf":
        return v.truth(parent_kind)
    return v.truth(kind)


def variant_rig(v: RigVariant) -> BvhData:
    """The variant's hierarchy (no frames): every offset is the T-pose bone seen
    from its parent's frame, so its zero pose is the variant's rest pose."""
    joints_spec = _variant_joints(v)
    kinds = {name: kind for name, _, kind in joints_spec}
    pos = {}  # T-pose position per rig joint, cm, template world
    for name, parent, kind in joints_spec:
        if kind.startswith("twist:"):
            s = kind[6:]
            pos[name] = 0.5 * (_T_POS[TEMPLATE.index(f"{s}_elbow")] + _T_POS[TEMPLATE.index(f"{s}_wrist")])
        elif kind == "leaf":
            pos[name] = _T_POS[TEMPLATE.index("head")] + 18.0 * _Y
        else:
            pos[name] = _T_POS[TEMPLATE.index(kind)]
    names = [n for n, _, _ in joints_spec]
    joints = []
    for name, parent, kind in joints_spec:
        rot_ch = tuple(f"{a}rotation" for a in v.order)
        if parent is None:
            offset, chans = np.zeros(3), ("Xposition", "Yposition", "Zposition") + rot_ch
        else:
            A_p = _truth_of(v, kinds[parent], kinds.get(next((p for n, p, _ in joints_spec if n == parent), None)))
            offset, chans = A_p.T @ (pos[name] - pos[parent]) * v.units, rot_ch
        end = None
        if kind != "leaf" and not kind.startswith("twist:") and not [c for c in joints_spec if c[1] == name]:
            t = kind
            tip = t[:-1] + "_tip" if t[-1] == "3" and _part(t) == "hand" else None
            A = v.truth(t)
            end = A.T @ ((_T_POS[TEMPLATE.index(tip)] - _T_POS[TEMPLATE.index(t)]) if tip else 8.0 * _bone(t)) * v.units
        elif kind == "leaf":
            end = np.zeros(3)
        joints.append(BvhJoint(name, names.index(parent) if parent else -1, offset, chans, end))
    return BvhData(joints, 1.0 / v.fps, np.zeros((0, sum(len(j.channels) for j in joints))))


def write_on_variant(motion: Motion, v: RigVariant) -> BvhData:
    """``motion`` (a template clip) as the variant's BVH clip at its frame rate:
    each rig joint takes the template joint's global orientation through the
    rig's truth, ``G_rig = W^T G_template A_truth`` (the retarget module's
    equation, with the truth in place of what the retargeter infers)."""
    from handprior_runtime.core.retarget import bvh_to_motion, motion_to_bvh, resample

    rig = variant_rig(v)
    m = resample(motion, v.fps)
    g_t, p_t = m.fk()
    W = v.world
    spec = _variant_joints(v)
    G = np.zeros((m.num_frames, len(spec), 3, 3))
    for k, (name, parent, kind) in enumerate(spec):
        if kind == "leaf":
            G[:, k] = G[:, [n for n, _, _ in spec].index(parent)]
            continue
        if kind.startswith("twist:"):  # the forearm's orientation, all its twist included
            G[:, k] = W.T @ g_t[:, TEMPLATE.index(kind[6:] + "_elbow")] @ v.truth(kind[6:] + "_elbow")
            continue
        G[:, k] = W.T @ g_t[:, TEMPLATE.index(kind)] @ v.truth(kind)
        if v.twist_bones and kind.endswith("_elbow"):  # the forearm bone itself: half its twist
            e = TEMPLATE.index(kind)
            axis = _bone(kind)
            q = rot.matrix_to_quat(rot.transpose(g_t[:, TEMPLATE.parents[e]]) @ g_t[:, e])
            twist = 2.0 * np.arctan2(q[:, 1:] @ axis, q[:, 0])
            G[:, k] = W.T @ g_t[:, e] @ rot.axis_angle_to_matrix(-0.5 * twist[:, None] * axis) @ v.truth(kind)
    skel = bvh_to_motion(rig).skeleton
    local = G.copy()
    for k, p in enumerate(skel.parents):
        if p >= 0:
            local[:, k] = rot.transpose(G[:, p]) @ G[:, k]
    pos = np.broadcast_to(skel.offsets, (m.num_frames, len(skel), 3)).copy()
    pos[:, 0] = (p_t[:, 0] @ W) * v.units  # W^T p for row vectors
    return motion_to_bvh(Motion(skel, local, pos, v.fps), rig)


RIG_VARIANTS = (
    RigVariant("template names, T-pose, Y up, cm, 30 FPS, fingers"),
    RigVariant("Mixamo names, A-pose, Z up, metres, 60 FPS, no fingers, extra joint",
               naming="mixamo", rest="A", z_up=True, units=0.01, fps=60.0, fingers=False, extra_leaf=True,
               order="XYZ"),
    RigVariant("Bandai names and bones-along-X frames, no fingers", naming="bandai", rest="bandai", fingers=False),
    RigVariant("own names and bones-along-X frames, inches, 24 FPS, fingers, forearm twist bones",
               naming="custom", rest="other", units=1 / 2.54, fps=24.0, twist_bones=True, order="YXZ"),
    RigVariant("Mixamo names, T-pose, fingers, forearm twist bones, 60 FPS", naming="mixamo", fps=60.0,
               twist_bones=True),
)
