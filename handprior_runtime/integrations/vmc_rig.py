"""The VRM / Unity humanoid skeleton of the VMC protocol, mapped onto the template.

VMC (sh-akira/VirtualMotionCaptureProtocol) sends each bone as
``/VMC/Ext/Bone/Pos name px py pz qx qy qz qw``: the bone's local position and
rotation relative to its parent, in Unity's coordinates (left-handed, Y up, the
avatar facing +Z so its left side is -X, metres), quaternions written (x, y, z, w),
rotations relative to the identity of the VRM normalised T-pose (palms down,
thumbs 45 degrees forward). ``/VMC/Ext/Root/Pos`` places the avatar's root.

The template (handprior_runtime.core.skeleton) is the same kind of skeleton in a
right-handed world: Y up, facing +Z, its left side +X, every local rotation the
identity in its T-pose with joint frames aligned to the world. So a VRM pose
becomes a template-handed pose by mirroring X, which for a rotation R is
``M R M`` with ``M = diag(-1, 1, 1)``: the quaternion (x, y, z, w) becomes
(x, -y, -z, w) (an involution, so the same map goes back). In this module
"rig" coordinates are that mirrored, right-handed frame; the engine's retargeter
then aligns the rig's T-pose with the template's exactly as for any BVH rig.

The rig's offsets are the avatar's own: taken from the local positions the
sender sends (constant for a normalised VRM), with defaults, scaled to the
avatar's forearm, for bones it never sends (fingers of a body-only sender).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.kinematics import Motion
from handprior_runtime.core.skeleton import TEMPLATE

SIDES = ("Left", "Right")
FINGERS = ("Thumb", "Index", "Middle", "Ring", "Little")
SEGMENTS = ("Proximal", "Intermediate", "Distal")
FINGER_BONES: tuple[str, ...] = tuple(f"{s}{f}{g}" for s in SIDES for f in FINGERS for g in SEGMENTS)  # 30
WRIST_BONES = ("LeftHand", "RightHand")

_TEMPLATE_FINGER = {"Thumb": "thumb", "Index": "index", "Middle": "middle", "Ring": "ring", "Little": "pinky"}


def _arm(side: str) -> list[tuple[str, str]]:
    s = side
    out = [(f"{s}Shoulder", "UpperChest"), (f"{s}UpperArm", f"{s}Shoulder"), (f"{s}LowerArm", f"{s}UpperArm"),
           (f"{s}Hand", f"{s}LowerArm")]
    for f in FINGERS:
        parent = f"{s}Hand"
        for g in SEGMENTS:
            out.append((f"{s}{f}{g}", parent))
            parent = f"{s}{f}{g}"
    return out


def _leg(side: str) -> list[tuple[str, str]]:
    s = side
    return [(f"{s}UpperLeg", "Hips"), (f"{s}LowerLeg", f"{s}UpperLeg"), (f"{s}Foot", f"{s}LowerLeg"),
            (f"{s}Toes", f"{s}Foot")]


# Unity's HumanBodyBones (all 55) with their humanoid parents, parents first.
HUMAN_BONES: tuple[tuple[str, str | None], ...] = tuple(
    [("Hips", None), ("Spine", "Hips"), ("Chest", "Spine"), ("UpperChest", "Chest"), ("Neck", "UpperChest"),
     ("Head", "Neck"), ("LeftEye", "Head"), ("RightEye", "Head"), ("Jaw", "Head")]
    + _arm("Left") + _arm("Right") + _leg("Left") + _leg("Right")
)
HUMAN_BONE_NAMES: tuple[str, ...] = tuple(b for b, _ in HUMAN_BONES)
_PARENT = dict(HUMAN_BONES)

# VRM 1.0's required humanoid bones plus the fingers the bridge writes: always in
# the rig (defaults where the sender sends none); the optional ones only if sent.
ALWAYS_BONES: frozenset[str] = frozenset(
    ["Hips", "Spine", "Head"]
    + [f"{s}{b}" for s in SIDES for b in ("UpperArm", "LowerArm", "Hand", "UpperLeg", "LowerLeg", "Foot")]
    + list(FINGER_BONES)
)

# VRM bone -> template joint (spine: Spine, Chest, UpperChest = spine1..3).
TEMPLATE_JOINT: dict[str, str] = {
    "Hips": "pelvis", "Spine": "spine1", "Chest": "spine2", "UpperChest": "spine3", "Neck": "neck", "Head": "head",
    **{f"{S}{vrm}": f"{s}_{t}" for S, s in (("Left", "left"), ("Right", "right")) for vrm, t in (
        ("Shoulder", "collar"), ("UpperArm", "shoulder"), ("LowerArm", "elbow"), ("Hand", "wrist"),
        ("UpperLeg", "hip"), ("LowerLeg", "knee"), ("Foot", "ankle"), ("Toes", "foot"))},
    **{f"{S}{f}{g}": f"{s}_{_TEMPLATE_FINGER[f]}{k + 1}" for S, s in (("Left", "left"), ("Right", "right"))
       for f in FINGERS for k, g in enumerate(SEGMENTS)},
}

_MIRROR = np.array([-1.0, 1.0, 1.0])
_CM_TO_M = 0.01


def mirror_vec(v: np.ndarray) -> np.ndarray:
    """Unity <-> rig coordinates for positions (..., 3): flip X."""
    return np.asarray(v, dtype=np.float64) * _MIRROR


def unity_to_rig_quat(q_xyzw: np.ndarray) -> np.ndarray:
    """Unity (x, y, z, w) -> rig (w, x, -y, -z): the rotation M R M (see module docstring)."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    return np.stack([q[..., 3], q[..., 0], -q[..., 1], -q[..., 2]], axis=-1)


def rig_to_unity_quat(q_wxyz: np.ndarray) -> np.ndarray:
    """Rig (w, x, y, z) -> Unity (x, -y, -z, w)."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    return np.stack([q[..., 1], -q[..., 2], -q[..., 3], q[..., 0]], axis=-1)


def _default_offsets() -> dict[str, np.ndarray]:
    """A template-proportioned VRM in its T-pose, Unity coordinates, metres."""
    out = {b: mirror_vec(TEMPLATE.offsets[TEMPLATE.index(t)]) * _CM_TO_M for b, t in TEMPLATE_JOINT.items()}
    out.update({"LeftEye": np.array([-0.03, 0.06, 0.08]), "RightEye": np.array([0.03, 0.06, 0.08]),
                "Jaw": np.array([0.0, -0.02, 0.03])})
    return out


DEFAULT_OFFSETS: dict[str, np.ndarray] = _default_offsets()
_DEFAULT_FOREARM = float(np.linalg.norm(DEFAULT_OFFSETS["LeftHand"]))


@dataclass(frozen=True)
class VmcRig:
    """One avatar's skeleton as the engine sees it (rig coordinates, see module docstring)."""

    bones: tuple[str, ...]  # parents first
    parents: tuple[int, ...]
    offsets: np.ndarray  # (J, 3) Unity local positions, metres
    joint_map: dict[str, str]  # template joint -> bone

    def index(self, bone: str) -> int:
        return self._lookup[bone]

    def joints(self) -> list[dict]:
        """The rig in the protocol's ``joints`` form (rig coordinates)."""
        return [{"name": b, "parent": self.bones[p] if p >= 0 else None, "offset": mirror_vec(o).tolist()}
                for b, p, o in zip(self.bones, self.parents, self.offsets)]

    def spec(self) -> dict:
        """``rig`` for a session: the joints and the template joint map."""
        return {"joints": self.joints(), "joint_map": dict(self.joint_map)}

    def matches(self, positions: dict[str, np.ndarray], tolerance: float = 0.005) -> bool:
        """Whether these local positions (and set of bones) still describe this avatar
        (a sender that loads another avatar sends other bones or lengths)."""
        for b, p in positions.items():
            if b == "Hips":
                continue  # the hips' local position moves with the character
            if b not in self._lookup:
                return False
            if float(np.max(np.abs(self.offsets[self._lookup[b]] - p))) > tolerance:
                return False
        return True

    @cached_property
    def _lookup(self) -> dict[str, int]:
        return {b: i for i, b in enumerate(self.bones)}


def build_vmc_rig(positions: dict[str, np.ndarray]) -> VmcRig:
    """The rig of an avatar from the local positions (Unity, metres) of the bones it
    sends: every bone it sends plus :data:`ALWAYS_BONES`, each under its nearest
    included humanoid ancestor; bones never sent get default offsets scaled to its
    forearm (summed over any skipped optional bones)."""
    unknown = [b for b in positions if b not in _PARENT]
    if unknown:
        raise ValueError(f"not HumanBodyBones names: {', '.join(sorted(unknown))}")
    included = [b for b in HUMAN_BONE_NAMES if b in positions or b in ALWAYS_BONES]
    scale = 1.0
    for side in SIDES:
        if f"{side}Hand" in positions:
            length = float(np.linalg.norm(positions[f"{side}Hand"]))
            if length > 1e-4:
                scale = length / _DEFAULT_FOREARM
                break
    index: dict[str, int] = {}
    parents, offsets = [], []
    for b in included:
        p = _PARENT[b]
        skipped = np.zeros(3)
        while p is not None and p not in index:
            skipped += DEFAULT_OFFSETS[p] * scale  # an optional bone the avatar lacks
            p = _PARENT[p]
        if b in positions:
            off = np.asarray(positions[b], dtype=np.float64)
        else:
            off = DEFAULT_OFFSETS[b] * scale + skipped
        index[b] = len(parents)
        parents.append(index[p] if p is not None else -1)
        offsets.append(off)
    joint_map = {TEMPLATE_JOINT[b]: b for b in included if b in TEMPLATE_JOINT}
    if "UpperChest" not in index and "Chest" in index:
        # One chest bone: it is the template's upper spine (the collars hang off it).
        joint_map.pop("spine2", None)
        joint_map["spine3"] = "Chest"
    return VmcRig(tuple(included), tuple(parents), np.array(offsets), joint_map)


def rig_pose(rig: VmcRig, bones: dict[str, tuple], root: tuple | None) -> tuple[np.ndarray, np.ndarray]:
    """One frame for the engine from the latest value of every bone (``bones``:
    name -> (px, py, pz, qx, qy, qz, qw) Unity) and of the root transform:
    the hips' world translation (3,) and every rig bone's local rotation (J, 4)
    w, x, y, z, in rig coordinates. Bones never received stay at the identity."""
    J = len(rig.bones)
    q = np.zeros((J, 4))
    q[:, 3] = 1.0
    for i, b in enumerate(rig.bones):
        v = bones.get(b)
        if v is not None:
            q[i] = v[3:7]
    q = unity_to_rig_quat(q)
    hips = bones.get("Hips")
    hips_pos = mirror_vec(hips[:3] if hips is not None else rig.offsets[0])
    if root is not None:
        # The root transform places the avatar: the hips' world pose is root * hips.
        r_pos, r_q = mirror_vec(root[:3]), unity_to_rig_quat(np.asarray(root[3:7]))
        hips_pos = r_pos + rot.quat_to_matrix(r_q) @ hips_pos
        q[0] = rot.quat_multiply(r_q, q[0])
    return hips_pos, q


@dataclass(frozen=True)
class VmcClip:
    """A clip as VMC sends it: per frame every bone's local position and rotation (Unity)."""

    bones: tuple[str, ...]
    positions: np.ndarray  # (T, B, 3) metres
    rotations: np.ndarray  # (T, B, 4) x, y, z, w
    fps: float


def template_to_vmc(motion: Motion) -> VmcClip:
    """A template clip (e.g. a BVH clip after :func:`retarget.load_motion`) as a VRM
    avatar of the template's proportions would stream it: the template's local
    rotations are already relative to a world-aligned T-pose, as VRM's are, so
    only the handedness changes. The hips carry the world translation."""
    bones = tuple(b for b in HUMAN_BONE_NAMES if b in TEMPLATE_JOINT)
    idx = TEMPLATE.indices([TEMPLATE_JOINT[b] for b in bones])
    T = motion.num_frames
    pos = np.broadcast_to(mirror_vec(TEMPLATE.offsets[idx]) * _CM_TO_M, (T, len(bones), 3)).copy()
    pos[:, 0] = mirror_vec(motion.positions[:, 0]) * _CM_TO_M
    quats = rig_to_unity_quat(rot.matrix_to_quat(motion.rotations[:, idx]))
    return VmcClip(bones, pos, quats, motion.fps)
