"""``meshrefine bench refine``: refinement quality and speed on known meshes (the protocol of docs/refine.md).

For each mesh: load (seams merged, Y-up → Z-up), normalise (bounding-box diagonal 1); targets =
the six 256² normal images + masks of the ground truth rendered with the project's rasteriser;
coarse input = ``decimate`` (quadric decimation to 500 faces, then 10 Taubin iterations,
λ 0.5, μ 0.53) or ``hull`` (visual hull carved from the six silhouettes, marching cubes,
decimated to 1000 faces); refine with the default :class:`RefineParams`; metrics on 100k
surface samples of each mesh: Chamfer-L1 (mean of the two directional mean nearest-neighbour
distances), normal consistency (mean |n·n'| at nearest neighbours, both directions), F-score at
τ = 0.01 and 0.005, distances ×100 (percent of the diagonal), share of refined samples whose
normal opposes the nearest ground-truth normal, watertight, self-intersecting face pairs.

``perturb`` (``--perturb KIND[,KIND...]``, ``--perturb-seed N``) gives the refinement faulty targets
instead (``meshrefine_core/refine/perturb.py``: warp, rotate, noise, mask-drop, mask-blob, all; the
kinds' parameters in docs/refine.md); the coarse input is still made from the clean ground truth and
its masks. Each row records the kinds, the seed and every fault's views and areas.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from ...job.cameras import CameraRig
from ...job.errors import InputError, MeshRefineError
from ...mesh.checks import mesh_report, self_intersections
from ...mesh.io import BUNDLED_MESHES as DEFAULT_MESH_DIR  # the packaged meshes (data/meshes/README.md)

SHARED_MESHES = ("spot", "cow", "fandisk", "stanford-bunny", "suzanne")


def default_meshes() -> list[Path]:
    """The packaged meshes (``meshrefine_core/data/meshes/*.obj``, sources in its README)."""
    found = sorted(DEFAULT_MESH_DIR.glob("*.obj"))
    if not found:
        raise InputError(f"no meshes given and none in {DEFAULT_MESH_DIR}", "pass mesh files: bench refine A.obj B.obj")
    return found


def load_ground_truth(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """The mesh in the Z-up world frame, seams merged, centred, bounding-box diagonal 1."""
    from ...mesh.io import Normalisation, load_mesh

    mesh, _ = load_mesh(path)
    v = np.asarray(mesh.vertices, dtype=np.float64)
    return Normalisation.of(v).apply(v), np.asarray(mesh.faces, dtype=np.int64)


def decimate_coarse(
    v: np.ndarray, f: np.ndarray, faces: int = 500, taubin_iters: int = 10, lamb: float = 0.5, mu: float = 0.53
) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation to ``faces`` faces, then Taubin smoothing (the benchmark's coarse input)."""
    if len(f) <= faces:
        raise InputError(
            f"the mesh has {len(f)} faces: decimating it to {faces} faces makes no coarse input",
            "benchmark a mesh with more faces, or use --coarse hull",
        )
    try:
        mesh = trimesh.Trimesh(v, f, process=False).simplify_quadric_decimation(face_count=faces)
    except ImportError as e:  # trimesh's decimation uses fast_simplification
        raise InputError(
            "quadric decimation needs the fast_simplification package", "pip install fast_simplification"
        ) from e
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)
    trimesh.smoothing.filter_taubin(mesh, lamb=lamb, nu=mu, iterations=taubin_iters)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces, dtype=np.int64)


def hull_coarse(masks: np.ndarray, rig: CameraRig, grid: int = 128, faces: int = 1000) -> tuple[np.ndarray, np.ndarray]:
    """Visual hull carved from the six silhouettes ``masks`` (6, H, W): voxels whose centre
    projects inside every mask, marching cubes, quadric decimation, light Taubin smoothing."""
    from skimage.measure import marching_cubes

    h, w = masks.shape[1:]
    lin = np.linspace(-0.55, 0.55, grid)
    pts = np.stack(np.meshgrid(lin, lin, lin, indexing="ij"), -1).reshape(-1, 3)
    occ = np.ones(len(pts), bool)
    ph = np.concatenate([pts, np.ones((len(pts), 1))], 1)
    for mvp, m in zip(rig.mvp(), masks):
        clip = ph @ mvp.T
        col = np.floor((clip[:, 0] + 1.0) * 0.5 * w).astype(np.int64)
        row = np.floor((1.0 - clip[:, 1]) * 0.5 * h).astype(np.int64)
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        ok = np.zeros(len(pts), bool)
        ok[inside] = m[row[inside], col[inside]] > 0.5
        occ &= ok
    vol = np.pad(occ.reshape(grid, grid, grid).astype(np.float32), 1)
    step = lin[1] - lin[0]
    vv, ff, _, _ = marching_cubes(vol, 0.5, spacing=(step, step, step))
    vv = vv - 0.55 - step  # undo the padding offset
    mesh = trimesh.Trimesh(vv, ff, process=True)
    if mesh.volume < 0:
        mesh.invert()
    mesh = mesh.simplify_quadric_decimation(face_count=faces)
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)
    trimesh.smoothing.filter_taubin(mesh, lamb=0.5, nu=0.53, iterations=5)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces, dtype=np.int64)


def _samples(v, f, n, seed):
    mesh = trimesh.Trimesh(v, f, process=False)
    pts, idx = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts), np.asarray(mesh.face_normals)[idx]


def surface_metrics(
    v_ref,
    f_ref,
    v,
    f,
    samples: int = 100_000,
    seed: int = 0,
    near: Callable[[np.ndarray], np.ndarray] | None = None,
    within: Callable[[np.ndarray], np.ndarray] | None = None,
) -> dict:
    """Chamfer-L1 ×100, normal consistency, F-scores (τ 0.01, 0.005, in %), flipped share, watertight,
    self-intersecting face pairs, faces; the 99th percentile of both directions' distances ×100
    (``p99``), and with ``near`` (points (N, 3) → bool, e.g. :func:`fault_test`) the same over the
    samples of either mesh it selects (``near_p99``, ``near_points``). With ``within`` (points →
    bool, e.g. inside a region's box) every distance and normal term is taken over the samples of
    either mesh it selects alone (their nearest points may lie anywhere on the other mesh); the
    mesh-wide checks (watertight, self-intersections, faces) stay whole."""
    pr, nr = _samples(v_ref, f_ref, samples, seed)
    pm, nm = _samples(v, f, samples, seed + 1)
    d_mr, i_mr = cKDTree(pr).query(pm, workers=1)  # mesh -> reference (precision)
    d_rm, i_rm = cKDTree(pm).query(pr, workers=1)  # reference -> mesh (recall)
    dots_m = (nm * nr[i_mr]).sum(1)
    dots_r = (nr * nm[i_rm]).sum(1)
    if within is not None:
        sel_m, sel_r = within(pm), within(pr)
        pm, d_mr, dots_m = pm[sel_m], d_mr[sel_m], dots_m[sel_m]
        pr, d_rm, dots_r = pr[sel_r], d_rm[sel_r], dots_r[sel_r]
    out = {
        "chamfer": float(50.0 * (d_mr.mean() + d_rm.mean())),
        "nc": float(0.5 * (np.abs(dots_m).mean() + np.abs(dots_r).mean())),
        "p99": float(100.0 * np.percentile(np.concatenate([d_mr, d_rm]), 99)),
    }
    if near is not None:
        d = np.concatenate([d_mr[near(pm)], d_rm[near(pr)]])
        out["near_p99"] = float(100.0 * np.percentile(d, 99)) if len(d) else None
        out["near_points"] = int(len(d))
    for tau, name in ((0.01, "f1"), (0.005, "f05")):
        prec, rec = (d_mr < tau).mean(), (d_rm < tau).mean()
        out[name] = float(100.0 * 2 * prec * rec / max(prec + rec, 1e-12))
    out["flipped"] = float((dots_m < 0).mean())
    out["watertight"] = bool(mesh_report(v, f).watertight)
    out["self_intersections"] = self_intersections(v, f)
    out["faces"] = int(len(f))
    return out


#: the faults whose pixels :func:`fault_test` watches: the wrong masks
MASK_FAULTS = ("mask-drop", "mask-blob")


def fault_test(faults, rig: CameraRig, grow_px: int = 3) -> Callable[[np.ndarray], np.ndarray] | None:
    """points (N, 3) → bool: the point projects into a wrong-mask pixel (the :data:`MASK_FAULTS`
    regions, grown by ``grow_px``) of some view; None when no such fault exists."""
    from ...refine.perturb import dilate

    regions = [f.regions for f in faults if f.kind in MASK_FAULTS]
    if not regions:
        return None
    region = dilate(torch.stack(regions).any(0), grow_px).cpu().numpy()  # (6, H, W)
    h, w = region.shape[1:]
    mvps = rig.mvp()

    def near(points: np.ndarray) -> np.ndarray:
        ph = np.concatenate([points, np.ones((len(points), 1))], 1)
        hit = np.zeros(len(points), bool)
        for mvp, reg in zip(mvps, region):
            clip = ph @ mvp.T
            col = np.floor((clip[:, 0] / clip[:, 3] + 1.0) * 0.5 * w).astype(np.int64)
            row = np.floor((1.0 - clip[:, 1] / clip[:, 3]) * 0.5 * h).astype(np.int64)
            ok = (col >= 0) & (col < w) & (row >= 0) & (row < h)
            hit[ok] |= reg[row[ok], col[ok]]
        return hit

    return near


#: what stage 3's last log row says about its robust options (refine/optimize.py), copied into the row
ROBUST_RECORD = (
    "consistency",
    "speckles",
    "normal_rotation_deg",
    "registration_px",
    "self_intersections",
    "after_untangle",
)


def bench_one(
    path: str | Path,
    iters: int = 2000,
    coarse: str = "decimate",
    params=None,
    device: str = "cpu",
    perturb: bool | str | Sequence[str] | None = False,
    log: Callable[[str], None] | None = None,
    samples: int = 100_000,
    perturb_seed: int = 0,
    region: Sequence[float] | None = None,
    competitors: int = 0,
    region_targets: str = "composited",
) -> dict:
    """Run the protocol on one mesh (``samples`` surface points per mesh for the metrics); returns the JSON row.

    ``perturb``: the perturbation kinds (``"warp,mask-drop"``, a list, ``"all"``; True: rotate and
    noise, as the old flag; False or None: clean targets), seeded by ``perturb_seed``.
    ``region``: a box (x0, y0, z0, x1, y1, z1) in the normalised frame: the row's run is the whole
    mesh's, and ``row["region"]`` adds a run of the coarse vertices inside the box alone
    (:func:`region_record`, on ``region_targets``). ``competitors``: also run it beside that many busy processes and
    record the slowdown (``row["competitors"]``: :func:`competition_record`)."""
    from ...mesh.backend import use_policy_threads
    from ...refine import RefineParams, RefineTargets, refine_mesh, render_targets

    name = Path(path).stem
    v_gt, f_gt = load_ground_truth(path)
    rig = CameraRig.fit(v_gt)
    normals, masks = render_targets(v_gt, f_gt, rig, 256, device)
    targets = RefineTargets(normals, masks)
    kinds, faults = perturb_kinds(perturb), ()
    if kinds:
        targets, faults = targets.with_faults(kinds, perturb_seed)
        if log:
            log(f"{name}: perturbed targets, " + format_faults(faults))
    # where the wrong masks of --perturb all at this seed are, clean run or not (so the two compare)
    near = fault_test(
        faults if set(MASK_FAULTS) <= set(kinds) else RefineTargets(normals, masks).with_faults("all", perturb_seed)[1],
        rig,
    )
    if coarse == "decimate":
        v_c, f_c = decimate_coarse(v_gt, f_gt)
    elif coarse == "hull":
        v_c, f_c = hull_coarse(masks.cpu().numpy(), rig)
    else:
        raise InputError(f"unknown coarse input {coarse!r}", "use decimate or hull")
    p = replace(params or RefineParams(), iters=int(iters))
    if region is not None:  # what a job gives stage 3 (coarse.ply is read as float32), for both runs
        v_c = v_c.astype(np.float32)
    if competitors:  # the kernels loaded and the caches warm before the run that is compared
        use_policy_threads()
        refine_mesh(v_c, f_c, targets, rig, replace(p, iters=min(int(iters), 30)), device=device)
        alone_threads = use_policy_threads()
    t, c = time.perf_counter(), time.process_time()
    v_r, f_r, rows = refine_mesh(v_c, f_c, targets, rig, p, device=device)
    seconds, cpu = time.perf_counter() - t, time.process_time() - c
    row = {
        "mesh": name,
        "error": None,
        "coarse": surface_metrics(v_gt, f_gt, v_c, f_c, samples),
        "refined": surface_metrics(v_gt, f_gt, v_r, f_r, samples, near=near),
        "seconds": round(seconds, 2),
        "cpu_seconds": round(cpu, 2),
        "iters": int(iters),
        "iters_per_s": round(iters / seconds, 2) if seconds > 0 else None,
        "faces_in": int(len(f_c)),
        "faces_out": int(len(f_r)),
        "coarse_kind": coarse,
        "perturbed": bool(kinds),
        "perturb": perturb_record(kinds, perturb_seed, faults),
        "device": device,
        "threads": torch.get_num_threads(),
        "params": changed_params(p),
        "robust": {k: rows[-1][k] for k in ROBUST_RECORD if k in rows[-1]},
    }
    if competitors:
        row["competitors"] = competition_record(
            competitors, seconds, lambda: refine_mesh(v_c, f_c, targets, rig, p, device=device)
        )
        row["competitors"]["threads_alone"] = alone_threads
    if region is not None:
        row["region"] = region_record(
            (v_gt, f_gt), (v_c, f_c), (v_r, f_r), seconds, region, targets, rig, p, device, samples, region_targets
        )
    if log:
        log(format_row(row))
    return row


REGION_TARGETS = ("composited", "generated")


def check_region_targets(region_targets: str) -> None:
    """An InputError unless ``region_targets`` is one of :data:`REGION_TARGETS`."""
    if region_targets not in REGION_TARGETS:
        raise InputError(f"unknown region targets {region_targets!r}", f"use one of {', '.join(REGION_TARGETS)}")


def composited_targets(targets, v_c, f_c, w, rig, device="cpu"):
    """What a job's stage 3 fits with a region (stages/masks.py ``composite_region``): ``targets``
    where the region is seen, the coarse mesh's own renders elsewhere, blended over the masks
    stage's band (``MaskParams.region_falloff``). Returns (RefineTargets, the band's width)."""
    from ...refine import RefineTargets, render_targets
    from ...refine.region import composite, region_images
    from ...stages.masks import MaskParams

    width = MaskParams().region_falloff
    res = int(targets.masks.shape[-1])
    coarse_n, coarse_m = render_targets(v_c, f_c, rig, res, device)
    blend = region_images(v_c, f_c, w, rig, res, width, device)
    return RefineTargets(*composite(targets.normals, targets.masks, coarse_n, coarse_m, blend)), width


def region_record(
    gt, coarse, whole, whole_seconds, box, targets, rig, p, device, samples, region_targets="composited"
) -> dict:
    """``row["region"]``: the coarse vertices inside ``box`` refined alone; the metrics restricted to
    the box (:func:`surface_metrics` ``within``) of the coarse input, that run and the whole-mesh
    run; the largest distance from a fixed coarse vertex to the nearest result vertex (units of the
    diagonal, 1 here); the dihedral angles of the edges within ``region_falloff`` of the border
    (mean and p95, degrees) of both runs; the runs' seconds. ``region_targets``: ``composited``
    (what a job gives stage 3: :func:`composited_targets`) or ``generated`` (``targets`` as they
    are, the whole run's; the rows before 2026-12-18's seventh session)."""
    from ...mesh.region import box_weights
    from ...refine import refine_mesh

    (v_gt, f_gt), (v_c, f_c), (v_w, f_w) = gt, coarse, whole
    w = box_weights(v_c, box)
    check_region_targets(region_targets)
    blend_width = None
    if region_targets == "composited":  # the targets outside the region are the coarse mesh's own, as in a job
        targets, blend_width = composited_targets(targets, v_c, f_c, w, rig, device)
    t, c = time.perf_counter(), time.process_time()
    v_r, f_r, rows = refine_mesh(v_c, f_c, targets, rig, p, device=device, region=w)
    seconds, cpu = time.perf_counter() - t, time.process_time() - c
    lo, hi = np.asarray(box[:3]), np.asarray(box[3:])

    def inside(x: np.ndarray) -> np.ndarray:
        return ((x >= lo) & (x <= hi)).all(1)

    out = {
        "box": [float(x) for x in box],
        "targets": region_targets,
        "blend_width": blend_width,
        "vertices_inside": int(w.sum()),
        "vertices_fixed": int((w == 0).sum()),
        "coarse": surface_metrics(v_gt, f_gt, v_c, f_c, samples, within=inside),
        "refined": surface_metrics(v_gt, f_gt, v_r, f_r, samples, within=inside),
        "whole": surface_metrics(v_gt, f_gt, v_w, f_w, samples, within=inside),
        # over the fixed vertices stage 3 keeps: its manifold repair (remesh/repair.py) drops the
        # vertices only duplicate (folded) faces use, in every run, region or not
        **outside_displacement(v_c, f_c, w, v_r),
        "crossings": region_crossings(v_c, f_c, w, v_r, f_r),
        "seconds": round(seconds, 2),
        "cpu_seconds": round(cpu, 2),
        "whole_seconds": round(whole_seconds, 2),
    }
    c0, cr, cw = out["coarse"]["chamfer"], out["refined"]["chamfer"], out["whole"]["chamfer"]
    out["improvement_share"] = round((c0 - cr) / (c0 - cw), 3) if c0 > cw else None
    meshes = {"refined": (v_r, f_r), "whole": (v_w, f_w)}
    out["band"] = band_angles(v_c, f_c, w, p.region_falloff, meshes, box=box, gt=(v_gt, f_gt))
    return out


def competition_record(n: int, seconds_alone: float, run: Callable[[], object]) -> dict:
    """``run()`` again beside ``n`` busy one-thread processes (cli/bench/competitors.py), with the threads
    job/threads.py's policy chooses then: both wall times, their ratio (the slowdown), the threads,
    and the load average just before."""
    from ...mesh.backend import use_policy_threads
    from .competitors import competing

    load = os.getloadavg()[0]
    with competing(n):
        threads = use_policy_threads()  # job/threads.py: the policy sees the competitors
        t = time.perf_counter()
        run()
        shared = time.perf_counter() - t
    return {
        "n": int(n),
        "seconds_alone": round(seconds_alone, 2),
        "seconds_shared": round(shared, 2),
        "slowdown": round(shared / seconds_alone, 3) if seconds_alone > 0 else None,
        "threads": threads,
        "load_before": round(load, 2),
    }


def fixed_vertices_of(v_c, w, v) -> np.ndarray:
    """(len(v),) bool: which of the vertices ``v`` are exactly a fixed (weight 0) vertex of the coarse
    ``v_c`` (a region run keeps those bit for bit)."""
    fixed = np.asarray(v_c)[np.asarray(w) == 0]
    if not len(fixed):
        return np.zeros(len(v), bool)
    return cKDTree(fixed).query(np.asarray(v), workers=1)[0] == 0


def outside_displacement(v_c, f_c, w, v_r) -> dict:
    """The largest distance from a fixed coarse vertex that the manifold repair keeps to the nearest
    result vertex, and how many fixed vertices the repair removed."""
    from ...remesh.repair import make_manifold

    kept = np.zeros(len(v_c), bool)
    kept[make_manifold(v_c, f_c, return_source=True)[3]] = True
    fixed = (w == 0) & kept
    d = cKDTree(v_r).query(v_c[fixed], workers=1)[0] if fixed.any() else np.zeros(1)
    return {"outside_max_displacement": float(d.max()), "outside_removed_by_repair": int(((w == 0) & ~kept).sum())}


def region_crossings(v_c, f_c, w, v_r, f_r) -> dict:
    """Self-intersecting face pairs of a region run against its input: ``coarse`` (the input as
    given), ``coarse_repaired`` (after the manifold repair stage 3 always makes first:
    remesh/repair.py ``make_manifold``, whose re-split folds may cross), ``refined`` (the result)
    and ``new``, the result's pairs with a face that has a corner other than a fixed coarse vertex
    (the pairs among fixed faces are the user's own geometry, which a region run may not move)."""
    from ...mesh.checks import self_intersecting_pairs
    from ...remesh.repair import make_manifold

    vm, fm = make_manifold(v_c, f_c)[:2]
    pairs = self_intersecting_pairs(v_r, f_r)
    kept = fixed_vertices_of(v_c, w, v_r)
    new = ~kept[np.asarray(f_r)[pairs]].all(2).all(1) if len(pairs) else np.zeros(0, bool)
    return {
        "coarse": int(len(self_intersecting_pairs(v_c, f_c))),
        "coarse_repaired": int(len(self_intersecting_pairs(vm, fm))),
        "refined": int(len(pairs)),
        "new": int(new.sum()),
    }


def _angle_stats(x: np.ndarray) -> dict:
    return {
        "edges": int(len(x)),
        "mean_deg": round(float(x.mean()), 2) if len(x) else None,
        "p95_deg": round(float(np.percentile(x, 95)), 2) if len(x) else None,
    }


def border_curve(v_c, f_c, w, per_edge: int = 8) -> np.ndarray:
    """(N, 3) points on the region's border line on the coarse mesh: its fixed vertices next to a
    region vertex and ``per_edge`` points along each edge between two fixed vertices of a face
    with a region corner."""
    v, f = np.asarray(v_c, np.float64), np.asarray(f_c, np.int64)
    fixed = np.asarray(w) == 0
    mixed = f[~fixed[f].all(1) & fixed[f].any(1)]
    e = np.unique(np.sort(np.concatenate([mixed[:, [0, 1]], mixed[:, [1, 2]], mixed[:, [2, 0]]]), 1), axis=0)
    e = e[fixed[e[:, 0]] & fixed[e[:, 1]]]
    t = (np.arange(1, per_edge + 1) / (per_edge + 1))[None, :, None]
    along = (v[e[:, 0], None] * (1 - t) + v[e[:, 1], None] * t).reshape(-1, 3)
    return np.concatenate([v[np.unique(mixed[fixed[mixed]])], along])


def truth_normals(gt, samples: int = 200_000) -> tuple[cKDTree, np.ndarray]:
    """``samples`` seeded surface points of the ground truth ``gt`` = (vertices, faces), as a KD-tree,
    and the (N, 3) normals of their faces: what :func:`truth_bends` looks up."""
    truth = trimesh.Trimesh(*gt, process=False)
    points, face = trimesh.sample.sample_surface(truth, samples, seed=0)
    return cKDTree(points), truth.face_normals[face]


def truth_bends(truth: tuple[cKDTree, np.ndarray], mesh: trimesh.Trimesh) -> np.ndarray:
    """(E,) per edge of ``mesh`` (``face_adjacency``), degrees: the angle between the ground truth's
    normals nearest to its two faces' centres (``truth``: :func:`truth_normals`): how much the true
    surface itself bends between the two faces, so a crease the truth has (the fandisk's 90° edges)
    is not counted as a step."""
    tree, normals = truth
    _, nearest = tree.query(mesh.triangles_center[mesh.face_adjacency].reshape(-1, 3), workers=1)
    n = normals[nearest].reshape(-1, 2, 3)
    return np.degrees(np.arccos(np.clip((n[:, 0] * n[:, 1]).sum(1), -1.0, 1.0)))


def band_angles(v_c, f_c, w, width: float, meshes: dict, box=None, gt=None) -> dict:
    """Per mesh, the mean and 95th percentile dihedral angle (degrees) of its edges whose midpoint
    lies within ``width`` of the fixed coarse surface (refine/region.py ``border_points``; both
    sides): ``all`` of them, and ``moved``, those with an end that is not one of the coarse input's
    fixed vertices (the edges between those are the user's own, as faceted as the coarse mesh is).
    With ``box``, the same zone for every mesh: ``inner``, the edges whose midpoint is in the box
    and within ``width`` of the border line (:func:`border_curve`), and ``seam``, the edges between
    two fixed coarse vertices with a face that is not all fixed (the border line itself; none in a
    whole-mesh run). A step or crease at the border shows as larger angles. With ``gt`` (vertices,
    faces) too, ``inner_excess``: the inner zone's dihedral angles less the truth's own bend there
    (:func:`truth_bends`)."""
    from ...refine.region import border_points

    border = border_points(v_c, f_c, w == 0)
    if not len(border):
        return {}
    tree = cKDTree(border)
    curve = cKDTree(border_curve(v_c, f_c, w)) if box is not None else None
    truth = truth_normals(gt) if gt is not None and box is not None else None  # sampled once for every mesh
    out = {}
    for name, (v, f) in meshes.items():
        m = trimesh.Trimesh(v, f, process=False)
        e = m.face_adjacency_edges
        mid = 0.5 * (m.vertices[e[:, 0]] + m.vertices[e[:, 1]])
        zone = tree.query(mid, workers=1)[0] <= max(width, 1e-9)
        kept = fixed_vertices_of(v_c, w, m.vertices)  # the coarse input's own fixed vertices
        moved = ~(kept[e[:, 0]] & kept[e[:, 1]])
        ang = np.degrees(m.face_adjacency_angles)
        rec = {key: _angle_stats(ang[sel]) for key, sel in (("all", zone), ("moved", zone & moved))}
        if curve is not None:
            lo, hi = np.asarray(box[:3]), np.asarray(box[3:])
            in_box = ((mid >= lo) & (mid <= hi)).all(1)
            inner = in_box & (curve.query(mid, workers=1)[0] <= max(width, 1e-9))
            rec["inner"] = _angle_stats(ang[inner])
            if truth is not None:
                rec["inner_excess"] = _angle_stats((ang - truth_bends(truth, m))[inner])
            all_fixed = kept[m.faces].all(1)[m.face_adjacency]  # (E, 2): each face of the edge
            rec["seam"] = _angle_stats(ang[~moved & ~all_fixed.all(1)])
        out[name] = rec
    return out


def changed_params(p) -> dict:
    """The refinement parameters that differ from :class:`RefineParams`' defaults (``iters`` aside)."""
    from ...refine import RefineParams

    base, now = RefineParams().to_dict(), p.to_dict()
    return {k: v for k, v in now.items() if k != "iters" and base.get(k) != v}


def perturb_kinds(perturb: bool | str | Sequence[str] | None) -> tuple[str, ...]:
    """The kinds ``perturb`` names, in application order (True: rotate and noise); bad names are an InputError."""
    from ...refine.perturb import DEFAULT_KINDS, parse_kinds

    if perturb is True:
        return DEFAULT_KINDS
    return parse_kinds(perturb or None)


def perturb_record(kinds: Sequence[str], seed: int, faults=()) -> dict | None:
    """The JSON rows' ``perturb``: kinds, seed and each fault's summary (views, areas, numbers; no pixels)."""
    if not kinds:
        return None
    return {"kinds": list(kinds), "seed": int(seed), "faults": [f.summary() for f in faults]}


def format_faults(faults) -> str:
    """One line: each fault's kind, views, the range of its areas (percent of the mask) and of its numbers."""

    def span(xs, fmt: str) -> str:
        lo, hi = min(xs), max(xs)
        return format(lo, fmt) if lo == hi else f"{lo:{fmt}}-{hi:{fmt}}"

    parts = []
    for f in faults:
        words = [f"views {','.join(map(str, f.views)) or 'none'}"]
        if f.areas:
            words.append(f"area {span([100 * a for a in f.areas], '.1f')} %")
        words += [f"{k} {span(v, '.2f')}" for k, v in f.info.items() if v]
        parts.append(f"{f.kind} ({', '.join(words)})")
    return "; ".join(parts)


HEADER = (
    f"{'mesh':<15} {'':>7} {'chamfer':>8} {'NC':>6} {'F@1%':>6} {'F@.5%':>6} {'flip%':>6} {'wt':>3} "
    f"{'self-x':>6} {'faces':>7} {'p99':>6} {'near99':>6} {'sec':>7} {'it/s':>6}"
)


def failed_row(
    path: str | Path,
    error: BaseException,
    iters: int,
    coarse: str,
    perturb: bool | str | Sequence[str] | None,
    device: str,
    perturb_seed: int = 0,
) -> dict:
    """The JSON row of a mesh the benchmark could not run: what went wrong instead of the metrics."""
    if isinstance(error, MeshRefineError):
        reason = f"{error.message} ({error.hint})" if error.hint else error.message
    else:
        reason = f"{type(error).__name__}: {error}"
    return {
        "mesh": Path(path).stem,
        "path": str(path),
        "error": reason,
        "iters": int(iters),
        "coarse_kind": coarse,
        "perturbed": bool(perturb_kinds(perturb)),
        "perturb": perturb_record(perturb_kinds(perturb), perturb_seed),
        "device": device,
    }


def format_row(r: dict) -> str:
    if r.get("error"):
        return f"{r['mesh']:<15} FAILED: {r['error']}"
    lines = []
    for kind in ("coarse", "refined"):
        m = r[kind]
        tail = f"{r['seconds']:>7.1f} {r['iters_per_s'] or 0:>6.1f}" if kind == "refined" else ""
        lines.append(
            f"{r['mesh'] if kind == 'coarse' else '':<15} {kind:>7} {m['chamfer']:>8.3f} {m['nc']:>6.3f} "
            f"{m['f1']:>6.1f} {m['f05']:>6.1f} {100 * m['flipped']:>6.2f} {'y' if m['watertight'] else 'n':>3} "
            f"{m.get('self_intersections', -1):>6} {m['faces']:>7} {m.get('p99', 0):>6.2f} "
            f"{m['near_p99'] if m.get('near_p99') is not None else 0:>6.2f} {tail}"
        )
    reg = r.get("region")
    if reg:
        for kind in ("coarse", "refined", "whole"):
            m = reg[kind]
            sec = reg["seconds"] if kind == "refined" else reg["whole_seconds"] if kind == "whole" else None
            lines.append(
                f"{'  in box':<15} {kind:>7} {m['chamfer']:>8.3f} {m['nc']:>6.3f} {m['f1']:>6.1f} {m['f05']:>6.1f} "
                f"{100 * m['flipped']:>6.2f} {'y' if m['watertight'] else 'n':>3} {m['self_intersections']:>6} "
                f"{m['faces']:>7} {m['p99']:>6.2f} {'':>6} " + (f"{sec:>7.1f}" if sec is not None else "")
            )
        band = reg.get("band", {})
        lines.append(
            f"{'':<15} region: {reg['vertices_inside']} of {reg['vertices_inside'] + reg['vertices_fixed']} coarse "
            f"vertices ({reg.get('targets', 'generated')} targets), improvement {reg['improvement_share']} of the "
            "whole run's, outside max displacement "
            f"{reg['outside_max_displacement']:.2e} ({reg['outside_removed_by_repair']} removed by the repair), "
            "band dihedral p95 (edges that moved) "
            + ", ".join(f"{k} {b['moved']['p95_deg']}" for k, b in band.items())
            + "; inner band p95 "
            + ", ".join(f"{k} {b['inner']['p95_deg']}" for k, b in band.items() if "inner" in b)
            + " (less the truth's own bend: "
            + ", ".join(f"{k} {b['inner_excess']['p95_deg']}" for k, b in band.items() if "inner_excess" in b)
            + ")"
            + f"; seam mean {band.get('refined', {}).get('seam', {}).get('mean_deg')}"
        )
        x = reg.get("crossings")
        if x:
            lines.append(
                f"{'':<15} crossing face pairs: coarse {x['coarse']} ({x['coarse_repaired']} after stage 3's manifold "
                f"repair), region run {x['refined']}, {x['new']} with a face that moved"
            )
    comp = r.get("competitors")
    if comp:
        lines.append(
            f"{'':<15} beside {comp['n']} busy process(es): {comp['seconds_shared']:.1f} s vs {comp['seconds_alone']:.1f} s "
            f"alone, slowdown {comp['slowdown']:.2f}x (threads {comp['threads']}, load {comp['load_before']} before)"
        )
    return "\n".join(lines)


def bench_refine(
    meshes: Sequence[str | Path] | None = None,
    iters: int = 2000,
    coarse: str = "decimate",
    json_path: str | Path | None = None,
    params=None,
    device: str = "cpu",
    perturb: bool | str | Sequence[str] | None = False,
    log: Callable[[str], None] = print,
    samples: int = 100_000,
    perturb_seed: int = 0,
    region: Sequence[float] | None = None,
    competitors: int = 0,
    region_targets: str = "composited",
) -> list[dict]:
    """Benchmark refinement on ``meshes`` (default the shared meshes); prints a table, returns the rows.

    A mesh that cannot be benchmarked (not a mesh, too few faces, an error in the run) gives a row with
    its ``error`` and the others still run; the JSON is rewritten after every mesh, so it always exists.
    Bad ``perturb`` kinds or seed are an InputError before any mesh runs (see :func:`bench_one`)."""
    from ...job.folder import atomic_write_text
    from ...refine.perturb import kind_seed

    kinds = perturb_kinds(perturb)
    if kinds:
        kind_seed(perturb_seed, kinds[0])  # checks the seed
    check_region_targets(region_targets)
    paths = [Path(m) for m in meshes] if meshes else default_meshes()
    log(HEADER)
    rows: list[dict] = []
    for pth in paths:
        try:
            rows.append(
                bench_one(
                    pth,
                    iters,
                    coarse,
                    params,
                    device,
                    kinds,
                    log,
                    samples,
                    perturb_seed,
                    region,
                    competitors,
                    region_targets,
                )
            )
        except Exception as e:  # noqa: BLE001 - one bad mesh is a failed row, not the end of the benchmark
            rows.append(failed_row(pth, e, iters, coarse, kinds, device, perturb_seed))
            log(format_row(rows[-1]))
        if json_path:
            atomic_write_text(
                Path(json_path), json.dumps([{k: r[k] for k in JSON_KEYS if k in r} for r in rows], indent=1)
            )
    return rows


JSON_KEYS = (
    "mesh",
    "path",
    "error",
    "coarse",
    "refined",
    "seconds",
    "cpu_seconds",
    "iters",
    "iters_per_s",
    "faces_in",
    "faces_out",
    "coarse_kind",
    "perturbed",
    "perturb",
    "device",
    "threads",
    "params",
    "region",
    "competitors",
    "robust",
)
