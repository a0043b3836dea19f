"""The Blender side: the armature's action out as BVH (Blender's own exporter), the
completed hands back in as bones and keyframes. Works with Blender 3.4's API and
with 4.4+ slotted actions (5.x has no ``Action.fcurves``).

Conventions (those of Blender's BVH exporter, io_anim_bvh): a joint's BVH rotation
R is its pose change from rest in armature axes, relative to its parent's, so a
bone whose rest orientation in armature space is B gets the pose-space rotation
``B^-1 R B`` (its ``matrix_basis``) whatever its parent does; BVH offsets are
``head_local`` differences in armature space.
"""

from __future__ import annotations

import os
import tempfile

import bpy
from mathutils import Quaternion, Vector

# --- frames and fcurves --------------------------------------------------------------------


def frame_range(obj) -> tuple[int, int]:
    action = obj.animation_data.action
    start, end = action.frame_range
    return int(round(start)), int(round(end))


def _channelbag(obj):
    """The slot's channel bag of a 4.4+ (slotted) action, None on older Blenders."""
    anim = obj.animation_data
    slot = getattr(anim, "action_slot", None)
    if slot is None or not hasattr(anim.action, "layers"):
        return None
    from bpy_extras import anim_utils

    return anim_utils.action_ensure_channelbag_for_slot(anim.action, slot)


def fcurves(obj):
    """The F-curve collection of the object's action (its slot's channel bag on 4.4+)."""
    bag = _channelbag(obj)
    return bag.fcurves if bag is not None else obj.animation_data.action.fcurves


def snapshot(obj) -> dict:
    """(data path, index) -> keyframe (frame, value) pairs of every F-curve."""
    out = {}
    for fc in fcurves(obj):
        co = [0.0] * (2 * len(fc.keyframe_points))
        fc.keyframe_points.foreach_get("co", co)
        out[(fc.data_path, fc.array_index)] = co
    return out


# --- out: the action as BVH ----------------------------------------------------------------------


def export_bvh(context, obj) -> str:
    """The armature's action as BVH text, written by Blender's own exporter."""
    if not hasattr(bpy.ops.export_anim, "bvh"):
        import addon_utils

        addon_utils.enable("io_anim_bvh", default_set=False)
    start, end = frame_range(obj)
    fd, path = tempfile.mkstemp(suffix=".bvh", prefix="handprior-")
    os.close(fd)
    try:
        with context.temp_override(active_object=obj, object=obj, selected_objects=[obj],
                                   selected_editable_objects=[obj]):
            bpy.ops.export_anim.bvh(filepath=path, check_existing=False, frame_start=start, frame_end=end,
                                    rotate_mode="NATIVE", root_transform_only=False)
        with open(path, encoding="utf-8") as f:
            return f.read()
    finally:
        os.remove(path)


# --- in: hand bones and keyframes -------------------------------------------------------------


def add_bones(context, obj, hand_joints: list[dict]) -> list[str]:
    """Add the joints the armature lacks (``added``), where the server says: under
    their parent, at its head plus their offset. Returns the names added."""
    new = [h for h in hand_joints if h.get("added") and h["name"] not in obj.data.bones]
    if not new:
        return []
    heads = {b.name: Vector(b.head_local) for b in obj.data.bones}
    for h in new:
        heads[h["name"]] = heads[h["parent"]] + Vector(h["offset"])
    children: dict[str, list[str]] = {}
    for h in new:
        children.setdefault(h["parent"], []).append(h["name"])
    previous_mode = obj.mode
    with context.temp_override(active_object=obj, object=obj, selected_objects=[obj]):
        bpy.ops.object.mode_set(mode="EDIT")
        try:
            bones = obj.data.edit_bones
            for h in new:
                eb = bones.new(h["name"])
                eb.head = heads[h["name"]]
                kids = children.get(h["name"])
                if h.get("end_site"):
                    tip = Vector(h["end_site"])
                elif kids:
                    tip = heads[kids[0]] - heads[h["name"]]
                else:
                    tip = Vector(h["offset"]) * 0.5
                if tip.length < 1e-6:
                    tip = Vector((0.0, 0.0, 0.01))
                eb.tail = eb.head + tip
                eb.parent = bones[h["parent"]]
                eb.use_connect = False
        finally:
            bpy.ops.object.mode_set(mode="OBJECT" if previous_mode == "EDIT" else previous_mode)
    return [h["name"] for h in new]


def write_keys(obj, hand_joints: list[dict], rotations: list, start: int, progress=None) -> int:
    """Key every hand joint's rotation at every frame (its old rotation keys are
    replaced; no other F-curve is touched). Returns the number of bones keyed."""
    bag = _channelbag(obj)
    curves = bag.fcurves if bag is not None else obj.animation_data.action.fcurves
    frames = [float(start + k) for k in range(len(rotations))]
    for i, h in enumerate(hand_joints):
        name = h["name"]
        pbone = obj.pose.bones[name]
        B = obj.data.bones[name].matrix_local.to_3x3()
        B_inv = B.inverted()
        mode = pbone.rotation_mode
        values = []  # per frame, the channel values
        prev_q, prev_e = None, None
        for frame in rotations:
            w, x, y, z = frame[i]
            basis = B_inv @ Quaternion((w, x, y, z)).to_matrix() @ B
            q = basis.to_quaternion()
            if prev_q is not None:
                q.make_compatible(prev_q)  # no sign flips between keys
            prev_q = q
            if mode == "QUATERNION":
                values.append(tuple(q))
            elif mode == "AXIS_ANGLE":
                axis, angle = q.to_axis_angle()
                values.append((angle, *axis))
            else:
                e = q.to_euler(mode, prev_e) if prev_e is not None else q.to_euler(mode)
                prev_e = e
                values.append(tuple(e))
        prop = {"QUATERNION": "rotation_quaternion", "AXIS_ANGLE": "rotation_axis_angle"}.get(mode, "rotation_euler")
        path = f'pose.bones["{_escape(name)}"].{prop}'
        for axis in range(len(values[0])):
            old = curves.find(path, index=axis)
            if old is not None:
                curves.remove(old)
            fc = _new_fcurve(curves, bag, path, axis, name)
            fc.keyframe_points.add(len(frames))
            co = [c for f, v in zip(frames, values) for c in (f, v[axis])]
            fc.keyframe_points.foreach_set("co", co)
            for kp in fc.keyframe_points:
                kp.interpolation = "LINEAR"  # one key per frame: nothing to ease between
            fc.update()
        if progress is not None:
            progress((i + 1) / len(hand_joints))
    return len(hand_joints)


def _new_fcurve(curves, bag, path: str, index: int, group: str):
    if bag is None:
        return curves.new(path, index=index, action_group=group)  # Action.fcurves (3.4 .. 4.3)
    fc = curves.new(path, index=index)  # a slotted action's channel bag (4.4+)
    grp = bag.groups.get(group) or bag.groups.new(group)
    try:
        fc.group = grp
    except (AttributeError, TypeError):  # grouping is cosmetic (the Graph Editor's folders)
        pass
    return fc


def _escape(name: str) -> str:
    return name.replace("\\", "\\\\").replace('"', '\\"')

