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

A bone direction leaves the *roll* about the bone open, and a rest pose only
settles it where it already is a T-pose: on a rig whose zero pose lays every
bone along +X (Bandai-Namco) the minimal swing rolls each arm by 90 degrees and
each leg by 180, and the right side differently from the left, so the same
elbow bend reads as a different rotation on every such rig (and the wrist the
prior learned from them is off by that roll on a T-pose rig). Two facts fix the
roll wherever the rest pose cannot:

- a limb's hinge: the elbow (knee) flexes about one axis of the upper arm
  (thigh), which on the template is -Y/+Y (+X) with the forearm (shank)
  bending forward (backward). The rig map may state the axis (the ``bandai``
  preset does); otherwise it is measured from the clip's own motion, when the
  limb bends enough, one way, to tell. The whole limb, from its collar (hip)
  down, is rolled so its hinge is the template's.
- a hand with fingers: its palm (wrist -> middle knuckle, and the knuckle line
  index -> pinky) gives the wrist its full frame.
- the spine faces where the pelvis faces: each spine, neck and head joint is
  rolled so that the axis of it which points forward while the character
  stands (stated by the rig map, or measured against the pelvis' heading over
  the clip) is the template's forward. Bandai-Namco's Spine, Chest, Neck and
  Head face their +Y and its Hips its +Z, which a zero pose cannot show.

A rig map states its axes in the joint frames of its own files. A BVH joint's
frame is its file's world at rest, so the same rig in a file with another up
axis (a Bandai clip imported into Blender and written by Blender's exporter:
Z up, which is what the Blender add-on sends) has its frames turned with the
world: a preset says which up its axes assume (``RigMap.axes_up``), and they
turn with the file. A stated hinge that the clip's own motion contradicts
(further than 45 degrees) gives way to the measured one; a stated facing does
not (where a character looks is behaviour: a walk sideways turns the head).

A measured roll within 20 degrees of a multiple of 90 is taken as that multiple:
rigs differ from the template by axis conventions, and what is left over is
the motion's own carrying angle or a solver's noise, not the rig.

Rigs also split the forearm's twist (pronation) differently: the Bandai-Namco
rig keeps it in the lower arm (its hand joint's twist about the forearm stays
within about 2 degrees of a constant in each clip; ``benchmarks/twist_split.py``),
Mixamo rigs all in the hand joint,
others partly in twist bones between the forearm and the hand. What the
forearm's bones carry is body, sent with the body: the template's elbow takes
the orientation of the joint the hand hangs from (the forearm, or the last
twist bone in its chain; a BVH twist bone shares the forearm's rest frame), and
the wrist the model generates is relative to it. A rig that keeps the twist in
its hand shows the model none, and the generated wrist then follows the
forearm, as such a rig's hand does at rest.

A solver may also hold a hand joint turned about its bone by a constant: the
Bandai-Namco hands keep their roll at 5.4 degrees in every frame of every clip.
That is the rig's, not motion (``RigMap.held_twist``, stated by the preset):
the template takes it as the wrist's rest (a roll of the hand's alignment, so
such a clip's own hands still come back channel for channel), where otherwise
the model would learn it as a palm turned 5.4 degrees and write that turn onto
every rig whose hand carries the twist.

A rig without fingers gets the template hand attached at its wrist: on the
template side the hand hangs off the retargeted wrist, and
:func:`add_template_hands` adds the finger joints to the user's rig with offsets
expressed in its wrist frame and scaled to its forearm, so
``from_template(to_template(clip))`` returns the user's own skeleton with hands.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.bvh import BvhData, add_joint, read_bvh
from handprior_runtime.core.constants import MODEL_FPS
from handprior_runtime.core.kinematics import (Motion, depth_levels, forward_kinematics, global_to_local,
                                               joint_position)
from handprior_runtime.core.skeleton import (
    FINGERS,
    SIDES,
    TEMPLATE,
    TEMPLATE_FOREARM_CM,
    Skeleton,
    finger_joint_name,
    template_skeleton,
)



class RetargetError(ValueError):
    """A rig that cannot be mapped onto the template (names the missing joints)."""


# --- rig maps ----------------------------------------------------------------

_BODY_REQUIRED = ("pelvis", "left_shoulder", "left_elbow", "left_wrist", "right_shoulder", "right_elbow", "right_wrist")


# The limb hinges that fix each limb's roll: hinge joint -> (upper joint, lower
# joint, direction the lower bone bends toward on the template).
_FORWARD, _BACKWARD = np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0])
HINGES: dict[str, tuple[str, str, np.ndarray]] = {
    "left_elbow": ("left_shoulder", "left_wrist", _FORWARD),
    "right_elbow": ("right_shoulder", "right_wrist", _FORWARD),
    "left_knee": ("left_hip", "left_ankle", _BACKWARD),
    "right_knee": ("right_hip", "right_ankle", _BACKWARD),
}
_LIMB_TOP = {"left_elbow": ("left_collar", "left_shoulder"), "right_elbow": ("right_collar", "right_shoulder"),
             "left_knee": ("left_hip",), "right_knee": ("right_hip",)}
SNAP_DEG = 20.0  # a measured roll this close to a multiple of 90 degrees is that multiple
SPINE = ("spine1", "spine2", "spine3", "neck", "head")  # rolled to face where the pelvis faces


@dataclass(frozen=True)
class RigMap:
    """Template joint name -> candidate joint names on the source rig (first found wins).

    For rigs whose rest pose is no T-pose (module docstring), and so that
    streams without frames need not measure them:

    ``hinges``: the flexion axis of an elbow or knee (template joint name) in
    the rig's upper arm (thigh) frame, pointing so that flexion is a positive
    rotation about it.
    ``facing``: the axis of a spine, neck or head joint's own frame that points
    forward while the character stands.
    ``held_twist``: degrees by which the rig's hand joint (template wrist name)
    is turned about its forearm in every frame: a solver's constant, not
    motion (the Bandai-Namco hands hold 5.4). Signed as the template's twist
    about +X, the same for mirror-image arms. The template takes it as the
    wrist's rest, so the model's wrists carry no rig's constant onto another.

    What is left out is measured from the clip's motion. ``axes_up``: the up
    axis of the files the axes were stated for (a preset's); a BVH joint's frame
    is its file's world at rest, so in a file with another up (the same rig
    re-exported by Blender, Z up) the axes turn with the world. None (a user's
    map): the axes are in the user's own files' frames, as given."""

    name: str
    joints: dict[str, tuple[str, ...]]
    hinges: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    facing: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    axes_up: tuple[float, float, float] | None = None
    held_twist: dict[str, float] = field(default_factory=dict)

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
        hints = ({k: raw.get(k, {}) for k in ("hinges", "facing", "held_twist")}
                 if isinstance(raw, dict) and "joints" in raw else {})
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
        axes = {k: _axes(name, k, hints.get(k, {}), valid) for k, valid in (("hinges", HINGES), ("facing", SPINE))}
        return cls(name, out, axes["hinges"], axes["facing"], held_twist=_held_twist(name, hints.get("held_twist", {})))


def _axes(name: str, key: str, raw: object, valid) -> dict[str, tuple[float, float, float]]:
    if not isinstance(raw, dict):
        raise RetargetError(f"rig map {name!r}: {key!r} must be an object of template joint -> [x, y, z]")
    out = {}
    for t, v in raw.items():
        a = np.asarray(v, dtype=np.float64) if isinstance(v, (list, tuple)) else np.zeros(0)
        if t not in valid or a.shape != (3,) or not np.isfinite(a).all() or np.linalg.norm(a) < 1e-6:
            raise RetargetError(f"rig map {name!r}: {key} {t!r} must be one of {', '.join(valid)} "
                                "with a non-zero [x, y, z] axis")
        out[t] = tuple(float(x) for x in a / np.linalg.norm(a))
    return out


def _held_twist(name: str, raw: object) -> dict[str, float]:
    wrists = tuple(f"{side}_wrist" for side in SIDES)
    bad = RetargetError(f"rig map {name!r}: 'held_twist' must be an object of {' or '.join(wrists)} -> "
                        "degrees between -90 and 90")
    if not isinstance(raw, dict):
        raise bad
    out = {}
    for t, v in raw.items():
        if t not in wrists or isinstance(v, bool) or not isinstance(v, (int, float)) or not abs(v) < 90:
            raise bad
        out[t] = float(v)
    return out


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
        # Measured on the whole dataset: every elbow bends about its upper arm's
        # -Y and every knee about its thigh's +Y, within 0.2 degrees; Spine,
        # Chest, Neck and Head face their +Y (the Hips their +Z).
        hinges={"left_elbow": (0.0, -1.0, 0.0), "right_elbow": (0.0, -1.0, 0.0),
                "left_knee": (0.0, 1.0, 0.0), "right_knee": (0.0, 1.0, 0.0)},
        facing={t: (0.0, 1.0, 0.0) for t in ("spine1", "spine3", "neck", "head")},
        axes_up=(0.0, 1.0, 0.0),
        # Every Hand_L / Hand_R holds its X channel (its roll about the bone) at
        # 5.4 degrees: the median over the 779 clips is 5.29 / 5.41, 96% / 98%
        # of them within 1 degree of it, 0.05 degrees of spread within a clip
        # (the forearm twists by 7). A solver's constant: as motion it would
        # turn every generated palm by it on rigs whose hands carry the twist.
        held_twist={"left_wrist": 5.4, "right_wrist": 5.4},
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


class ChannelDecoder:
    """BVH channel rows -> local rotation matrices and translations, for one hierarchy.

    Everything that depends only on the hierarchy (which column is which joint's
    angle or position, the joints of each rotation order, the offsets) is worked
    out once: a stream decodes one frame per message, and redoing that per call
    cost more than the conversion itself (benchmarks/frame_profile.py)."""

    def __init__(self, data: BvhData) -> None:
        self.skeleton = bvh_skeleton(data)
        self.fps = data.fps
        probe = BvhData(data.joints, data.frame_time, np.zeros((0, data.motion.shape[1])))
        self._rot_cols, self._rot_joints, self._rot_slots, self._pos_cols, self._pos_joints, self._pos_axes = \
            probe._layout()
        self._offsets = data.offsets
        # One conversion per rotation order (rigs use one or two), not per joint.
        self._groups = [(order, np.asarray(joints)) for order, joints in _joints_by_order(data).items()]

    def decode(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(T, C) channel values -> (T, J, 3, 3) local rotations, (T, J, 3) local translations."""
        values = np.asarray(values, dtype=np.float64)
        T, J = values.shape[0], len(self._offsets)
        deg = np.zeros((T, J, 3))
        deg[:, self._rot_joints, self._rot_slots] = values[:, self._rot_cols]
        rots = np.empty((T, J, 3, 3))
        for order, joints in self._groups:
            rots[:, joints] = rot.euler_to_matrix(np.radians(deg[:, joints]), order) if order else np.eye(3)
        pos = np.repeat(self._offsets[None], T, axis=0)
        pos[:, self._pos_joints, self._pos_axes] = values[:, self._pos_cols]
        return rots, pos

    def motion(self, values: np.ndarray) -> Motion:
        rots, pos = self.decode(values)
        return Motion(self.skeleton, rots, pos, self.fps)


def bvh_to_motion(data: BvhData) -> Motion:
    """Local rotation matrices and translations of a BVH clip (its own skeleton)."""
    return ChannelDecoder(data).motion(data.motion)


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
    rolls: dict[str, float] = field(default_factory=dict)  # limb top joint -> roll (rad) about its bone, see module docstring

    @cached_property
    def template_sources(self) -> tuple[list[int], list[int], np.ndarray]:
        """What :func:`to_template` reads, fixed by the rig: the template joints it maps, the
        source joint each takes its orientation from (an elbow: :func:`forearm_carrier`) and
        each one's alignment transposed, (M, 3, 3)."""
        mapped = [j for j, n in enumerate(TEMPLATE.names) if n in self.mapping]
        src = [self.mapping[TEMPLATE.names[j]] for j in mapped]
        carriers = [forearm_carrier(self, TEMPLATE.names[j][:-6]) if TEMPLATE.names[j].endswith("_elbow") else s
                    for j, s in zip(mapped, src)]
        return mapped, carriers, np.asarray(self.align)[src].transpose(0, 2, 1)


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


def tpose_alignment(skel: Skeleton, mapping: dict[str, int], world: np.ndarray,
                    rolls: dict[str, float] | None = None) -> np.ndarray:
    """Global orientation of every source joint with the rig posed in the
    template's T-pose, in the template world (see module docstring).
    ``rolls``: template joint -> angle (rad) by which that joint, and with it
    everything below, is rolled about its template bone direction."""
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
            g, bone = _aligned(skel, j, t_name, g, mapping, mapped, zero_pos)
            if rolls and t_name in rolls:
                g = _roll(_bone_axis(t_name) if bone is None else bone, rolls[t_name]) @ g
        g_rot[j] = g
    return g_rot


_TEMPLATE_REST_POS = forward_kinematics(TEMPLATE.parents, rot.identity((len(TEMPLATE),)), TEMPLATE.offsets)[1]


def _template_dir(t_name: str, child_t: str) -> np.ndarray:
    return _TEMPLATE_REST_POS[TEMPLATE.index(child_t)] - _TEMPLATE_REST_POS[TEMPLATE.index(t_name)]


def _aligned(skel, j, t_name, g, mapping, mapped, zero_pos) -> tuple[np.ndarray, np.ndarray | None]:
    """The joint's aligned global, and the unit template direction its bone was
    put on (None where it kept its parent's frame)."""
    # zero-pose vectors are in the source root frame; j's zero-pose global is
    # identity relative to the root, so (zero_pos[c] - zero_pos[j]) is already
    # in j's frame as long as every joint on the way keeps its zero-pose local.
    def vec(c: int) -> np.ndarray:
        return zero_pos[c] - zero_pos[j]

    two = {"pelvis": ("spine1", "left_hip", "right_hip"), "spine3": ("neck", "left_collar", "right_collar")}
    if t_name in two:
        up_t, l_t, r_t = two[t_name]
        up_t = next((n for n in (up_t, "spine2", "spine3", "neck", "head") if _first_mapped(skel, j, mapping, (n,)) is not None), None)
        if up_t is not None and l_t in mapping and r_t in mapping:
            up = g @ vec(mapping[up_t])
            left = g @ (vec(mapping[l_t]) - vec(mapping[r_t]))
            frame = rot.frame_from_two_vectors(up, left, primary_axis=1, secondary_axis=0)
            # ... onto the template's own two directions (its spine leans 5.7 degrees).
            frame_t = rot.frame_from_two_vectors(_template_dir(t_name, up_t), _template_dir(l_t, r_t) * -1.0,
                                                 primary_axis=1, secondary_axis=0)
            return frame_t @ frame.T @ g, None
    if t_name.endswith("_wrist"):
        palm = _palm_aligned(skel, j, t_name, g, mapping, vec)
        if palm is not None:
            return palm, None
    child_t = _template_child(t_name)
    if child_t is None:
        return g, None
    child_s = mapping.get(child_t)
    if child_s is None or not _is_below(skel, j, child_s):
        child_s = _descendant_of(skel, j, mapped)
        # A rig that skips a template joint (Bandai has no spine2): aim at the
        # template joint the rig's next one stands for.
        found = next((t for t, s in mapping.items() if s == child_s), None)
        if found is not None and _is_below(TEMPLATE, TEMPLATE.index(t_name), TEMPLATE.index(found)):
            child_t = found
    if child_s is not None:
        v = vec(child_s)
    elif skel.children(j):
        v = vec(skel.children(j)[0])
    else:
        return g, None
    if np.linalg.norm(v) < 1e-8:
        return g, None
    target = _template_dir(t_name, child_t)
    return rot.rotation_between(g @ v, target) @ g, target / np.linalg.norm(target)


def _palm_vectors(side: str, vec) -> tuple[np.ndarray, np.ndarray] | None:
    """Wrist -> middle knuckle and the knuckle line index -> pinky (ring if no
    pinky), from ``vec(name)``: None where the hand lacks those fingers."""
    middle, index = vec(f"{side}_middle1"), vec(f"{side}_index1")
    little = vec(f"{side}_pinky1")
    little = vec(f"{side}_ring1") if little is None else little
    if middle is None or index is None or little is None:
        return None
    return middle, index - little


def _palm_aligned(skel, j, t_name, g, mapping, vec) -> np.ndarray | None:
    side = t_name.split("_")[0]

    def source_vec(name: str) -> np.ndarray | None:
        s = mapping.get(name)
        return vec(s) if s is not None and _is_below(skel, j, s) else None

    def template_vec(name: str) -> np.ndarray:
        return _TEMPLATE_REST_POS[TEMPLATE.index(name)] - _TEMPLATE_REST_POS[TEMPLATE.index(t_name)]

    src, tmpl = _palm_vectors(side, source_vec), _palm_vectors(side, template_vec)
    if src is None or min(np.linalg.norm(src[0]), np.linalg.norm(np.cross(*src))) < 1e-8:
        return None
    # The swing puts the middle finger on the template's; the palm says how far
    # to roll about it.
    swung = rot.rotation_between(g @ src[0], tmpl[0]) @ g
    frame_s = rot.frame_from_two_vectors(swung @ src[0], swung @ src[1], primary_axis=0, secondary_axis=2)
    frame_t = rot.frame_from_two_vectors(tmpl[0], tmpl[1], primary_axis=0, secondary_axis=2)
    roll = rot.matrix_to_axis_angle(frame_t @ frame_s.T)
    axis = tmpl[0] / np.linalg.norm(tmpl[0])
    return _roll(axis, snap_roll(float(roll @ axis))) @ swung


def snap_roll(angle: float) -> float:
    """A roll (rad) within SNAP_DEG of a multiple of 90 degrees, as that multiple."""
    k = round(angle / (np.pi / 2))
    return k * np.pi / 2 if abs(angle - k * np.pi / 2) < np.radians(SNAP_DEG) else angle


def _roll(axis: np.ndarray, angle: float) -> np.ndarray:
    return rot.axis_angle_to_matrix(np.asarray(axis, dtype=np.float64) * angle)


def _bone_axis(t_name: str) -> np.ndarray:
    """A template joint's bone direction in the T-pose: toward its child, or for
    an end joint (the head) on from its parent."""
    child = _template_child(t_name)
    if child is None:
        d = -_template_dir(t_name, TEMPLATE.names[TEMPLATE.parents[TEMPLATE.index(t_name)]])
    else:
        d = _template_dir(t_name, child)
    return d / np.linalg.norm(d)


def _hinge_axis_template(hinge: str) -> np.ndarray:
    """The template's flexion axis of an elbow or knee, in its upper joint's frame
    (= world, in the T-pose): the upper bone crossed with where the lower bends."""
    upper, _, toward = HINGES[hinge]
    n = np.cross(_bone_axis(upper), toward)
    return n / np.linalg.norm(n)


MIN_MEASURE_FRAMES = 10  # fewer frames say nothing about how a rig moves


def measure_hinge(g: np.ndarray, p: np.ndarray, mapping: dict[str, int], hinge: str) -> np.ndarray | None:
    """A hinge's flexion axis in the rig's upper-limb frame, from the clip's
    global rotations ``g`` and positions ``p`` (source FK): the mean of (upper
    bone x lower bone), which points along the axis whenever the limb bends one
    way. None when the clip cannot tell: the limb held (nearly) straight, or
    bends that do not share an axis."""
    upper, lower, _ = HINGES[hinge]
    if any(t not in mapping for t in (upper, hinge, lower)):
        return None
    a, b, c = mapping[upper], mapping[hinge], mapping[lower]
    g_t = rot.transpose(g[:, a])
    u = np.einsum("tij,tj->ti", g_t, p[:, b] - p[:, a])
    d = np.einsum("tij,tj->ti", g_t, p[:, c] - p[:, b])
    u /= np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-9)
    d /= np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
    cross = np.cross(u, d)
    mean = cross.mean(axis=0)
    size = float(np.linalg.norm(mean))
    # About 6 degrees of mean bend, 80% of it about one axis.
    if size < 0.1 or size < 0.8 * float(np.linalg.norm(cross, axis=-1).mean()):
        return None
    return mean / size


def rest_rolls(source: Motion, rig: RigMap, mapping: dict[str, int], world: np.ndarray) -> tuple[dict[str, float], np.ndarray]:
    """Roll (rad) per template joint, about its bone, that the rest pose leaves
    out (module docstring): each limb's from its hinge, applied at the limb's
    top (collar or hip), and each spine joint's from where it faces. What the
    rig map does not state is measured from ``source``'s frames; a roll that
    is neither stated nor measurable stays the rest pose's. Returns the rolls
    and the alignment (:func:`tpose_alignment`) they give."""
    rolls: dict[str, float] = {}
    align = tpose_alignment(source.skeleton, mapping, world)
    # The stated axes in this file's joint frames: turned from the preset's world into this one.
    turn = np.eye(3) if rig.axes_up is None else rot.rotation_between(np.asarray(rig.axes_up, dtype=np.float64),
                                                                        world.T @ np.array([0.0, 1.0, 0.0]))
    hinges = {k: turn @ np.asarray(v, dtype=np.float64) for k, v in rig.hinges.items()}
    facing = {k: turn @ np.asarray(v, dtype=np.float64) for k, v in rig.facing.items()}
    g, p = source.fk() if source.num_frames >= MIN_MEASURE_FRAMES else (None, None)
    for hinge, (upper, _, _) in HINGES.items():
        if upper not in mapping:
            continue
        measured = None if g is None else measure_hinge(g, p, mapping, hinge)
        n_src = _trusted(hinges.get(hinge), measured, align[mapping[upper]].T @ _bone_axis(upper))
        if n_src is None:
            continue
        angle = _roll_onto(align[mapping[upper]] @ n_src, _hinge_axis_template(hinge), _bone_axis(upper))
        if angle:
            top = next(t for t in _LIMB_TOP[hinge] if t in mapping and (t == upper or _is_below(
                source.skeleton, mapping[t], mapping[upper])))
            rolls[top] = angle
    aligned_with = {}  # the rolls `align` was computed with
    for t in SPINE:  # top down: each sees the rolls above it
        if t not in mapping or t == "spine3" and t not in facing and _is_two_vector(source.skeleton, t, mapping):
            continue
        if aligned_with != rolls:
            align, aligned_with = tpose_alignment(source.skeleton, mapping, world, rolls), dict(rolls)
        # Where a character looks is behaviour, not the rig (a walk sideways turns the head
        # 80 degrees): a stated facing stands; only an unstated one is measured.
        stated = facing.get(t)
        forward = stated if stated is not None else None if g is None else measure_facing(g, mapping, world, align, t)
        if forward is None:
            continue
        angle = _roll_onto(align[mapping[t]] @ forward, _FORWARD, _bone_axis(t))
        # Measured, only a rig convention counts (a multiple of 90 degrees): a
        # smaller twist is how the clip stands.
        if angle and (stated is not None or np.isclose(angle, round(angle / (np.pi / 2)) * np.pi / 2)):
            rolls[t] = rolls.get(t, 0.0) + angle
    for t, deg in rig.held_twist.items():
        if t in mapping:  # about the wrist's own bone: +X on the left, -X on the right
            rolls[t] = rolls.get(t, 0.0) + np.radians(deg) * float(np.sign(_bone_axis(t)[0]))
    if aligned_with != rolls:
        align = tpose_alignment(source.skeleton, mapping, world, rolls)
    return rolls, align


TRUSTED_DEG = 45.0  # a stated hinge further than this from the clip's measured one is not this file's


def _trusted(stated: np.ndarray | None, measured: np.ndarray | None, bone: np.ndarray) -> np.ndarray | None:
    """The hinge axis to use: the stated one, unless the clip's motion shows another
    (further than TRUSTED_DEG, compared off ``bone``, the joint's bone axis in its own
    frame, about which they roll it): then the file's joint frames are not the ones
    the axis was stated in, and the measured hinge, which is geometry, wins. Where
    the clip cannot tell (a limb held straight), the stated axis stands."""
    if stated is None:
        return measured
    if measured is not None:
        a, b = (v - (v @ bone) * bone for v in (stated, np.asarray(measured, dtype=np.float64)))
        na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
        if na > 1e-6 and nb > 1e-6 and float(a @ b) / (na * nb) < np.cos(np.radians(TRUSTED_DEG)):
            return measured
    return stated


def _roll_onto(v: np.ndarray, ref: np.ndarray, axis: np.ndarray) -> float:
    """The roll about ``axis`` taking ``v`` onto ``ref`` (both projected off the
    axis), snapped (:func:`snap_roll`); 0 where ``v`` runs along the axis."""
    v = v - (v @ axis) * axis
    if np.linalg.norm(v) < 1e-6:
        return 0.0
    return snap_roll(float(np.arctan2(np.cross(v, ref) @ axis, v @ ref)))


def _is_two_vector(skel: Skeleton, t: str, mapping: dict[str, int]) -> bool:
    # The chest's own frame comes from its neck and collars (see _aligned).
    return all(k in mapping for k in ("left_collar", "right_collar")) and _first_mapped(
        skel, mapping[t], mapping, ("neck", "head")) is not None


def measure_facing(g: np.ndarray, mapping: dict[str, int], world: np.ndarray, align: np.ndarray,
                   t: str) -> np.ndarray | None:
    """The axis of the source joint mapped to ``t`` that points where the pelvis
    faces, averaged over the clip's global rotations ``g`` (in that joint's
    frame): None when the joint does not face one way."""
    if "pelvis" not in mapping:
        return None
    from handprior_runtime.core.features import facing_rotation  # features builds on this module's output

    pelvis = world @ g[:, mapping["pelvis"]] @ align[mapping["pelvis"]].T
    forward = facing_rotation(pelvis)[:, :, 2] @ world  # the source world's forward, per frame
    local = np.einsum("tji,tj->ti", g[:, mapping[t]], forward).mean(axis=0)
    return local / np.linalg.norm(local) if np.linalg.norm(local) > 0.5 else None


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
    rolls, align = rest_rolls(source, rig, mapping, world)
    return Retargeter(
        source=source.skeleton,
        rig=rig,
        mapping=mapping,
        world=world,
        align=align,
        scale=_scale(source.skeleton, mapping),
        has_fingers=has_fingers,
        rolls=rolls,
    )


# --- transfer -------------------------------------------------------------------


def to_template(source: Motion, rt: Retargeter) -> Motion:
    """Retarget a clip onto the template. Template joints the rig lacks keep
    an identity local rotation (so they follow their parent)."""
    g_src = source.global_rotations()
    T = source.num_frames
    g_t = np.zeros((T, len(TEMPLATE), 3, 3))
    # Mapped joints in one batched product (a stream converts a few frames per
    # window, where a loop over the template's joints cost more than the math).
    mapped, carriers, align_t = rt.template_sources
    g_t[:, mapped] = rt.world @ g_src[:, carriers] @ align_t
    for j, p in enumerate(TEMPLATE.parents):  # parents first: an unmapped joint follows its parent
        if TEMPLATE.names[j] not in rt.mapping:
            g_t[:, j] = g_t[:, p] if p >= 0 else np.eye(3)
    local = global_to_local(TEMPLATE.parents, g_t)
    pos = np.broadcast_to(TEMPLATE.offsets, (T, len(TEMPLATE), 3)).copy()
    pelvis = joint_position(source.skeleton.parents, g_src, source.positions, rt.mapping["pelvis"])
    pos[:, 0] = (pelvis @ rt.world.T) * rt.scale
    return Motion(TEMPLATE, local, pos, source.fps)


def forearm_carrier(rt: Retargeter, side: str) -> int:
    """The source joint whose orientation the template's ``side`` elbow takes:
    the joint the hand hangs from when it is a twist bone below the mapped
    forearm, else the forearm (module docstring)."""
    forearm, wrist = rt.mapping[f"{side}_elbow"], rt.mapping.get(f"{side}_wrist")
    parent = -1 if wrist is None else int(rt.source.parents[wrist])
    return parent if parent != forearm and parent >= 0 and _is_below(rt.source, forearm, parent) else forearm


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
        align=tpose_alignment(src.skeleton, mapping, rt.world, rt.rolls),
        scale=rt.scale,
        has_fingers=True,
        rolls=rt.rolls,
    )
    return out, rt2


def to_source(template: Motion, source: Motion, rt: Retargeter, joints: list[str] | tuple[str, ...]) -> Motion:
    """Write the given template joints back onto the source clip: their rotations
    (and, if ``pelvis`` is among them, the root translation). Every other joint
    keeps its original channels, so completing hands leaves the body untouched."""
    g_t = template.global_rotations()
    g_s = source.global_rotations()
    parents_s = rt.source.parents
    pelvis_parent = parents_s[rt.mapping["pelvis"]] if "pelvis" in joints else -1
    if pelvis_parent >= 0:  # where the written root translation hangs from, before anything moves
        p_parent = joint_position(parents_s, g_s, source.positions, pelvis_parent)
    rots = source.rotations.copy()
    pos = source.positions.copy()
    targets = {rt.mapping[t]: TEMPLATE.index(t) for t in joints if t in rt.mapping}
    is_target = np.zeros(len(rt.source), bool)
    is_target[list(targets)] = True
    # Joints whose global changes: the targets and everything below them. The rest keep
    # the source's globals (a stream writes the hands only: the body's levels are skipped).
    moved = is_target.copy()
    for j, p in enumerate(parents_s):  # parents first
        moved[j] |= p >= 0 and moved[p]
    tmpl = np.zeros(len(rt.source), int)
    tmpl[list(targets)] = list(targets.values())
    align = np.asarray(rt.align)
    # Depth by depth, parents first (one batched product per level, not one per
    # joint): a target takes its new global, every other moved joint's global is
    # recomputed from its (possibly new) parent; roots that are targets keep theirs.
    roots = [s for s in targets if parents_s[s] < 0]
    for s in roots:
        g_s[:, s] = rots[:, s] = rt.world.T @ g_t[:, targets[s]] @ align[s]
    for level, parents in depth_levels(parents_s):
        tg = is_target[level]
        if tg.any():
            js, ps = level[tg], parents[tg]
            g_s[:, js] = rt.world.T @ g_t[:, tmpl[js]] @ align[js]
            rots[:, js] = rot.transpose(g_s[:, ps]) @ g_s[:, js]
        follow = ~tg & moved[level]
        if follow.any():
            g_s[:, level[follow]] = g_s[:, parents[follow]] @ rots[:, level[follow]]
    if "pelvis" in joints:
        world_pos = (template.positions[:, 0] / rt.scale) @ rt.world  # the template's pelvis is its root
        if pelvis_parent >= 0:
            world_pos = np.einsum("tji,tj->ti", g_s[:, pelvis_parent], world_pos - p_parent)
        pos[:, rt.mapping["pelvis"]] = world_pos
    return Motion(source.skeleton, rots, pos, source.fps)


# --- resampling -------------------------------------------------------------------


def resample(motion: Motion, fps: float = MODEL_FPS) -> Motion:
    """Resample to ``fps``: slerp for rotations, linear for translations."""
    # BVH frame times are written with ~7 digits (0.0333333): treat 1e-4
    # relative as the same rate rather than dropping a frame to rounding.
    if abs(motion.fps - fps) < 1e-4 * fps or motion.num_frames < 2:
        return Motion(motion.skeleton, motion.rotations, motion.positions, fps)
    from handprior_runtime.core.interpolation import interpolate

    duration = (motion.num_frames - 1) / motion.fps
    n_out = int(np.floor(duration * fps + 1e-6)) + 1
    t = np.arange(n_out) / fps * motion.fps
    R, pos = interpolate(t, motion.num_frames, motion.rotations, motion.positions)
    return Motion(motion.skeleton, R, pos, fps)


# --- convenience ---------------------------------------------------------------------


def load_motion(path: str | Path, rig: str | RigMap | None = None) -> tuple[Motion, Retargeter, BvhData]:
    """Read a BVH clip, retarget it onto the template and resample to 30 FPS."""
    data = read_bvh(path)
    src = bvh_to_motion(data)
    rig_map = rig if isinstance(rig, RigMap) else get_rig(rig, data.names)
    rt = build_retargeter(src, rig_map)
    return resample(to_template(src, rt)), rt, data
