"""Per-vertex region weights: which part of the coarse mesh a localized refinement may change.

A region is (V,) weights in [0, 1] for the vertices of the coarse mesh: 0 = outside (never moves),
above 0 = inside (moves, its step scaled by the weight; docs/refine.md "Localized refinement").
It comes from a ``.npy`` file, a PLY with a vertex property ``region``, the ``region`` property of
the coarse PLY itself, or the add-on (a vertex group or the selected faces). In a job it is
:data:`REGION_FILE` beside ``coarse.ply``, one float32 weight per vertex of ``coarse.ply``; the
stages that read it hash it (job/runner.py). numpy only: the add-on writes it (addon/_core.py).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..job.errors import InputError
from ..job.folder import atomic_write_bytes

#: the job's region weights, beside coarse.ply (absent: the whole mesh is refined)
REGION_FILE = "region.npy"
#: the vertex property a PLY carries the weights in
PLY_PROPERTY = "region"


def check_weights(weights, vertices: int, source: str = "the region") -> np.ndarray:
    """``weights`` as (V,) float32 after checking them: one finite value in [0, 1] per vertex and
    at least one above 0; each failure an InputError saying what to do."""
    try:
        w = np.asarray(weights, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(f"{source} is not an array of numbers ({e})", "give one weight in [0, 1] per vertex") from e
    w = w.reshape(-1) if w.ndim == 2 and 1 in w.shape else w
    if w.ndim != 1 or len(w) != vertices:
        raise InputError(
            f"{source} has {w.size} weights in shape {tuple(w.shape)}, but the coarse mesh has {vertices} vertices",
            "give one weight per vertex of the coarse mesh, in its vertex order",
        )
    if not np.isfinite(w).all():
        raise InputError(f"{source} has NaN or infinite weights", "give weights in [0, 1] (0 = keep, 1 = refine)")
    if w.min() < 0.0 or w.max() > 1.0:
        raise InputError(
            f"{source} has weights in [{w.min():g}, {w.max():g}], outside [0, 1]",
            "give weights in [0, 1] (0 = keep, 1 = refine); rescale them first",
        )
    if not (w > 0).any():
        raise InputError(
            f"{source} is empty: every weight is 0, so nothing would be refined",
            "mark the part to refine with weights above 0 (or refine without a region)",
        )
    return w.astype(np.float32)


def load_weights(path: str | Path, vertices: int) -> np.ndarray:
    """Region weights from a file: ``.npy`` (V,) or a PLY with a vertex property ``region``."""
    from .ply import read_ply_vertex_property

    p = Path(path)
    if not p.is_file():
        raise InputError(f"region file not found: {p}", "give a .npy of per-vertex weights or a PLY with 'region'")
    ext = p.suffix.lower()
    if ext == ".npy":
        try:
            w = np.load(p, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise InputError(f"{p.name} is not a readable .npy array ({e})", "save it with numpy.save") from e
    elif ext == ".ply":
        w = read_ply_vertex_property(p, PLY_PROPERTY)
        if w is None:
            raise InputError(
                f"{p.name} has no vertex property '{PLY_PROPERTY}'", "add a float vertex property 'region'"
            )
    else:
        raise InputError(f"unsupported region file {p.name}", "give a .npy array or a PLY with a 'region' property")
    return check_weights(w, vertices, f"the region {p.name}")


def carry_weights(source_vertices, source_faces, weights, vertices) -> np.ndarray:
    """The weights of ``source_vertices`` on ``vertices``, the copy mesh/clean.py ``clean_arrays``
    made of the mesh (it keeps positions, drops unused vertices and merges those on one grid cell of
    ``merge_groups``): each cleaned vertex takes the largest weight of the face-referenced source
    vertices on its cell. numpy only (the add-on's job preparation uses it too)."""
    from .clean import MERGE_TOLERANCE, diagonal, unique_rows

    src = np.asarray(source_vertices, dtype=np.float64)
    used = np.unique(np.asarray(source_faces, dtype=np.int64).reshape(-1))
    vu, wu = src[used], np.asarray(weights, np.float64).reshape(-1)[used]
    diag = diagonal(vu)
    step = MERGE_TOLERANCE * diag if diag > 0 else 1.0
    lo = vu.min(axis=0)
    cells = np.floor((np.concatenate([vu, np.asarray(vertices, np.float64)]) - lo) / step + 0.5).astype(np.int64)
    first, group = unique_rows(cells)
    best = np.full(len(first), -1.0)
    np.maximum.at(best, group[: len(vu)], wu)
    out = best[group[len(vu) :]]
    if (out < 0).any():
        raise InputError(
            f"{int((out < 0).sum())} vertices of the cleaned mesh are not in the mesh the region was given for",
            "give the region for the same mesh (its vertex order), before any decimation",
        )
    return out.astype(np.float32)


def box_weights(vertices, box) -> np.ndarray:
    """(V,) 1.0 for the vertices inside the axis-aligned ``box`` (x0, y0, z0, x1, y1, z1), else 0."""
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = np.asarray(box[:3], np.float64), np.asarray(box[3:], np.float64)
    return ((v >= lo) & (v <= hi)).all(1).astype(np.float32)


def parse_box(text: str) -> tuple[float, ...]:
    """``"box:X0,Y0,Z0,X1,Y1,Z1"`` → the six numbers (lower corner first)."""
    kind, _, rest = str(text).partition(":")
    try:
        vals = tuple(float(x) for x in rest.split(","))
    except ValueError:
        vals = ()
    if kind != "box" or len(vals) != 6 or any(a >= b for a, b in zip(vals[:3], vals[3:])):
        raise InputError(
            f"bad region {text!r}", "write box:X0,Y0,Z0,X1,Y1,Z1 with X0 < X1, Y0 < Y1, Z0 < Z1 (normalised frame)"
        )
    return vals


def write_job_region(path: str | Path, weights: np.ndarray) -> None:
    """Write the job's :data:`REGION_FILE` (float32, atomic): the same weights give the same bytes."""
    import io

    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(weights, dtype="<f4"), allow_pickle=False)
    atomic_write_bytes(Path(path), buf.getvalue())


def read_job_region(path: str | Path, vertices: int) -> np.ndarray | None:
    """The job's region weights (checked against the coarse mesh's vertex count), None when it has none."""
    p = Path(path)
    if not p.exists():
        return None
    return load_weights(p, vertices)
