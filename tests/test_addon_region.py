"""Localized refinement from Blender (bpy wheel, headless): a vertex group on the coarse object, or the
faces selected in Edit Mode ("Use selection"), is the region; the masks stage composites stage 3's
targets (shown as the "Targets" image sheet); the result is a new object whose vertices outside the
region are the input's."""

from __future__ import annotations

import numpy as np
import pytest
from test_addon_operators import _blender

from meshrefine_core.job.folder import JobDir
from meshrefine_core.mesh import ply
from meshrefine_core.mesh.region import REGION_FILE

pytestmark = pytest.mark.blender

#: choose the region, then {after} (each test's own checks); the set-up between is shared
CODE = """
names = bh.add_primitive_assembly()
body = bpy.data.objects["Body"]
before = bh.snapshot(names)
{choose}
settings.iterations = 8
settings.prompt = "a snowman"
c = selection.collect(bpy.context)
root = session.job_root_for(settings, c.base_name)
masks = {{"method": "threshold", "distrust_iou": 0.0, "distrust_share": 1.0}}  # no SAM; keep every view
job, _ = J.prepare_job_from_arrays(root, c.vertices, c.faces, dict(session.job_params(settings, prefs), masks=masks),
                                   0.0, region=c.region)
rig = __import__("meshrefine_core.job.cameras", fromlist=["x"]).CameraRig.load(job.path("cameras.json"))
import bmesh, numpy as np
from PIL import Image
from addon import results, panel
bm = bmesh.new(); bmesh.ops.create_icosphere(bm, subdivisions=4, radius=0.33)
sv = np.array([v.co[:] for v in bm.verts]); sv[:, 2] *= 1.3
sf = np.array([[v.index for v in f.verts] for f in bm.faces]); bm.free()
tgt = render.render_views(sv, sf, rig, 256)
for i in range(6):  # a stand-in for stage 2: the generated normals, colours (on transparent) and masks
    rgba = images.encode_normals(tgt["normals"][i], tgt["mask"][i])
    png.write_png(job.path("multiview/" + view_file("normal", i)), rgba)
    png.write_png(job.path("multiview/" + view_file("rgb", i)), rgba)
    png.write_png(job.path("multiview/" + view_file("mask", i)), rgba[..., 3])
mark_done(job, "multiview", producer="test")
out = {{"views": run(step="VIEWS", stages="masks")}}  # Blender renders the coarse; the masks stage composites

def tile0(kind):  # the first view of an image sheet, row 0 at the top
    im = bpy.data.images.get(results.image_name(c.base_name, kind))
    if im is None:
        return None
    w, h = im.size
    px = np.empty(w * h * 4, np.float32); im.pixels.foreach_get(px)
    return px.reshape(h, w, 4)[::-1][:256, :256]

t = tile0("targets")
if t is not None:
    f0, g0 = (np.asarray(Image.open(job.path("multiview/" + view_file(k, 0))), np.float32) / 255
              for k in ("target_normal", "normal"))
    out["targets"] = {{"size": list(bpy.data.images[results.image_name(c.base_name, "targets")].size),
                      "vs_file": float(np.abs(t - f0).max()),
                      "vs_generated": float(np.abs(t - g0)[..., :3].mean()),
                      "vs_coarse": float(np.abs(t - tile0("coarse"))[..., :3].mean())}}
settings.preview = "targets"
me = type("Self", (), {{}})(); me.layout = bh.RecordingLayout()
panel.VIEW3D_PT_meshrefine_images.draw(me, bpy.context)
out["shown"] = [e["props"].get("image") for e in me.layout.calls("operator")
                if e["args"]["operator"] == "meshrefine.show_image"]
r = run(step="REFINE", mode="SYNC")
obj = bpy.data.objects.get("Body_refined")
out.update({{"run": r, "status": state.status, "exists": obj is not None, "job": str(job.root),
            "coarse": c.vertices.tolist(), "region": c.region.tolist(), "had_region": job.path("region.npy").is_file()}})
if obj is not None:
    v, f = bh.mesh_world(obj.name)
    out.update(result=v.tolist())
{after}
emit(out)
"""

GROUP = """
group = body.vertex_groups.new(name="top")
group.add([v.index for v in body.data.vertices if v.co.z > 0], 1.0, "REPLACE")  # the cube's top face
settings.region_mode, settings.region_group = "GROUP", "top"
"""

#: after the group run: the same job without a region; its targets (files and image) go
GROUP_AFTER = """
settings.region_mode = "NONE"
name = results.image_name(c.base_name, "targets")
mat = bpy.data.materials.new("uses the targets")  # the user put the sheet into a material
mat.use_nodes = True
mat.node_tree.nodes.new("ShaderNodeTexImage").image = bpy.data.images[name]
out["whole_views"] = run(step="VIEWS", stages="masks")
out["kept_while_used"] = name in bpy.data.images and mat.node_tree.nodes["Image Texture"].image is not None
bpy.data.materials.remove(mat)
out["whole_views_2"] = run(step="VIEWS", stages="masks")
out["targets_after"] = name in bpy.data.images
"""

#: all three objects in Edit Mode; the Body's top and front faces and the Nose's front cap selected
SELECTION = """
import bmesh
bpy.ops.object.mode_set(mode="EDIT")
picked = []
for n in names:
    o = bpy.data.objects[n]
    bm = bmesh.from_edit_mesh(o.data)
    for f in bm.faces:
        ctr = o.matrix_world @ f.calc_center_median()
        on = (n == "Body" and (ctr.z > 0.9 or ctr.y < -0.35)) or (n == "Nose" and ctr.y < -0.55)
        f.select_set(on)
        if on:
            picked += [list(o.matrix_world @ v.co) for v in f.verts]
    bmesh.update_edit_mesh(o.data)
settings.region_mode = "SELECTION"
"""

SELECTION_AFTER = """
out["picked"] = picked
out["modes"] = sorted({o.mode for o in bpy.data.objects if o.name in names})
def hint():  # the Controls panel's note that outside Edit Mode the stored face selection counts
    return "stored face selection" in " ".join(e["args"].get("text", "")
                                               for e in bh.draw_panel(panel.VIEW3D_PT_meshrefine_controls).calls("label"))
out["hint_in_edit"] = hint()
bpy.ops.object.mode_set(mode="OBJECT")
out["hint_in_object"] = hint()
out["unchanged"] = bh.snapshot(names) == before
"""


def _check_run(res):
    """The shared checks: the targets sheet shows the composites; the result keeps the rest exactly."""
    from scipy.spatial import cKDTree

    assert res["views"].get("ok") == ["FINISHED"], res["views"]
    tg = res["targets"]
    assert tg["size"] == [3 * 256, 2 * 256] and tg["vs_file"] < 0.01  # the job's target_normal files
    assert tg["vs_generated"] > 0.01 and tg["vs_coarse"] > 0.01  # neither the generated nor the coarse views
    assert res["shown"] and res["shown"][0].endswith(" targets"), res["shown"]
    assert res["run"].get("ok") == ["FINISHED"], res
    assert res["status"] == "done" and res["exists"]
    coarse, region, out = (np.array(res[k]) for k in ("coarse", "region", "result"))
    assert 0 < (region > 0).sum() < len(region)
    diag = np.linalg.norm(coarse.max(0) - coarse.min(0))
    d_out = cKDTree(out).query(coarse[region == 0])[0]
    assert d_out.max() < 1e-6 * diag  # outside the region: the input's vertices (float32 round trip)
    d_in = cKDTree(out).query(coarse[region > 0])[0]
    assert d_in.max() > 1e-3 * diag  # the region moved
    job = JobDir.open(res["job"])
    assert res["had_region"] and job.data["stages"]["refine"]["info"]["region"]["fixed"] > 0
    return job


def test_vertex_group_region_keeps_the_rest_exactly(tmp_path):
    res = _blender(CODE.format(choose=GROUP, after=GROUP_AFTER), tmp_path)
    job = _check_run(res)
    assert 0 < (np.array(res["region"]) > 0).sum() <= 4  # the cube's top only
    assert res["whole_views"].get("ok") == ["FINISHED"], res["whole_views"]
    assert not job.path(REGION_FILE).exists() and not job.path("multiview/target_normal_00.png").exists()
    assert res["kept_while_used"]  # a material uses the sheet: never removed
    assert res["whole_views_2"].get("ok") == ["FINISHED"], res["whole_views_2"]
    assert res["targets_after"] is False  # no stale Targets image once the job has no region


def test_use_selection_region_is_the_selected_faces(tmp_path):
    from scipy.spatial import cKDTree

    res = _blender(CODE.format(choose=SELECTION, after=SELECTION_AFTER), tmp_path)
    assert res["modes"] == ["EDIT"]  # the run went from Edit Mode
    job = _check_run(res)
    assert res["unchanged"]  # the user's objects: only a new one was added
    assert not res["hint_in_edit"] and res["hint_in_object"]  # the panel says what counts outside Edit Mode
    picked = np.unique(np.round(np.array(res["picked"]), 6), axis=0)
    assert len(picked) == 4 + 2 + 12  # top (4) and front (4, 2 shared) of the cube, the nose's cap (12)
    v, _ = ply.read_ply(job.path("coarse.ply"))
    norm = job.data["normalisation"]
    world = np.asarray(v, np.float64) * norm["scale"] + np.asarray(norm["center"])
    weights = np.load(job.path(REGION_FILE))
    d, _ = cKDTree(picked).query(world)
    on = d < 1e-5
    assert on.sum() == len(picked)  # every selected face's vertex is in the job's mesh, once
    assert np.all(weights[on] == 1.0) and np.all(weights[~on] == 0.0)
