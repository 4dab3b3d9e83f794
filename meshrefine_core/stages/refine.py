"""The ``refine`` stage: the job's coarse mesh refined against its six normal images.

Reads ``coarse.ply``, ``cameras.json`` and ``multiview/normal_XX.png`` + ``multiview/mask_XX.png``
(``params["refine"]["targets"] = "render"`` reads ``render/`` instead: the coarse mesh's own
renders, for checks). With a region (``region.npy``) only that part moves (refine/region.py) and
the targets are the masks stage's composites, ``multiview/target_normal_XX.png`` + ``target_mask_XX.png``. Writes ``refine/refined.ply`` (normalised frame), ``refine/refined_world.ply``
(the object's place and size, from job.json's normalisation), ``refine/log.jsonl`` and
``refine/previews/preview.ply`` (overwritten every ``snapshot_every`` steps). Every file is
written atomically, so a cancelled or killed run never leaves a half-written mesh.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import trimesh

from ..job.cameras import CameraRig
from ..job.folder import atomic_write_text
from ..job.params import choice
from ..mesh import backend
from ..mesh.io import save_mesh
from ..mesh.region import REGION_FILE, read_job_region
from ..refine.optimize import refine_mesh
from ..refine.params import RefineParams
from ..refine.targets import RefineTargets
from .prepare import job_normalisation, load_coarse

TARGET_FOLDERS = ("multiview", "render")
#: What the first refinement after an install says while numba compiles its kernels (cli/warmup.py).
COMPILING = "compiling the CPU kernels, once after an install (1-2 min on 2 cores; `meshrefine warmup` does it ahead)"


def kernels_ready() -> bool:
    """Whether every CPU kernel is in numba's disk cache (unknown counts as ready: no false alarm)."""
    state = backend.kernel_cache_state()
    return state["cached"] is None or state["cached"] >= state["kernels"]


@dataclass
class RefineStageParams(RefineParams):
    """The job's ``refine`` section: :class:`RefineParams` (seed from the top level unless set)
    plus the folder the targets come from."""

    GLOBALS: ClassVar[tuple[str, ...]] = ("seed",)

    targets: str = choice("multiview", TARGET_FOLDERS)


def run(ctx) -> dict:
    """Stage function for the runner (``meshrefine_core.job.runner``)."""
    p = RefineStageParams.from_params(ctx.params, ctx.globals)
    folder = p.targets
    verts, faces = load_coarse(ctx.job)
    rig = CameraRig.load(ctx.path("cameras.json"))
    region = read_job_region(ctx.path(REGION_FILE), len(verts))
    # a region's targets are the masks stage's composites (generated inside, the coarse renders outside)
    prefix = "target_" if region is not None and folder == "multiview" else ""
    targets = RefineTargets.from_folder(ctx.path(folder), device=ctx.device, prefix=prefix)
    out_dir = ctx.path("refine")
    (out_dir / "previews").mkdir(parents=True, exist_ok=True)
    preview_path = out_dir / "previews" / "preview.ply"

    def snapshot(step: int, v: np.ndarray, f: np.ndarray) -> str:
        save_mesh(trimesh.Trimesh(v, f, process=False), preview_path)
        return str(preview_path)

    where = f", region of {int((region > 0).sum())} vertices" if region is not None else ""
    ctx.log(f"refine: {len(faces)} faces, {p.iters} iterations, targets from {folder}/{prefix}*{where}")
    if str(ctx.device).startswith("cpu") and backend.enabled() and not kernels_ready():
        ctx.report(0, p.iters, COMPILING)
    v, f, log = refine_mesh(
        verts,
        faces,
        targets,
        rig,
        p,
        progress=ctx.progress,
        cancel=ctx.cancel,
        snapshot=snapshot,
        device=ctx.device,
        region=region,
    )
    mesh = trimesh.Trimesh(v, f, process=False)
    save_mesh(mesh, out_dir / "refined.ply")
    norm = job_normalisation(ctx.job)
    if norm is not None:
        save_mesh(trimesh.Trimesh(norm.invert(v), f, process=False), out_dir / "refined_world.ply")
    atomic_write_text(out_dir / "log.jsonl", "".join(json.dumps(r) + "\n" for r in log))
    last = log[-1] if log else {}
    return {
        "vertices": int(len(v)),
        "faces": int(len(f)),
        "iters": p.iters,
        "targets": folder,
        "loss": last.get("loss"),
        "seconds": last.get("seconds"),
        "region": last.get("region"),
    }
