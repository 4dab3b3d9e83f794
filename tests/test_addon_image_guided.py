"""Image-guided stage 1 from the panel (real Blender, tiny models): a generated Blender image as the
Picture is saved into the job folder, replaces stage 1, and 'Run all' ends in a new object."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import pytest
from blender_helpers import run_blender

pytestmark = [pytest.mark.blender, pytest.mark.slow]


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory):
    from meshrefine_core.testing import tiny_sd

    root = tmp_path_factory.mktemp("models")
    tiny_sd.build_tiny_models(root, ["wonder3d"])  # no SD 1.5: a pictured stage 1 needs none
    return root


def test_run_all_with_a_blender_image_as_the_picture(tiny_models, tmp_path):
    code = f"""
    import numpy as np
    prefs = bh.enable_repo_addon()
    from addon import panel, session, selection, job as J
    prefs.models_dir = {str(tiny_models)!r}
    prefs.device = "cpu"
    settings = bpy.context.scene.meshrefine
    settings.job_dir = {str(tmp_path / "jobs")!r}
    settings.prompt = ""  # a picture needs no prompt
    settings.iterations = 3
    names = bh.add_primitive_assembly()
    # a generated (never saved) image: a dark ellipse on a transparent background
    img = bpy.data.images.new("Concept", 200, 260, alpha=True)
    yy, xx = np.mgrid[0:260, 0:200]
    inside = (((xx - 100) / 60.0) ** 2 + ((yy - 130) / 110.0) ** 2 <= 1).astype(np.float32)
    px = np.zeros((260, 200, 4), np.float32)
    px[..., 0], px[..., 1], px[..., 2], px[..., 3] = 0.4, 0.3, 0.2, inside
    img.pixels.foreach_set(px.ravel())
    settings.guide_image = img
    class Self: pass
    me = Self(); me.layout = bh.RecordingLayout()
    panel.VIEW3D_PT_meshrefine_controls.draw(me, bpy.context)
    out = {{"drawn": [str(e["args"]) for e in me.layout.calls("prop")]}}
    c = selection.collect(bpy.context)
    J.prepare_job_from_arrays(session.job_root_for(settings, c.base_name), c.vertices, c.faces,
                              {{"multiview": {{"steps": 2}}}}, 0.0)
    state = bpy.context.window_manager.meshrefine_state
    try:
        r = sorted(bpy.ops.meshrefine.run(step="ALL", mode="SYNC"))
    except RuntimeError as e:
        r = str(e)
    out["run"] = {{"result": r, "status": state.status, "error": state.error}}
    out["job"] = state.job_path
    out["result"] = state.result_object
    out["objects"] = sorted(o.name for o in bpy.data.objects)
    out["picture"] = img.filepath  # the user's image is not repointed at the saved copy
    emit(out)
    """
    res = run_blender(textwrap.dedent(code), tmp_path, timeout=600)
    assert any("guide_image" in d for d in res["drawn"]), res["drawn"]
    assert res["run"]["result"] == ["FINISHED"] and res["run"]["status"] == "done", res["run"]
    assert res["result"] and res["result"] in res["objects"] and len(res["objects"]) == 4  # Body, Head, Nose + result
    assert res["picture"] == ""
    job = Path(res["job"])
    data = json.loads((job / "job.json").read_text())
    saved = job / "guide_image.png"
    assert saved.is_file() and data["params"]["single"]["image"] == str(saved)
    info = data["stages"]["single"]["info"]
    assert info["source"] == "image" and info["cutout"] == "alpha" and info["picture_size"] == [200, 260]
    assert 0 < info["fit"]["iou"] <= 1 and isinstance(info["warnings"], list)
    assert data["stages"]["refine"]["status"] == "done"
    assert (job / "single" / "image.png").is_file() and (job / "single" / "mask.png").is_file()
