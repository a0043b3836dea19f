"""Settings, the operator and the panel (3D Viewport > Sidebar > handprior).

No ``from __future__ import annotations`` here: Blender reads the property
annotations of a PropertyGroup as objects."""

import threading
import traceback

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty, StringProperty

from . import keys
from .completion import (
    OPTIONS,
    CompletionError,
    Controls,
    Options,
    build_request,
    check_answer,
    complete_local,
    complete_remote,
    find_python,
    motion_rows,
    read_rig_map,
)

CONTROL_GUIDANCE = OPTIONS["control_guidance"]

RIGS = [
    ("auto", "Detect", "Recognise the rig by its bone names (Bandai-Namco, Mixamo, SMPL-X)"),
    ("bandai", "Bandai-Namco", "Bandai-Namco-Research-Motiondataset bone names"),
    ("mixamo", "Mixamo", "Mixamo bone names, with or without the mixamorig: prefix"),
    ("smplx", "SMPL-X", "SMPL-X joint names"),
    ("map", "Rig map file", "A JSON file mapping template joints to this armature's bones"),
]


class HandpriorSettings(bpy.types.PropertyGroup):
    source: EnumProperty(name="Hands from", items=[
        ("server", "Server", "A running `handprior serve` (REST)"),
        ("local", "Local package", "handprior installed in a Python environment on this machine"),
    ], default="server")
    server_url: StringProperty(name="Server", default="http://127.0.0.1:8000",
                               description="The address of `handprior serve`")
    api_key: StringProperty(name="API key", subtype="PASSWORD", default="",
                            description="The server's HANDPRIOR_API_KEY, if it has one")
    python: StringProperty(name="handprior Python", subtype="FILE_PATH", default="",
                           description="The python of the environment with handprior installed "
                                       "(empty: the one the `handprior` command on PATH uses)")
    rig: EnumProperty(name="Rig", items=RIGS, default="auto")
    rig_map: StringProperty(name="Rig map", subtype="FILE_PATH", default="",
                            description="JSON: template joint -> bone name, e.g. {\"left_wrist\": \"hand.L\", ...}")
    steps: IntProperty(name="Steps", default=OPTIONS["steps"]["default"], min=OPTIONS["steps"]["lo"],
                       max=OPTIONS["steps"]["hi"], description="Sampler steps per window")
    guidance: FloatProperty(name="Guidance", default=OPTIONS["guidance"]["default"], min=OPTIONS["guidance"]["lo"],
                            max=OPTIONS["guidance"]["hi"], description="Classifier-free guidance scale")
    # Blender's IntProperty is 32-bit; handprior's seeds go to 63 bits.
    seed: IntProperty(name="Seed", default=OPTIONS["seed"]["default"], min=OPTIONS["seed"]["lo"],
                      max=min(OPTIONS["seed"]["hi"], 2**31 - 1), description="Same seed, same hands")
    sampler: EnumProperty(name="Sampler", items=[(c, c.upper(), "") for c in OPTIONS["sampler"]["choices"]],
                          default=OPTIONS["sampler"]["default"])
    commit: IntProperty(name="Window", default=OPTIONS["commit"]["default"], min=OPTIONS["commit"]["lo"],
                        max=OPTIONS["commit"]["hi"], description="Frames kept per generated window (45: the paper's)")
    # Controls (handprior's control adapters; the server's hello lists what it serves).
    use_fist: BoolProperty(name="Fist", default=False, description="Control the fist tightness")
    fist: FloatProperty(name="Tightness", default=0.5, min=0.0, max=1.0, subtype="FACTOR",
                        description="0: the data's most open hands, 1: its tightest fists")
    use_spread: BoolProperty(name="Spread", default=False, description="Control the finger spread")
    spread: FloatProperty(name="Spread", default=0.5, min=0.0, max=1.0, subtype="FACTOR",
                          description="0: fingers together, 1: spread wide")
    prompt: StringProperty(name="Text", default="",
                           description="A prompt naming the hands' behaviour, e.g. 'clenches both hands into "
                                       "fists' (needs a server with the text extra)")
    use_control_guidance: BoolProperty(name="Control guidance", default=False,
                                       description="Set the controls' guidance (off: the server's default for "
                                                   "the kind of control)")
    control_guidance: FloatProperty(name="Scale", default=CONTROL_GUIDANCE["default"]["attribute"],
                                    min=CONTROL_GUIDANCE["lo"], max=CONTROL_GUIDANCE["hi"],
                                    description=CONTROL_GUIDANCE["doc"])
    progress: FloatProperty(name="Progress", default=0.0, min=0.0, max=1.0, subtype="FACTOR")
    status: StringProperty(name="Status", default="")


def _options(s: HandpriorSettings) -> Options:
    return Options(steps=s.steps, guidance=s.guidance, seed=s.seed, sampler=s.sampler, commit=s.commit)


def _controls(s: HandpriorSettings) -> Controls:
    return Controls(fist=s.fist if s.use_fist else None, spread=s.spread if s.use_spread else None,
                    text=s.prompt, guidance=s.control_guidance if s.use_control_guidance else None)


def _asker(s: HandpriorSettings):
    """The blocking part as a function of the request, with the settings read now
    (on the main thread: a worker thread must not touch Blender's data)."""
    if s.source == "local":
        python = find_python(bpy.path.abspath(s.python) if s.python else "")
        return lambda request: complete_local(python, request)
    url, key = s.server_url, s.api_key
    return lambda request: complete_remote(url, request, api_key=key)


class HANDPRIOR_OT_complete_hands(bpy.types.Operator):
    """Generate wrist and finger motion for the selected armature's action (body keys stay as they are)"""

    bl_idname = "handprior.complete_hands"
    bl_label = "Complete Hands"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        return obj is not None and obj.type == "ARMATURE" and obj.animation_data is not None \
            and obj.animation_data.action is not None

    # Steps shared by the blocking (background, scripts) and the modal (UI) runs.
    def _prepare(self, context):
        s = context.scene.handprior
        obj = context.active_object
        self._set(context, 0.05, "exporting the action")
        bvh = keys.export_bvh(context, obj)
        joint_map = read_rig_map(bpy.path.abspath(s.rig_map)) if s.rig == "map" else None
        if s.rig == "map" and not s.rig_map:
            raise CompletionError("choose a rig map file, or a rig preset")
        request = build_request(bvh, s.rig, joint_map, _options(s), _controls(s))
        self._frames = len(motion_rows(bvh)[1])
        self._start = keys.frame_range(obj)[0]
        self._obj = obj
        where = "the local package" if s.source == "local" else s.server_url
        self._set(context, 0.15, f"completing {self._frames} frames with {where}")
        return request

    def _apply(self, context, answer: dict) -> None:
        check_answer(answer, self._frames)
        added = keys.add_bones(context, self._obj, answer["hand_joints"])
        self._set(context, 0.85, "writing keyframes")
        n = keys.write_keys(self._obj, answer["hand_joints"], answer["rotations"], self._start,
                            progress=lambda f: self._set(context, 0.85 + 0.15 * f, None))
        msg = f"handprior: keyed {n} hand bones over {self._frames} frames" + (
            f", added {len(added)} finger bones" if added else "")
        self._set(context, 1.0, msg)
        self.report({"INFO"}, msg)

    def _set(self, context, progress, status):
        s = context.scene.handprior
        s.progress = progress
        if status is not None:
            s.status = status
        wm = context.window_manager
        if hasattr(self, "_wm_progress"):
            wm.progress_update(progress)
        for area in getattr(context.screen, "areas", ()):
            area.tag_redraw()

    def _fail(self, context, exc: BaseException) -> set:
        if isinstance(exc, CompletionError):
            msg = str(exc)
        else:  # a bug: say what and where in the report, keep the details in the console
            traceback.print_exc()
            msg = f"{type(exc).__name__}: {exc} (details in the system console)"
        context.scene.handprior.status = f"error: {msg}"
        context.scene.handprior.progress = 0.0
        self.report({"ERROR"}, f"handprior: {msg}")
        return {"CANCELLED"}

    def execute(self, context):
        try:
            request = self._prepare(context)
            answer = _asker(context.scene.handprior)(request)
            self._apply(context, answer)
        except Exception as exc:
            return self._fail(context, exc)
        return {"FINISHED"}

    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        try:
            request = self._prepare(context)
            ask = _asker(context.scene.handprior)
        except Exception as exc:
            return self._fail(context, exc)
        self._result = {}

        def work() -> None:
            try:
                self._result["answer"] = ask(request)
            except Exception as exc:  # handed to the main thread, reported there
                self._result["error"] = exc

        self._thread = threading.Thread(target=work, daemon=True)
        self._thread.start()
        wm = context.window_manager
        wm.progress_begin(0.0, 1.0)
        self._wm_progress = True
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type != "TIMER" or self._thread.is_alive():
            return {"PASS_THROUGH"}
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        try:
            if "error" in self._result:
                return self._fail(context, self._result["error"])
            try:
                self._apply(context, self._result["answer"])
            except Exception as exc:
                return self._fail(context, exc)
            return {"FINISHED"}
        finally:
            wm.progress_end()


class HANDPRIOR_PT_panel(bpy.types.Panel):
    bl_label = "handprior"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "handprior"

    def draw(self, context):
        s = context.scene.handprior
        col = self.layout.column()
        col.prop(s, "source", expand=True)
        if s.source == "server":
            col.prop(s, "server_url")
            col.prop(s, "api_key")
        else:
            col.prop(s, "python")
        col.prop(s, "rig")
        if s.rig == "map":
            col.prop(s, "rig_map")
        box = col.box()
        box.label(text="Sampler")
        box.prop(s, "steps")
        box.prop(s, "guidance")
        box.prop(s, "seed")
        box.prop(s, "sampler")
        box.prop(s, "commit")
        box = col.box()
        box.label(text="Controls")
        for use, value in (("use_fist", "fist"), ("use_spread", "spread")):
            row = box.row()
            row.prop(s, use)
            sub = row.row()
            sub.enabled = getattr(s, use)
            sub.prop(s, value, text="")
        box.prop(s, "prompt")
        row = box.row()
        row.prop(s, "use_control_guidance")
        sub = row.row()
        sub.enabled = s.use_control_guidance
        sub.prop(s, "control_guidance", text="")
        col.operator(HANDPRIOR_OT_complete_hands.bl_idname, icon="VIEW_PAN")
        if s.status:
            col.prop(s, "progress", text="")
            col.label(text=s.status, icon="ERROR" if s.status.startswith("error") else "INFO")


CLASSES = (HandpriorSettings, HANDPRIOR_OT_complete_hands, HANDPRIOR_PT_panel)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.handprior = PointerProperty(type=HandpriorSettings)


def unregister() -> None:
    del bpy.types.Scene.handprior
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
