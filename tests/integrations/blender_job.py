"""Runs inside Blender's Python (the ``bpy`` module): installs the add-on zip,
imports a BVH with Blender's own importer, completes its hands with the add-on's
operator, and writes what happened as JSON for test_blender.py to judge.

    python blender_job.py --zip ADDON.zip --bvh CLIP.bvh --out report.json --url http://127.0.0.1:PORT
                          [--local PYTHON] [--bad-url http://127.0.0.1:1] [--controls]
"""

import argparse
import json
import math
import re
import sys

import bpy


def _bvh_rotation(row, start, channels):
    from mathutils import Matrix

    m = Matrix.Identity(3)
    for k, c in enumerate(channels):
        if c.endswith("rotation"):  # intrinsic, in the order listed (BVH)
            m = m @ Matrix.Rotation(math.radians(row[start + k]), 3, c[0])
    return m.to_quaternion()


def roundtrip(source, keys) -> float:
    """The add-on's BVH -> pose conversion undoes Blender's exporter: key a copy's
    wrists and one body bone from its own exported rotations; the poses must match."""
    obj = source.copy()
    obj.data = source.data.copy()
    obj.animation_data.action = source.animation_data.action.copy()
    bpy.context.collection.objects.link(obj)
    text = keys.export_bvh(bpy.context, obj)
    names, chans = [], []
    for line in text.split("MOTION")[0].splitlines():
        t = line.split()
        if t and t[0] in ("ROOT", "JOINT"):
            names.append(t[1])
        elif t and t[0] == "CHANNELS":
            chans.append(t[2:])
    start, col = {}, 0
    for n, c in zip(names, chans):
        start[n] = (col, c)
        col += len(c)
    rows = [[float(v) for v in line.split()] for line in text.split("Frame Time:")[1].splitlines()[1:] if line.strip()]
    chosen = [n for n in names if n in ("Hand_L", "Hand_R", "LowerArm_R", "Spine", "mixamorig:LeftHand",
                                        "mixamorig:RightForeArm", "mixamorig:Spine")]
    joints = [{"name": n} for n in chosen]
    rotations = [[tuple(_bvh_rotation(row, *start[n])) for n in chosen] for row in rows]
    first = keys.frame_range(obj)[0]
    scene = bpy.context.scene
    expected = []
    for k in range(len(rows)):
        scene.frame_set(first + k)
        expected.append([obj.pose.bones[n].matrix_basis.to_quaternion() for n in chosen])
    keys.write_keys(obj, joints, rotations, first)
    worst = 0.0
    for k in range(len(rows)):
        scene.frame_set(first + k)
        for n, q in zip(chosen, expected[k]):
            worst = max(worst, q.rotation_difference(obj.pose.bones[n].matrix_basis.to_quaternion()).angle)
    return worst


def finger_bend(obj) -> float:
    """Mean rotation (rad) of the finger bones from their rest pose over the action: the
    tighter the fist, the larger."""
    bones = [b for b in obj.pose.bones if re.search("thumb|index|middle|ring|pinky", b.name, re.I)]
    first, last = (int(f) for f in obj.animation_data.action.frame_range)
    total, n = 0.0, 0
    for f in range(first, last + 1):
        bpy.context.scene.frame_set(f)
        for b in bones:
            total += b.matrix_basis.to_quaternion().angle
            n += 1
    return total / max(n, 1)


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--zip", required=True)
    p.add_argument("--bvh", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--url", required=True)
    p.add_argument("--local", default=None, help="a Python with handprior: also run the local-package mode")
    p.add_argument("--bad-url", default=None)
    p.add_argument("--controls", action="store_true", help="also complete with the fist controlled (tight / open)")
    args = p.parse_args(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:])

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.preferences.addon_install(filepath=args.zip, overwrite=True)
    bpy.ops.preferences.addon_enable(module="handprior_blender")
    from handprior_blender import keys

    report = {"blender": bpy.app.version_string, "runs": {}}
    bpy.ops.import_anim.bvh(filepath=args.bvh, update_scene_fps=True, update_scene_duration=True)
    source = bpy.context.active_object
    report["bones_before"] = sorted(b.name for b in source.data.bones)
    report["fps"] = bpy.context.scene.render.fps / bpy.context.scene.render.fps_base

    report["roundtrip_rad"] = roundtrip(source, keys)
    # (name, server, local python, fist tightness asked for)
    runs = [("server", args.url, None, None)] + ([("local", None, args.local, None)] if args.local else [])
    if args.controls:
        runs += [("server, fist 1", args.url, None, 1.0), ("server, fist 0", args.url, None, 0.0)]
        if args.local:
            runs.append(("local, fist 1", None, args.local, 1.0))
    if args.bad_url:
        runs.append(("unreachable", args.bad_url, None, None))
    for name, url, python, fist in runs:
        obj = source.copy()  # each run on its own copy of the imported armature and action
        obj.data = source.data.copy()
        obj.animation_data.action = source.animation_data.action.copy()
        bpy.context.collection.objects.link(obj)
        for o in bpy.context.view_layer.objects:
            o.select_set(o == obj)
        bpy.context.view_layer.objects.active = obj
        s = bpy.context.scene.handprior
        s.source = "local" if python else "server"
        if url:
            s.server_url = url
        if python:
            s.python = python
        s.steps, s.seed = 4, 1
        s.use_fist = fist is not None
        if fist is not None:
            s.fist = fist
        before = keys.snapshot(obj)
        run = {}
        try:
            run["result"] = sorted(bpy.ops.handprior.complete_hands())
        except RuntimeError as exc:  # an operator's ERROR report reaches a script as RuntimeError
            run["result"] = ["CANCELLED"]
            run["error"] = str(exc)
        run["status"] = s.status
        after = keys.snapshot(obj)
        run["bones_after"] = sorted(b.name for b in obj.data.bones)
        run["unchanged"] = sorted(f"{p}[{i}]" for (p, i), co in before.items() if after.get((p, i)) == co)
        run["changed"] = sorted(f"{p}[{i}]" for (p, i), co in before.items() if after.get((p, i)) != co)
        run["new"] = sorted(f"{p}[{i}]" for (p, i) in after if (p, i) not in before)
        run["curves"] = {f"{p}[{i}]": co[1::2] for (p, i), co in after.items() if (p, i) not in before
                         or after[(p, i)] != before[(p, i)]}
        run["frames"] = list(obj.animation_data.action.frame_range)
        run["finite"] = all(math.isfinite(v) for co in after.values() for v in co)
        run["finger_bend_rad"] = finger_bend(obj)
        report["runs"][name] = run
    with open(args.out, "w") as f:
        json.dump(report, f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
