"""Localized refinement from Blender (bpy wheel, headless): a vertex group on the coarse object is the
region; the result is a new object whose vertices outside the region are the input's."""

from __future__ import annotations

import numpy as np
import pytest
from test_addon_operators import _blender

pytestmark = pytest.mark.blender

CODE = """
names = bh.add_primitive_assembly()
body = bpy.data.objects["Body"]
group = body.vertex_groups.new(name="top")
group.add([v.index for v in body.data.vertices if v.co.z > 0], 1.0, "REPLACE")  # the cube's top face
settings.region_mode, settings.region_group = "GROUP", "top"
settings.iterations = 8
settings.prompt = "a snowman"
c = selection.collect(bpy.context)
root = session.job_root_for(settings, c.base_name)
job, _ = J.prepare_job_from_arrays(root, c.vertices, c.faces, session.job_params(settings, prefs), 0.0, region=c.region)
rig = __import__("meshrefine_core.job.cameras", fromlist=["x"]).CameraRig.load(job.path("cameras.json"))
import bmesh, numpy as np
bm = bmesh.new(); bmesh.ops.create_icosphere(bm, subdivisions=4, radius=0.33)
sv = np.array([v.co[:] for v in bm.verts]); sv[:, 2] *= 1.3
sf = np.array([[v.index for v in f.verts] for f in bm.faces]); bm.free()
tgt = render.render_views(sv, sf, rig, 256)
for i in range(6):  # stand-ins for stages 1-2: the same images as the generated and the composited targets
    rgba = images.encode_normals(tgt["normals"][i], tgt["mask"][i])
    for kind in ("normal", "target_normal"):
        png.write_png(job.path("multiview/" + view_file(kind, i)), rgba)
    png.write_png(job.path("multiview/" + view_file("rgb", i)), rgba[..., :3])
    for kind in ("mask", "target_mask"):
        png.write_png(job.path("multiview/" + view_file(kind, i)), rgba[..., 3])
mark_done(job, "multiview", producer="test")
mark_done(job, "masks", producer="test")
r = run(step="REFINE", mode="SYNC")
obj = bpy.data.objects.get("Body_refined")
out = {"run": r, "status": state.status, "exists": obj is not None, "job": str(job.root),
       "coarse": c.vertices.tolist(), "region": c.region.tolist()}
if obj is not None:
    v, f = bh.mesh_world(obj.name)
    out.update(result=v.tolist())
emit(out)
"""


def test_vertex_group_region_keeps_the_rest_exactly(tmp_path):
    from scipy.spatial import cKDTree

    from meshrefine_core.job.folder import JobDir

    res = _blender(CODE, tmp_path)
    assert res["run"].get("ok") == ["FINISHED"], res
    assert res["status"] == "done" and res["exists"]
    coarse, region, out = (np.array(res[k]) for k in ("coarse", "region", "result"))
    assert 0 < (region > 0).sum() < len(region)  # the cube's top only
    diag = np.linalg.norm(coarse.max(0) - coarse.min(0))
    d_out = cKDTree(out).query(coarse[region == 0])[0]
    assert d_out.max() < 1e-6 * diag  # outside the region: the input's vertices (float32 round trip)
    d_in = cKDTree(out).query(coarse[region > 0])[0]
    assert d_in.max() > 1e-3 * diag  # the region moved
    job = JobDir.open(res["job"])
    assert job.path("region.npy").is_file() and job.data["stages"]["refine"]["info"]["region"]["fixed"] > 0
