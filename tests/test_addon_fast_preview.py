"""The panel's image preset reaches stage 1: 'Preview image' with Fast runs the LCM-LoRA preset (tiny models)."""

from __future__ import annotations

import json
import textwrap

import pytest
from blender_helpers import run_blender

pytestmark = [pytest.mark.blender, pytest.mark.slow]


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory):
    from meshrefine_core.testing import tiny_sd

    root = tmp_path_factory.mktemp("models")
    tiny_sd.build_tiny_models(root, ["sd15", "controlnet-depth", "lcm-lora-sd15"])
    return root


def test_preview_image_uses_the_panels_preset(tiny_models, tmp_path):
    code = f"""
    prefs = bh.enable_repo_addon()
    from addon import panel, session
    prefs.models_dir = {str(tiny_models)!r}
    prefs.device = "cpu"
    settings = bpy.context.scene.meshrefine
    settings.job_dir = {str(tmp_path / "jobs")!r}
    settings.prompt = "a snowman"
    out = {{"default": settings.single_preset}}
    settings.single_preset = "fast"
    class Self: pass
    me = Self(); me.layout = bh.RecordingLayout()
    panel.VIEW3D_PT_meshrefine_controls.draw(me, bpy.context)
    out["drawn"] = [e["args"] for e in me.layout.calls("prop")]
    bh.add_primitive_assembly()
    state = bpy.context.window_manager.meshrefine_state
    try:
        r = sorted(bpy.ops.meshrefine.run(step="PREVIEW", mode="SYNC"))
    except RuntimeError as e:
        r = str(e)
    out["run"] = {{"result": r, "status": state.status, "error": state.error}}
    out["job"] = state.job_path
    emit(out)
    """
    res = run_blender(textwrap.dedent(code), tmp_path, timeout=400)
    assert res["default"] == "standard"
    assert any("single_preset" in str(args) for args in res["drawn"]), res["drawn"]
    assert res["run"]["result"] == ["FINISHED"] and res["run"]["status"] == "done", res["run"]
    job = json.loads((tmp_path / "jobs" / "Body" / "job.json").read_text()) if not res["job"] else None
    if job is None:
        from pathlib import Path

        job = json.loads((Path(res["job"]) / "job.json").read_text())
    assert job["params"]["single"]["preset"] == "fast"
    info = job["stages"]["single"]["info"]
    assert info["preset"] == "fast" and info["timesteps"] == 4
