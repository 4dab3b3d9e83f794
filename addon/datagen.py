"""Blender side of ``meshrefine train render-data``: one object file → the training views.

Runs in a Python that has bpy (the bpy wheel, or ``blender -b --python-expr``), never in the core:
``meshrefine_core.train.render_data`` starts it as a long-lived subprocess (``--serve``: one JSON
request per stdin line, one reply per object) or it renders a single file from the command line.

For one object it

1. imports the file into an empty scene with Blender's own importers (OBJ/glTF are Y-up and are
   converted as the core's ``mesh.io`` does: (x, y, z)_file → (x, −z, y)_world);
2. tilts it by the elevation jitter about the start camera's horizontal axis (positive = the start
   camera sees it from above; the rig itself keeps Wonder3D's elevation 0, so its camera embedding
   stays valid), then normalises it (bounding-box centre, unit diagonal: docs/conventions.md);
3. fits the rig (``CameraRig.fit``) at the given start azimuth;
4. renders, per view, the normals in the start-view frame and the mask with the add-on's
   ``render.render_views`` (the same Blender renders as the job's ``render`` stage: the core's
   area-weighted vertex normals interpolated, or face normals; one sample at each pixel centre), and the colour image with Cycles: a white environment light
   plus a key sun fixed to the object, camera rays seeing pure white, so the image is on white
   (the object's own materials; Blender's default grey when it has none).

Files (``folder.view_file`` names, XX = 00..05 in view order): ``rgb_XX.png`` (RGB on white),
``normal_XX.png`` (RGBA, start-view frame, alpha = mask), ``mask_XX.png``, ``cameras.json`` and
``meta.json`` (source, azimuth, elevation, the file-world → normalised matrix). The core then adds
the blurred control images and the done marker.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path

import bpy
import numpy as np

from . import job, render, selection
from ._core import cameras, folder, images, png

#: stdout lines of the ``--serve`` protocol start with this (Blender prints its own lines too).
REPLY_PREFIX = "@@meshrefine-datagen@@ "
IMPORTERS = {
    ".obj": lambda p: bpy.ops.wm.obj_import(filepath=p),
    ".glb": lambda p: bpy.ops.import_scene.gltf(filepath=p),
    ".gltf": lambda p: bpy.ops.import_scene.gltf(filepath=p),
    ".ply": lambda p: bpy.ops.wm.ply_import(filepath=p),
    ".stl": lambda p: bpy.ops.wm.stl_import(filepath=p),
    ".fbx": lambda p: bpy.ops.import_scene.fbx(filepath=p),
}


class DatagenError(Exception):
    """An object that cannot be rendered (broken file, no geometry): reported, then skipped."""


@dataclass
class DatagenOptions:
    resolution: int = 256
    start_azimuth_deg: float = 0.0
    elevation_deg: float = 0.0  # tilt of the object about the start camera's x axis
    samples: int = 16  # Cycles samples of the colour images
    max_bounces: int = 4
    environment_strength: float = 0.6  # white environment light of the colour images
    sun_strength: float = 2.0  # key light (W/m²) from above the start camera's left; 0 = none
    device: str = "CPU"  # Cycles device of the colour images: CPU, CUDA, OPTIX, HIP, METAL, ONEAPI
    threads: int = 0  # Cycles threads (0 = all cores)
    normals: str = "vertex"  # "vertex": the core's interpolated area-weighted vertex normals; "face"

    @classmethod
    def from_dict(cls, d: dict) -> "DatagenOptions":
        known = cls.__dataclass_fields__
        return cls(**{k: v for k, v in d.items() if k in known})


# --------------------------------------------------------------------------- scene
def reset_scene() -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)


def import_file(path: str) -> list:
    """Import ``path`` into the current (empty) scene; returns the new objects."""
    ext = Path(path).suffix.lower()
    if ext not in IMPORTERS:
        raise DatagenError(f"unsupported format {ext or '(none)'}; supported: {', '.join(sorted(IMPORTERS))}")
    if not os.path.isfile(path):
        raise DatagenError("file not found")
    before = set(bpy.data.objects)
    try:
        result = IMPORTERS[ext](path)
    except RuntimeError as e:  # Blender reports importer errors as RuntimeError
        raise DatagenError(f"Blender could not import it: {str(e).strip().splitlines()[0][:300]}") from e
    if "FINISHED" not in result:
        raise DatagenError(f"Blender's importer returned {sorted(result)}")
    return [o for o in bpy.data.objects if o not in before]


def world_triangles(objects) -> tuple[np.ndarray, np.ndarray]:
    """Evaluated (modifiers applied) world-space triangles of every geometry object, joined."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    verts, faces, offset = [], [], 0
    for ob in objects:
        if ob.type not in selection.GEOMETRY_TYPES:
            continue
        v, f = selection.evaluated_triangles(ob, depsgraph)
        if len(f) == 0:
            continue
        verts.append(v)
        faces.append(f + offset)
        offset += len(v)
    if not faces:
        raise DatagenError("no surface geometry (no triangles) in the file")
    return np.concatenate(verts), np.concatenate(faces)


def tilt_matrix(start_azimuth: float, elevation: float) -> np.ndarray:
    """3×3 rotation about the start camera's x axis (cos a0, sin a0, 0) by ``elevation`` (radians).

    A positive angle turns the object's top toward the start camera: it then looks as if seen
    from that elevation.
    """
    axis = np.array([math.cos(start_azimuth), math.sin(start_azimuth), 0.0])
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(elevation) * k + (1 - math.cos(elevation)) * (k @ k)


def normalising_transform(vertices: np.ndarray, start_azimuth: float, elevation: float) -> tuple[np.ndarray, dict]:
    """4×4 file-world → normalised matrix (tilt, then centre + unit diagonal) and the normalisation."""
    rot = tilt_matrix(start_azimuth, elevation)
    norm = job.normalisation_of(np.asarray(vertices) @ rot.T)
    m = np.eye(4)
    m[:3, :3] = rot / norm["scale"]
    m[:3, 3] = -np.asarray(norm["center"]) / norm["scale"]
    return m, norm


def place_roots(objects, matrix: np.ndarray) -> None:
    """Left-multiply the world matrix of every root among ``objects`` (children follow)."""
    from mathutils import Matrix

    m = Matrix(matrix.tolist())
    for ob in objects:
        if ob.parent is None:
            ob.matrix_world = m @ ob.matrix_world
    bpy.context.view_layer.update()


# --------------------------------------------------------------------------- colour renders
def _set_cycles_device(scene, device: str) -> None:
    if device.upper() == "CPU":
        scene.cycles.device = "CPU"
        return
    prefs = bpy.context.preferences.addons["cycles"].preferences
    prefs.compute_device_type = device.upper()
    prefs.get_devices()
    for d in prefs.devices:
        d.use = d.type != "CPU"
    scene.cycles.device = "GPU"


def _white_world(strength: float):
    """Camera rays see pure white (the background); light rays see a white environment of ``strength``."""
    world = bpy.data.worlds.new("MeshRefine datagen world")
    if bpy.app.version < (5, 0, 0):
        world.use_nodes = True
    nt = world.node_tree
    for node in list(nt.nodes):
        nt.nodes.remove(node)
    light = nt.nodes.new("ShaderNodeBackground")
    light.inputs["Strength"].default_value = float(strength)
    seen = nt.nodes.new("ShaderNodeBackground")
    seen.inputs["Strength"].default_value = 1.0
    for bg in (light, seen):
        bg.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    path = nt.nodes.new("ShaderNodeLightPath")
    mix = nt.nodes.new("ShaderNodeMixShader")
    out = nt.nodes.new("ShaderNodeOutputWorld")
    nt.links.new(path.outputs["Is Camera Ray"], mix.inputs["Fac"])
    nt.links.new(light.outputs["Background"], mix.inputs[1])
    nt.links.new(seen.outputs["Background"], mix.inputs[2])
    nt.links.new(mix.outputs["Shader"], out.inputs["Surface"])
    return world


def _key_light(scene, rig: "cameras.CameraRig", strength: float):
    """A sun from above the start camera's left shoulder (fixed to the object, so all views agree)."""
    from mathutils import Vector

    sun = bpy.data.lights.new("MeshRefine datagen sun", "SUN")
    sun.energy = float(strength)
    sun.angle = math.radians(10.0)
    ob = bpy.data.objects.new("MeshRefine datagen sun", sun)
    scene.collection.objects.link(ob)
    start = rig.start
    toward = Vector((start.position / np.linalg.norm(start.position)).tolist())
    left = Vector((-start.rotation[0]).tolist())
    d = (toward + 0.6 * left + Vector((0.0, 0.0, 1.0))).normalized()  # direction to the light
    ob.rotation_euler = d.to_track_quat("Z", "Y").to_euler()  # a sun shines along its -Z
    return ob


def configure_colour_scene(scene, opts: DatagenOptions) -> None:
    """Cycles, a white world (pure white where the camera sees it: the image is on white), sRGB PNG."""
    r = scene.render
    r.engine = "CYCLES"
    _set_cycles_device(scene, opts.device)
    cy = scene.cycles
    cy.samples = int(opts.samples)
    cy.use_adaptive_sampling = False
    cy.use_denoising = False
    cy.max_bounces = int(opts.max_bounces)
    cy.seed = 0
    r.film_transparent = False
    r.resolution_x = r.resolution_y = int(opts.resolution)
    r.resolution_percentage = 100
    r.pixel_aspect_x = r.pixel_aspect_y = 1.0
    r.use_compositing = False
    r.use_sequencer = False
    if opts.threads:
        r.threads_mode = "FIXED"
        r.threads = int(opts.threads)
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    scene.world = _white_world(opts.environment_strength)
    fmt = r.image_settings
    if hasattr(fmt, "media_type"):
        fmt.media_type = "IMAGE"
    fmt.file_format = "PNG"
    fmt.color_mode = "RGB"
    fmt.color_depth = "8"


def render_colour_views(scene, rig: "cameras.CameraRig", out_dir: Path, opts: DatagenOptions) -> list[Path]:
    """``rgb_XX.png`` of the scene's objects from the rig's six views (Blender writes them).

    The camera, key light and world it adds are removed afterwards (the scene's own camera and
    world are put back), so it can render a temporary scene inside a user's file too.
    """
    from mathutils import Matrix

    old_world, old_camera = scene.world, scene.camera
    configure_colour_scene(scene, opts)
    added = [(scene.world, bpy.data.worlds)]
    cam_data = bpy.data.cameras.new("MeshRefine datagen camera")
    cam = bpy.data.objects.new("MeshRefine datagen camera", cam_data)
    added += [(cam, bpy.data.objects), (cam_data, bpy.data.cameras)]
    try:
        if opts.sun_strength > 0:
            sun = _key_light(scene, rig, opts.sun_strength)
            added += [(sun, bpy.data.objects), (sun.data, bpy.data.lights)]
        cam_data.type = "ORTHO"
        cam_data.ortho_scale = rig.ortho_scale
        cam_data.clip_start, cam_data.clip_end = rig.near, rig.far
        cam_data.sensor_fit = "AUTO"
        scene.collection.objects.link(cam)
        scene.camera = cam
        paths = []
        for i, view in enumerate(rig.views):
            cam.matrix_world = Matrix(view.camera_to_world.tolist())
            paths.append(out_dir / folder.view_file("rgb", i))
            scene.render.filepath = str(paths[-1])
            bpy.ops.render.render(write_still=True, scene=scene.name)
        return paths
    finally:
        scene.world, scene.camera = old_world, old_camera
        for block, coll in added:  # objects first, then their data
            try:
                coll.remove(block)
            except (ReferenceError, RuntimeError):
                pass


# --------------------------------------------------------------------------- one object
def render_object(src: str, out_dir: str | Path, opts: DatagenOptions) -> dict:
    """Render ``src`` into ``out_dir`` (see the module docstring); returns what meta.json holds."""
    t0 = time.perf_counter()
    out = Path(out_dir)
    reset_scene()
    objects = import_file(str(src))
    v, f = world_triangles(objects)
    try:
        v, f, rep = job.clean_arrays(v, f, name=Path(src).name)
    except job.InputError as e:
        raise DatagenError(e.message) from e
    a0 = math.radians(opts.start_azimuth_deg)
    to_norm, norm = normalising_transform(v, a0, math.radians(opts.elevation_deg))
    vn = v @ to_norm[:3, :3].T + to_norm[:3, 3]
    rig = cameras.CameraRig.fit(vn, start_azimuth=a0, resolution=opts.resolution)
    out.mkdir(parents=True, exist_ok=True)

    if opts.normals not in ("vertex", "face"):
        raise DatagenError(f"unknown normals option {opts.normals!r} (vertex or face)")
    views = render.render_views(vn, f, rig, opts.resolution, engine="CYCLES", normals=opts.normals)
    for i in range(len(rig.views)):
        rgba = images.encode_normals(views["normals"][i], views["mask"][i])
        png.write_png(out / folder.view_file("normal", i), rgba)
        png.write_png(out / folder.view_file("mask", i), rgba[..., 3])
    place_roots(objects, to_norm)
    render_colour_views(bpy.context.scene, rig, out, opts)
    rig.save(out / "cameras.json")
    meta = {
        "source": str(Path(src).resolve()),
        "start_azimuth_deg": float(opts.start_azimuth_deg),
        "elevation_deg": float(opts.elevation_deg),
        "to_normalised": to_norm.tolist(),
        "normalisation_after_tilt": norm,
        "vertices": int(len(vn)),
        "faces": int(len(f)),
        "repairs": rep.repairs,
        "coverage": [float(m.mean()) for m in views["mask"]],
        "options": asdict(opts),
        "blender": bpy.app.version_string,
        "seconds": round(time.perf_counter() - t0, 3),
    }
    folder.atomic_write_json(out / "meta.json", meta)
    return meta


# --------------------------------------------------------------------------- entry points
def _reply(obj: dict) -> None:
    sys.stdout.write(REPLY_PREFIX + json.dumps(obj) + "\n")
    sys.stdout.flush()


def serve(stream=None) -> int:
    """One JSON request per line ``{"src", "out", "options"}`` → one reply line per request."""
    stream = stream or sys.stdin
    _reply({"ready": True, "blender": bpy.app.version_string})
    for line in stream:
        line = line.strip()
        if not line:
            continue
        try:
            req = json.loads(line)
        except json.JSONDecodeError as e:
            _reply({"ok": False, "error": f"bad request: {e}", "kind": "protocol"})
            continue
        if req.get("quit"):
            break
        try:
            meta = render_object(req["src"], req["out"], DatagenOptions.from_dict(req.get("options", {})))
            _reply({"ok": True, "id": req.get("id"), "meta": meta})
        except DatagenError as e:
            _reply({"ok": False, "id": req.get("id"), "error": str(e), "kind": "input"})
        except Exception as e:  # a bug or a Blender failure: report it, keep serving
            _reply(
                {
                    "ok": False,
                    "id": req.get("id"),
                    "error": f"{type(e).__name__}: {e}",
                    "kind": "internal",
                    "traceback": traceback.format_exc(limit=8),
                }
            )
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="datagen", description="Render one object into MeshRefine's training format.")
    p.add_argument("src", nargs="?", help="mesh file (obj, glb, gltf, ply, stl, fbx)")
    p.add_argument("out", nargs="?", help="output folder for this object")
    p.add_argument("--serve", action="store_true", help="read JSON requests on stdin (used by the core)")
    p.add_argument("--options", default="{}", help="DatagenOptions as JSON")
    args = p.parse_args(argv)
    if args.serve:
        return serve()
    if not (args.src and args.out):
        p.error("give SRC and OUT, or --serve")
    try:
        meta = render_object(args.src, args.out, DatagenOptions.from_dict(json.loads(args.options)))
    except DatagenError as e:
        print(f"error: {args.src}: {e}", file=sys.stderr)
        return 2
    print(json.dumps({"ok": True, "meta": meta}))
    return 0
