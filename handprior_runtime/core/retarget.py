"""Retargeting between a user's rig and the unified template, both ways.

Rotations are transferred as *global* orientations with a per-joint rest-pose
alignment, not by copying local angles (local angles mean different things on
rigs whose joint frames differ):

    G_template[t] = W @ G_source[s] @ A[s]^T        A[s]: the source joint's global
    G_source[s]   = W^T @ G_template[t] @ A[s]      orientation when the source is
                                                    posed in the template's T-pose

``W`` turns the source's world (Y-up, Z-up, ...) into the template's Y-up world.
``A`` comes from :func:`tpose_alignment`, which poses the source skeleton in a
T-pose by swinging every mapped bone onto the template's bone direction (pelvis
and chest use two directions, up and left, so the torso's facing is fixed too).

A rig without fingers gets the template hand attached at its wrist: on the
template side the hand hangs off the retargeted wrist, and
:func:`add_template_hands` adds the finger joints to the user's rig with offsets
expressed in its wrist frame and scaled to its forearm, so
``from_template(to_template(clip))`` returns the user's own skeleton with hands.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.bvh import BvhData, add_joint, read_bvh
from handprior_runtime.core.kinematics import Motion, forward_kinematics, global_to_local
from handprior_runtime.core.skeleton import (
    FINGERS,
    TEMPLATE,
    TEMPLATE_FOREARM_CM,
    Skeleton,
    finger_joint_name,
    template_skeleton,
)

TARGET_FPS = 30.0  # the prior runs at 30 FPS; every clip is resampled to it


class RetargetError(ValueError):
    """A rig that cannot be mapped onto the template (names the missing joints)."""


# --- rig maps ----------------------------------------------------------------

_BODY_REQUIRED = ("pelvis", "left_shoulder", "left_elbow", "left_wrist", "right_shoulder", "right_elbow", "right_wrist")


@dataclass(frozen=True)
class RigMap:
    """Template joint name -> candidate joint names on the source rig (first found wins)."""

    name: str
    joints: dict[str, tuple[str, ...]]

    @classmethod
    def from_json(cls, path: str | Path) -> "RigMap":
        try:
            raw = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise RetargetError(f"{path}: cannot read the rig map: {exc}") from None
        return cls.from_mapping(raw, name=Path(path).stem)

    @classmethod
    def from_mapping(cls, raw: dict, name: str = "custom") -> "RigMap":
        joints = raw.get("joints", raw) if isinstance(raw, dict) else None
        if not isinstance(joints, dict) or not joints:
            raise RetargetError(f"rig map {name!r}: expected an object of template joint -> rig joint name(s)")
        out: dict[str, tuple[str, ...]] = {}
        for t, s in joints.items():
            if t not in TEMPLATE.names:
                raise RetargetError(f"rig map {name!r}: {t!r} is not a template joint; valid names: {', '.join(TEMPLATE.names)}")
            names = (s,) if isinstance(s, str) else tuple(s)
            if not names or not all(isinstance(n, str) for n in names):
                raise RetargetError(f"rig map {name!r}: joint {t!r} must map to a name or a list of names")
            out[t] = names
        return cls(name, out)


def _sided(left: dict[str, tuple[str, ...]], l_tag: str, r_tag: str) -> dict[str, tuple[str, ...]]:
    out = dict(left)
    for t, names in left.items():
        if t.startswith("left_"):
            out["right_" + t[5:]] = tuple(n.replace(l_tag, r_tag) for n in names)
    return out


def _template_finger_names(side: str) -> dict[str, tuple[str, ...]]:
    return {
        finger_joint_name(side, f, s): (finger_joint_name(side, f, s),)
        for f in FINGERS
        for s in range(1, 5)
    }


_MIXAMO_FINGER = {"thumb": "Thumb", "index": "Index", "middle": "Middle", "ring": "Ring", "pinky": "Pinky"}

PRESETS: dict[str, RigMap] = {
    # Bandai-Namco-Research-Motiondataset (../shared/data/bandai-namco): 22 joints, no
    # fingers; fingers added by handprior carry the template's names.
    "bandai": RigMap(
        "bandai",
        {
            "pelvis": ("Hips",), "spine1": ("Spine",), "spine3": ("Chest",), "neck": ("Neck",), "head": ("Head",),
            **_sided({
                "left_collar": ("Shoulder_L",), "left_shoulder": ("UpperArm_L",), "left_elbow": ("LowerArm_L",),
                "left_wrist": ("Hand_L",), "left_hip": ("UpperLeg_L",), "left_knee": ("LowerLeg_L",),
                "left_ankle": ("Foot_L",), "left_foot": ("Toes_L",),
            }, "_L", "_R"),
            **_template_finger_names("left"), **_template_finger_names("right"),
        },
    ),
    # Mixamo ("mixamorig:" prefix optional): fingers LeftHandIndex1..4 (4 = tip).
    "mixamo": RigMap(
        "mixamo",
        {
            "pelvis": ("Hips",), "spine1": ("Spine",), "spine2": ("Spine1",), "spine3": ("Spine2",),
            "neck": ("Neck",), "head": ("Head",),
            **_sided({
                "left_collar": ("LeftShoulder",), "left_shoulder": ("LeftArm",), "left_elbow": ("LeftForeArm",),
                "left_wrist": ("LeftHand",), "left_hip": ("LeftUpLeg",), "left_knee": ("LeftLeg",),
                "left_ankle": ("LeftFoot",), "left_foot": ("LeftToeBase",),
            }, "Left", "Right"),
            **{
                finger_joint_name(side, f, s): (f"{side.title()}Hand{_MIXAMO_FINGER[f]}{s}", finger_joint_name(side, f, s))
                for side in ("left", "right") for f in FINGERS for s in range(1, 5)
            },
        },
    ),
    # SMPL-X joint names (the template uses them, so this map is the identity).
    "smplx": RigMap("smplx", {n: (n,) for n in TEMPLATE.names}),
}


def _bare(name: str) -> str:
    # "mixamorig:LeftHand", "mixamorig1:LeftHand", "Armature|LeftHand" -> "lefthand"
    return re.split(r"[:|]", name)[-1].lower()


def resolve_map(rig: RigMap, names: list[str] | tuple[str, ...]) -> dict[str, int]:
    """Template joint -> source joint index for the joints present on this rig."""
    lookup = {}
    for i, n in enumerate(names):
        lookup.setdefault(n, i)
        lookup.setdefault(_bare(n), i)
    out = {}
    for t, candidates in rig.joints.items():
        for c in candidates:
            i = lookup.get(c, lookup.get(_bare(c)))
            if i is not None:
                out[t] = i
                break
    return out


def detect_rig(names: list[str] | tuple[str, ...]) -> RigMap:
    """The preset that maps the most joints, if it maps the required arm chain."""
    best = max(PRESETS.values(), key=lambda r: len(resolve_map(r, names)))
    found = resolve_map(best, names)
    missing = [t for t in _BODY_REQUIRED if t not in found]
    if missing:
        raise RetargetError(
            "could not recognise the rig: no preset (bandai, mixamo, smplx) names its "
            f"{', '.join(missing)}; pass --rig-map FILE with a JSON map of template joint -> rig joint"
        )
    return best


def get_rig(name_or_path: str | None, names) -> RigMap:
    if name_or_path is None or name_or_path == "auto":
        return detect_rig(names)
    if name_or_path in PRESETS:
        return PRESETS[name_or_path]
    if Path(name_or_path).suffix == ".json":
        return RigMap.from_json(name_or_path)
    raise RetargetError(f"unknown rig {name_or_path!r}: use one of {', '.join(PRESETS)}, 'auto', or a .json map")


# --- source skeleton <-> Motion ------------------------------------------------


def bvh_skeleton(data: BvhData) -> Skeleton:
    return Skeleton(tuple(data.names), tuple(int(p) for p in data.parents), data.offsets.astype(np.float64))


def bvh_to_motion(data: BvhData) -> Motion:
    """Local rotation matrices and translations of a BVH clip (its own skeleton)."""
    deg = data.rotations_deg()
    rots = np.empty(deg.shape[:2] + (3, 3))
    # One conversion per rotation order (rigs use one or two), not per joint.
    for order, joints in _joints_by_order(data).items():
        rots[:, joints] = rot.euler_to_matrix(np.radians(deg[:, joints]), order) if order else np.eye(3)
    return Motion(bvh_skeleton(data), rots, data.positions().astype(np.float64), data.fps)


def _joints_by_order(data: BvhData) -> dict[str, list[int]]:
    groups: dict[str, list[int]] = {}
    for j in range(len(data.joints)):
        order = data.rotation_order(j)
        if 0 < len(order) < 3:
            # One or two rotation channels: the missing axes come last, at zero
            # (rotations_deg fills the first slots).
            order += "".join(a for a in "XYZ" if a not in order)
        groups.setdefault(order, []).append(j)
    return groups


def motion_to_bvh(motion: Motion, like: BvhData) -> BvhData:
    """Write ``motion`` back into the channels of ``like`` (same hierarchy)."""
    deg = np.zeros(motion.rotations.shape[:2] + (3,))
    for order, joints in _joints_by_order(like).items():
        if order:
            deg[:, joints] = np.degrees(rot.matrix_to_euler(motion.rotations[:, joints], order))
    out = like.with_motion(deg, motion.positions)
    out.frame_time = 1.0 / motion.fps
    return out


# --- rest-pose alignment --------------------------------------------------------


def _descendant_of(skel: Skeleton, j: int, targets: set[int]) -> int | None:
    """The first joint in ``targets`` found below ``j`` (breadth first)."""
    frontier = skel.children(j)
    while frontier:
        for c in frontier:
            if c in targets:
                return c
        frontier = [g for c in frontier for g in skel.children(c)]
    return None


def _up_axis(motion: Motion, mapping: dict[str, int]) -> np.ndarray:
    """The source world's up axis, from where the neck/head sits above the pelvis."""
    _, pos = motion.fk()
    top = mapping.get("head", mapping.get("neck", mapping.get("spine3")))
    if top is None:
        top = mapping["left_shoulder"]
    d = (pos[:, top] - pos[:, mapping["pelvis"]]).mean(axis=0)
    axis = np.zeros(3)
    k = int(np.argmax(np.abs(d)))
    axis[k] = np.sign(d[k]) or 1.0
    return axis


@dataclass
class Retargeter:
    """Everything needed to move motion between one source rig and the template."""

    source: Skeleton
    rig: RigMap
    mapping: dict[str, int]  # template joint -> source joint
    world: np.ndarray  # W (3, 3): source world -> template world
    align: np.ndarray  # A (Js, 3, 3): source globals in the T-pose, template world
    scale: float  # template cm per source unit
    has_fingers: bool


def _bone_length(skel: Skeleton, a: int, b: int) -> float:
    # Sum of offsets along the path from descendant b up to ancestor a.
    total, j = 0.0, b
    while j != a and j >= 0:
        total += float(np.linalg.norm(skel.offsets[j]))
        j = skel.parents[j]
    return total


def _scale(skel: Skeleton, m: dict[str, int]) -> float:
    if all(k in m for k in ("left_hip", "left_knee", "left_ankle")):
        src = _bone_length(skel, m["left_hip"], m["left_ankle"])
        tmpl = _bone_length(TEMPLATE, TEMPLATE.index("left_hip"), TEMPLATE.index("left_ankle"))
    else:
        src = _bone_length(skel, m["left_shoulder"], m["left_wrist"])
        tmpl = _bone_length(TEMPLATE, TEMPLATE.index("left_shoulder"), TEMPLATE.index("left_wrist"))
    if src <= 1e-6:
        raise RetargetError("the rig's limbs have zero length: cannot infer its scale")
    return tmpl / src


def tpose_alignment(skel: Skeleton, mapping: dict[str, int], world: np.ndarray) -> np.ndarray:
    """Global orientation of every source joint with the rig posed in the
    template's T-pose, in the template world (see module docstring)."""
    inv = {s: t for t, s in mapping.items()}
    mapped = set(mapping.values())
    g_rot = np.zeros((len(skel), 3, 3))
    # The zero-pose bone vector from j to a descendant, in j's frame, through
    # any unmapped intermediate joints (which keep their zero-pose locals).
    _, zero_pos = forward_kinematics(skel.parents, rot.identity((len(skel),)), skel.offsets)
    for j, p in enumerate(skel.parents):
        g = world.copy() if p < 0 else g_rot[p].copy()
        t_name = inv.get(j)
        if t_name is not None:
            g = _aligned(skel, j, t_name, g, mapping, mapped, zero_pos)
        g_rot[j] = g
    return g_rot


_TEMPLATE_REST_POS = forward_kinematics(TEMPLATE.parents, rot.identity((len(TEMPLATE),)), TEMPLATE.offsets)[1]


def _template_dir(t_name: str, child_t: str) -> np.ndarray:
    return _TEMPLATE_REST_POS[TEMPLATE.index(child_t)] - _TEMPLATE_REST_POS[TEMPLATE.index(t_name)]


def _aligned(skel, j, t_name, g, mapping, mapped, zero_pos) -> np.ndarray:
    # zero-pose vectors are in the source root frame; j's zero-pose global is
    # identity relative to the root, so (zero_pos[c] - zero_pos[j]) is already
    # in j's frame as long as every joint on the way keeps its zero-pose local.
    def vec(c: int) -> np.ndarray:
        return zero_pos[c] - zero_pos[j]

    two = {"pelvis": ("spine1", "left_hip", "right_hip"), "spine3": ("neck", "left_collar", "right_collar")}
    if t_name in two:
        up_t, l_t, r_t = two[t_name]
        up_s = _first_mapped(skel, j, mapping, (up_t, "spine2", "spine3", "neck", "head"))
        if up_s is not None and l_t in mapping and r_t in mapping:
            up = g @ vec(up_s)
            left = g @ (vec(mapping[l_t]) - vec(mapping[r_t]))
            frame = rot.frame_from_two_vectors(up, left, primary_axis=1, secondary_axis=0)
            return frame.T @ g
    child_t = _template_child(t_name)
    if child_t is None:
        return g
    child_s = mapping.get(child_t)
    if child_s is None or not _is_below(skel, j, child_s):
        child_s = _descendant_of(skel, j, mapped)
    if child_s is not None:
        v = vec(child_s)
    elif skel.children(j):
        v = vec(skel.children(j)[0])
    else:
        return g
    if np.linalg.norm(v) < 1e-8:
        return g
    target = _template_dir(t_name, child_t)
    return rot.rotation_between(g @ v, target) @ g


def _first_mapped(skel, j, mapping, names) -> int | None:
    for n in names:
        s = mapping.get(n)
        if s is not None and _is_below(skel, j, s):
            return s
    return None


def _is_below(skel: Skeleton, ancestor: int, j: int) -> bool:
    while j >= 0:
        j = skel.parents[j]
        if j == ancestor:
            return True
    return False


def _template_child(t_name: str) -> str | None:
    """The template joint whose direction defines ``t_name``'s bone."""
    special = {"pelvis": "spine1", "spine3": "neck", "left_wrist": "left_middle1", "right_wrist": "right_middle1"}
    if t_name in special:
        return special[t_name]
    kids = TEMPLATE.children(TEMPLATE.index(t_name))
    return TEMPLATE.names[kids[0]] if kids else None


def build_retargeter(source: Motion, rig: RigMap | None = None, up_axis: np.ndarray | None = None) -> Retargeter:
    """``source`` supplies the skeleton and, unless ``up_axis`` is given, frames
    from which the world's up axis is inferred (a rest pose works for rigs whose
    zero pose stands upright)."""
    names = source.skeleton.names
    rig = rig or detect_rig(names)
    mapping = resolve_map(rig, names)
    missing = [t for t in _BODY_REQUIRED if t not in mapping]
    if missing:
        raise RetargetError(f"rig {rig.name!r}: the clip has no joint for {', '.join(missing)}")
    up = _up_axis(source, mapping) if up_axis is None else np.asarray(up_axis, dtype=np.float64)
    world = rot.rotation_between(up, np.array([0.0, 1.0, 0.0]))
    has_fingers = all(finger_joint_name(s, f, 1) in mapping for s in ("left", "right") for f in FINGERS)
    return Retargeter(
        source=source.skeleton,
        rig=rig,
        mapping=mapping,
        world=world,
        align=tpose_alignment(source.skeleton, mapping, world),
        scale=_scale(source.skeleton, mapping),
        has_fingers=has_fingers,
    )


# --- transfer -------------------------------------------------------------------


def to_template(source: Motion, rt: Retargeter) -> Motion:
    """Retarget a clip onto the template. Template joints the rig lacks keep
    an identity local rotation (so they follow their parent)."""
    g_src, p_src = source.fk()
    T = source.num_frames
    g_t = np.zeros((T, len(TEMPLATE), 3, 3))
    for j, p in enumerate(TEMPLATE.parents):
        s = rt.mapping.get(TEMPLATE.names[j])
        if s is not None:
            g_t[:, j] = rt.world @ g_src[:, s] @ rt.align[s].T
        else:
            g_t[:, j] = g_t[:, p] if p >= 0 else np.eye(3)
    local = global_to_local(TEMPLATE.parents, g_t)
    pos = np.broadcast_to(TEMPLATE.offsets, (T, len(TEMPLATE), 3)).copy()
    pos[:, 0] = (p_src[:, rt.mapping["pelvis"]] @ rt.world.T) * rt.scale
    return Motion(TEMPLATE, local, pos, source.fps)


def add_template_hands(data: BvhData, rt: Retargeter) -> tuple[BvhData, Retargeter]:
    """Add the template's finger joints (and fingertip end sites) under the rig's
    wrists, oriented by the rig's own wrist frame and scaled to its forearm.
    Returns the extended clip (finger channels zero) and a retargeter for it."""
    if rt.has_fingers:
        return data, rt
    out = data
    names = list(data.names)
    for side in ("left", "right"):
        wrist_s = rt.mapping[f"{side}_wrist"]
        forearm = float(np.linalg.norm(rt.source.offsets[wrist_s])) * rt.scale
        hand = template_skeleton(forearm if forearm > 1e-3 else TEMPLATE_FOREARM_CM)
        # World T-pose direction -> the rig's wrist frame, in the rig's units.
        to_rig = rt.align[wrist_s].T / rt.scale
        order = data.rotation_order(data.names.index(names[wrist_s])) or "ZXY"
        channels = tuple(f"{a}rotation" for a in order)
        for f in FINGERS:
            parent = names[wrist_s]
            for seg in (1, 2, 3):
                tname = finger_joint_name(side, f, seg)
                off = to_rig @ hand.offsets[hand.index(tname)]
                tip = None
                if seg == 3:
                    tip = to_rig @ hand.offsets[hand.index(finger_joint_name(side, f, 4))]
                out = add_joint(out, tname, out.names.index(parent), off, channels=channels, end_site=tip)
                parent = tname
    src = bvh_to_motion(out)
    mapping = resolve_map(PRESETS["smplx"], src.skeleton.names)
    mapping.update({t: src.skeleton.names.index(rt.source.names[s]) for t, s in rt.mapping.items()})
    rt2 = Retargeter(
        source=src.skeleton,
        rig=rt.rig,
        mapping=mapping,
        world=rt.world,
        align=tpose_alignment(src.skeleton, mapping, rt.world),
        scale=rt.scale,
        has_fingers=True,
    )
    return out, rt2


def to_source(template: Motion, source: Motion, rt: Retargeter, joints: list[str] | tuple[str, ...]) -> Motion:
    """Write the given template joints back onto the source clip: their rotations
    (and, if ``pelvis`` is among them, the root translation). Every other joint
    keeps its original channels, so completing hands leaves the body untouched."""
    g_t, p_t = template.fk()
    g_s, p_s = source.fk()
    rots = source.rotations.copy()
    pos = source.positions.copy()
    targets = {rt.mapping[t]: TEMPLATE.index(t) for t in joints if t in rt.mapping}
    first = min(targets, default=len(rt.source))
    # Joints in order, parents first: a target takes its new global, every later
    # joint's global is recomputed from its (possibly new) parent.
    for s in range(first, len(rt.source)):
        p = rt.source.parents[s]
        if s in targets:
            g_s[:, s] = rt.world.T @ g_t[:, targets[s]] @ rt.align[s]
            rots[:, s] = rot.transpose(g_s[:, p]) @ g_s[:, s] if p >= 0 else g_s[:, s]
        elif p >= 0:
            g_s[:, s] = g_s[:, p] @ rots[:, s]
    if "pelvis" in joints:
        s, p = rt.mapping["pelvis"], rt.source.parents[rt.mapping["pelvis"]]
        world_pos = (p_t[:, 0] / rt.scale) @ rt.world
        pos[:, s] = world_pos if p < 0 else np.einsum("tji,tj->ti", g_s[:, p], world_pos - p_s[:, p])
    return Motion(source.skeleton, rots, pos, source.fps)


# --- resampling -------------------------------------------------------------------


def resample(motion: Motion, fps: float = TARGET_FPS) -> Motion:
    """Resample to ``fps``: slerp for rotations, linear for translations."""
    # BVH frame times are written with ~7 digits (0.0333333): treat 1e-4
    # relative as the same rate rather than dropping a frame to rounding.
    if abs(motion.fps - fps) < 1e-4 * fps or motion.num_frames < 2:
        return Motion(motion.skeleton, motion.rotations, motion.positions, fps)
    duration = (motion.num_frames - 1) / motion.fps
    n_out = int(np.floor(duration * fps + 1e-6)) + 1
    t = np.arange(n_out) / fps * motion.fps
    i0 = np.clip(np.floor(t).astype(int), 0, motion.num_frames - 2)
    w = (t - i0)[:, None]
    q = rot.matrix_to_quat(motion.rotations)
    q_out = rot.quat_slerp(q[i0], q[i0 + 1], np.broadcast_to(w, q[i0].shape[:-1]))
    pos = motion.positions[i0] * (1 - w[..., None]) + motion.positions[i0 + 1] * w[..., None]
    return Motion(motion.skeleton, rot.quat_to_matrix(q_out), pos, fps)


# --- convenience ---------------------------------------------------------------------


def load_motion(path: str | Path, rig: str | RigMap | None = None) -> tuple[Motion, Retargeter, BvhData]:
    """Read a BVH clip, retarget it onto the template and resample to 30 FPS."""
    data = read_bvh(path)
    src = bvh_to_motion(data)
    rig_map = rig if isinstance(rig, RigMap) else get_rig(rig, data.names)
    rt = build_retargeter(src, rig_map)
    return resample(to_template(src, rt)), rt, data
