"""The add-on's operators in real Blender (bpy wheel, headless): bad input, the refine chain, cancel, crash.

Every test runs in a fresh Blender subprocess with isolated user folders (blender_helpers).
The worker runs as a real subprocess; ``addon_stages`` (tests/) is loaded into it as a stage
plug-in through the add-on preferences.
"""

from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest
from blender_helpers import run_blender

from meshrefine_core.job.folder import JobDir

pytestmark = pytest.mark.blender

SETUP = """
import time, signal
prefs = bh.enable_repo_addon()
from addon import session, selection, job as J, render
from meshrefine_core.job import images, png
from meshrefine_core.job.folder import view_file
from meshrefine_core.job.runner import mark_done
prefs.worker_plugins = "addon_stages"
prefs.device = "cpu"
prefs.cancel_grace = 3.0
settings = bpy.context.scene.meshrefine
settings.job_dir = JOBS
state = bpy.context.window_manager.meshrefine_state

def run(**kw):
    try:
        r = bpy.ops.meshrefine.run(**kw)
        return {"ok": sorted(r), "error": state.error, "hint": state.hint, "kind": state.error_kind}
    except RuntimeError as e:
        return {"raised": str(e), "error": state.error, "hint": state.hint, "kind": state.error_kind}

def pump_until(cond, timeout=90.0):
    t0 = time.monotonic()
    while not cond():
        session.tick()
        assert time.monotonic() - t0 < timeout, "timed out"
        time.sleep(0.05)
"""


def _blender(code, tmp_path, timeout=600):
    jobs = tmp_path / "jobs"
    return run_blender(f"JOBS = {str(jobs)!r}\n" + SETUP + textwrap.dedent(code), tmp_path, timeout=timeout)


def test_bad_inputs_give_clear_messages(tmp_path):
    res = _blender(
        """
        out = {}
        bh.clear_scene()
        out["nothing"] = run(step="REFINE")
        cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam")); bpy.context.scene.collection.objects.link(cam)
        bh.select_only(["Cam"])
        out["camera"] = run(step="REFINE")
        empty = bpy.data.objects.new("Empty mesh", bpy.data.meshes.new("e")); bpy.context.scene.collection.objects.link(empty)
        bh.select_only(["Empty mesh"])
        out["empty"] = run(step="REFINE")
        me = bpy.data.meshes.new("flat"); me.from_pydata([(0, 0, 0), (1, 1, 1), (2, 2, 2)], [], [(0, 1, 2)])
        flat = bpy.data.objects.new("Collinear", me); bpy.context.scene.collection.objects.link(flat)
        bh.select_only(["Collinear"])
        out["degenerate"] = run(step="REFINE")
        crv = bpy.data.curves.new("c", "CURVE"); sp = crv.splines.new("POLY"); sp.points.add(2)
        cobj = bpy.data.objects.new("Thin curve", crv); bpy.context.scene.collection.objects.link(cobj)
        bh.select_only(["Thin curve"])
        out["curve_no_fill"] = run(step="REFINE")
        bpy.ops.mesh.primitive_cube_add(); cube = bpy.context.active_object; cube.name = "Squashed"
        cube.scale = (1.0, 0.0, 1.0)
        bh.select_only(["Squashed"])
        out["zero_scale"] = run(step="REFINE")
        cube.scale = (1.0, 1.0, 1.0)
        bh.select_only(["Squashed"])
        settings.prompt = "   "
        out["no_prompt"] = run(step="PREVIEW")
        bpy.ops.mesh.primitive_uv_sphere_add(segments=64, ring_count=32); big = bpy.context.active_object
        big.name = "Dense"; big.modifiers.new("s", "SUBSURF").levels = 2
        prefs.max_faces = 5000
        bh.select_only(["Dense"])
        before = bh.snapshot(["Dense"])
        out["huge"] = run(step="REFINE")
        settings.decimate_faces = 2000
        out["decimate"] = sorted(bpy.ops.meshrefine.decimate_copy())
        out["selected_after"] = sorted(o.name for o in bpy.context.selected_objects)
        out["copy_modifiers"] = [m.type for m in bpy.data.objects["Dense_decimated"].modifiers]
        out["original_unchanged"] = bh.snapshot(["Dense"]) == before
        c = selection.collect(bpy.context, max_faces=prefs.max_faces)
        out["decimated_faces"] = len(c.faces)
        out["no_job_dirs_for_bad_input"] = sorted(os.listdir(JOBS)) if os.path.isdir(JOBS) else []
        emit(out)
    """,
        tmp_path,
    )
    expect = {
        "nothing": "nothing is selected",
        "camera": "holds no mesh",
        "empty": "have no faces",
        "degenerate": "degenerate",
        "curve_no_fill": "have no faces",
        "zero_scale": "zero scale",
        "no_prompt": "prompt is empty",
        "huge": "triangles (the limit is 5,000)",
    }
    for case, text in expect.items():
        r = res[case]
        assert "raised" in r, (case, r)  # an operator error, reported, not a Python traceback
        assert text in r["error"], (case, r)
        assert r["hint"] and "Traceback" not in r["raised"], (case, r)
    assert res["huge"]["kind"] == "HugeMeshError" and "Decimate a copy" in res["huge"]["hint"]
    assert res["decimate"] == ["FINISHED"] and res["selected_after"] == ["Dense_decimated"]
    assert res["copy_modifiers"] == ["SUBSURF", "DECIMATE"] and res["original_unchanged"]
    assert res["decimated_faces"] <= 5000
    assert res["no_job_dirs_for_bad_input"] == []


def test_selection_joins_evaluated_geometry_without_touching_it(tmp_path):
    res = _blender(
        """
        import numpy as np
        names = bh.add_primitive_assembly()
        bpy.ops.object.text_add(location=(2, 0, 0)); txt = bpy.context.active_object; txt.data.extrude = 0.05
        bpy.ops.curve.primitive_bezier_circle_add(location=(-2, 0, 0)); circ = bpy.context.active_object
        circ.data.bevel_depth = 0.1
        bpy.ops.object.metaball_add(location=(0, 2, 0)); ball = bpy.context.active_object
        bpy.ops.object.light_add(location=(0, 0, 5))
        everything = names + [txt.name, circ.name, ball.name, bpy.context.active_object.name]
        bh.select_only(everything)
        bpy.context.view_layer.objects.active = bpy.data.objects["Body"]
        before = bh.snapshot()
        c = selection.collect(bpy.context)
        dg = bpy.context.evaluated_depsgraph_get()
        per = {o: selection.evaluated_triangles(bpy.data.objects[o], dg) for o in c.objects}
        head_eval = per["Head"][0]
        emit({"objects": c.objects, "expected": names + [txt.name, circ.name, ball.name], "skipped": c.skipped, "base": c.base_name, "collection": c.collection,
              "faces": len(c.faces), "sum_faces": sum(len(f) for _, f in per.values()),
              "head_bbox": [head_eval.min(0).tolist(), head_eval.max(0).tolist()],
              "head_own_faces": len(bpy.data.objects["Head"].data.polygons),
              "lo": c.vertices.min(0).tolist(), "hi": c.vertices.max(0).tolist(),
              "unchanged": bh.snapshot() == before, "meshes": len(bpy.data.meshes)})
    """,
        tmp_path,
    )
    assert sorted(res["objects"]) == sorted(res["expected"]) and len(res["objects"]) == 6
    assert (
        len(res["skipped"]) == 1
        and res["skipped"][0].endswith("(light)")
        and res["base"] == "Body"
        and res["collection"] == "Collection"
    )
    assert res["faces"] == res["sum_faces"]
    assert res["sum_faces"] > 0
    lo, hi = np.array(res["head_bbox"])
    assert np.allclose((lo + hi) / 2, [0, 0, 1.3], atol=0.02)  # world space: the head sits at z = 1.3
    assert np.array(res["hi"])[0] > 2.0 and np.array(res["lo"])[0] < -2.0  # text at +x, circle at -x joined
    assert res["unchanged"]


def _targets_code(iters: int) -> str:
    """Python (inside Blender) that prepares the assembly's job and writes sphere-like normal targets."""
    return f"""\
        names = bh.add_primitive_assembly()
        bpy.ops.ed.undo_push(message="assembly")
        before = bh.snapshot(names)
        settings.iterations = {iters}
        settings.prompt = "a snowman"
        c = selection.collect(bpy.context)
        root = session.job_root_for(settings, c.base_name)
        job, _ = J.prepare_job_from_arrays(root, c.vertices, c.faces, session.job_params(settings, prefs), 0.0)
        rig = __import__("meshrefine_core.job.cameras", fromlist=["x"]).CameraRig.load(job.path("cameras.json"))
        import bmesh, numpy as np
        bm = bmesh.new(); bmesh.ops.create_icosphere(bm, subdivisions=4, radius=0.33)
        sv = np.array([v.co[:] for v in bm.verts]); sv[:, 2] *= 1.3
        sf = np.array([[v.index for v in f.verts] for f in bm.faces]); bm.free()
        tgt = render.render_views(sv, sf, rig, 256)
        for i in range(6):
            rgba = images.encode_normals(tgt["normals"][i], tgt["mask"][i])
            png.write_png(job.path("multiview/" + view_file("normal", i)), rgba)
            png.write_png(job.path("multiview/" + view_file("rgb", i)), rgba[..., :3])
            png.write_png(job.path("multiview/" + view_file("mask", i)), rgba[..., 3])
        mark_done(job, "multiview", producer="test")
        mark_done(job, "masks", producer="test")
    """


def test_refine_chain_result_undo(tmp_path):
    res = _blender(
        _targets_code(iters=4)
        + """
        settings.hide_coarse = True
        t0 = time.monotonic()
        r = run(step="REFINE", mode="SYNC")
        seconds = time.monotonic() - t0
        obj = bpy.data.objects.get("Body_refined")
        hidden = [bpy.data.objects[n].hide_get() for n in names]
        out = {"run": r, "seconds": seconds, "status": state.status, "message": state.message,
               "result": state.result_object, "exists": obj is not None,
               "unchanged": bh.snapshot(names) == before, "job": str(job.root),
               "preview_left": [o.name for o in bpy.data.objects if o.get("meshrefine_preview")]}
        if obj is not None:
            v, f = bh.mesh_world(obj.name)
            out.update(collection=[c.name for c in obj.users_collection], nv=len(v), nf=len(f),
                       lo=v.min(0).tolist(), hi=v.max(0).tolist(), job_prop=obj.get("meshrefine_job"))
            cv = c.vertices
            out.update(coarse_lo=cv.min(0).tolist(), coarse_hi=cv.max(0).tolist(), coarse_nv=len(cv))
        out["hidden"] = hidden
        out["undo"] = sorted(bpy.ops.ed.undo())
        out["hidden_after_undo"] = [bpy.data.objects[n].hide_get() for n in names]
        out["after_undo_exists"] = "Body_refined" in bpy.data.objects
        out["after_undo_unchanged"] = bh.snapshot(names) == before
        # texture the result from the six colour views (the core's texture stage)
        t0 = time.monotonic()
        out["texture_run"] = run(step="TEXTURE", mode="SYNC")
        out["texture_seconds"] = time.monotonic() - t0
        tex = bpy.data.objects.get(state.result_object)
        if tex is not None:
            mats = [m for m in tex.data.materials if m is not None]
            imgs = [n.image for m in mats for n in m.node_tree.nodes if n.type == "TEX_IMAGE" and n.image]
            tv, _ = bh.mesh_world(tex.name)
            out.update(tex_name=tex.name, tex_mats=len(mats), tex_images=[i.size[:] for i in imgs],
                       tex_uv=len(tex.data.uv_layers), tex_lo=tv.min(0).tolist(), tex_hi=tv.max(0).tolist(),
                       selected=sorted(o.name for o in bpy.context.selected_objects),
                       leftover=[o.name for o in bpy.data.objects if o.name not in names + [tex.name]])
        out["torch_in_blender"] = "torch" in sys.modules  # every heavy stage ran in the worker
        emit(out)
    """,
        tmp_path,
    )
    assert res["run"].get("ok") == ["FINISHED"], res
    assert res["status"] == "done" and res["exists"] and res["result"] == "Body_refined"
    assert res["collection"] == ["Collection"] and res["job_prop"] == res["job"]
    assert res["preview_left"] == []
    # at the coarse selection's place and size, but a different shape
    lo, hi, clo, chi = (np.array(res[k]) for k in ("lo", "hi", "coarse_lo", "coarse_hi"))
    diag = np.linalg.norm(chi - clo)
    assert np.linalg.norm((lo + hi) / 2 - (clo + chi) / 2) < 0.2 * diag
    assert 0.5 < np.linalg.norm(hi - lo) / diag < 1.5
    assert res["nv"] != res["coarse_nv"] or np.abs(hi - chi).max() > 1e-3 or np.abs(lo - clo).max() > 1e-3
    assert res["unchanged"]
    assert res["hidden"] == [True, True, True] and res["hidden_after_undo"] == [False, False, False]
    assert res["undo"] == ["FINISHED"] and not res["after_undo_exists"] and res["after_undo_unchanged"]
    assert res["texture_run"].get("ok") == ["FINISHED"], res["texture_run"]
    assert res["tex_name"] == "Body_refined" and res["tex_mats"] >= 1 and res["tex_uv"] >= 1
    assert res["tex_images"] and min(min(s) for s in res["tex_images"]) >= 64
    assert np.allclose(res["tex_lo"], res["lo"], atol=0.02 * diag) and np.allclose(
        res["tex_hi"], res["hi"], atol=0.02 * diag
    )
    assert res["leftover"] == []  # the glTF importer's objects are gone
    assert res["torch_in_blender"] is False
    # the core's refine stage ran (there is no stand-in to fall back to): its record and its own files
    job = JobDir.open(res["job"])
    rec = job.data["stages"]["refine"]
    assert rec["status"] == "done" and "implementation" not in rec["info"], rec
    assert rec["info"]["iters"] == 4 and rec["info"]["targets"] == "multiview" and rec["info"]["faces"] == res["nf"]
    assert job.path("refine/refined_world.ply").is_file() and job.path("refine/log.jsonl").read_text().strip()
    print(f"refine {res['seconds']:.1f} s; texture {res['texture_seconds']:.1f} s")


def test_texture_after_refine_textures_the_result_object(tmp_path):
    """Refine, then Texture without an undo between: the texture goes onto the refine's result object
    (no second, untextured copy), also when run again or after the user renamed the result; after a
    new refine whose result was deleted, Texture makes one new object and leaves the old one as it was."""
    res = _blender(
        _targets_code(iters=4)
        + """
        def results():
            return sorted(o.name for o in bpy.data.objects if o.get("meshrefine_job"))

        def textured(name):
            o = bpy.data.objects[name]
            imgs = [n.image for m in o.data.materials if m for n in m.node_tree.nodes if n.type == "TEX_IMAGE" and n.image]
            v, _ = bh.mesh_world(name)
            return {"images": len(imgs), "uv": len(o.data.uv_layers), "lo": v.min(0).tolist(), "hi": v.max(0).tolist(),
                    "loc": list(o.location)}

        out = {"refine": run(step="REFINE", mode="SYNC")}
        out["after_refine"] = results()
        rv, _ = bh.mesh_world("Body_refined")
        out["refined_lo"], out["refined_hi"] = rv.min(0).tolist(), rv.max(0).tolist()
        out["texture"] = run(step="TEXTURE", mode="SYNC")
        out["after_texture"], out["texture_result"] = results(), state.result_object
        out["tex1"] = textured("Body_refined")
        out["texture2"] = run(step="TEXTURE", mode="SYNC")
        out["after_texture2"], out["texture2_result"] = results(), state.result_object
        bpy.data.objects["Body_refined"].name = "My head"
        state.result_object = ""  # as after reopening the file: found by its properties, not the name
        out["texture3"] = run(step="TEXTURE", mode="SYNC")
        out["after_rename"], out["rename_result"] = results(), state.result_object
        # a new refine (other iterations), its result deleted: Texture adds one object, not onto 'My head'
        old = bh.snapshot(["My head"])
        settings.iterations = 5
        out["refine2"] = run(step="REFINE", mode="SYNC")
        out["after_refine2"] = results()
        bpy.data.objects.remove(bpy.data.objects[state.result_object])
        out["texture4"] = run(step="TEXTURE", mode="SYNC")
        out["after_texture4"], out["texture4_result"] = results(), state.result_object
        out["tex4"] = textured(state.result_object)
        out["old_unchanged"] = bh.snapshot(["My head"]) == old
        out["coarse_unchanged"] = bh.snapshot(names) == before
        emit(out)
    """,
        tmp_path,
        timeout=360,
    )
    for key in ("refine", "texture", "texture2", "texture3", "refine2", "texture4"):
        assert res[key].get("ok") == ["FINISHED"], (key, res[key])
    assert res["after_refine"] == ["Body_refined"]
    assert res["after_texture"] == ["Body_refined"] and res["texture_result"] == "Body_refined"  # no .001
    tex = res["tex1"]
    assert tex["images"] >= 1 and tex["uv"] >= 1
    diag = np.linalg.norm(np.array(res["refined_hi"]) - np.array(res["refined_lo"]))
    assert np.allclose(tex["lo"], res["refined_lo"], atol=0.02 * diag)  # where the refined object was
    assert np.allclose(tex["hi"], res["refined_hi"], atol=0.02 * diag)
    assert res["after_texture2"] == ["Body_refined"] and res["texture2_result"] == "Body_refined"
    assert res["after_rename"] == ["My head"] and res["rename_result"] == "My head"
    assert res["after_refine2"] == ["Body_refined", "My head"]
    assert len(res["after_texture4"]) == 2 and "My head" in res["after_texture4"]
    assert res["texture4_result"] != "My head" and res["tex4"]["images"] >= 1 and res["tex4"]["uv"] >= 1
    assert res["old_unchanged"] and res["coarse_unchanged"]


def test_cancel_and_killed_worker(tmp_path):
    res = _blender(
        """
        import numpy as np
        names = bh.add_primitive_assembly()
        before = bh.snapshot(names)
        c = selection.collect(bpy.context)
        root = session.job_root_for(settings, c.base_name)
        J.prepare_job_from_arrays(root, c.vertices, c.faces,
                                  {"test_refine": {"iters": 2000, "test_sleep": 0.05, "preview_every": 2}}, 0.0)
        out = {}
        # 1. cancel while the preview mesh updates live
        out["start"] = run(stages="test_refine", mode="ASYNC")
        out["again"] = run(step="REFINE", mode="SYNC")  # a job is already running
        pump_until(lambda: bpy.data.objects.get("Body_refining") is not None)
        pv = bpy.data.objects["Body_refining"]
        n1 = np.array(pv.data.vertices[0].co)
        pump_until(lambda: state.step >= 12)
        out["preview_moves"] = float(np.abs(np.array(bpy.data.objects["Body_refining"].data.vertices[0].co) - n1).max())
        out["progress_step"] = state.step
        t0 = time.monotonic()
        out["cancel"] = sorted(bpy.ops.meshrefine.cancel())
        pump_until(lambda: not session.is_running(), timeout=30)
        out["cancel_seconds"] = time.monotonic() - t0
        out["cancel_status"] = state.status
        out["after_cancel"] = sorted(o.name for o in bpy.data.objects)
        # 2. the worker process dies (as on a segfault or an out-of-memory kill)
        out["start2"] = run(stages="test_refine", mode="ASYNC", force=True)
        pump_until(lambda: state.step >= 4)
        os.kill(session.ACTIVE.worker.pid, signal.SIGKILL)
        pump_until(lambda: not session.is_running(), timeout=30)
        out["kill_status"], out["kill_error"], out["kill_hint"] = state.status, state.error, state.hint
        out["after_kill"] = sorted(o.name for o in bpy.data.objects)
        # 3. Blender is alive and usable, and the next job starts
        bpy.ops.mesh.primitive_cube_add(location=(5, 5, 5))
        out["alive"] = bpy.context.active_object.name
        out["unchanged"] = bh.snapshot(names) == before
        out["job"] = root
        emit(out)
    """,
        tmp_path,
    )
    assert res["start"]["ok"] == ["FINISHED"]
    assert "already running" in res["again"]["error"]
    assert res["preview_moves"] > 1e-4 and res["progress_step"] >= 12
    assert res["cancel"] == ["FINISHED"] and res["cancel_status"] == "cancelled"
    assert res["cancel_seconds"] < 10
    expected = sorted(["Body", "Head", "Nose"])
    assert res["after_cancel"] == expected  # no preview, no partial result
    assert (
        res["kill_status"] == "error" and "stopped unexpectedly" in res["kill_error"] and "SIGKILL" in res["kill_error"]
    )
    assert "worker.log" in res["kill_hint"]
    assert res["after_kill"] == expected
    assert res["alive"] == "Cube" and res["unchanged"]
    rec = json.loads((JobDir.open(res["job"]).root / "job.json").read_text())["stages"]["test_refine"]
    assert rec["status"] in ("running", "cancelled") and rec.get("hash") is None  # never mistaken for done


def test_panel_draws_in_every_state_and_start_view(tmp_path):
    """The panels' draw code, on a recording layout checked against Blender's UILayout API, draws for each
    state what it must: the step buttons (disabled while running), a progress bar and Cancel while running,
    the error with a Decimate button for a too-big selection, the result when done; the start view follows
    the object's front axis or the viewport."""
    res = _blender(
        """
        from addon import panel
        class Self:
            pass
        big = "the selection has 300,000 triangles (the limit is 200,000); it would take hours to refine"
        logs = {}
        names = bh.add_primitive_assembly()
        for label, setup in [("idle", {}),
                             ("running", {"running": True, "stage": "refine", "message": "iteration", "step": 3,
                                          "total": 10, "progress": 0.3}),
                             ("error", {"status": "error", "error": big, "hint": "use Decimate", "running": False,
                                        "error_kind": "HugeMeshError", "progress": 0.0, "message": ""}),
                             ("error_other", {"error_kind": "InputError"}),
                             ("done", {"status": "done", "message": "done in 3 s", "error": "", "error_kind": ""})]:
            for k, v in setup.items():
                setattr(state, k, v)
            layout = bh.RecordingLayout()
            for cls in panel.CLASSES:
                s = Self(); s.layout = layout
                cls.draw(s, bpy.context)
            logs[label] = layout.log
        # start view: the active object's front axis, or the viewport's azimuth
        import math
        from mathutils import Euler
        body = bpy.data.objects["Body"]
        body.rotation_euler = (0.0, 0.0, math.radians(90))  # its front (-Y) now faces +X
        bpy.context.view_layer.update()
        az = {"object": session.start_azimuth(bpy.context, settings)}
        settings.front_axis = "+X"  # ... and its +X now faces +Y (the back)
        az["object_plus_x"] = session.start_azimuth(bpy.context, settings)
        settings.start_view = "VIEW"
        rv3d = selection.find_region_3d(bpy.context)
        rv3d.view_rotation = Euler((math.pi / 2, 0.0, -math.pi / 2)).to_quaternion()  # Blender's Left view
        az["view"] = session.start_azimuth(bpy.context, settings)
        rv3d.view_rotation = Euler((0.0, 0.0, 0.0)).to_quaternion()  # Top view: no azimuth
        try:
            session.start_azimuth(bpy.context, settings)
        except Exception as e:
            az["top"] = str(e)
        out = {"logs": logs, "azimuth": az, "big": big}
        emit(out)
    """,
        tmp_path,
    )
    az = res["azimuth"]
    assert az["object"] == pytest.approx(90.0, abs=1e-4) and az["object_plus_x"] == pytest.approx(180.0, abs=1e-4)
    assert az["view"] == pytest.approx(270.0, abs=1e-3)  # camera on -X
    assert "straight up or down" in az["top"]
    logs = res["logs"]

    def ops(state, idname):
        return [e for e in logs[state] if e["call"] == "operator" and e["args"]["operator"] == idname]

    def disabled(e):
        return any(a.get("enabled") is False for a in e["within"])

    steps = {"PREVIEW", "VIEWS", "REFINE", "TEXTURE", "ALL", "REFERENCE"}
    for state in logs:
        assert {e["props"]["step"] for e in ops(state, "meshrefine.run")} == steps, state
        assert all(disabled(e) == (state == "running") for e in ops(state, "meshrefine.run")), state
        assert bool(ops(state, "meshrefine.cancel")) == (state == "running"), state
        assert bool([e for e in logs[state] if e["call"] == "progress"]) == (state == "running"), state
        assert bool(ops(state, "meshrefine.decimate_copy")) == (state == "error"), state
        assert [e["args"]["property"] for e in logs[state] if e["call"] == "prop"].count("reference") == 1, state
    bar = [e["args"] for e in logs["running"] if e["call"] == "progress"]
    assert bar == [{"factor": pytest.approx(0.3), "text": "refine: iteration (3/10)"}]
    # the error, word for word, in an alert box, with the Decimate button and its face count beside it
    alert = [e for e in logs["error"] if any(a.get("alert") for a in e["within"])]
    words = " ".join(e["args"]["text"] for e in alert if e["call"] == "label")
    assert words == res["big"] + " use Decimate"
    assert ops("error", "meshrefine.decimate_copy")[0] in alert
    assert [e["args"]["property"] for e in alert if e["call"] == "prop"] == ["decimate_faces"]
    assert any(
        e["call"] == "label" and e["args"].get("text") == "done in 3 s" and e["args"].get("icon") == "CHECKMARK"
        for e in logs["done"]
    )
