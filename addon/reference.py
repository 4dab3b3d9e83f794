"""Stage-3 targets rendered by Blender from a reference object ("Refine toward reference").

A weights-free path: instead of generated normal views (stages 1-2, which need the diffusion
models), a second, detailed object in the scene is rendered in the job's camera rig and its
renders become the ``multiview`` and ``masks`` stages' outputs. Stage 3 then refines the coarse
selection toward it — the add-on's counterpart of the CLI's offline demo (``meshrefine demo``).

- Geometry: the reference's evaluated world-space triangles (``selection.reference_triangles``,
  the coarse selection's depsgraph path, called by ``session.begin`` before the job is made),
  mapped into the job's normalised frame with the *coarse* job's normalisation (job.json
  ``normalisation``), so the reference is seen where and as large as it stands beside the coarse
  mesh.
- Normals and masks: ``render.render_views`` in the job's rig at the multi-view resolution,
  encoded with the core's encoders (``images.encode_normals``, ``png.write_png``).
- Colour (``rgb_XX.png``, for the texture stage): datagen's colour render (white world, key sun,
  Cycles) of a temporary copy of the reference's evaluated mesh with its materials, in a
  temporary scene that is removed afterwards.

job.json records where the targets came from (``reference``: object name, a key of what was
rendered, the files' hashes) and the stages are marked done with ``producer="blender-reference"``.
A rerun with the same key and unchanged files reuses them; anything else renders again, so targets
of another reference are never used. Generated views (stage 2) found in multiview/ are copied to
``multiview_generated/`` before they are replaced.
"""

from __future__ import annotations

import hashlib
import shutil
import tempfile
import time
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix

from . import datagen, render
from . import job as jobmod
from ._core import cameras, folder, images, png, runner

PRODUCER = "blender-reference"
RECORD = "reference"  # job.json key of the note
KEPT_FOLDER = "multiview_generated"  # where generated views are kept before the reference replaces them
#: bump when what is rendered changes (invalidates the recorded key)
VERSION = "1"
#: Cycles samples of the colour views: datagen's 16 take ~10 s for six 256² views on two cores; 8
#: are visibly noise-free enough for the texture stage at half the wait
COLOUR_SAMPLES = 8
TARGET_FILES = [
    f"multiview/{folder.view_file(k, i)}" for k in ("normal", "mask", "rgb") for i in range(cameras.N_VIEWS)
]


def normalised_geometry(vertices: np.ndarray, faces: np.ndarray, norm: dict) -> tuple[np.ndarray, np.ndarray]:
    """World-space reference triangles in the coarse job's normalised frame (float64, int64)."""
    return jobmod.apply_normalisation(np.asarray(vertices, np.float64), norm), np.asarray(faces, np.int64)


def material_signature(obj) -> str:
    """What of ``obj``'s materials the colour views show, as text: per slot the material's name and
    viewport colour, its nodes' types, input values and images, and its links. Cheap; edits it does
    not see (e.g. an image's pixels painted in place) need a forced run."""
    parts = []
    for slot in obj.material_slots:
        m = slot.material
        if m is None:
            parts.append("-")
            continue
        parts.append(f"{m.name}{tuple(m.diffuse_color)}")
        nodes = m.node_tree.nodes if m.node_tree else []
        for node in sorted(nodes, key=lambda n: n.name):
            parts.append(f"{node.name}:{node.bl_idname}")
            for sock in node.inputs:
                v = getattr(sock, "default_value", None)
                parts.append(repr(tuple(v) if hasattr(v, "__len__") and not isinstance(v, str) else v))
            img = getattr(node, "image", None)
            if img is not None:
                parts.append(f"{img.name}:{img.filepath}:{tuple(img.size)}")
        for link in m.node_tree.links if m.node_tree else []:
            parts.append(
                f"{link.from_node.name}.{link.from_socket.identifier}>{link.to_node.name}.{link.to_socket.identifier}"
            )
    return "|".join(parts)


def target_key(obj, vertices: np.ndarray, faces: np.ndarray, job: "folder.JobDir", resolution: int) -> str:
    """A hash of everything the targets depend on: the reference's normalised geometry, its name and
    materials (:func:`material_signature`), the rig, the resolution and this module's version."""
    h = hashlib.sha256()
    h.update(f"{VERSION}|{obj.name}|{resolution}|".encode())
    h.update(material_signature(obj).encode())
    h.update(np.ascontiguousarray(vertices, np.float32).tobytes())
    h.update(np.ascontiguousarray(faces, np.int64).tobytes())
    h.update((folder.file_hash(job.path("cameras.json")) or "").encode())
    return h.hexdigest()


def targets_current(job: "folder.JobDir", key: str) -> bool:
    """Whether multiview/ holds this key's targets, untouched, and both stages are still done."""
    note = job.data.get(RECORD)
    if not isinstance(note, dict) or note.get("key") != key:
        return False
    files = note.get("files") or {}
    if any(files.get(p) != folder.file_hash(job.path(p)) for p in TARGET_FILES):
        return False
    recs = job.data.get("stages", {})
    return all(
        recs.get(s, {}).get("producer") == PRODUCER and runner.is_up_to_date(job, runner.STAGES[s])
        for s in ("multiview", "masks")
    )


def write_targets(
    job: "folder.JobDir",
    obj,
    vertices: np.ndarray,
    faces: np.ndarray,
    key: str,
    options: "render.RenderOptions",
    colour: "datagen.DatagenOptions | None" = None,
) -> dict:
    """Render the normalised reference into multiview/ (normals, masks, colour) and mark the
    ``multiview`` and ``masks`` stages done; returns job.json's note.

    Generated views already there are kept first (:func:`keep_generated`); while the files are
    rewritten both stages are recorded as not done, so a failure half-way never leaves a mix of
    old and new targets marked done.
    """
    t0 = time.perf_counter()
    kept = keep_generated(job)
    for stage in ("multiview", "masks"):
        job.set_stage(stage, status="running", hash=None, producer=PRODUCER, started=time.strftime("%Y-%m-%dT%H:%M:%S"))
    try:
        note = _render_into(job, obj, vertices, faces, key, options, colour)
    except BaseException as e:
        for stage in ("multiview", "masks"):
            job.set_stage(stage, status="failed", hash=None, error=f"reference render: {type(e).__name__}: {e}")
        raise
    note.update(seconds=round(time.perf_counter() - t0, 3), kept_generated=kept)
    with job.edit() as d:
        d[RECORD] = note
    for stage in ("multiview", "masks"):
        runner.mark_done(job, stage, producer=PRODUCER, seconds=note["seconds"])
        job.set_stage(stage, reference=obj.name, error=None)
    return note


def keep_generated(job: "folder.JobDir") -> str:
    """Copy stage 2's views made by another producer (Wonder3D, given targets) from multiview/ to
    ``multiview_generated/`` before the reference's renders replace them; returns that folder ("" if
    there was nothing to keep). Generated views take minutes on a GPU: they are never just lost."""
    rec = job.data.get("stages", {}).get("multiview", {})
    if rec.get("status") != "done" or rec.get("producer") == PRODUCER:
        return ""
    files = [p for p in TARGET_FILES if job.path(p).is_file()]
    if not files:
        return ""
    dst = job.path(KEPT_FOLDER)
    dst.mkdir(parents=True, exist_ok=True)
    for p in files:
        shutil.copy2(job.path(p), dst / Path(p).name)
    return KEPT_FOLDER


def _render_into(job, obj, vertices, faces, key, options, colour) -> dict:
    """Write the 18 target files; returns the note without timing."""
    rig = cameras.CameraRig.load(job.path("cameras.json"))
    res = int(options.view_resolution)
    views = render.render_views(vertices, faces, rig, res, options.engine, options.normals)
    out = job.path("multiview")
    out.mkdir(parents=True, exist_ok=True)
    for i in range(cameras.N_VIEWS):
        rgba = images.encode_normals(views["normals"][i], views["mask"][i])
        png.write_png(out / folder.view_file("normal", i), rgba)
        png.write_png(out / folder.view_file("mask", i), rgba[..., 3])
    colour = colour or datagen.DatagenOptions(samples=COLOUR_SAMPLES)
    colour.resolution = res
    render_colour(obj, job.data["normalisation"], rig, out, colour)
    return {
        "object": obj.name,
        "key": key,
        "vertices": int(len(vertices)),
        "faces": int(len(faces)),
        "coverage": [round(float(m.mean()), 4) for m in views["mask"]],
        "files": {p: folder.file_hash(job.path(p)) for p in TARGET_FILES},
    }


def render_colour(obj, norm: dict, rig: "cameras.CameraRig", out_dir: Path, opts: "datagen.DatagenOptions") -> None:
    """``rgb_XX.png``: datagen's colour render of a copy of ``obj``'s evaluated mesh (its materials
    kept) placed in the normalised frame, alone in a temporary scene; nothing of ``obj`` changes."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    ob_eval = obj.evaluated_get(depsgraph)
    mesh = bpy.data.meshes.new_from_object(ob_eval, preserve_all_data_layers=True, depsgraph=depsgraph)
    scene = bpy.data.scenes.new("MeshRefine reference colour (temporary)")
    copy = bpy.data.objects.new("MeshRefine reference copy", mesh)
    tmp = Path(tempfile.mkdtemp(prefix="meshrefine_reference_"))
    had_render_result = "Render Result" in bpy.data.images
    try:
        scene.collection.objects.link(copy)
        copy.matrix_world = Matrix(to_normalised(norm).tolist()) @ ob_eval.matrix_world
        for path in datagen.render_colour_views(scene, rig, tmp, opts):  # then moved in: no half-written file
            shutil.move(str(path), str(out_dir / path.name))
    finally:
        bpy.data.objects.remove(copy)
        bpy.data.meshes.remove(mesh)
        bpy.data.scenes.remove(scene)
        if not had_render_result and "Render Result" in bpy.data.images:
            bpy.data.images.remove(bpy.data.images["Render Result"])
        shutil.rmtree(tmp, ignore_errors=True)


def to_normalised(norm: dict) -> np.ndarray:
    """4×4 world → normalised matrix of ``norm`` (``(x − center) / scale``)."""
    s, c = float(norm["scale"]), np.asarray(norm["center"], np.float64)
    m = np.eye(4)
    m[:3, :3] /= s
    m[:3, 3] = -c / s
    return m


def prepare(job: "folder.JobDir", obj, v_world: np.ndarray, faces: np.ndarray, options, force: bool = False) -> dict:
    """The targets of reference ``obj`` (world-space triangles from ``selection.reference_triangles``)
    for ``job``: reused when current (and not ``force``), else rendered. Returns ``{"object",
    "rendered", "seconds"}``."""
    v, f = normalised_geometry(v_world, faces, job.data["normalisation"])
    key = target_key(obj, v, f, job, options.view_resolution)
    if not force and targets_current(job, key):
        return {"object": obj.name, "rendered": False, "seconds": 0.0}
    note = write_targets(job, obj, v, f, key, options)
    return {"object": obj.name, "rendered": True, "seconds": note["seconds"]}
