"""Operators: run a step, cancel, new seed, decimate a copy, show an image, open the job folder."""

import os
import random
import traceback

import bpy
from bpy.props import BoolProperty, EnumProperty, StringProperty

from . import compat, session
from ._core import MeshRefineError
from .selection import HugeMeshError, selected_objects

STEP_ITEMS = [
    ("PREVIEW", "Preview image", "Stage 1: one image from the start-view depth and the prompt"),
    ("VIEWS", "Views", "Stage 2: six normal and colour views, and their masks"),
    ("REFINE", "Refine", "Stage 3: optimise the mesh against the six normal views"),
    ("TEXTURE", "Texture", "Texture the refined mesh from the six colour views"),
    ("ALL", "Run all", "Every stage in order"),
    (
        "REFERENCE",
        "Refine toward reference",
        "Refine the selection toward the Reference object: Blender renders its normals and masks as "
        "stage 3's targets (needs no model weights); with Texture on, also textures from its colours",
    ),
]


class MESHREFINE_OT_run(bpy.types.Operator):
    """Run MeshRefine stages on the selected objects"""

    bl_idname = "meshrefine.run"
    bl_label = "Run MeshRefine"
    bl_options = {"REGISTER"}

    step: EnumProperty(name="Step", items=STEP_ITEMS, default="ALL")
    stages: StringProperty(
        name="Stages",
        default="",
        options={"SKIP_SAVE"},
        description="Comma-separated worker stages instead of the step's (advanced)",
    )
    force: BoolProperty(
        name="Force",
        default=False,
        options={"SKIP_SAVE"},
        description="Rerun the stages even when their inputs did not change",
    )
    mode: EnumProperty(
        name="Mode",
        default="AUTO",
        options={"SKIP_SAVE"},
        items=[
            ("AUTO", "Auto", "In the background when Blender has an event loop, else blocking"),
            ("SYNC", "Blocking", "Wait for the worker (scripts, blender -b)"),
            ("ASYNC", "Background", "Return at once; a timer applies the results"),
        ],
    )

    @classmethod
    def description(cls, context, props):
        return dict((i, d) for i, _, d in STEP_ITEMS).get(props.step, cls.__doc__)

    def execute(self, context):
        try:
            run = session.begin(context, self.step, self.stages, self.force)
        except HugeMeshError as e:
            return self._fail(e.message, e.hint, "HugeMeshError")
        except MeshRefineError as e:
            return self._fail(e.message, e.hint, type(e).__name__)
        except Exception as e:  # a bug: keep the traceback in the console, a sentence in the panel
            traceback.print_exc()
            return self._fail(
                f"internal error: {type(e).__name__}: {e}", "see the system console for details", "internal"
            )
        sync = self.mode == "SYNC" or (self.mode == "AUTO" and not compat.timers_work())
        if sync:
            status = run.run_to_end()
            st = session.state()
            if status == "error":
                self.report({"ERROR"}, f"MeshRefine: {st.error}" + (f" ({st.hint})" if st.hint else ""))
                return {"CANCELLED"}
            for w in run.warnings:
                self.report({"WARNING"}, f"MeshRefine: {w}")
            self.report({"INFO"}, f"MeshRefine: {status}" + (f", {st.result_object}" if st.result_object else ""))
            return {"FINISHED"} if status == "done" else {"CANCELLED"}
        if compat.timers_work() and not bpy.app.timers.is_registered(session.tick):
            bpy.app.timers.register(session.tick, first_interval=0.1, persistent=True)
        self.report({"INFO"}, "MeshRefine started (Esc or Cancel stops it)")
        return {"FINISHED"}

    def _fail(self, message: str, hint: str, kind: str):
        session.set_error(message, hint, kind)
        self.report({"ERROR"}, f"MeshRefine: {message}" + (f" — {hint}" if hint else ""))
        return {"CANCELLED"}


class MESHREFINE_OT_cancel(bpy.types.Operator):
    """Stop the running MeshRefine job (the job folder stays consistent)"""

    bl_idname = "meshrefine.cancel"
    bl_label = "Cancel"

    @classmethod
    def poll(cls, context):
        return session.is_running()

    def execute(self, context):
        session.cancel_active()
        self.report({"INFO"}, "MeshRefine: cancelling")
        return {"FINISHED"}


class MESHREFINE_OT_new_seed(bpy.types.Operator):
    """Pick a new random seed"""

    bl_idname = "meshrefine.new_seed"
    bl_label = "New seed"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        context.scene.meshrefine.seed = random.randint(0, 2**31 - 1)
        return {"FINISHED"}


class MESHREFINE_OT_decimate_copy(bpy.types.Operator):
    """Make decimated copies of the selected meshes (a Decimate modifier on each copy) and select them"""

    bl_idname = "meshrefine.decimate_copy"
    bl_label = "Decimate a copy"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        from .selection import _count_all

        objs = [o for o in selected_objects(context) if o.type == "MESH"]
        if not objs:
            self.report({"ERROR"}, "MeshRefine: select the mesh objects to decimate")
            return {"CANCELLED"}
        depsgraph = context.evaluated_depsgraph_get()
        total = max(_count_all(objs, depsgraph), 1)
        ratio = min(1.0, context.scene.meshrefine.decimate_faces / total)
        copies = []
        for o in objs:
            c = o.copy()
            c.data = o.data.copy()
            c.name = f"{o.name}_decimated"
            for coll in o.users_collection:
                coll.objects.link(c)
            mod = c.modifiers.new("MeshRefine decimate", "DECIMATE")
            mod.ratio = ratio
            copies.append(c)
        for o in objs:
            o.select_set(False)
        for c in copies:
            c.select_set(True)
        context.view_layer.objects.active = copies[0]
        session.clear_error()
        self.report({"INFO"}, f"MeshRefine: {len(copies)} decimated copies (ratio {ratio:.3f}) selected")
        return {"FINISHED"}


class MESHREFINE_OT_show_image(bpy.types.Operator):
    """Show this image in an Image Editor"""

    bl_idname = "meshrefine.show_image"
    bl_label = "Show in Image Editor"

    image: StringProperty()

    def execute(self, context):
        img = bpy.data.images.get(self.image)
        if img is None:
            self.report({"WARNING"}, "MeshRefine: that image does not exist yet; run its stage")
            return {"CANCELLED"}
        wm = context.window_manager
        areas = [a for w in wm.windows for a in (w.screen.areas if w.screen else []) if a.type == "IMAGE_EDITOR"]
        for area in areas:
            area.spaces.active.image = img
            area.tag_redraw()
        if not areas:
            self.report({"INFO"}, f"MeshRefine: open an Image Editor and pick '{img.name}'")
        return {"FINISHED"}


class MESHREFINE_OT_open_job(bpy.types.Operator):
    """Open the job folder in the file browser of the system"""

    bl_idname = "meshrefine.open_job"
    bl_label = "Open job folder"

    @classmethod
    def poll(cls, context):
        return bool(context.window_manager.meshrefine_state.job_path)

    def execute(self, context):
        path = context.window_manager.meshrefine_state.job_path
        if not os.path.isdir(path):
            self.report({"WARNING"}, f"MeshRefine: {path} does not exist")
            return {"CANCELLED"}
        bpy.ops.wm.path_open(filepath=path)
        return {"FINISHED"}


class MESHREFINE_OT_clear_error(bpy.types.Operator):
    """Dismiss the message"""

    bl_idname = "meshrefine.clear_error"
    bl_label = "Dismiss"

    def execute(self, context):
        session.clear_error()
        compat.tag_redraw_all()
        return {"FINISHED"}


class MESHREFINE_OT_report(bpy.types.Operator):
    """Report a finished background run's warning (Blender shows it in the status bar and the Info log)"""

    bl_idname = "meshrefine.report"
    bl_label = "MeshRefine report"
    bl_options = {"INTERNAL"}

    message: StringProperty(name="Message", default="")

    def execute(self, context):
        self.report({"WARNING"}, self.message)
        return {"FINISHED"}


CLASSES = (
    MESHREFINE_OT_run,
    MESHREFINE_OT_report,
    MESHREFINE_OT_cancel,
    MESHREFINE_OT_new_seed,
    MESHREFINE_OT_decimate_copy,
    MESHREFINE_OT_show_image,
    MESHREFINE_OT_open_job,
    MESHREFINE_OT_clear_error,
)

_keymaps: list = []


_register_classes, _unregister_classes = bpy.utils.register_classes_factory(CLASSES)


def register() -> None:
    _register_classes()
    kc = bpy.context.window_manager.keyconfigs.addon
    if kc is not None:  # None in background mode
        km = kc.keymaps.new(name="Window", space_type="EMPTY")
        kmi = km.keymap_items.new(MESHREFINE_OT_cancel.bl_idname, "ESC", "PRESS")
        _keymaps.append((km, kmi))


def unregister() -> None:
    for km, kmi in _keymaps:
        try:
            km.keymap_items.remove(kmi)
        except (ReferenceError, RuntimeError):
            pass
    _keymaps.clear()
    _unregister_classes()
