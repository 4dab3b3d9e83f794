"""One job run from Blender: prepare the job from the selection, render, run the worker, apply results.

``begin(context, ...)`` does the quick main-thread part (selection → arrays → job directory →
Blender renders) and starts the worker; ``Session.pump()`` drains the worker's messages and applies
them (progress, image and mesh previews, results). Interactive Blender calls ``pump`` from a timer;
background mode (``blender -b``, the bpy module: no timers) calls ``run_to_end``, which pumps until
the worker exits. Only the main thread touches bpy data.
"""

from __future__ import annotations

import os
import time
import traceback
from dataclasses import dataclass, field

import bpy

from . import compat, guide_image, reference, render, results, selection
from . import job as jobmod
from ._core import InputError, MeshRefineError, folder
from ._core import runner as core_stages
from .prefs import get_prefs, worker_config
from .worker_client import ResidentWorker, WorkerProcess

#: Panel buttons → worker stages (the ``render`` stage is done by Blender beforehand when needed);
#: "ALL" is the core's pipeline order (job/runner.py: PIPELINE_ORDER) less render and texture.
STEP_STAGES = {
    "PREVIEW": ["single"],
    "VIEWS": ["multiview", "masks"],
    "REFINE": ["refine"],
    "TEXTURE": ["texture"],
    "REFERENCE": ["refine"],  # after Blender renders the reference object's targets (addon/reference.py)
    "ALL": [s for s in core_stages.PIPELINE_ORDER if s not in ("render", "texture")],
}
NEEDS_RENDER = {"single", "multiview", "masks"}

#: The running (or last) session; there is at most one job at a time.
ACTIVE: "Session | None" = None
#: The resident worker every run reuses (preference "Worker": keep models loaded); started on the first run.
RESIDENT: "ResidentWorker | None" = None


@dataclass
class JobSpec:
    stages: list[str]
    job_root: str
    base_name: str
    collection: str
    objects: list[str]
    norm: dict
    force: bool = False
    hide_coarse: bool = False
    notes: list[str] = field(default_factory=list)


def state():
    return bpy.context.window_manager.meshrefine_state


def is_running() -> bool:
    return ACTIVE is not None and ACTIVE.running


# --------------------------------------------------------------------------- starting
def stages_for(step: str, texture: bool, override: str = "") -> list[str]:
    if override:
        return [s.strip() for s in override.split(",") if s.strip()]
    names = list(STEP_STAGES[step])
    if step in ("ALL", "REFERENCE") and texture:
        names.append("texture")
    return names


def job_params(settings, prefs, job_root: str = "") -> dict:
    device = prefs.device if settings.device == "PREFS" else settings.device
    params = {
        "prompt": settings.prompt,
        "negative_prompt": settings.negative_prompt,
        "seed": int(settings.seed),
        "device": device,
        "single": {"control_fraction": round(settings.single_control / 100.0, 4), "preset": settings.single_preset},
        "multiview": {"control_fraction": round(settings.multiview_control / 100.0, 4)},
        "refine": {"iters": int(settings.iterations)},
    }
    if prefs.models_dir:
        params["models"] = {"dir": bpy.path.abspath(prefs.models_dir)}
    params["single"]["image"] = guide_image.single_image(settings, job_root)  # "": generate
    return params


def start_azimuth(context, settings) -> float:
    if settings.start_view == "VIEW":
        rv3d = selection.find_region_3d(context)
        if rv3d is None:
            raise InputError(
                "there is no 3D viewport to take the start view from",
                "set Start view to 'Object front', or start the job from a 3D viewport",
            )
        return selection.view_azimuth_deg(rv3d)
    return selection.front_azimuth_deg(context.active_object, settings.front_axis)


def job_root_for(settings, base_name: str) -> str:
    root = (
        bpy.path.abspath(settings.job_dir)
        if settings.job_dir
        else jobmod.default_job_root(bpy.data.filepath, bpy.app.tempdir or os.environ.get("TMPDIR", "/tmp"))
    )
    return os.path.join(root, jobmod.safe_name(base_name))


def begin(context, step: str = "ALL", stages_override: str = "", force: bool = False) -> "Session":
    """Validate, prepare the job folder, render with Blender if needed and start the worker."""
    global ACTIVE
    if is_running():
        raise MeshRefineError(
            "a MeshRefine job is already running", "wait until it finishes, or press Cancel (Esc) to stop it"
        )
    settings = context.scene.meshrefine
    prefs = get_prefs(context)
    names = stages_for(step, settings.texture, stages_override)
    if not prefs.worker_plugins.strip():  # plug-in stages are known to the worker only
        core_stages.ordered(names)  # unknown names → a clear error
    if "single" in names and not settings.prompt.strip() and not guide_image.is_set(settings):
        raise InputError("the prompt is empty", "describe the object you want, e.g. 'a cute mouse'")
    coarse = selection.collect(context, max_faces=int(prefs.max_faces))
    ref = None
    if step == "REFERENCE":  # checked before the job folder is made, like the selection
        selected = [o.name for o in selection.selected_objects(context)]
        ref = (settings.reference, *selection.reference_triangles(context, settings.reference, selected))
    azimuth = start_azimuth(context, settings)
    root = job_root_for(settings, coarse.base_name)
    job, rep = jobmod.prepare_job_from_arrays(
        root,
        coarse.vertices,
        coarse.faces,
        job_params(settings, prefs, root),
        azimuth,
        source={"blender": {"objects": coarse.objects, "file": bpy.data.filepath}},
        region=coarse.region,
    )
    spec = JobSpec(
        stages=names,
        job_root=str(job.root),
        base_name=coarse.base_name,
        collection=coarse.collection,
        objects=coarse.objects,
        norm=job.data["normalisation"],
        force=force,
        hide_coarse=settings.hide_coarse,
        notes=rep.repairs + [f"skipped {s}" for s in coarse.skipped],
    )
    st = state()
    st.job_path, st.base_name = spec.job_root, spec.base_name
    if "single" in names:
        st.picture = guide_image.identity(settings)
    if ref is not None:
        reference_targets(job, spec, ref, render.RenderOptions(engine=prefs.render_engine))
    if any(s in NEEDS_RENDER for s in names) and (
        force or not core_stages.is_up_to_date(job, core_stages.STAGES["render"])
    ):
        _set_progress("render", 0, 1, "rendering the coarse mesh with Blender")
        render.render_job(job, render.RenderOptions(engine=prefs.render_engine))
        results.load_stage_images(spec.job_root, spec.base_name, "render")
    session = Session(spec, worker_config(prefs))
    ACTIVE = session
    session.start()
    return session


def reference_targets(job, spec: JobSpec, ref: tuple, options: "render.RenderOptions") -> None:
    """ "Refine toward reference": the reference's renders as the multiview/masks targets (rendered,
    or reused when current: addon/reference.py), shown as the job's normals/colour/masks images."""
    obj, vertices, faces = ref
    _set_progress("reference", 0, 1, f"rendering the reference {obj.name} with Blender")
    done = reference.prepare(job, obj, vertices, faces, options, force=spec.force)
    spec.notes.append(f"targets of the reference {done['object']} {'rendered' if done['rendered'] else 'reused'}")
    for stage in ("multiview", "masks"):
        results.load_stage_images(spec.job_root, spec.base_name, stage)


def _set_progress(stage: str, step: int, total: int, message: str) -> None:
    st = state()
    st.stage, st.step, st.total = stage, step, total
    st.progress = (step / total) if total else 0.0
    st.message = message
    compat.set_status_text(f"MeshRefine · {stage}: {message}" if message else f"MeshRefine · {stage}")
    compat.tag_redraw_all()


def set_error(message: str, hint: str = "", kind: str = "") -> None:
    st = state()
    st.status, st.error, st.hint, st.error_kind = "error", message, hint, kind
    st.running = False
    compat.set_status_text(None)
    compat.tag_redraw_all()


def clear_error() -> None:
    st = state()
    st.status = st.error = st.hint = st.error_kind = ""


# --------------------------------------------------------------------------- the session
class Session:
    def __init__(self, spec: JobSpec, cfg):
        self.spec = spec
        self.cfg = cfg
        self.worker = open_worker(cfg, spec)
        self.running = False
        self.status = ""  # done | error | cancelled
        self.preview_name = f"{spec.base_name}_refining"
        self.result_object = ""
        self.previous_result = ""  # the panel's result before this job (Texture prefers it)
        self.log: list[str] = []
        self.stage_results: dict[str, str] = {}
        self.models: dict = {}  # the done line's report of the worker's model cache (job/worker.py)
        self.warnings: list[str] = []  # the run's stages' warnings in job.json (e.g. a picture that fits badly)
        self.started_at = 0.0

    def start(self) -> None:
        st = state()
        clear_error()
        self.previous_result = st.result_object
        st.running, st.result_object = True, ""
        self.running = True
        self.started_at = time.monotonic()
        try:
            self.worker.start()
        except OSError as e:
            self.running = False
            raise MeshRefineError(
                f"cannot start the worker with {self.cfg.python!r}: {e.strerror or e}",
                "check the interpreter in the add-on preferences (Check setup)",
            ) from e
        _set_progress(self.spec.stages[0], 0, 0, "starting the worker")

    # -- pumping -------------------------------------------------------------------
    def pump(self) -> bool:
        """Apply what the worker sent; returns True while the job runs."""
        if not self.running:
            return False
        try:
            self._apply(self.worker.messages())
            if self.worker.finished():
                self._apply(self.worker.messages())
                self._finish()
        except Exception as e:  # never leave the UI stuck in 'running'
            traceback.print_exc()
            self.worker.kill()
            self._cleanup_preview()
            self.running = False
            self.status = "error"
            set_error(
                f"internal error while applying results: {type(e).__name__}: {e}",
                "please report this with the job folder's worker.log",
            )
        return self.running

    def run_to_end(self, poll_s: float = 0.05) -> str:
        """Pump until the worker exits (background mode); Ctrl+C cancels."""
        while self.running:
            try:
                self.pump()
                time.sleep(poll_s)
            except KeyboardInterrupt:
                self.cancel()
        return self.status

    def cancel(self) -> None:
        if self.running:
            self.worker.cancel()
            _set_progress(state().stage or "job", state().step, state().total, "cancelling…")

    def _apply(self, msgs: list[dict]) -> None:
        preview_mesh = None
        for m in msgs:
            kind = m.get("type")
            if kind == "progress":
                msg = m.get("message") or ""
                data = m.get("data") or {}
                if "loss" in data and isinstance(data["loss"], (int, float)):
                    msg = f"{msg} loss {data['loss']:.4g}".strip()
                _set_progress(m.get("stage", ""), int(m.get("step", 0)), int(m.get("total", 0)), msg)
            elif kind == "preview":
                path = m.get("path", "")
                if path.lower().endswith(".ply"):
                    preview_mesh = path  # only the newest snapshot of a batch is shown
                elif path.lower().endswith(".png") and os.path.isfile(path):
                    results.load_image(results.image_name(self.spec.base_name, "preview"), path)
            elif kind == "started":
                _set_progress(self.spec.stages[0], 0, 0, f"worker started on {m.get('device', '?')}")
            elif kind == "log":
                self.log.append(str(m.get("message", "")))
                del self.log[:-50]
            elif kind == "done":
                self.stage_results = dict(m.get("stages") or {})
                self.models = dict(m.get("models") or {})  # loads / hits / evictions / resident
        if preview_mesh and os.path.isfile(preview_mesh):
            results.update_preview_object(self.preview_name, self.spec.collection, preview_mesh, self.spec.norm)

    def _finish(self) -> None:
        status, message, hint = self.worker.outcome()
        self.worker.close()
        self._cleanup_preview()
        self.running = False
        st = state()
        st.running = False
        if status == "done":
            try:
                self._apply_results()
            except MeshRefineError as e:
                status, message, hint = "error", e.message, e.hint
            except (LookupError, ValueError, RuntimeError, OSError) as e:
                status, message, hint = "error", f"could not apply the result: {e}", "the job folder keeps the files"
        self.status = status
        if status == "error":
            set_error(message, hint, "worker")
        else:
            st.status, st.error, st.hint = status, "", ""
            secs = time.monotonic() - self.started_at
            st.message = (
                f"done in {secs:.1f} s" + (f": {self.result_object}" if self.result_object else "")
                if status == "done"
                else message
            )
            st.progress = 1.0 if status == "done" else st.progress
            compat.set_status_text(None)
            self.warnings = results.stage_warnings(self.spec.job_root, self.spec.stages)
            if self.warnings:
                st.message += f" ({len(self.warnings)} warning{'s' if len(self.warnings) > 1 else ''}: see below)"
                for w in self.warnings:
                    print(f"MeshRefine: warning: {w}")
        compat.tag_redraw_all()

    def _cleanup_preview(self) -> None:
        try:
            results.remove_object(self.preview_name)
        except ReferenceError:
            pass

    def _apply_results(self) -> None:
        spec, st = self.spec, state()
        for stage in spec.stages:
            results.load_stage_images(spec.job_root, spec.base_name, stage)
        refined = os.path.join(spec.job_root, "refine", "refined.ply")
        refine_hash = refine_result_hash(spec.job_root)
        if "refine" in spec.stages:
            self.result_object = results.create_result_object(
                spec.base_name, spec.collection, refined, spec.norm, spec.job_root, refine_hash
            )
            if spec.hide_coarse:
                for name in spec.objects:
                    obj = bpy.data.objects.get(name)
                    if obj is not None:
                        obj.hide_set(True)
            results.push_undo(f"MeshRefine: add {self.result_object}")
        if "texture" in spec.stages:
            glb = os.path.join(spec.job_root, "texture", "textured.glb")
            target = self.result_object or results.find_result_object(
                spec.job_root, refine_hash, prefer=self.previous_result, exclude=spec.objects
            )
            if not target:  # deleted, or showing an earlier refine: one new object
                target = results.create_result_object(
                    spec.base_name, spec.collection, refined, spec.norm, spec.job_root, refine_hash
                )
            self.result_object = results.apply_texture(target, glb, spec.norm)
            results.push_undo(f"MeshRefine: texture {self.result_object}")
        if self.result_object:
            st.result_object = self.result_object


def refine_result_hash(job_root: str) -> str:
    """sha256 of the finished refine stage's ``refined.ply`` ("" when there is none): which refine
    result an object shows (the stage's own hash stays the same when a forced rerun gives new bytes)."""
    try:
        rec = folder.JobDir.open(job_root).data.get("stages", {}).get("refine", {})
    except MeshRefineError:
        return ""
    if rec.get("status") != "done":
        return ""
    return folder.file_hash(os.path.join(job_root, "refine", "refined.ply")) or ""


def tick() -> float | None:
    """bpy.app.timers callback: pump the active session; stop when it is done (reporting its warnings:
    a blocking run's operator reports them itself)."""
    if ACTIVE is None or not ACTIVE.running:
        return None
    if ACTIVE.pump():
        return 0.1
    report_warnings(ACTIVE.warnings)
    return None


def report_warnings(warnings: list[str]) -> None:
    """Each warning as a WARNING report (status bar, Info log) from a context without an operator."""
    for w in warnings:
        try:
            with compat.window_context():
                bpy.ops.meshrefine.report(message=f"MeshRefine: {w}")
        except (RuntimeError, AttributeError):  # unregistered meanwhile: the panel still shows it
            pass


def cancel_active() -> bool:
    if is_running():
        ACTIVE.cancel()
        return True
    return False


def open_worker(cfg, spec: JobSpec):
    """The run's worker: a request on the resident worker (started, or restarted with a new
    configuration, as needed), or with the one-shot preference a process of its own."""
    global RESIDENT
    if not cfg.resident:
        return WorkerProcess(cfg, spec.job_root, spec.stages, force=spec.force)
    if RESIDENT is not None and RESIDENT.cfg != cfg:  # preferences changed: a worker started with the new ones
        RESIDENT.stop()
        RESIDENT = None
    if RESIDENT is None:
        RESIDENT = ResidentWorker(cfg)
    return RESIDENT.request(spec.job_root, spec.stages, force=spec.force)


def shutdown(keep_resident: bool = False) -> None:
    """Unregister / file load: stop a running worker so it does not outlive its session; on
    unregister (``keep_resident`` False) stop the resident worker too (quitting Blender closes its
    stdin, which stops it as well)."""
    global RESIDENT
    if ACTIVE is not None and ACTIVE.running:
        ACTIVE.worker.cancel()
        if ACTIVE.worker.wait(timeout=2.0) is None:
            ACTIVE.worker.kill()
        ACTIVE.running = False
    if not keep_resident and RESIDENT is not None:
        RESIDENT.stop()
        RESIDENT = None
