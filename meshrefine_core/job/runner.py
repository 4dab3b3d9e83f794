"""Stages and the stage runner.

A :class:`Stage` names the files it reads and writes in the job directory, the parameters
it depends on and the function that runs it (imported lazily, so running ``refine`` never
imports diffusers). The runner hashes a stage's parameters, the bytes of its inputs and the
hashes of the stages it depends on; an unchanged stage whose outputs exist is skipped, an
edited input reruns that stage and, through the dependency hashes, everything after it.

Extra stages (tests, plugins) register with :func:`register_stage`, or through the
``meshrefine.stages`` entry-point group / the worker's ``--plugin MODULE`` option.
"""

from __future__ import annotations

import copy
import errno
import hashlib
import importlib
import json
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

from .cameras import N_VIEWS
from .errors import Cancelled, InputError, JobDirError, MeshRefineError, NotAvailableYet
from .folder import JobDir, deep_merge, file_hash, view_file, write_error
from .params import JobGlobals, ModelCacheParams, Params, field_names
from .progress import CancelToken, ProgressCallback, ProgressEvent, no_progress


def _views(kind: str, folder: str) -> list[str]:
    return [f"{folder}/{view_file(kind, i)}" for i in range(N_VIEWS)]


@dataclass
class Stage:
    """One step of the pipeline, described by the files it reads and writes."""

    name: str
    func: str  # "module:function", called as func(ctx) -> dict | None
    inputs: list[str]
    outputs: list[str]
    depends: list[str] = field(default_factory=list)  # stages whose outputs it reads
    param_keys: list[str] = field(default_factory=list)  # global params it reads besides params[name]
    optional_inputs: list[str] = field(default_factory=list)
    version: str = "1"  # bump when the stage's code changes its results
    description: str = ""
    params: str = ""  # "module:Class", a params.Params subclass for params[name] ("": free-form, e.g. toy stages)
    models: list[str] = field(default_factory=list)  # registry names it cannot run without
    #: keys of params[name] whose value is a file (relative to the job folder, or absolute) whose bytes
    #: count like an input's when set (single.image: the user's picture)
    param_files: list[str] = field(default_factory=list)

    def load(self) -> Callable[["StageContext"], Any]:
        return self._import(self.func)

    def parse_params(self, job_params: dict) -> Params | None:
        """This stage's section of ``job_params`` (the whole params block) as its checked parameter class."""
        if not self.params:
            section = job_params.get(self.name, {})
            if not isinstance(section, dict):
                raise InputError(
                    f"parameters {self.name} = {section!r} are not an object", 'write them as {"key": value}'
                )
            return None
        return self._import(self.params).from_params(job_params.get(self.name), job_params)

    def _import(self, ref: str):
        mod, _, attr = ref.partition(":")
        try:
            module = importlib.import_module(mod)
        except ModuleNotFoundError as e:
            if e.name and (mod == e.name or mod.startswith(e.name + ".")):
                raise NotAvailableYet(
                    f"stage {self.name!r} is not available in this version ({mod} is missing)",
                    "update MeshRefine; see README for what each version provides",
                ) from e
            raise
        try:
            return getattr(module, attr)
        except AttributeError:
            raise NotAvailableYet(
                f"stage {self.name!r} is not available in this version ({ref} is missing)", "update MeshRefine"
            ) from None


STAGES: dict[str, Stage] = {}


def register_stage(stage: Stage, replace: bool = False) -> Stage:
    if stage.name in STAGES and not replace:
        raise ValueError(f"stage {stage.name!r} already registered")
    STAGES[stage.name] = stage
    return stage


for _s in [
    Stage(
        "render",
        "meshrefine_core.stages.render:run",
        inputs=["coarse.ply", "cameras.json"],
        outputs=["render/depth_start.png", *_views("normal", "render"), *_views("mask", "render")],
        params="meshrefine_core.stages.render:RenderParams",
        description="depth of the start view and normals/masks of the six views of the coarse mesh",
    ),
    Stage(
        "single",
        "meshrefine_core.stages.single:run",
        inputs=["render/depth_start.png"],
        outputs=["single/image.png", "single/mask.png"],
        depends=["render"],
        param_keys=["prompt", "negative_prompt", "seed", "models"],
        params="meshrefine_core.stages.single:SingleViewParams",
        param_files=["image"],
        models=["sd15", "controlnet-depth"],
        description="one RGB image from the start-view depth and the prompt (SD 1.5 + depth ControlNet)",
    ),
    Stage(
        "multiview",
        "meshrefine_core.stages.multiview:run",
        inputs=["single/image.png", "single/mask.png", *_views("normal", "render"), *_views("mask", "render")],
        outputs=[*_views("normal", "multiview"), *_views("rgb", "multiview")],
        depends=["single", "render"],
        param_keys=["seed", "models"],
        params="meshrefine_core.stages.multiview:MultiViewParams",
        models=["wonder3d"],
        description="six normal and RGB views (Wonder3D + structural control)",
    ),
    Stage(
        "masks",
        "meshrefine_core.stages.masks:run",
        inputs=[*_views("rgb", "multiview"), *_views("mask", "render")],
        outputs=_views("mask", "multiview"),
        depends=["multiview", "render"],
        # the cross-view consistency record needs the rig (skipped without); with a region
        # (region.npy) the stage composites stage 3's targets from the coarse mesh's renders
        optional_inputs=["cameras.json", "region.npy", "coarse.ply", *_views("normal", "render")],
        param_keys=["models"],
        # 2: that record (refine/robust.py); 3: a missing part may reach past the coarse silhouette;
        # 4: ... by 6 px of a 256² view, not 3 (masks.consistency_grow_px, as refine's);
        # 5: a missing part's core floods the coarse silhouette's inside (a thin coarse leg holds no core);
        # 6: a region's targets blend over the band's width from the border, per pixel (refine/region.py);
        # 7: missing parts found again against the hull with the others' filled in, and thin parts hold cores;
        # 8: ... first looked for in the hull of all but one of the other views (masks.consistency_spare_views)
        version="8",
        params="meshrefine_core.stages.masks:MaskParams",
        description="foreground masks of the six generated views (Segment Anything)",
    ),
    Stage(
        "refine",
        "meshrefine_core.stages.refine:run",
        inputs=["coarse.ply", "cameras.json", *_views("normal", "multiview"), *_views("mask", "multiview")],
        outputs=["refine/refined.ply"],
        depends=["masks", "multiview"],
        # with a region: the weights and the masks stage's composited targets (refine/region.py)
        optional_inputs=["region.npy", *_views("target_normal", "multiview"), *_views("target_mask", "multiview")],
        param_keys=["seed"],
        # 2: robust weights (consistency, silhouette band, normal alignment) on by default;
        # 3: the final untangle runs up to 200 rounds, until no faces cross or it stalls;
        # 4: a missing mask part may reach past the coarse silhouette (refine.consistency_grow_px);
        # 5: each view but the start view registered to the mesh by an affine map (refine.register_at);
        # 6: lone wrong normals of the targets filled in from their neighbours (refine.despeckle_deg),
        # and a missing mask part may reach 6 px past the coarse silhouette, not 3;
        # 7: a missing part's core floods the coarse silhouette's inside (refine/robust.py flood);
        # 8: missing parts found again against the hull with the others' filled in, thin parts hold cores;
        # 9: the silhouette weight w_sil 1, not 2;
        # 10: missing parts looked for in the hull of all but one of the other views (refine.consistency_spare_views);
        # 11: a missing part inside the coarse silhouette takes the coarse render as its target (refine.missing_fill)
        version="11",
        params="meshrefine_core.stages.refine:RefineStageParams",
        description="optimise the mesh against the six normal images (continuous remeshing)",
    ),
    Stage(
        "texture",
        "meshrefine_core.stages.texture:run",
        inputs=["refine/refined.ply", "cameras.json", *_views("rgb", "multiview"), *_views("mask", "multiview")],
        outputs=["texture/textured.glb", "texture/texture.png"],
        depends=["refine"],
        optional_inputs=["single/image.png"],
        params="meshrefine_core.stages.texture:TextureParams",
        description="texture the refined mesh from the six RGB views",
    ),
]:
    register_stage(_s)

#: The stages in pipeline order: the one list (the CLI's default run and the add-on's buttons derive from it).
PIPELINE_ORDER = ["render", "single", "multiview", "masks", "refine", "texture"]


def parse_stage_list(text: str) -> list[str]:
    """``"render, refine"`` → ["render", "refine"]; an empty list is an error (it would run nothing)."""
    names = [s.strip() for s in str(text).split(",") if s.strip()]
    if not names:
        raise MeshRefineError(
            f"no stages given ({text!r})", f"name one or more of {', '.join(STAGES)}, comma-separated"
        )
    return names


def ordered(names: list[str]) -> list[str]:
    """Stage names sorted into pipeline order (registered extras after, in given order)."""
    unknown = [n for n in names if n not in STAGES]
    if unknown:
        raise MeshRefineError(f"unknown stage(s): {', '.join(unknown)}", f"stages are: {', '.join(STAGES)}")
    rank = {n: i for i, n in enumerate(PIPELINE_ORDER)}
    out: list[str] = []

    def visit(n: str, seen: tuple = ()) -> None:  # dependencies first, then pipeline order
        if n in out or n in seen:
            return
        for d in sorted(STAGES[n].depends, key=lambda x: rank.get(x, len(rank))):
            if d in names:
                visit(d, seen + (n,))
        out.append(n)

    for n in sorted(dict.fromkeys(names), key=lambda x: rank.get(x, len(rank))):
        visit(n)
    return out


# --------------------------------------------------------------------------- context
@dataclass
class StageContext:
    """What a stage function gets: the job, its parameters, device, seed, progress, cancel."""

    job: JobDir
    stage: str
    params: dict  # job.params[stage] (stage-specific)
    globals: dict  # the whole job.params (prompt, seed, device, models, ...)
    device: str = "cpu"
    progress: ProgressCallback = no_progress
    cancel: CancelToken = field(default_factory=CancelToken)
    log: Callable[[str], None] = lambda msg: None

    @property
    def seed(self) -> int:
        return int(self.globals.get("seed", 0))

    def path(self, rel: str):
        return self.job.path(rel)

    def report(self, step: int, total: int, message: str = "", preview: Optional[str] = None, **data) -> None:
        """Send a progress event; a relative ``preview`` path is taken relative to the job folder."""
        if preview is not None:
            preview = str(self.job.root.resolve() / preview)  # an absolute path stays as it is
        self.progress(ProgressEvent(self.stage, step, total, message, preview, data))

    def check_cancel(self) -> None:
        self.cancel.check()


# --------------------------------------------------------------------------- hashing
def stage_hash(job: JobDir, stage: Stage) -> str:
    """Hash of a stage's parameters, input file bytes, upstream hashes and code version."""
    g = job.params
    record = {
        "stage": stage.name,
        "version": stage.version,
        "params": g.get(stage.name, {}),
        "globals": {k: _hashed_global(k, g.get(k)) for k in stage.param_keys},
        "inputs": {p: file_hash(job.path(p)) for p in stage.inputs + stage.optional_inputs},
        "upstream": {d: job.data.get("stages", {}).get(d, {}).get("hash") for d in stage.depends},
    }
    section = g.get(stage.name) if isinstance(g.get(stage.name), dict) else {}
    files = {k: file_hash(job.path(str(section[k]))) for k in stage.param_files if section.get(k)}
    if files:  # only when set: a job without them keeps its hashes
        record["param_files"] = files
    blob = json.dumps(record, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()


def _hashed_global(key: str, value: Any) -> Any:
    """A top-level parameter as hashed: the ``models`` block without the resident cache's keys
    (``keep_gb``: job/params.py ``ModelCacheParams``), a memory budget that changes no result; a block
    left empty is hashed as an absent one."""
    if key != "models" or not isinstance(value, dict):
        return value
    return {k: v for k, v in value.items() if k not in field_names(ModelCacheParams)} or None


def is_up_to_date(job: JobDir, stage: Stage) -> bool:
    rec = job.data.get("stages", {}).get(stage.name, {})
    return (
        rec.get("status") == "done"
        and rec.get("hash") == stage_hash(job, stage)
        and all(job.path(p).exists() for p in stage.outputs)
    )


def mark_done(job: JobDir, name: str, producer: str = "external", seconds: float = 0.0) -> None:
    """Record that ``name``'s outputs were provided from outside (Blender renders, given targets)."""
    stage = STAGES[name]
    missing = [p for p in stage.outputs if not job.path(p).exists()]
    if missing:
        raise JobDirError(
            f"cannot mark stage {name!r} done: missing {', '.join(missing)}", "write all of the stage's outputs first"
        )
    job.set_stage(
        name,
        status="done",
        hash=stage_hash(job, stage),
        producer=producer,
        seconds=seconds,
        finished=time.strftime("%Y-%m-%dT%H:%M:%S"),
    )


# --------------------------------------------------------------------------- parameters
def check_params(params: Any, sections: list[str] | None = None) -> None:
    """Raise :class:`InputError` unless ``params`` (a whole job.json params block) is valid:
    known top-level keys of the right types and ranges (:class:`~meshrefine_core.job.params.JobGlobals`),
    only sections named after stages, and each stage section in ``sections`` (default: every one
    present) accepted by its parameter class."""
    if not isinstance(params, dict):
        raise InputError(
            f"the job parameters are {type(params).__name__}, not an object",
            'write them as {"prompt": ..., "refine": {"iters": ...}}',
        )
    known = field_names(JobGlobals)
    unknown = [k for k in params if k not in STAGES and k not in known]
    if unknown:
        raise InputError(
            f"unknown stage or parameter {', '.join(repr(k) for k in unknown)}",
            f"stages are {', '.join(STAGES)}; job parameters are {', '.join(sorted(known))} "
            "(write STAGE.KEY=VALUE, e.g. refine.iters=500)",
        )
    JobGlobals.from_params({k: v for k, v in params.items() if k in known})
    for name in sections if sections is not None else [k for k in params if k in STAGES]:
        STAGES[name].parse_params(params)


def apply_overrides(job: JobDir, overrides: dict) -> None:
    """Merge ``overrides`` (e.g. from ``--set``) into the job's parameters, checked first: under the
    job's lock, the merged parameters are validated and only then saved, so a typo never reaches
    job.json and every later run reads what passed."""
    if not overrides:
        return
    with job.lock("changing parameters"):
        job.reload()
        merged = copy.deepcopy(job.params)
        deep_merge(merged, overrides)
        touched = [k for k in overrides if k in STAGES]
        if any(k not in STAGES for k in overrides):  # a top-level change can affect any section
            touched = [k for k in merged if k in STAGES]
        check_params(merged, touched)
        job.update_params(overrides)


# --------------------------------------------------------------------------- runner
_DISK_ERRNOS = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC), errno.EROFS}


def run_stages(
    job: JobDir,
    names: list[str],
    progress: ProgressCallback = no_progress,
    cancel: CancelToken | None = None,
    device: str = "cpu",
    force: bool = False,
    log: Callable[[str], None] = lambda msg: None,
) -> dict[str, str]:
    """Run ``names`` in pipeline order; returns {stage: 'ran' | 'skipped'}.

    The whole run holds the job's lock (a second process is refused, naming this one). Before any
    work: stages left "running" by a killed process are marked interrupted and its temporary files
    removed, every stage's parameters are checked, and the output folders must be writable with
    space free. A stage whose required inputs are missing raises :class:`JobDirError` naming them.
    A cancelled (also Ctrl-C) or failed stage is recorded as such in job.json (its hash cleared, so
    it is never mistaken for done) and the exception propagates.
    """
    cancel = cancel or CancelToken()
    order = ordered(names)
    if not order:
        raise MeshRefineError("no stages to run", f"name at least one of: {', '.join(STAGES)}")
    with job.lock(f"running {', '.join(order)}", reserve=True):
        for note in job.recover():
            log(note)
        check_params(job.params, order)
        job.check_can_write(sorted({str(Path(p).parent) for n in order for p in STAGES[n].outputs}))
        return {name: _run_one(job, STAGES[name], progress, cancel, device, force, log) for name in order}


def _run_one(job: JobDir, stage: Stage, progress, cancel: CancelToken, device: str, force: bool, log) -> str:
    name = stage.name
    if not force and is_up_to_date(job, stage):
        log(f"{name}: up to date, skipped")
        return "skipped"
    missing = [p for p in stage.inputs if not job.path(p).exists()]
    if missing:
        raise JobDirError(
            f"stage {name!r} cannot run: missing {', '.join(missing[:4])}{' ...' if len(missing) > 4 else ''}",
            f"run the stage(s) that write them first ({', '.join(stage.depends) or 'job creation'})",
        )
    cancel.check()
    func = stage.load()
    ctx = StageContext(
        job=job,
        stage=name,
        params=dict(job.params.get(name, {})),
        globals=job.params,
        device=device,
        progress=progress,
        cancel=cancel,
        log=log,
    )
    h = stage_hash(job, stage)
    job.set_stage(name, status="running", hash=None, started=time.strftime("%Y-%m-%dT%H:%M:%S"), error=None)
    t0 = time.perf_counter()
    try:
        info = func(ctx) or {}
    except (Cancelled, KeyboardInterrupt):
        job.set_stage(
            name, status="cancelled", hash=None, seconds=time.perf_counter() - t0, error="cancelled by the user"
        )
        raise
    except BaseException as e:
        err = e
        if isinstance(e, OSError) and e.errno in _DISK_ERRNOS:  # a stage's own write hit a full or read-only disk
            err = write_error(Path(e.filename) if e.filename else job.root / f"(outputs of stage {name})", e)
        try:
            job.set_stage(
                name,
                status="failed",
                hash=None,
                seconds=time.perf_counter() - t0,
                error=getattr(err, "message", None) or str(err) or type(err).__name__,
                traceback=traceback.format_exc(limit=20),
            )
        except JobDirError as not_saved:  # e.g. the disk is full: say so; the stage stays not-done
            log(f"{name}: could not record the failure in job.json: {not_saved.message}")
        if err is not e:
            raise err from e
        raise
    missing = [p for p in stage.outputs if not job.path(p).exists()]
    if missing:
        job.set_stage(name, status="failed", hash=None, error=f"did not write {', '.join(missing)}")
        raise MeshRefineError(
            f"stage {name!r} finished without writing {', '.join(missing)}",
            "this is a bug in the stage; please report it with job.json",
        )
    job.set_stage(
        name,
        status="done",
        hash=h,
        seconds=time.perf_counter() - t0,
        finished=time.strftime("%Y-%m-%dT%H:%M:%S"),
        info=_jsonable(info),
    )
    return "ran"


def _jsonable(obj: Any) -> Any:
    try:
        json.dumps(obj)
        return obj
    except TypeError:
        return json.loads(json.dumps(obj, default=str))


def load_plugins(modules: list[str] = ()) -> None:
    """Import plugin modules (they call :func:`register_stage`) and ``meshrefine.stages`` entry points."""
    from importlib import metadata

    for m in modules:
        importlib.import_module(m)
    for ep in metadata.entry_points(group="meshrefine.stages"):
        ep.load()
