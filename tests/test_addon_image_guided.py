"""Image-guided stage 1 from the panel (real Blender, tiny models): a generated Blender image as the
Picture is saved into the job folder and replaces stage 1; the panel shows the fit's IoU, a picture of
another object gives the low-IoU warning (alert row, operator report), shown as the last run's once the
Picture changes, and 'Run all' ends in a new object."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from blender_helpers import run_blender, tiny_models_fixture

pytestmark = [pytest.mark.blender, pytest.mark.slow]

tiny_models = tiny_models_fixture("wonder3d")  # no SD 1.5: a pictured stage 1 needs none


def test_run_all_with_a_blender_image_as_the_picture(tiny_models, tmp_path):
    code = f"""
    import numpy as np
    from addon import panel, session
    from meshrefine_core.job.images import read_depth_png
    # no prompt: a picture needs none
    prefs, settings, names = bh.start_addon({str(tiny_models)!r}, {str(tmp_path / "jobs")!r}, "",
                                            {{"multiview": {{"steps": 2}}}})
    settings.iterations = 3
    state = bpy.context.window_manager.meshrefine_state

    def picture(name, inside):  # a generated (never saved) image: a dark object on a transparent background
        h, w = inside.shape
        img = bpy.data.images.new(name, w, h, alpha=True)
        px = np.zeros((h, w, 4), np.float32)
        px[..., 0], px[..., 1], px[..., 2], px[..., 3] = 0.4, 0.3, 0.2, inside
        img.pixels.foreach_set(px[::-1].ravel())  # Blender's row 0 is the bottom
        return img

    def drawn():  # the main panel's labels: (text, in an alert layout)
        labels = bh.draw_panel(panel.VIEW3D_PT_meshrefine).calls("label")
        return [(e["args"].get("text", ""), any(a.get("alert") for a in e["within"])) for e in labels]

    def press(step):
        return dict(bh.press(step), warnings=list(session.ACTIVE.warnings) if session.ACTIVE else None, drawn=drawn())

    out = {{"idle": drawn()}}
    bar = np.zeros((300, 400), np.float32)
    bar[135:165, 10:390] = 1.0  # another object: a long thin bar, nothing like the snowman from the front
    settings.guide_image = picture("Bar", bar)
    out["controls"] = [str(e["args"]) for e in bh.draw_panel(panel.VIEW3D_PT_meshrefine_controls).calls("prop")]
    out["bar"] = press("PREVIEW")
    # again the panel's way (no wait; a timer pumps, here by hand): up to date, and the warning reported again
    out["bar_async"] = bh.press("PREVIEW", mode="ASYNC")
    import time
    t0 = time.monotonic()
    while session.tick() is not None and time.monotonic() - t0 < 120:
        time.sleep(0.05)
    out["bar_async"].update(status=state.status, stages=session.ACTIVE.stage_results)
    # the snowman's own start-view silhouette (Blender's render of it), cropped and padded off-centre
    sil = read_depth_png(state.job_path + "/render/depth_start.png") > 0
    ys, xs = np.nonzero(sil)
    crop = sil[ys.min() : ys.max() + 1, xs.min() : xs.max() + 1].astype(np.float32)
    own = np.pad(crop, ((30, 70), (60, 20)))
    img = picture("Concept", own)
    settings.guide_image = img
    out["changed"] = drawn()  # another picture, stage 1 not rerun yet: the bar's fit shown as the last run's
    out["own_size"] = [own.shape[1], own.shape[0]]
    out["run"] = press("ALL")
    out["result"] = state.result_object
    out["objects"] = sorted(o.name for o in bpy.data.objects)
    out["picture"] = img.filepath  # the user's image is not repointed at the saved copy
    emit(out)
    """
    res, output = run_blender(code, tmp_path, timeout=600, output=True)
    assert any("guide_image" in d for d in res["controls"]), res["controls"]
    assert not any("IoU" in t for t, _ in res["idle"])  # no job yet: no fit shown
    # a picture of another object: the stage runs, the add-on warns (alert row, report, message)
    bar = res["bar"]
    assert bar["result"] == ["FINISHED"] and bar["status"] == "done", bar
    assert len(bar["warnings"]) == 1 and "IoU" in bar["warnings"][0], bar
    assert "1 warning" in bar["message"]
    reported = "Warning: MeshRefine: the picture fits the coarse mesh's start-view silhouette with IoU"
    assert output.count(reported) == 2, output[-3000:]  # the blocking press and the background one
    again = res["bar_async"]
    assert again["result"] == ["FINISHED"] and again["status"] == "done" and again["stages"] == {"single": "skipped"}
    alert_text = " ".join(t for t, alert in bar["drawn"] if alert)
    assert alert_text.startswith("the picture fits the coarse mesh's start-view silhouette with IoU"), bar["drawn"]
    assert "does not show this shape" in alert_text
    ious = [float(t.rsplit(" ", 1)[1]) for t, _ in bar["drawn"] if t.startswith("Picture fit to the start view: IoU")]
    assert len(ious) == 1 and ious[0] < 0.7, bar["drawn"]
    changed = res["changed"]
    assert any(t.startswith("The picture changed") for t, _ in changed), changed
    assert not any(alert for _, alert in changed), changed  # the bar's warning no longer an alert
    assert " ".join(t for t, _ in changed).count("does not show this shape") == 1  # but still there
    # the snowman's own silhouette: a good fit, no warning; Run all ends in a new object
    run = res["run"]
    assert run["result"] == ["FINISHED"] and run["status"] == "done", run
    assert run["warnings"] == [] and "warning" not in run["message"]
    assert not any(alert for _, alert in run["drawn"]), run["drawn"]
    assert res["result"] and res["result"] in res["objects"] and len(res["objects"]) == 4  # Body, Head, Nose + result
    assert res["picture"] == ""
    job = Path(run["job"])
    data = json.loads((job / "job.json").read_text())
    saved = job / "guide_image.png"
    assert saved.is_file() and data["params"]["single"]["image"] == str(saved)
    info = data["stages"]["single"]["info"]
    assert info["source"] == "image" and info["cutout"] == "alpha" and info["picture_size"] == res["own_size"]
    assert info["fit"]["iou"] > 0.9 and info["warnings"] == []
    shown = [t for t, _ in run["drawn"] if t.startswith("Picture fit to the start view: IoU")]
    assert shown == [f"Picture fit to the start view: IoU {info['fit']['iou']:.2f}"]  # the job's own figure
    assert data["stages"]["refine"]["status"] == "done"
    assert (job / "single" / "image.png").is_file() and (job / "single" / "mask.png").is_file()


def test_the_panels_reading_of_the_fit_and_warnings(tmp_path):
    """results.stage_records / picture_fit / stage_warnings on job.json files: rewritten, generated, broken."""
    job = tmp_path / "job"
    job.mkdir()
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "job.json").write_text("{not json")
    (tmp_path / "odd").mkdir()
    (tmp_path / "odd" / "job.json").write_text('{"stages": [1, 2]}')
    code = f"""
    import json, os
    from addon import results
    job = {str(job)!r}
    def write(stages):  # as the core writes it: a new file replaces the old one
        with open(os.path.join(job, "job.tmp"), "w") as fh:
            json.dump({{"stages": stages}}, fh)
        os.replace(os.path.join(job, "job.tmp"), os.path.join(job, "job.json"))
    def read():
        return [results.picture_fit(job), results.stage_warnings(job, ["single", "masks"])]
    out = {{}}
    write({{"single": {{"info": {{"source": "image", "fit": {{"iou": 0.31}}, "warnings": ["WARNING: bad fit"]}}}}}})
    out["image"] = read()
    write({{"single": {{"info": {{"source": "image", "fit": {{"iou": 0.93}}, "warnings": ["WARNING: bad fix"]}}}}}})
    out["rewritten"] = read()  # a rewritten job.json (same size, maybe the same mtime) is read again
    write({{"single": {{"info": {{"source": "generated"}}}}, "masks": {{"info": {{"warnings": ["w2", 3, " "]}}}}}})
    out["generated"] = read()
    out["broken"] = [results.picture_fit(p) for p in ({str(tmp_path / "bad")!r}, {str(tmp_path / "odd")!r}, "", "/nowhere")]
    emit(out)
    """
    res = run_blender(code, tmp_path)
    assert res["image"] == [{"iou": 0.31}, ["bad fit"]]
    assert res["rewritten"] == [{"iou": 0.93}, ["bad fix"]]
    assert res["generated"] == [None, ["w2"]]
    assert res["broken"] == [None, None, None, None]
