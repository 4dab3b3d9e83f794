"""Stages 1-2 from the panel's buttons on tiny random models (real diffusers/transformers loading path).

The tiny models' outputs are noise: this checks the plumbing from Blender — renders, the worker,
the model folder preference, images appearing as datablocks — not image quality.
"""

from __future__ import annotations

import pytest
from blender_helpers import run_blender, tiny_models_fixture

pytestmark = [pytest.mark.blender, pytest.mark.slow]


tiny_models = tiny_models_fixture("sd15", "controlnet-depth", "wonder3d", "sam")


def test_preview_and_views_stages_on_tiny_models(tiny_models, tmp_path):
    code = f"""
    import time
    from addon import panel, session
    # few denoising steps (not in the panel: a job parameter, as `--set single.steps=2` on the CLI)
    prefs, settings, names = bh.start_addon({str(tiny_models)!r}, {str(tmp_path / "jobs")!r}, "a snowman",
                                            {{"single": {{"steps": 2}}, "multiview": {{"steps": 2}}}})
    settings.seed = 7
    before = bh.snapshot(names)
    out = {{"stages": {{k: session.stages_for(k, False) for k in ("PREVIEW", "VIEWS")}}}}
    # Preview image + Views in one worker run (one start-up of torch/diffusers instead of two)
    t0 = time.monotonic()
    out["run"] = dict(bh.press(stages="single,multiview,masks"), seconds=time.monotonic() - t0)
    out["images"] = {{i.name: list(i.size) for i in bpy.data.images if i.name.startswith("MR ")}}
    # the panel's image preview and "Show in Image Editor" with the real images
    settings.preview = "rgb"
    layout = bh.draw_panel(panel.VIEW3D_PT_meshrefine_images)
    out["icon"] = [e["args"]["icon_value"] for e in layout.calls("template_icon")]
    out["show_image"] = [e["props"] for e in layout.calls("operator")]
    area = bpy.context.screen.areas[0]
    area.type = "IMAGE_EDITOR"
    bpy.ops.meshrefine.show_image(image="MR Body normals")
    out["editor_image"] = area.spaces.active.image.name
    out["unchanged"] = bh.snapshot(names) == before
    out["objects"] = sorted(o.name for o in bpy.data.objects)
    emit(out)
    """
    res = run_blender(code, tmp_path, timeout=400)
    assert res["stages"] == {"PREVIEW": ["single"], "VIEWS": ["multiview", "masks"]}
    assert res["run"]["result"] == ["FINISHED"] and res["run"]["status"] == "done", res["run"]
    imgs = res["images"]
    assert imgs["MR Body single"] == [512, 512]
    assert imgs["MR Body depth"] == [512, 512]
    for kind in ("coarse", "normals", "rgb", "masks"):
        assert imgs[f"MR Body {kind}"] == [768, 512], kind  # six 256² views, 3 × 2
    assert res["unchanged"] and res["objects"] == ["Body", "Head", "Nose"]
    assert len(res["icon"]) == 1  # the image's preview icon (its id is 0 headless: no preview renders)
    assert res["show_image"] == [{"image": "MR Body rgb"}]  # "Show in Image Editor" for the image shown
    assert res["editor_image"] == "MR Body normals"
    print({k: round(v["seconds"], 1) for k, v in res.items() if isinstance(v, dict) and "seconds" in v})
