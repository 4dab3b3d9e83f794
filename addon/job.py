"""Job creation inside Blender, without trimesh or torch.

What ``meshrefine_core.stages.prepare.prepare_job`` does, for arrays that come from Blender, with
the core's torch-free parts only: clean the joined mesh (``mesh.clean``), normalise it
(``mesh.normalisation``: bounding-box centre, unit diagonal), write ``coarse.ply`` (``mesh.ply``),
fit and save the camera rig, record the normalisation in job.json. Same files, same conventions
(tests/test_addon_units.py compares the two).
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ._core import InputError, cameras, folder, mesh_clean, mesh_region, normalisation, ply  # noqa: F401  (InputError: datagen catches job.InputError)

#: The refusals worded for a Blender selection.
HINTS = mesh_clean.Hints(
    empty="select objects with surface geometry (curves need an extrusion or bevel depth)",
    non_finite="fix or delete those vertices (Mesh > Clean Up) and try again",
    degenerate="the geometry is flat-collapsed or all points coincide; check the objects' shape and scale",
)


@dataclass
class CleanReport:
    repairs: list[str] = field(default_factory=list)


def clean_arrays(
    vertices: np.ndarray, faces: np.ndarray, name: str = "selection"
) -> tuple[np.ndarray, np.ndarray, CleanReport]:
    """``meshrefine_core.mesh.clean.clean_arrays``: merge coincident vertices (relative to the size),
    drop collapsed / zero-area / duplicate faces and unused vertices.

    Returns new arrays; raises InputError when nothing with area is left.
    """
    c = mesh_clean.clean_arrays(
        np.asarray(vertices).reshape(-1, 3), np.asarray(faces).reshape(-1, 3), name=name, hints=HINTS
    )
    return c.vertices, c.faces, CleanReport(c.repairs)


def normalisation_of(vertices: np.ndarray) -> dict:
    """``{"center", "scale"}`` of ``meshrefine_core.mesh.normalisation.Normalisation.of``."""
    return normalisation.Normalisation.of(
        vertices, what="the selection", hint="give the objects some extent; check their scale"
    ).to_dict()


def apply_normalisation(vertices: np.ndarray, norm: dict) -> np.ndarray:
    return normalisation.Normalisation.from_dict(norm).apply(vertices)


def invert_normalisation(vertices: np.ndarray, norm: dict) -> np.ndarray:
    return normalisation.Normalisation.from_dict(norm).invert(vertices)


def safe_name(name: str) -> str:
    """A folder name from an object name."""
    s = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "object"
    return s[:64]


def prepare_job_from_arrays(
    root: str | Path,
    vertices: np.ndarray,
    faces: np.ndarray,
    params: dict,
    start_azimuth_deg: float = 0.0,
    source: dict | None = None,
    region: np.ndarray | None = None,
) -> tuple["folder.JobDir", CleanReport]:
    """Create or update the job at ``root`` from world-space arrays (the inputs are not modified).
    ``region`` (V,) weights of ``vertices`` follow them through the cleaning into ``region.npy``
    (``mesh.region``); without one, an old region is removed."""
    v, f, rep = clean_arrays(vertices, faces)
    weights = None
    if region is not None:
        weights = mesh_region.check_weights(
            mesh_region.carry_weights(vertices, faces, region, v), len(v), "the region (vertex group or selection)"
        )
    norm = normalisation_of(v)
    params = dict(params)
    params["start_azimuth_deg"] = float(start_azimuth_deg)
    job = folder.JobDir.create(root, params)
    coarse = apply_normalisation(v, norm)
    # Stage hashes are content hashes: rewriting identical bytes keeps every stage up to date.
    ply.write_ply(job.path("coarse.ply"), coarse, f)
    if weights is not None:
        mesh_region.write_job_region(job.path(mesh_region.REGION_FILE), weights)
    else:
        job.path(mesh_region.REGION_FILE).unlink(missing_ok=True)
    cameras.CameraRig.fit(coarse, start_azimuth=math.radians(start_azimuth_deg)).save(job.path("cameras.json"))
    with job.edit() as d:
        d.update(
            normalisation=norm,
            status="prepared",
            source=dict(source or {}, report=[f"{len(v)} vertices, {len(f)} faces", *rep.repairs]),
        )
    return job, rep


def default_job_root(blend_path: str, tempdir: str) -> str:
    """``//meshrefine_jobs`` next to a saved .blend, else the temporary folder."""
    if blend_path:
        return os.path.join(os.path.dirname(blend_path), "meshrefine_jobs")
    return os.path.join(tempdir, "meshrefine_jobs")
