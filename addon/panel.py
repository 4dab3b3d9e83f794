"""The sidebar panel of the 3D viewport (tab "MeshRefine")."""

from __future__ import annotations

import bpy

from . import guide_image
from .results import distrusted_views, image_name, picture_fit, stage_records, stage_warnings


class _Base:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "MeshRefine"


class VIEW3D_PT_meshrefine(_Base, bpy.types.Panel):
    bl_label = "MeshRefine"

    def draw(self, context):
        layout = self.layout
        s = context.scene.meshrefine
        st = context.window_manager.meshrefine_state
        col = layout.column()
        col.prop(s, "prompt", placeholder="e.g. a cute mouse")
        col.prop(s, "negative_prompt")
        row = col.row(align=True)
        row.prop(s, "seed")
        row.operator("meshrefine.new_seed", text="", icon="FILE_REFRESH")
        col.prop(s, "start_view")
        if s.start_view == "OBJECT":
            col.prop(s, "front_axis")
        col.prop(s, "device")

        running = st.running
        box = layout.column(align=True)
        box.enabled = not running
        row = box.row(align=True)
        _step(row, "PREVIEW", "Preview image", "IMAGE_DATA")
        _step(row, "VIEWS", "Views", "CAMERA_DATA")
        row = box.row(align=True)
        _step(row, "REFINE", "Refine", "MOD_REMESH")
        _step(row, "TEXTURE", "Texture", "TEXTURE")
        row = box.row()
        row.scale_y = 1.4
        _step(row, "ALL", "Run all", "PLAY")
        box.separator()
        box.prop(s, "reference")
        _step(box.row(), "REFERENCE", "Refine toward reference", "MOD_SHRINKWRAP")
        _status(layout, st, context.scene.meshrefine)


def _step(row, step: str, text: str, icon: str) -> None:
    op = row.operator("meshrefine.run", text=text, icon=icon)
    op.step = step


def _status(layout, st, settings) -> None:
    if st.running:
        box = layout.box()
        label = f"{st.stage}: {st.message}" if st.message else st.stage
        if hasattr(box, "progress"):
            box.progress(
                factor=st.progress if st.total else 0.0, text=f"{label} ({st.step}/{st.total})" if st.total else label
            )
        else:
            box.label(text=label)
        box.operator("meshrefine.cancel", icon="CANCEL")
        return
    if st.status == "error" and st.error:
        box = layout.box()
        box.alert = True
        _wrapped(box, st.error, icon="ERROR")
        if st.hint:
            _wrapped(box, st.hint, icon="INFO")
        row = box.row(align=True)
        if st.error_kind == "HugeMeshError":
            row.operator("meshrefine.decimate_copy", icon="MOD_DECIM")
            row.prop(bpy.context.scene.meshrefine, "decimate_faces", text="")
        if st.job_path:
            row.operator("meshrefine.open_job", text="", icon="FILE_FOLDER")
        row.operator("meshrefine.clear_error", text="", icon="X")
    elif st.status:
        row = layout.row()
        row.label(text=st.message or st.status, icon="CHECKMARK" if st.status == "done" else "INFO")
        if st.job_path:
            row.operator("meshrefine.open_job", text="", icon="FILE_FOLDER")
    _job_notes(layout, st.job_path, st.picture != guide_image.identity(settings))


def _job_notes(layout, job_root: str, picture_changed: bool = False) -> None:
    """The job's picture fit (image-guided stage 1: its IoU) and its stages' warnings, from job.json.
    Once the panel names another picture than stage 1 used, the fit and stage 1's warnings are shown
    as the last run's (no alert): they say nothing about the new picture until stage 1 reruns."""
    fit = picture_fit(job_root)
    stages = list(stage_records(job_root))
    first = stage_warnings(job_root, [s for s in stages if s == "single"])
    later = stage_warnings(job_root, [s for s in stages if s != "single"])
    if picture_changed and (fit is not None or first):
        _wrapped(layout, "The picture changed; until Stage 1 reruns, these are the last run's:", "INFO")
    if fit is not None:
        layout.label(text=f"Picture fit to the start view: IoU {fit['iou']:.2f}", icon="IMAGE_DATA")
    for warnings, alert in ((first, not picture_changed), (later, True)):
        if warnings:
            box = layout.box()
            box.alert = alert
            for w in warnings:
                _wrapped(box, w, icon="ERROR" if alert else "INFO")


def _wrapped(layout, text: str, icon: str = "NONE", width: int = 42) -> None:
    words, line, first = text.split(), "", True
    for w in words:
        if line and len(line) + len(w) + 1 > width:
            layout.label(text=line, icon=icon if first else "BLANK1")
            line, first = w, False
        else:
            line = f"{line} {w}".strip()
    if line:
        layout.label(text=line, icon=icon if first else "BLANK1")


class VIEW3D_PT_meshrefine_controls(_Base, bpy.types.Panel):
    bl_label = "Controls"
    bl_parent_id = "VIEW3D_PT_meshrefine"

    def draw(self, context):
        s = context.scene.meshrefine
        col = self.layout.column()
        col.prop(s, "guide_image")
        if s.guide_image is None:
            col.prop(s, "guide_image_file")
        sub = col.column()
        sub.enabled = s.guide_image is None and not s.guide_image_file.strip()  # a picture replaces stage 1
        sub.prop(s, "single_control", slider=True)
        sub.prop(s, "single_preset", expand=True)
        col.prop(s, "multiview_control", slider=True)
        col.prop(s, "iterations")
        col.prop(s, "region_mode")
        if s.region_mode == "GROUP":
            obj = context.active_object
            if obj is not None and obj.type == "MESH":
                col.prop_search(s, "region_group", obj, "vertex_groups", text="Group")
            else:
                col.prop(s, "region_group", text="Group")
        elif s.region_mode == "SELECTION" and context.mode != "EDIT_MESH":
            # outside Edit Mode the faces Blender stored as selected count (a new primitive: all)
            _wrapped(col, "Not in Edit Mode: each object's stored face selection counts", "INFO")
        col.prop(s, "texture")
        col.prop(s, "hide_coarse")
        col.prop(s, "job_dir")


class VIEW3D_PT_meshrefine_images(_Base, bpy.types.Panel):
    bl_label = "Images"
    bl_parent_id = "VIEW3D_PT_meshrefine"

    def draw(self, context):
        s = context.scene.meshrefine
        st = context.window_manager.meshrefine_state
        layout = self.layout
        layout.prop(s, "preview", expand=True)
        if not st.base_name:
            layout.label(text="Run a stage to see its images")
            return
        distrusted = distrusted_views(st.job_path)
        if distrusted:  # the masks stage's cross-view check (job.json stages.masks.info.distrusted)
            box = layout.box()
            box.alert = True
            _wrapped(box, f"Masks distrusted: {', '.join(v.replace('_', ' ') for v in distrusted)}", icon="ERROR")
        img = bpy.data.images.get(image_name(st.base_name, s.preview))
        if img is None:
            made_by = "Views with a Region" if s.preview == "targets" else "its stage"
            layout.label(text=f"Not made yet: run {made_by}", icon="INFO")
            return
        if s.preview == "consistency":  # the masks stage's cross-view check
            layout.label(text="Red: no other view explains it; blue: missing")
        _image(layout, img)


def _image(layout, img) -> None:
    try:
        img.preview_ensure()
        layout.template_icon(icon_value=img.preview.icon_id, scale=9.0)
    except (AttributeError, RuntimeError):
        layout.label(text=img.name, icon="IMAGE_DATA")
    layout.operator("meshrefine.show_image", icon="IMAGE").image = img.name


CLASSES = (VIEW3D_PT_meshrefine, VIEW3D_PT_meshrefine_controls, VIEW3D_PT_meshrefine_images)


register, unregister = bpy.utils.register_classes_factory(CLASSES)
