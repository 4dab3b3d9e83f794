"""The resident worker from Blender: "Preview image" pressed twice in one Blender session reuses one
worker process and its loaded models (tiny random models; the real loading path)."""

from __future__ import annotations

import textwrap

import pytest
from blender_helpers import run_blender

pytestmark = [pytest.mark.blender, pytest.mark.slow]


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory):
    from meshrefine_core.testing import tiny_sd

    root = tmp_path_factory.mktemp("models")
    tiny_sd.build_tiny_models(root, ["sd15", "controlnet-depth", "sam"])
    return root


def test_preview_twice_reuses_the_worker_and_its_models(tiny_models, tmp_path):
    code = f"""
    import time
    prefs = bh.enable_repo_addon()
    from addon import session, selection, job as J
    prefs.models_dir = {str(tiny_models)!r}
    prefs.device = "cpu"
    out = {{"mode": prefs.worker_mode}}
    settings = bpy.context.scene.meshrefine
    settings.job_dir = {str(tmp_path / "jobs")!r}
    settings.prompt = "a snowman"
    settings.seed = 7
    state = bpy.context.window_manager.meshrefine_state
    bh.add_primitive_assembly()
    c = selection.collect(bpy.context)
    J.prepare_job_from_arrays(session.job_root_for(settings, c.base_name), c.vertices, c.faces,
                              {{"single": {{"steps": 2, "resolution": 64}}}}, 0.0)
    runs = []
    for seed in (7, 8):  # a new seed: the second press runs the stage again (not skipped as up to date)
        settings.seed = seed
        t0 = time.monotonic()
        try:
            r = sorted(bpy.ops.meshrefine.run(step="PREVIEW", mode="SYNC"))
        except RuntimeError as e:
            r = str(e)
        runs.append({{"result": r, "status": state.status, "error": state.error,
                      "seconds": time.monotonic() - t0, "stages": session.ACTIVE.stage_results,
                      "models": session.ACTIVE.models, "pid": session.ACTIVE.worker.pid,
                      "starts": session.RESIDENT.starts}})
    out["runs"] = runs
    proc = session.RESIDENT.proc
    out["alive_between"] = proc.poll() is None
    bpy.ops.preferences.addon_disable(module="addon")  # unregister stops the resident worker
    out["stopped"] = proc.wait(timeout=30)
    out["resident_after"] = session.RESIDENT is None
    emit(out)
    """
    res = run_blender(textwrap.dedent(code), tmp_path, timeout=400)
    first, second = res["runs"]
    assert res["mode"] == "RESIDENT"
    for run in (first, second):
        assert run["result"] == ["FINISHED"] and run["status"] == "done", run
        assert run["stages"] == {"single": "ran"}
    assert first["models"]["loads"] >= 1  # SD 1.5 + ControlNet, SAM
    assert second["models"]["loads"] == 0 and second["models"]["hits"] >= 1  # nothing reloaded
    assert first["pid"] == second["pid"] and second["starts"] == 1  # one worker process
    assert res["alive_between"] and res["stopped"] == 0 and res["resident_after"]
    print({i: round(r["seconds"], 2) for i, r in enumerate(res["runs"])})
