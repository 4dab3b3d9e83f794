"""'Refine toward reference' in real Blender (bpy wheel, headless): the add-on's weights-free path.

A coarse object and a detailed reference stand in the scene; Blender renders the reference's normals,
masks and colours in the job's rig as stage 3's targets and the real ``refine`` stage (a worker
subprocess) refines the coarse selection toward it. Each test runs in a fresh Blender subprocess
(blender_helpers).
"""

from __future__ import annotations

import textwrap

import pytest
from blender_helpers import run_blender

from meshrefine_core.job.folder import JobDir, file_hash

pytestmark = pytest.mark.blender

SETUP = """
import os, time
prefs = bh.enable_repo_addon()
from addon import session, selection, render, job as J
from meshrefine_core.job.cameras import CameraRig
prefs.device = "cpu"
settings = bpy.context.scene.meshrefine
settings.job_dir = JOBS
state = bpy.context.window_manager.meshrefine_state

def run(**kw):
    try:
        r = bpy.ops.meshrefine.run(**kw)
        return {"ok": sorted(r), "error": state.error, "hint": state.hint}
    except RuntimeError as e:
        return {"raised": str(e), "error": state.error, "hint": state.hint}

def scene():
    '''A faceted low-poly icosphere (the coarse shape) and, at the same place, a detailed
    reference: a UV sphere with a Subdivision and a Displace modifier (bumps from a texture).'''
    bh.clear_scene()
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=2, radius=0.5, location=(1.0, 2.0, 0.5))
    coarse = bpy.context.active_object
    coarse.name = "Blob"
    bpy.ops.mesh.primitive_uv_sphere_add(segments=48, ring_count=24, radius=0.5, location=(1.0, 2.0, 0.5))
    ref = bpy.context.active_object
    ref.name = "Detailed"
    ref.scale = (1.0, 1.0, 1.25)
    ref.modifiers.new("Subdiv", "SUBSURF").levels = 1
    tex = bpy.data.textures.new("bumps", "STUCCI")
    tex.noise_scale = 0.35
    disp = ref.modifiers.new("Bumps", "DISPLACE")
    disp.texture, disp.strength, disp.mid_level = tex, 0.08, 0.5
    bh.select_only([coarse.name])
    return coarse, ref
"""


def _blender(code, tmp_path, timeout=300):
    jobs = tmp_path / "jobs"
    return run_blender(f"JOBS = {str(jobs)!r}\n" + SETUP + textwrap.dedent(code), tmp_path, timeout=timeout)


def test_refine_toward_reference_object(tmp_path):
    res = _blender(
        """
        import numpy as np
        coarse, ref = scene()
        names = [coarse.name, ref.name]
        before = bh.snapshot(names)
        settings.reference = ref
        settings.iterations = ITERS
        # the job already holds stage-2 views (here: the coarse's own renders as a stand-in)
        c = selection.collect(bpy.context)
        pre, _ = J.prepare_job_from_arrays(session.job_root_for(settings, c.base_name), c.vertices, c.faces,
                                           session.job_params(settings, prefs), 0.0)
        from meshrefine_core.job import images, png
        from meshrefine_core.job.folder import view_file, file_hash
        from meshrefine_core.job.runner import mark_done
        own = render.render_views(*__import__("meshrefine_core.mesh.ply", fromlist=["x"]).read_ply(pre.path("coarse.ply")),
                                  CameraRig.load(pre.path("cameras.json")), 256)
        for i in range(6):
            rgba = images.encode_normals(own["normals"][i], own["mask"][i])
            png.write_png(pre.path("multiview/" + view_file("normal", i)), rgba)
            png.write_png(pre.path("multiview/" + view_file("rgb", i)), rgba[..., :3])
            png.write_png(pre.path("multiview/" + view_file("mask", i)), rgba[..., 3])
        mark_done(pre, "multiview", producer="test")
        mark_done(pre, "masks", producer="test")
        generated = {n: file_hash(pre.path("multiview/" + n)) for n in os.listdir(pre.path("multiview"))}
        t0 = time.monotonic()
        out = {"run": run(step="REFERENCE", mode="SYNC")}
        kept = pre.path("multiview_generated")
        out["kept"] = sorted(generated) == sorted(os.listdir(kept)) and all(
            file_hash(kept / n) == h for n, h in generated.items())
        out["seconds"] = time.monotonic() - t0
        out.update(status=state.status, result=state.result_object, job=state.job_path,
                   unchanged=bh.snapshot(names) == before,
                   objects=sorted(o.name for o in bpy.data.objects),
                   images=sorted(i.name for i in bpy.data.images))
        obj = bpy.data.objects.get(state.result_object)
        job = J.folder.JobDir.open(state.job_path)
        norm = job.data["normalisation"]
        rig = CameraRig.load(job.path("cameras.json"))
        dg = bpy.context.evaluated_depsgraph_get()
        meshes = {"reference": selection.evaluated_triangles(ref, dg),
                  "coarse": selection.evaluated_triangles(coarse, dg)}
        if obj is not None:
            meshes["result"] = bh.mesh_world(obj.name)
            out["result_job"] = obj.get("meshrefine_job")
        views = {k: render.render_views(J.apply_normalisation(v, norm), f, rig, 256) for k, (v, f) in meshes.items()}
        ref_n, ref_m = views["reference"]["normals"], views["reference"]["mask"] > 0.5
        out["metrics"] = {}
        for k in ("coarse", "result"):
            if k not in views:
                continue
            n, m = views[k]["normals"], views[k]["mask"] > 0.5
            both = m & ref_m
            ang = np.degrees(np.arccos(np.clip((n * ref_n).sum(-1), -1, 1)))[both]
            out["metrics"][k] = {"normal_error_deg": float(ang.mean()), "iou": float((both).sum() / (m | ref_m).sum()),
                      "faces": len(meshes[k][1])}
        # a second run with nothing changed reuses the rendered targets (and the refine)
        def stamps():
            return {p: os.stat(job.path(p)).st_mtime_ns for p in job.data["reference"]["files"]}
        out["note1"], stamps1 = job.data["reference"], stamps()
        out["refine1"] = job.data["stages"]["refine"]["finished"]
        time.sleep(1.1)  # job.json's 'finished' stamps have one-second resolution
        t0 = time.monotonic()
        out["rerun"] = run(step="REFERENCE", mode="ASYNC")  # the panel's way: a timer applies the results
        while session.is_running():
            session.tick()
            time.sleep(0.05)
        out["rerun_seconds"] = time.monotonic() - t0
        job.reload()
        out["rerun_same_files"] = stamps() == stamps1 and job.data["reference"] == out["note1"]
        out["refine2"] = job.data["stages"]["refine"]["finished"]
        out["rerun_result"], out["rerun_status"] = state.result_object, state.status
        # another reference: the targets are rendered again, never the old ones used
        bpy.ops.mesh.primitive_cube_add(size=0.9, location=(1.0, 2.0, 0.5))
        cube = bpy.context.active_object
        cube.name = "Boxy"
        bh.select_only([coarse.name])
        settings.reference = cube
        settings.iterations = 2
        settings.texture = True  # ... and the texture stage from the reference's colour views
        n_before = len(bpy.data.objects)
        out["other"] = run(step="REFERENCE", mode="SYNC")
        tex = bpy.data.objects.get(state.result_object)
        out["other_result"] = state.result_object
        out["other_new_objects"] = len(bpy.data.objects) - n_before
        if tex is not None:
            imgs = [n.image for m in tex.data.materials if m for n in m.node_tree.nodes if n.type == "TEX_IMAGE" and n.image]
            px = np.empty(imgs[0].size[0] * imgs[0].size[1] * 4, np.float32) if imgs else np.zeros(4)
            if imgs:
                imgs[0].pixels.foreach_get(px)
            out["other_texture"] = {"images": len(imgs), "uv": len(tex.data.uv_layers),
                                    "mean_rgb": px.reshape(-1, 4)[:, :3].mean(0).tolist()}
        emit(out)
    """.replace("ITERS", "60"),
        tmp_path,
    )
    assert res["run"].get("ok") == ["FINISHED"], res["run"]
    assert res["status"] == "done" and res["result"] == "Blob_refined" and res["result_job"] == res["job"]
    assert res["unchanged"]  # the coarse object and the reference, byte for byte
    assert res["kept"]  # the views already there were copied to multiview_generated/ first
    assert "Blob_refined" in res["objects"] and "Blob_refining" not in res["objects"]
    assert "MR Blob normals" in res["images"] and "MR Blob masks" in res["images"]
    c, r = res["metrics"]["coarse"], res["metrics"]["result"]
    print(
        f"\nreference refine {res['seconds']:.1f} s (rerun {res['rerun_seconds']:.1f} s): normal error "
        f"coarse {c['normal_error_deg']:.2f}° → result {r['normal_error_deg']:.2f}°, "
        f"IoU {c['iou']:.4f} → {r['iou']:.4f}, faces {c['faces']} → {r['faces']}"
    )
    assert r["normal_error_deg"] < 0.75 * c["normal_error_deg"], (c, r)
    assert r["iou"] >= c["iou"] - 0.005 and r["iou"] > 0.95, (c, r)
    job = JobDir.open(res["job"])
    for stage in ("multiview", "masks"):
        rec = job.data["stages"][stage]
        assert rec["status"] == "done" and rec["producer"] == "blender-reference", rec
    refine = job.data["stages"]["refine"]
    assert refine["status"] == "done" and refine["info"]["targets"] == "multiview"
    # rerun: the targets reused (not one file rewritten) and the refine skipped as up to date
    assert res["rerun"].get("ok") == ["FINISHED"], res["rerun"]
    assert res["rerun_same_files"] and res["refine2"] == res["refine1"], res
    assert res["note1"]["object"] == "Detailed" and res["rerun_result"] == "Blob_refined.001"
    assert res["note1"]["kept_generated"] == "multiview_generated" and res["rerun_status"] == "done"
    # the other reference: its own targets, recorded under its name
    assert res["other"].get("ok") == ["FINISHED"], res["other"]
    assert res["other_result"] == "Blob_refined.002" and res["other_new_objects"] == 1  # one, textured
    tex = res["other_texture"]
    assert tex["images"] == 1 and tex["uv"] >= 1
    assert 0.2 < min(tex["mean_rgb"]) and max(tex["mean_rgb"]) < 0.95  # the grey of the lit cube, not white
    note = job.data["reference"]
    assert note["object"] == "Boxy" and job.data["stages"]["multiview"]["reference"] == "Boxy"
    assert all(file_hash(job.path(p)) == h for p, h in note["files"].items())
    assert len(note["files"]) == 18
    first = res["note1"]["files"]
    assert all(note["files"][p] != first[p] for p in first if "normal_" in p or "mask_" in p)


def test_reference_errors(tmp_path):
    res = _blender(
        """
        coarse, ref = scene()
        out = {"none": run(step="REFERENCE", mode="SYNC")}
        settings.reference = ref
        bh.select_only([coarse.name, ref.name])
        out["selected"] = run(step="REFERENCE", mode="SYNC")
        bh.select_only([coarse.name])
        settings.iterations = 1  # should a refusal fail, the run ends soon
        ref.hide_viewport = True  # not evaluated: its modifiers would be missing
        out["disabled"] = run(step="REFERENCE", mode="SYNC")
        ref.hide_viewport = False
        coll = bpy.data.collections.new("Refs"); bpy.context.scene.collection.children.link(coll)
        for c in list(ref.users_collection):
            c.objects.unlink(ref)
        coll.objects.link(ref)
        bpy.context.view_layer.layer_collection.children["Refs"].exclude = True
        out["excluded"] = run(step="REFERENCE", mode="SYNC")
        bpy.context.view_layer.layer_collection.children["Refs"].exclude = False
        coll.hide_viewport = True
        out["coll_disabled"] = run(step="REFERENCE", mode="SYNC")
        coll.hide_viewport = False
        ref.hide_set(True)  # hidden (H) is fine: still evaluated
        out["hidden_ok"] = len(selection.reference_triangles(bpy.context, ref)[1])
        out["full"] = len(selection.evaluated_triangles(ref, bpy.context.evaluated_depsgraph_get())[1])
        ref.hide_set(False)
        me = bpy.data.meshes.new("edges"); me.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [(0, 1), (1, 2)], [])
        wire = bpy.data.objects.new("Wire", me); bpy.context.scene.collection.objects.link(wire)
        settings.reference = wire
        bh.select_only([coarse.name])
        out["no_faces"] = run(step="REFERENCE", mode="SYNC")
        cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam")); bpy.context.scene.collection.objects.link(cam)
        settings.reference = cam  # the field has no poll callback (bpy 4.2's exit crash): refused at the run
        out["camera"] = run(step="REFERENCE", mode="SYNC")
        # the targets' key sees material edits (the colour views would change)
        from addon import reference
        sig = [reference.material_signature(ref)]
        mat = bpy.data.materials.new("Paint")
        if bpy.app.version < (5, 0, 0):
            mat.use_nodes = True
        ref.data.materials.append(mat)
        sig.append(reference.material_signature(ref))
        mat.diffuse_color = (1.0, 0.0, 0.0, 1.0)
        sig.append(reference.material_signature(ref))
        bsdf = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
        bsdf.inputs["Base Color"].default_value = (0.0, 1.0, 0.0, 1.0)
        sig.append(reference.material_signature(ref))
        out["signatures_differ"] = len(set(sig)) == len(sig)
        import os
        out["job_dirs"] = sorted(os.listdir(JOBS)) if os.path.isdir(JOBS) else []
        emit(out)
    """,
        tmp_path,
    )
    expect = {
        "none": "no reference object is chosen",
        "selected": "is one of the selected coarse objects",
        "no_faces": "has no faces",
        "camera": "is a camera, not a mesh",
        "disabled": "is not part of this view layer",
        "excluded": "is not part of this view layer",
        "coll_disabled": "is not part of this view layer",
    }
    for case, text in expect.items():
        r = res[case]
        assert "raised" in r and text in r["error"], (case, r)
        assert r["hint"] and "Traceback" not in r["raised"], (case, r)
    assert res["job_dirs"] == []  # refused before a job folder is made
    assert res["signatures_differ"]
    assert res["hidden_ok"] == res["full"] > 48 * 24 * 2  # the Subdivision modifier applied
