"""The resident worker from Blender: "Preview image" pressed twice in one Blender session reuses one
worker process and its loaded models (tiny random models; the real loading path)."""

from __future__ import annotations

import pytest
from blender_helpers import run_blender, tiny_models_fixture

pytestmark = [pytest.mark.blender, pytest.mark.slow]

tiny_models = tiny_models_fixture("sd15", "controlnet-depth", "sam")


def test_preview_twice_reuses_the_worker_and_its_models(tiny_models, tmp_path):
    code = f"""
    import time
    from addon import session
    prefs, settings, names = bh.start_addon({str(tiny_models)!r}, {str(tmp_path / "jobs")!r}, "a snowman",
                                            {{"single": {{"steps": 2, "resolution": 64}}}})
    out = {{"mode": prefs.worker_mode}}
    runs = []
    for seed in (7, 8):  # a new seed: the second press runs the stage again (not skipped as up to date)
        settings.seed = seed
        t0 = time.monotonic()
        run = bh.press("PREVIEW")
        run.update(seconds=time.monotonic() - t0, stages=session.ACTIVE.stage_results, models=session.ACTIVE.models,
                   pid=session.ACTIVE.worker.pid, starts=session.RESIDENT.starts)
        runs.append(run)
    out["runs"] = runs
    proc = session.RESIDENT.proc
    out["alive_between"] = proc.poll() is None
    bpy.ops.preferences.addon_disable(module="addon")  # unregister stops the resident worker
    out["stopped"] = proc.wait(timeout=30)
    out["resident_after"] = session.RESIDENT is None
    emit(out)
    """
    res = run_blender(code, tmp_path, timeout=400)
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
