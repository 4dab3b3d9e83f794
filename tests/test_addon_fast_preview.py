"""The panel's image preset reaches stage 1: 'Preview image' with Fast runs the LCM-LoRA preset (tiny models)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from blender_helpers import run_blender, tiny_models_fixture

pytestmark = [pytest.mark.blender, pytest.mark.slow]

tiny_models = tiny_models_fixture("sd15", "controlnet-depth", "lcm-lora-sd15")


def test_preview_image_uses_the_panels_preset(tiny_models, tmp_path):
    code = f"""
    from addon import panel
    prefs, settings, names = bh.start_addon({str(tiny_models)!r}, {str(tmp_path / "jobs")!r}, "a snowman")
    out = {{"default": settings.single_preset}}
    settings.single_preset = "fast"
    out["drawn"] = [e["args"] for e in bh.draw_panel(panel.VIEW3D_PT_meshrefine_controls).calls("prop")]
    out["run"] = bh.press("PREVIEW")
    emit(out)
    """
    res = run_blender(code, tmp_path, timeout=400)
    assert res["default"] == "standard"
    assert any("single_preset" in str(args) for args in res["drawn"]), res["drawn"]
    assert res["run"]["result"] == ["FINISHED"] and res["run"]["status"] == "done", res["run"]
    job = json.loads((Path(res["run"]["job"]) / "job.json").read_text())
    assert job["params"]["single"]["preset"] == "fast"
    info = job["stages"]["single"]["info"]
    assert info["preset"] == "fast" and info["timesteps"] == 4
