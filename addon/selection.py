"""The coarse input: every selected geometry object joined into one world-space triangle mesh.

Meshes, curves, surfaces, metaballs and text contribute their *evaluated* mesh (modifiers,
geometry nodes, constraints and parents applied through the depsgraph). Nothing of the user's
objects is modified: evaluated meshes are temporary and cleared after reading. Bad input raises
an :class:`~meshrefine_core.job.errors.InputError` whose message and hint the panel shows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import bpy
import numpy as np

from ._core import InputError, mesh_clean

GEOMETRY_TYPES = {"MESH", "CURVE", "SURFACE", "META", "FONT"}
#: Above this many triangles refinement gets slow and memory-hungry: offer to decimate a copy
#: (the core's one limit, which ``meshrefine run`` applies too).
DEFAULT_MAX_FACES = mesh_clean.MAX_FACES


class HugeMeshError(InputError):
    """The selection has more triangles than the limit; the panel offers "Decimate a copy"."""

    def __init__(self, faces: int, limit: int):
        super().__init__(
            f"the selection has {faces:,} triangles (the limit is {limit:,})",
            "use 'Decimate a copy' to work on a lighter copy, or raise the limit in the preferences",
        )
        self.faces, self.limit = faces, limit


@dataclass
class CoarseInput:
    vertices: np.ndarray  # (V, 3) float64, world space
    faces: np.ndarray  # (F, 3) int64
    objects: list[str]  # names of the contributing objects
    base_name: str  # the result is called "<base_name>_refined"
    collection: str  # name of the collection the result goes into ("" = scene collection)
    skipped: list[str] = field(default_factory=list)  # non-geometry objects in the selection
    region: np.ndarray | None = None  # (V,) weights in [0, 1] of the part to refine (None: all)


def selected_objects(context) -> list:
    objs = getattr(context, "selected_objects", None)
    if objs is None:
        objs = [o for o in context.view_layer.objects if o.select_get()]
    return sorted(objs, key=lambda o: o.name)


def collect(context, objects=None, max_faces: int = DEFAULT_MAX_FACES, region=None) -> CoarseInput:
    """Join the evaluated meshes of ``objects`` (default: the selection) in world space.

    ``region`` = (mode, vertex group) (default: the scene settings' ``region_mode``, ``region_group``):
    ``GROUP`` takes each object's weights of that vertex group (0 where it has none), ``SELECTION``
    the vertices of the faces selected in Edit Mode; :attr:`CoarseInput.region` gets them."""
    objs = selected_objects(context) if objects is None else list(objects)
    if not objs:
        raise InputError("nothing is selected", "select one or more mesh objects (the coarse shape) in the 3D viewport")
    geo = [o for o in objs if o.type in GEOMETRY_TYPES]
    skipped = [f"{o.name} ({o.type.lower()})" for o in objs if o.type not in GEOMETRY_TYPES]
    if not geo:
        raise InputError(
            f"the selection holds no mesh: {', '.join(skipped)}",
            "select mesh objects (or curves, text, metaballs with surface geometry)",
        )
    for o in geo:
        _check_scale(o)
    mode, group = region if region is not None else _region_settings(context)
    if mode == "SELECTION":
        for o in geo:
            if o.mode == "EDIT":
                o.update_from_editmode()  # the edit mesh's selection into the object's data
    depsgraph = context.evaluated_depsgraph_get()
    verts, faces, used, offset, weights = [], [], [], 0, []
    total = 0
    for o in geo:
        v, f = evaluated_triangles(o, depsgraph)
        if len(f) == 0:
            continue
        total += len(f)
        if total > max_faces:
            raise HugeMeshError(_count_all(geo, depsgraph), max_faces)
        verts.append(v)
        faces.append(f + offset)
        offset += len(v)
        used.append(o.name)
        if mode != "NONE":
            weights.append(region_weights(o, depsgraph, mode, group))
    if not used:
        names = ", ".join(o.name for o in geo)
        raise InputError(
            f"the selected objects have no faces: {names}",
            "give them surface geometry (a curve needs Extrude or Bevel depth; a mesh needs faces, not only edges)",
        )
    active = getattr(context, "active_object", None)
    base = active if active is not None and active.name in used else bpy.data.objects[used[0]]
    coll = base.users_collection[0] if base.users_collection else None
    collection = "" if coll is None or coll == context.scene.collection else coll.name
    w = None
    if mode != "NONE":
        w = np.concatenate(weights)
        if not (w > 0).any():
            what = f"the vertex group '{group}'" if mode == "GROUP" else "the selected faces"
            raise InputError(
                f"the region is empty: {what} of the selected objects mark no vertex",
                "assign vertices to the group (weight above 0)"
                if mode == "GROUP"
                else "select faces in Edit Mode, or set Region to Whole",
            )
    return CoarseInput(np.concatenate(verts), np.concatenate(faces), used, base.name, collection, skipped, w)


def _region_settings(context) -> tuple[str, str]:
    s = getattr(context.scene, "meshrefine", None)
    return (getattr(s, "region_mode", "NONE"), getattr(s, "region_group", "")) if s is not None else ("NONE", "")


def region_weights(obj, depsgraph, mode: str, group: str) -> np.ndarray:
    """(V,) region weights of ``obj``'s evaluated mesh, in :func:`evaluated_triangles`' vertex order:
    its weights in the vertex group ``group`` (``GROUP``; 0 where unassigned or absent), or 1 on the
    corners of its selected faces (``SELECTION``)."""
    ob_eval = obj.evaluated_get(depsgraph)
    try:
        mesh = ob_eval.to_mesh(preserve_all_data_layers=True, depsgraph=depsgraph)
    except RuntimeError:
        return np.zeros(0, np.float32)
    try:
        if mesh is None:
            return np.zeros(0, np.float32)
        w = np.zeros(len(mesh.vertices), np.float32)
        if mode == "GROUP":
            vg = obj.vertex_groups.get(group) if group else None
            if vg is not None:
                for i, v in enumerate(mesh.vertices):
                    for g in v.groups:
                        if g.group == vg.index:
                            w[i] = g.weight
        else:
            mesh.calc_loop_triangles()
            m = len(mesh.loop_triangles)
            tri = np.empty(m * 3, np.int32)
            mesh.loop_triangles.foreach_get("vertices", tri)
            poly = np.empty(m, np.int32)
            mesh.loop_triangles.foreach_get("polygon_index", poly)
            sel = np.zeros(len(mesh.polygons), bool)
            mesh.polygons.foreach_get("select", sel)
            w[tri.reshape(-1, 3)[sel[poly]].reshape(-1)] = 1.0
        return np.clip(w, 0.0, 1.0)
    finally:
        ob_eval.to_mesh_clear()


def reference_triangles(context, obj, coarse_objects=()) -> tuple[np.ndarray, np.ndarray]:
    """World-space evaluated triangles of the reference object ``obj`` ("Refine toward reference").

    The same depsgraph path as the coarse selection (:func:`evaluated_triangles`). Refused with a
    message: no reference; the reference is one of ``coarse_objects`` (it would be refined toward
    itself); not a geometry object; zero scale; no faces.
    """
    if obj is None:
        raise InputError(
            "no reference object is chosen",
            "pick the detailed object to refine toward in the panel's Reference field",
        )
    if obj.name in coarse_objects:
        raise InputError(
            f"the reference '{obj.name}' is one of the selected coarse objects",
            "select only the coarse objects, and choose another (detailed) object as the reference",
        )
    if obj.type not in GEOMETRY_TYPES:
        raise InputError(
            f"the reference '{obj.name}' is a {obj.type.lower()}, not a mesh",
            "choose a mesh (or a curve, text or metaball with surface geometry) as the reference",
        )
    _check_scale(obj)
    depsgraph = context.evaluated_depsgraph_get()
    if not enabled_in_view_layer(obj, context.view_layer) or not obj.evaluated_get(depsgraph).is_evaluated:
        raise InputError(
            f"the reference '{obj.name}' is not part of this view layer (disabled in viewports, its "
            "collection excluded, or in another scene)",
            "enable it in viewports (the screen icon in the Outliner) in this scene; it may stay hidden (H)",
        )
    v, f = evaluated_triangles(obj, depsgraph)
    if len(f) == 0:
        raise InputError(
            f"the reference '{obj.name}' has no faces",
            "give it surface geometry (a curve needs Extrude or Bevel depth; a mesh needs faces, not only edges)",
        )
    return v, f


def enabled_in_view_layer(obj, view_layer) -> bool:
    """Whether the depsgraph evaluates ``obj`` (modifiers applied): it is not disabled in viewports
    and one of its collections is reached from the view layer without an excluded or disabled one.

    Hidden (H, the eye) is fine. A disabled object's ``to_mesh`` is its bare mesh, without its
    modifiers, and ``is_evaluated`` is not a reliable sign of it (a stale copy can be left over).
    """
    if obj.hide_viewport:
        return False

    def reaches(lc) -> bool:
        if lc.exclude or getattr(lc.collection, "hide_viewport", False):
            return False
        return obj.name in lc.collection.objects or any(reaches(c) for c in lc.children)

    return reaches(view_layer.layer_collection)


def evaluated_triangles(obj, depsgraph) -> tuple[np.ndarray, np.ndarray]:
    """World-space (V, 3) float64 vertices and (F, 3) int64 triangles of ``obj``'s evaluated mesh."""
    ob_eval = obj.evaluated_get(depsgraph)
    try:
        mesh = ob_eval.to_mesh(preserve_all_data_layers=False, depsgraph=depsgraph)
    except RuntimeError:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    try:
        if mesh is None:
            return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
        mesh.calc_loop_triangles()
        n, m = len(mesh.vertices), len(mesh.loop_triangles)
        co = np.empty(n * 3, np.float32)
        mesh.vertices.foreach_get("co", co)
        tri = np.empty(m * 3, np.int32)
        mesh.loop_triangles.foreach_get("vertices", tri)
        mw = np.array(ob_eval.matrix_world, dtype=np.float64)
        v = co.reshape(-1, 3).astype(np.float64) @ mw[:3, :3].T + mw[:3, 3]
        return v, tri.reshape(-1, 3).astype(np.int64)
    finally:
        ob_eval.to_mesh_clear()


def _count_all(objs, depsgraph) -> int:
    total = 0
    for o in objs:
        ob_eval = o.evaluated_get(depsgraph)
        try:
            mesh = ob_eval.to_mesh()
            if mesh is not None:
                mesh.calc_loop_triangles()
                total += len(mesh.loop_triangles)
        except RuntimeError:
            pass
        finally:
            ob_eval.to_mesh_clear()
    return total


def _check_scale(obj) -> None:
    m = np.array(obj.matrix_world, dtype=np.float64)[:3, :3]
    axes = np.linalg.norm(m, axis=0)
    if not np.isfinite(m).all() or axes.min() < 1e-9 * max(axes.max(), 1e-30) or axes.max() < 1e-12:
        scale = tuple(round(s, 6) for s in obj.scale)
        raise InputError(
            f"object '{obj.name}' has zero scale (scale {scale})",
            "give it a non-zero scale on every axis (N panel > Item > Scale), or check its parents",
        )


def front_azimuth_deg(obj, axis: str = "-Y") -> float:
    """Azimuth (degrees) of a camera looking at the side of ``obj`` its local ``axis`` points to.

    Azimuth a puts the camera on (sin a, -cos a, 0) (meshrefine_core.job.cameras); an unrotated
    object's -Y is its front, azimuth 0.
    """
    local = {"-Y": (0, -1, 0), "+Y": (0, 1, 0), "+X": (1, 0, 0), "-X": (-1, 0, 0)}[axis]
    if obj is None:
        d = np.array(local, np.float64)
    else:
        rot = np.array(obj.matrix_world, dtype=np.float64)[:3, :3]
        d = rot @ np.array(local, np.float64)
    if math.hypot(d[0], d[1]) < 1e-6:  # the axis points up or down: use it unrotated
        d = np.array(local, np.float64)
    return math.degrees(math.atan2(d[0], -d[1])) % 360.0


def view_azimuth_deg(region_3d) -> float:
    """Azimuth (degrees) of the viewport: the camera sits opposite the view direction."""
    from mathutils import Vector

    view_dir = region_3d.view_rotation @ Vector((0.0, 0.0, -1.0))
    px, py = -view_dir.x, -view_dir.y
    if math.hypot(px, py) < 1e-6:
        raise InputError(
            "the viewport looks straight up or down, so it has no azimuth",
            "orbit the view to look at the object from the side, or use the object's front axis",
        )
    return math.degrees(math.atan2(px, -py)) % 360.0


def find_region_3d(context):
    rv3d = getattr(context, "region_data", None)
    if rv3d is not None and hasattr(rv3d, "view_rotation"):
        return rv3d
    screen = getattr(context, "screen", None)
    for area in screen.areas if screen else []:
        if area.type == "VIEW_3D":
            return area.spaces.active.region_3d
    return None
