"""Results into Blender: image datablocks for each stage, the live preview object, the refined object.

Meshes in the job directory are in the normalised frame; ``job.json["normalisation"]`` takes them
back: the new object sits at the normalisation centre and its vertices are scaled by the
normalisation scale, so it lands at the coarse selection's place and size.
"""

from __future__ import annotations

import json
import os

import bpy
import numpy as np
from mathutils import Matrix

from . import compat
from ._core import cameras, folder, ply
from .render import fill_mesh, mesh_from_arrays

#: image kind → (files in the job directory, sheet?)
IMAGE_FILES = {
    "depth": (["render/depth_start.png"], False),
    "coarse": ([f"render/{folder.view_file('normal', i)}" for i in range(cameras.N_VIEWS)], True),
    "single": (["single/image.png"], False),
    "normals": ([f"multiview/{folder.view_file('normal', i)}" for i in range(cameras.N_VIEWS)], True),
    "rgb": ([f"multiview/{folder.view_file('rgb', i)}" for i in range(cameras.N_VIEWS)], True),
    "masks": ([f"multiview/{folder.view_file('mask', i)}" for i in range(cameras.N_VIEWS)], True),
    # the masks stage's cross-view check: mask grey, unexplained red, missing blue, distrusted framed red
    "consistency": ([f"multiview/{folder.view_file('consistency', i)}" for i in range(cameras.N_VIEWS)], True),
    # with a region: what stage 3 fits, generated normals inside the region's projection, the coarse
    # mesh's own outside (the masks stage's composites; alpha = target_mask)
    "targets": ([f"multiview/{folder.view_file('target_normal', i)}" for i in range(cameras.N_VIEWS)], True),
}
#: stage → image kinds it produces
STAGE_IMAGES = {
    "render": ["depth", "coarse"],
    "single": ["single"],
    "multiview": ["normals", "rgb"],
    "masks": ["masks", "consistency"],
}
#: stage → image kinds it writes in some jobs only (the region's targets): the image goes when its files do
OPTIONAL_STAGE_IMAGES = {"masks": ["targets"]}


def image_name(base: str, kind: str) -> str:
    return f"MR {base} {kind}"


_STAGES: dict = {}  # job.json path -> ((inode, mtime, size), its "stages" record): the panel redraws often


def stage_records(job_root: str) -> dict:
    """``job.json``'s ``stages`` record ({} without a readable job.json): the add-on's one reader of the
    stages' info for the panel and the reports, cached by inode, mtime and size (the core replaces
    job.json atomically, so each write changes the inode). No bpy: testable anywhere."""
    path = os.path.join(job_root, folder.JOB_FILE) if job_root else ""
    try:
        st = os.stat(path)
    except OSError:
        return {}
    key = (st.st_ino, st.st_mtime_ns, st.st_size)
    hit = _STAGES.get(path)
    if hit is not None and hit[0] == key:
        return hit[1]
    try:
        with open(path, encoding="utf-8") as fh:
            stages = json.load(fh).get("stages") or {}
        if not isinstance(stages, dict):
            stages = {}
    except (OSError, ValueError, AttributeError):
        stages = {}
    _STAGES[path] = (key, stages)
    return stages


def stage_info(job_root: str, stage: str) -> dict:
    """``stages.<stage>.info`` of the job ({} if none)."""
    rec = stage_records(job_root).get(stage)
    info = rec.get("info") if isinstance(rec, dict) else None
    return info if isinstance(info, dict) else {}


def distrusted_views(job_root: str) -> list[str]:
    """The views the masks stage distrusted (``job.json`` stages.masks.info.distrusted, view names),
    [] if none, no such record, or no readable job.json."""
    return [str(v) for v in stage_info(job_root, "masks").get("distrusted") or [] if isinstance(v, str)]


def stage_warnings(job_root: str, stages) -> list[str]:
    """The warnings (``stages.<stage>.info.warnings``) of ``stages``, in order, "WARNING: " dropped."""
    out = []
    for stage in stages:
        for w in stage_info(job_root, stage).get("warnings") or []:
            if isinstance(w, str) and w.strip():
                out.append(w.removeprefix("WARNING:").strip())
    return out


def picture_fit(job_root: str) -> dict | None:
    """The image-guided stage 1's fit of the user's picture (``stages.single.info.fit``, with its
    ``iou``), or None when the job's single view was generated or not made yet."""
    info = stage_info(job_root, "single")
    fit = info.get("fit")
    if info.get("source") != "image" or not isinstance(fit, dict) or not isinstance(fit.get("iou"), (int, float)):
        return None
    return fit


# --------------------------------------------------------------------------- images
def used_elsewhere(img) -> bool:
    """Whether another datablock (a material's image node, a texture, a brush ...) uses ``img``: the
    add-on then updates it in place or leaves it, never removes it (it may be in the user's work)."""
    return bool(bpy.data.user_map(subset=[img]).get(img))


def load_image(name: str, path: str):
    """An image datablock ``name`` showing the file ``path`` (reloaded if it exists already; an
    existing one is pointed at the new file, so materials using it keep it)."""
    img = bpy.data.images.get(name)
    if img is not None and img.source == "FILE":
        if bpy.path.abspath(img.filepath) != os.path.abspath(path):
            img.filepath = path
        img.reload()
        return img
    if img is not None:
        if used_elsewhere(img):
            img.name = f"{name} (old)"  # not ours to remove: a new one takes the name
        else:
            bpy.data.images.remove(img)
    img = bpy.data.images.load(path, check_existing=False)
    img.name = name
    return img


def sheet_image(name: str, paths: list[str], cols: int = 3):
    """One image with the six views tiled (row-major, front first, top-left), packed into the .blend."""
    tiles = []
    for p in paths:
        src = bpy.data.images.load(p, check_existing=False)
        try:
            w, h = src.size
            buf = np.empty(w * h * 4, np.float32)
            src.pixels.foreach_get(buf)
            tiles.append(buf.reshape(h, w, 4)[::-1])  # top row first
        finally:
            bpy.data.images.remove(src)
    h, w = tiles[0].shape[:2]
    rows = (len(tiles) + cols - 1) // cols
    sheet = np.zeros((rows * h, cols * w, 4), np.float32)
    for i, t in enumerate(tiles):
        r, c = divmod(i, cols)
        sheet[r * h : (r + 1) * h, c * w : (c + 1) * w] = t[:h, :w]
    img = bpy.data.images.get(name)
    if img is not None and tuple(img.size) != (cols * w, rows * h):
        img.scale(cols * w, rows * h)  # resized in place: whatever uses it keeps it
    if img is None:
        img = bpy.data.images.new(name, width=cols * w, height=rows * h, alpha=True)
    img.pixels.foreach_set(np.ascontiguousarray(sheet[::-1]).ravel())
    img.update()
    try:
        img.pack()
    except RuntimeError:
        pass
    return img


def load_stage_images(job_root: str, base: str, stage: str) -> list[str]:
    """Image datablocks for a finished stage; returns their names (missing files are skipped)."""
    names = []
    optional = OPTIONAL_STAGE_IMAGES.get(stage, [])
    for kind in STAGE_IMAGES.get(stage, []) + optional:
        files, sheet = IMAGE_FILES[kind]
        paths = [os.path.join(job_root, f) for f in files]
        if not all(os.path.isfile(p) for p in paths):
            old = bpy.data.images.get(image_name(base, kind)) if kind in optional else None
            if old is not None and not used_elsewhere(old):  # e.g. the region's targets after a run
                bpy.data.images.remove(old)  # without a region: no stale sheet (unless the user's work has it)
            continue
        name = image_name(base, kind)
        img = sheet_image(name, paths) if sheet else load_image(name, paths[0])
        names.append(img.name)
    return names


# --------------------------------------------------------------------------- objects
def _collection(name: str):
    coll = bpy.data.collections.get(name) if name else None
    return coll if coll is not None else bpy.context.scene.collection


def world_mesh(v_norm: np.ndarray, norm: dict) -> tuple[np.ndarray, np.ndarray]:
    """Object-space vertices (scaled, centred) and the object location for normalised vertices."""
    return np.asarray(v_norm, np.float64) * float(norm["scale"]), np.asarray(norm["center"], np.float64)


def update_preview_object(name: str, collection: str, ply_path: str, norm: dict) -> str:
    """Create or update the live preview object from a mesh snapshot; returns its name."""
    v, f = ply.read_ply(ply_path)
    local, loc = world_mesh(v, norm)
    obj = bpy.data.objects.get(name)
    if obj is None or obj.type != "MESH":
        mesh = mesh_from_arrays(name, local, f)
        obj = bpy.data.objects.new(name, mesh)
        obj["meshrefine_preview"] = True
        _collection(collection).objects.link(obj)
    else:
        fill_mesh(obj.data, local, f)
    obj.location = loc
    compat.shade_smooth(obj.data)
    return obj.name


def remove_object(name: str) -> None:
    obj = bpy.data.objects.get(name)
    if obj is None:
        return
    mesh = obj.data if obj.type == "MESH" else None
    bpy.data.objects.remove(obj)
    if mesh is not None and mesh.users == 0:
        bpy.data.meshes.remove(mesh)


#: Custom properties of a result object: the job folder it came from, and the sha256 of the
#: ``refine/refined.ply`` it shows. Texture finds the object by them (a renamed result is still
#: found; one showing an earlier refine, or another job's, is not reused).
JOB_PROP = "meshrefine_job"
REFINE_PROP = "meshrefine_refined_sha256"


def create_result_object(
    base: str, collection: str, ply_path: str, norm: dict, job_root: str = "", refine_hash: str = ""
) -> str:
    """The refined mesh as a new object ``<base>_refined`` at the coarse selection's place and size."""
    v, f = ply.read_ply(ply_path)
    local, loc = world_mesh(v, norm)
    name = f"{base}_refined"
    mesh = mesh_from_arrays(name, local, f)
    compat.shade_smooth(mesh)
    obj = bpy.data.objects.new(name, mesh)
    obj.location = loc
    obj[JOB_PROP] = job_root
    obj[REFINE_PROP] = refine_hash or ""
    _collection(collection).objects.link(obj)
    return obj.name


def find_result_object(job_root: str, refine_hash: str, prefer: str = "", exclude=()) -> str:
    """The name of an existing result object of ``job_root`` showing the refine ``refine_hash``, or "".

    Matched by the custom properties :data:`JOB_PROP` and :data:`REFINE_PROP` (not by name, so a
    renamed result is found; a result of an earlier refine, or of another job, is not). ``prefer``
    (the name the panel last showed) wins among several (e.g. after Shift+D); ``exclude`` (the
    coarse objects) is never returned, so the user's own objects are never modified.
    """
    if not job_root or not refine_hash:
        return ""
    found = sorted(
        o.name
        for o in bpy.data.objects
        if o.type == "MESH"
        and o.name not in exclude
        and not o.get("meshrefine_preview")
        and o.get(JOB_PROP) == job_root
        and o.get(REFINE_PROP) == refine_hash
    )
    if prefer in found:
        return prefer
    return found[0] if found else ""


def apply_texture(obj_name: str, glb_path: str, norm: dict) -> str:
    """Give ``obj_name`` the textured mesh of ``glb_path`` (UVs + material with the baked image).

    The glTF is Y-up in the normalised frame; Blender's importer converts it to Z-up, the
    imported objects are removed afterwards and the selection is restored.
    """
    obj = bpy.data.objects.get(obj_name)
    if obj is None:
        raise LookupError(f"the refined object {obj_name!r} no longer exists")
    if not os.path.isfile(glb_path):
        raise LookupError(f"the texture stage wrote no {os.path.basename(glb_path)}")
    with compat.window_context():
        return _apply_texture(obj, glb_path, norm)


def _apply_texture(obj, glb_path: str, norm: dict) -> str:
    ctx = bpy.context
    view_layer = ctx.view_layer
    selected = [o.name for o in ctx.selected_objects] if hasattr(ctx, "selected_objects") else []
    active = view_layer.objects.active.name if view_layer.objects.active else None
    before = set(bpy.data.objects.keys())
    bpy.ops.import_scene.gltf(filepath=glb_path)
    new = [bpy.data.objects[n] for n in set(bpy.data.objects.keys()) - before]
    meshes = [o for o in new if o.type == "MESH"]
    try:
        if not meshes:
            raise ValueError(f"{os.path.basename(glb_path)} holds no mesh")
        src = meshes[0]
        mesh = src.data.copy()
        mesh.transform(Matrix(np.array(src.matrix_world).tolist()))
        mesh.transform(Matrix.Scale(float(norm["scale"]), 4))
        mesh.name = f"{obj.name}_textured"
        old = obj.data
        obj.data = mesh
        if old.users == 0:
            bpy.data.meshes.remove(old)
    finally:
        for o in new:
            data = o.data if o.type == "MESH" else None
            bpy.data.objects.remove(o)
            if data is not None and data.users == 0:
                bpy.data.meshes.remove(data)
        for o in view_layer.objects:
            o.select_set(o.name in selected)
        if active and active in view_layer.objects:
            view_layer.objects.active = view_layer.objects[active]
    return obj.name


def push_undo(message: str) -> bool:
    """One undo step named ``message`` (also from a timer, where there is no window in the context)."""
    try:
        with compat.window_context():
            bpy.ops.ed.undo_push(message=message)
        return True
    except RuntimeError:
        return False
