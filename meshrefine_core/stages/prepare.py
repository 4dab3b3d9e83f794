"""Start a job from a coarse mesh: normalise it, fit the camera rig, write the job directory."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import trimesh

from ..job.cameras import CameraRig
from ..job.errors import InputError
from ..job.folder import JobDir
from ..mesh.clean import MAX_FACES
from ..mesh.io import (
    Y_UP_FORMATS,
    MeshReport,
    Normalisation,
    clean_mesh,
    decimate,
    load_mesh,
    save_mesh,
    y_up_to_z_up,
)
from ..mesh.ply import read_ply_vertex_property
from ..mesh.region import (
    PLY_PROPERTY,
    REGION_FILE,
    carry_weights,
    check_weights,
    load_weights,
    write_job_region,
)


def check_size(faces: int, limit: int = MAX_FACES) -> None:
    """Refuse a coarse mesh of more than ``limit`` faces, saying how to reduce it."""
    if faces > limit:
        raise InputError(
            f"the coarse mesh has {faces:,} faces, more than the limit of {limit:,}",
            "decimate it: meshrefine run ... --decimate 50000 (or decimate a copy in your modelling "
            "tool); a coarse mesh needs no fine detail",
        )


def decimated(tm: trimesh.Trimesh, report: MeshReport, faces: int) -> tuple[trimesh.Trimesh, MeshReport]:
    """``tm`` decimated to about ``faces`` faces and cleaned again; the report says so."""
    n0 = len(tm.faces)
    small = decimate(tm, faces)
    if len(small.faces) == n0:
        return tm, report
    tm, after = clean_mesh(np.asarray(small.vertices), np.asarray(small.faces), name="decimated mesh")
    after.path, after.vertices_in, after.faces_in = report.path, report.vertices_in, report.faces_in
    after.repairs = report.repairs + [f"decimated from {n0:,} to {len(small.faces):,} faces (quadric)"] + after.repairs
    return tm, after


def prepare_job(
    root: str | Path,
    mesh: str | Path | trimesh.Trimesh,
    params: dict | None = None,
    start_azimuth_deg: float = 0.0,
    decimate_to: int | None = None,
    region: str | Path | np.ndarray | None = None,
) -> tuple[JobDir, MeshReport]:
    """Create (or update) the job at ``root`` from ``mesh`` (a path or a Z-up trimesh).

    With ``decimate_to`` a mesh of more faces is first decimated to about that many; a mesh of
    more than :data:`MAX_FACES` faces is refused (nothing is written). Writes ``coarse.ply``
    (normalised frame), ``cameras.json`` and the normalisation into job.json. The source file is
    only read. ``region``: per-vertex weights of ``mesh`` (a .npy/.ply file or an array,
    mesh/region.py); a PLY ``mesh`` with a ``region`` vertex property brings its own. They follow
    the vertices through the repairs into ``region.npy``; without one, a job's old region is removed.
    """
    if isinstance(mesh, (str, Path)):
        tm, report = load_mesh(mesh)
        source = str(Path(mesh).resolve())
    else:
        tm, report = clean_mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), name="input mesh")
        source = "<in memory>"
    weights = source_region(mesh, region)
    if weights is not None and decimate_to is not None and len(tm.faces) > int(decimate_to):
        raise InputError(
            "a region cannot follow the mesh through decimation", "decimate the mesh first, then mark the region on it"
        )
    if weights is not None:
        src_v, src_f = weights[1], weights[2]
        weights = check_weights(carry_weights(src_v, src_f, weights[0], tm.vertices), len(tm.vertices), "the region")
    if decimate_to is not None:
        tm, report = decimated(tm, report, int(decimate_to))
    check_size(len(tm.faces))
    params = dict(params or {})
    params.setdefault("start_azimuth_deg", float(start_azimuth_deg))
    job = JobDir.create(root, params)
    norm = Normalisation.of(tm.vertices)
    coarse = trimesh.Trimesh(norm.apply(tm.vertices), tm.faces, process=False)
    save_mesh(coarse, job.path("coarse.ply"))
    if weights is not None:
        write_job_region(job.path(REGION_FILE), weights)
    else:
        job.path(REGION_FILE).unlink(missing_ok=True)
    rig = CameraRig.fit(np.asarray(coarse.vertices), start_azimuth=math.radians(job.params["start_azimuth_deg"]))
    rig.save(job.path("cameras.json"))
    with job.edit() as d:
        d.update(normalisation=norm.to_dict(), source={"path": source, "report": report.lines()}, status="prepared")
    return job, report


def source_region(mesh, region) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(weights, vertices, faces) of the mesh as given, before any repair: from ``region`` (a file
    or an array) or a PLY mesh's ``region`` property; None without a region."""
    own = None
    if region is None:
        if not (isinstance(mesh, (str, Path)) and Path(mesh).suffix.lower() == ".ply"):
            return None
        own = read_ply_vertex_property(mesh, PLY_PROPERTY)
        if own is None:
            return None
    if isinstance(mesh, (str, Path)):
        raw = trimesh.load(Path(mesh), process=False, force="mesh")
        v, f = np.asarray(raw.vertices, np.float64), np.asarray(raw.faces, np.int64)
        if Path(mesh).suffix.lower() in Y_UP_FORMATS:
            v = y_up_to_z_up(v)
    else:
        v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    if own is not None:
        return check_weights(own, len(v), f"the '{PLY_PROPERTY}' property of {Path(mesh).name}"), v, f
    if isinstance(region, (str, Path)):
        return load_weights(region, len(v)), v, f
    return check_weights(region, len(v)), v, f


def load_coarse(job: JobDir) -> tuple[np.ndarray, np.ndarray]:
    """The job's coarse mesh (normalised frame) as float32 vertices, int64 faces."""
    m = trimesh.load(job.path("coarse.ply"), process=False, force="mesh")
    return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int64)


def job_normalisation(job: JobDir) -> Normalisation | None:
    """The job's normalised → world transform (job.json's ``normalisation``), None if it has none."""
    d = job.data.get("normalisation")
    return Normalisation.from_dict(d) if d else None
