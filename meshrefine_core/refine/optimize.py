"""Stage 3: optimise a coarse mesh against six normal images with continuous remeshing.

Each step renders the current mesh's antialiased start-frame normals and coverage
(:mod:`.views`), takes the L1 loss against the targets (:mod:`.losses`), back-propagates to
the vertices, and lets :class:`~meshrefine_core.remesh.MeshOptimizer` move them (steps in
units of the local edge length, Laplacian scaled by the vertex's relative speed, more of it
where the views see the surface poorly). Every ``remesh_interval`` steps the vertices are
projected into the distance band around the coarse surface (:mod:`.bound`) and the mesh is
remeshed toward the optimizer's per-vertex edge lengths, which never go below
``min_edge_px`` pixels of the current resolution. The first ``coarse_fraction`` of the steps
run at ``coarse_resolution`` (cheap, and the coarse shape converges there first).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, replace
from typing import Callable, Optional

import numpy as np
import torch

from ..job.cameras import CameraRig
from ..job.errors import InputError
from ..job.progress import CancelToken, ProgressCallback, ProgressEvent
from ..remesh import MeshOptimizer
from ..remesh.repair import make_manifold, untangle
from .bound import DistanceBand
from .losses import foreground_box, refine_losses
from .params import RefineParams
from .perturb import (  # robustness lengths are in pixels of a view this size, scaled
    REFERENCE_RESOLUTION,
    dilate,
    warp_images,
    warp_weights,
)
from .region import (
    BorderDistance,
    border_points,
    check_region,
    fill_background,
    fixed_edge_lengths,
    pixel_weights,
    step_scale,
)
from .robust import (
    affine_field,
    band_weights,
    blur,
    consistency_lengths,
    fill_missing,
    fill_speckles,
    mask_consistency,
    normal_rotations,
    register_silhouettes,
    register_views,
    resample,
    residual_weights,
    rotation_degrees,
    speckles,
)
from .targets import RefineTargets
from .views import ViewRenderer

#: ``snapshot(step, vertices, faces) -> preview path or None``, called every ``snapshot_every`` steps.
SnapshotCallback = Callable[[int, np.ndarray, np.ndarray], Optional[str]]


def _as_tensors(verts, faces, device) -> tuple[torch.Tensor, torch.Tensor]:
    v = torch.as_tensor(np.asarray(verts.detach().cpu() if torch.is_tensor(verts) else verts), dtype=torch.float32)
    f = torch.as_tensor(np.asarray(faces.detach().cpu() if torch.is_tensor(faces) else faces), dtype=torch.int64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3:
        raise InputError(
            f"the coarse mesh's vertices must be (V >= 3, 3), got {tuple(v.shape)}", "pass a triangle mesh"
        )
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise InputError(f"the coarse mesh's faces must be (F >= 1, 3), got {tuple(f.shape)}", "pass a triangle mesh")
    if not bool(torch.isfinite(v).all()):
        raise InputError("the coarse mesh has NaN or infinite coordinates", "fix the mesh and try again")
    return v.to(device), f.to(device)


def _schedule(p: RefineParams, full_res: int) -> Callable[[int], int]:
    coarse = min(int(p.coarse_resolution or full_res), full_res)
    switch = int(round(p.coarse_fraction * p.iters)) if coarse < full_res else 0
    return lambda it: coarse if it < switch else full_res


def lr_scale_at(p: RefineParams, it: int) -> float:
    """Cosine decay from 1 to ``lr_final`` over the steps after ``decay_start``·iters."""
    start = p.decay_start * p.iters
    if it < start or p.iters <= 0:
        return 1.0
    x = min(1.0, (it - start) / max(1.0, p.iters - start))
    return p.lr_final + (1.0 - p.lr_final) * 0.5 * (1.0 + math.cos(math.pi * x))


def _product(a: torch.Tensor | None, b: torch.Tensor | None) -> torch.Tensor | None:
    """a·b of two optional weight images (None: all 1)."""
    return b if a is None else a if b is None else a * b


def visibility_scale(normals: torch.Tensor, view_dirs: torch.Tensor, strength: float) -> torch.Tensor:
    """(V,) Laplacian multiplier 1 + strength·(1 − s)², s = how squarely the best view sees the vertex
    (its unit normal ``normals`` (V, 3) against the views' directions (6, 3))."""
    seen = (-(view_dirs @ normals.t())).clamp_min(0.0).amax(0)
    return 1.0 + strength * (1.0 - seen) ** 2


@torch.no_grad()
def static_weights(
    p: RefineParams, targets: RefineTargets, renderer: ViewRenderer, v0: torch.Tensor, f0: torch.Tensor
) -> tuple[RefineTargets, torch.Tensor | None, dict]:
    """The targets with the missing parts filled in from the coarse mesh (``missing_fill``), their
    (6, H, W) per-pixel trust at their resolution from the options that need only the targets, the rig
    and the coarse mesh (``consistency``, ``sil_band_px``; refine/robust.py), or None when both are off;
    and a log record (per view, the shares flagged extra and missing, and the pixels filled in)."""
    if not p.consistency and p.sil_band_px <= 0:
        return targets, None, {}
    res = targets.resolution
    px = res / REFERENCE_RESOLUTION
    coarse_img = renderer.render(v0, f0, res)
    coarse = coarse_img[..., 3]
    weights, record = torch.ones_like(targets.masks), {}
    if p.consistency:
        c = mask_consistency(
            targets.masks,
            renderer.mvp,
            renderer.pixel_size,
            coarse,
            **consistency_lengths(p, res),
        )
        weights = weights * c.weights
        extra, missing = c.shares(targets.masks)
        record = {"extra": [round(x, 4) for x in extra], "missing": [round(x, 4) for x in missing]}
        if p.missing_fill > 0:
            normals, masks, weights, filled = fill_missing(
                targets.normals, targets.masks, weights, c.missing, coarse_img, p.missing_fill
            )
            targets = RefineTargets(normals, masks)
            record["filled"] = filled
    if p.sil_band_px > 0:
        weights = weights * band_weights(targets.masks, coarse, p.sil_band_px * px)
    return targets, weights, record


def silhouette_maps(
    p: RefineParams, targets: RefineTargets, trust: torch.Tensor | None, renderer: ViewRenderer
) -> torch.Tensor:
    """(6, 6) affine maps (pixels of the targets) that make the targets' six silhouettes consistent
    (``register_silhouettes``, refine/robust.py): the masks with the pixels ``consistency`` distrusts
    mended (a dropped part filled in, a blob removed: as masks they would carve the hull of the others),
    and their own deficits not counted within 3 pixels (of a 256² view) of them."""
    fg = targets.masks > 0.5
    flagged = torch.zeros_like(fg) if trust is None or not p.consistency else trust <= 0  # only consistency gives 0
    near = max(1, round(3 * targets.resolution / REFERENCE_RESOLUTION))
    return register_silhouettes(
        (fg ^ flagged).to(targets.masks.dtype),
        renderer.mvp,
        renderer.pixel_size,
        (~dilate(flagged, near)).to(targets.masks.dtype),
        max_px=p.register_max_px,
        seed=p.seed,
    )


@torch.no_grad()
def despeckled(targets: RefineTargets, max_deg: float) -> tuple[RefineTargets, list[float]]:
    """``targets`` with their isolated wrong normals filled in (``despeckle_deg``, refine/robust.py
    ``speckles``), and per view the share of its foreground that was."""
    flagged = speckles(targets.normals, targets.masks, max_deg)
    fg = (targets.masks > 0.5).flatten(1).sum(1).clamp_min(1)
    share = (flagged.flatten(1).sum(1) / fg).tolist()
    return RefineTargets(fill_speckles(targets.normals, targets.masks, flagged), targets.masks), [
        round(x, 4) for x in share
    ]


def refine_mesh(
    verts,
    faces,
    targets: RefineTargets,
    rig: CameraRig,
    params: RefineParams | None = None,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
    snapshot: SnapshotCallback | None = None,
    device: str | torch.device | None = None,
    region=None,
) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """Refine the coarse mesh (normalised frame) toward ``targets`` seen by ``rig``.

    The input is first made manifold (:func:`~meshrefine_core.remesh.repair.make_manifold`;
    what it changed is the first log row). Returns (vertices (V, 3) float32, faces (F, 3)
    int64, log rows; the last row also counts the self-intersections smoothed away at the end,
    :func:`~meshrefine_core.remesh.repair.untangle`). Deterministic for
    ``params.seed`` on a given device. ``cancel`` is checked before every step
    (:class:`~meshrefine_core.job.errors.Cancelled` propagates). The inputs are not modified.

    ``region`` (V,) weights in [0, 1] refines only part of the mesh (refine/region.py): the
    vertices of weight 0 keep their positions exactly and the faces between them their topology,
    the others' steps fade in over ``params.region_falloff`` from the border, and the loss counts
    only the pixels where the region is visible. Without it, nothing of this runs.
    """
    p = params or RefineParams()
    dev = torch.device(device) if device is not None else targets.normals.device
    v0, f0 = _as_tensors(verts, faces, "cpu")
    if region is None:
        vm, fm, repair = make_manifold(v0.numpy(), f0.numpy())  # decimators leave folds and bowties
    else:
        w_in = check_region(region, len(v0))
        vm, fm, repair, source = make_manifold(v0.numpy(), f0.numpy(), return_source=True)
        w0 = w_in[torch.as_tensor(source, dtype=torch.int64)]
    if len(fm) == 0:
        raise InputError(
            "the coarse mesh has no usable faces (all degenerate or duplicated)",
            "check the mesh in your modelling tool",
        )
    v0 = torch.as_tensor(vm, dtype=torch.float32, device=dev)
    f0 = torch.as_tensor(fm, dtype=torch.int64, device=dev)
    targets = targets.to(dev)
    speckle_share = None
    if p.despeckle_deg > 0:
        targets, speckle_share = despeckled(targets, p.despeckle_deg)
    gen = torch.Generator().manual_seed(int(p.seed))
    renderer = ViewRenderer(rig, dev)
    full_res = int(p.resolution or targets.resolution)
    res_at = _schedule(p, full_res)
    images: dict[int, torch.Tensor] = {}
    view_w = torch.tensor(p.view_weights, dtype=torch.float32, device=dev)
    band = DistanceBand(v0.cpu().numpy(), f0.cpu().numpy(), p.max_offset, seed=p.seed) if p.max_offset > 0 else None
    targets, trust, trust_log = static_weights(p, targets, renderer, v0, f0)  # trust (6, H, W) or None
    weights = trust  # times the IRLS weights once they exist
    weighted: dict[int, tuple] = {}  # per resolution: (6, R, R) weights, the weighted targets
    irls_from = int(math.ceil(p.irls_start * p.iters))

    lo, hi = p.optimizer.edge_len_lims

    def floor_for(res: int) -> float:
        return max(lo, min(hi, p.min_edge_px * rig.ortho_scale / res))

    opt = MeshOptimizer(
        v0,
        f0,
        replace(p.optimizer, edge_len_lims=(floor_for(res_at(0)), hi), max_vertices=max(4, p.max_faces // 2)),
        attributes=None if region is None else w0.to(dev)[:, None],
    )
    topo = renderer.topology(opt.faces, opt.vertices.shape[0], opt.topology)
    scale, region_bg, inside = None, {}, None  # the region's step scales, filled-in backgrounds, (V,) bool
    if region is not None:
        if not bool((w0 > 0).any()):
            raise InputError(
                "the region lost every vertex when the mesh was made manifold", "mark faces that have area"
            )
        fixed = (w0 <= 0).numpy()
        border = BorderDistance(border_points(vm, fm, fixed))
        kept = torch.as_tensor(fixed_edge_lengths(vm, fm, fixed, (lo, hi)), dtype=opt.ref_len.dtype, device=dev)
        opt.ref_len = torch.where(torch.as_tensor(fixed, device=dev), kept, opt.ref_len)

        def rescale() -> None:
            nonlocal scale, inside
            w = opt.attributes[:, 0]
            inside = w > 0
            scale = step_scale(w, border(opt.vertices.detach()), p.region_falloff)

        def background(r: int) -> torch.Tensor:  # (6, r, r): the coarse region, filled into the background
            if r not in region_bg:
                with torch.no_grad():
                    renderer.render(v0, f0, r, attribute=(w0.to(dev) > 0).float())
                region_bg.clear()
                region_bg[r] = fill_background(renderer.last_attribute, renderer.last_covered)
            return region_bg[r]

        rescale()
    log: list[dict] = []
    if repair.changed:
        log.append({"step": 0, "repair": asdict(repair)})
    record: dict = {"consistency": trust_log} if trust_log else {}  # goes into the last log row
    if speckle_share is not None:
        record["speckles"] = speckle_share
    switch = next((i for i in range(1, p.iters) if res_at(i) != res_at(0)), 0)

    def aligned(tg: RefineTargets, step: int) -> RefineTargets:
        """``tg`` with each view's normals rotated onto the current mesh's render (``align_normals``)."""
        with torch.no_grad():
            now = renderer.render(opt.vertices, opt.faces, full_res, None, topo, face_weight=p.face_normal_weight)
            img = tg.image(full_res)
            rot = normal_rotations(now, img if weights is None else img * resample(weights, full_res)[..., None])
        record.setdefault("normal_rotation_deg", []).append([round(x, 3) for x in rotation_degrees(rot)])
        return RefineTargets(torch.einsum("vij,vhwj->vhwi", rot, tg.normals), tg.masks)

    # not with a region: its targets outside it are the coarse mesh's own renders, already registered
    reg_steps = set() if region is not None else {int(round(f * p.iters)) for f in p.register_at} - {0}
    base, base_trust, theta, irls_w = targets, trust, None, None

    def registered(fit: bool = True) -> tuple[RefineTargets, torch.Tensor | None]:
        """The start targets and their trust moved onto the current mesh's render (``register_at``),
        at the targets' own resolution; the maps start from the last registration's (``fit`` False:
        moved by the last maps, ``theta``, as they are)."""
        nonlocal theta
        r = base.resolution
        img = base.image()
        if fit:
            with torch.no_grad():
                now = renderer.render(opt.vertices, opt.faces, r, None, topo, face_weight=p.face_normal_weight)
            theta = register_views(
                now,
                img,
                base_trust,
                max_px=p.register_max_px * r / REFERENCE_RESOLUTION,
                init=theta,
                channels=(0, 1, 2, 3) if p.register_normals else (3,),
            )
        e = affine_field(theta, r, r)
        moved = warp_images(img, e, "zeros")
        m = moved[..., 3].clamp(0.0, 1.0)
        n = torch.nn.functional.normalize(moved[..., :3], dim=-1, eps=1e-12)
        tr = None if base_trust is None else warp_weights(base_trust, e)
        fg = base.masks > 0.5
        record.setdefault("registration_px" if fit else "silhouette_registration_px", []).append(
            [round(float(e[i][fg[i]].norm(dim=-1).mean()) if fg[i].any() else 0.0, 3) for i in range(len(e))]
        )
        return RefineTargets(n, m), tr

    t0 = time.perf_counter()
    clamped = 0
    res = res_at(0)

    def emit(step: int, terms: dict, preview: Optional[str] = None) -> None:
        row = {
            "step": step,
            **{k: round(float(x), 6) for k, x in terms.items()},
            "resolution": res,
            "vertices": int(opt.vertices.shape[0]),
            "faces": int(opt.faces.shape[0]),
            "seconds": round(time.perf_counter() - t0, 3),
            "clamped": clamped,
        }
        if preview:
            row["preview"] = preview
        log.append(row)
        if progress is not None:
            msg = f"loss {row.get('loss', 0.0):.4f}, {row['faces']} faces"
            progress(ProgressEvent("refine", step, p.iters, msg, preview, dict(row)))

    terms: dict = {}
    for it in range(p.iters):
        if cancel is not None:
            cancel.check()
        new_res = res_at(it)
        if new_res != res or it == 0:
            res = new_res
            opt.params = replace(opt.params, edge_len_lims=(floor_for(res), hi))
        if it in reg_steps:
            targets, trust = registered()
            weights = _product(trust, irls_w)
            images, weighted = {}, {}
        if p.align_normals and (it == 0 or it == switch or it in reg_steps):
            targets, images, weighted = aligned(targets, it), {}, {}
            if it == 0:
                base = targets
        if it == 0 and p.register_silhouettes and region is None:
            theta = silhouette_maps(p, base, base_trust, renderer)
            targets, trust = registered(fit=False)
            weights, images, weighted = _product(trust, irls_w), {}, {}
        if p.irls_every > 0 and it >= irls_from and (it - irls_from) % p.irls_every == 0:
            with torch.no_grad():  # the current residual, all six views at full resolution
                now = renderer.render(opt.vertices, opt.faces, full_res, None, topo, face_weight=p.face_normal_weight)
                irls_w = residual_weights(now, targets.image(full_res), p.irls_scale)
            weights, weighted = _product(trust, irls_w), {}
        if res not in images:
            images = {res: targets.image(res)}  # keep only the current resolution's targets
            target_box = {res: foreground_box(images[res].abs().sum(-1))}
        if weights is not None and res not in weighted:
            w_res = resample(weights, res)
            weighted = {res: (w_res, images[res] * w_res[..., None])}
        tgt = images[res] if weights is None else weighted[res][1]
        if p.views_per_step < 6:
            views = torch.randperm(6, generator=gen)[: p.views_per_step].sort().values.to(dev)
            tgt_v, w_v = tgt.index_select(0, views), view_w.index_select(0, views)
        else:
            views, tgt_v, w_v = None, tgt, view_w

        opt.zero_grad()
        bg = None if region is None else background(res)  # before the render: it renders too
        pred = renderer.render(
            opt.vertices,
            opt.faces,
            res,
            views,
            topo,
            face_weight=p.face_normal_weight,
            crop_to=target_box[res],
            attribute=None if inside is None else inside.to(opt.vertices.dtype),
        )
        r0, r1, c0, c1 = renderer.last_box  # the window rendered: it holds the mesh and the targets' foreground
        tgt_v = tgt_v[:, r0:r1, c0:c1]
        w_pix = None  # a weighted L1, w·|p − t| = |w·p − w·t|: the loss's kernel multiplies pred by w
        if weights is not None:
            w_pix = (weighted[res][0] if views is None else weighted[res][0].index_select(0, views))[:, r0:r1, c0:c1]
        if region is not None:  # only where the region is visible (or its silhouette may grow to)
            bg = bg if views is None else bg.index_select(0, views)
            w_reg = pixel_weights(renderer.last_attribute, renderer.last_covered, bg[:, r0:r1, c0:c1])
            w_pix = _product(w_pix, w_reg)
        if p.warp_blur_px > 0 and res == full_res:
            sigma = p.warp_blur_px * res / REFERENCE_RESOLUTION
            if w_pix is not None:  # weigh before the blur
                pred, w_pix = pred * w_pix[..., None], None
            pred, tgt_v = blur(pred, sigma), blur(tgt_v, sigma)
        total, parts = refine_losses(
            pred,
            tgt_v,
            w_v,
            p.w_normal,
            p.w_grad,
            p.w_sil,
            box=(0, r1 - r0, 0, c1 - c0),
            full_size=(res, res),
            pixel_weights=w_pix,
        )
        (total * p.loss_scale).backward()
        if opt.vertices.grad is not None:  # one bad pixel must not poison the optimizer state
            torch.nan_to_num_(opt.vertices.grad, nan=0.0, posinf=0.0, neginf=0.0)
        lap = (
            visibility_scale(renderer.last_vertex_normals, renderer.view_dirs, p.unseen_smoothing)
            if p.unseen_smoothing > 0
            else None
        )
        opt.step(lap, lr_scale_at(p, it), step_scale=scale)
        terms = {"loss": total.detach(), **{k: x.detach() for k, x in parts.items()}}

        last = it == p.iters - 1
        # While the learning rate decays the mesh should settle: remesh less (each collapse and
        # split perturbs the surface the optimizer then has to re-fit).
        interval = p.remesh_interval * (p.settle_remesh_factor if it >= p.decay_start * p.iters else 1)
        if (it + 1) % interval == 0 or last:
            if band is not None and ((it + 1) % (5 * p.remesh_interval) == 0 or last):
                clamped = band.project_(opt.vertices.data)
            opt.remesh(movable=inside)
            topo = renderer.topology(opt.faces, opt.vertices.shape[0], opt.topology)
            if region is not None:
                rescale()
        step = it + 1
        preview = None
        if snapshot is not None and p.snapshot_every > 0 and (step % p.snapshot_every == 0 or last):
            preview = snapshot(step, opt.vertices.detach().cpu().numpy(), opt.faces.cpu().numpy())
        if step % max(1, p.log_every) == 0 or last or preview:
            emit(step, terms, preview)

    if p.iters == 0:
        emit(0, {})
    if region is not None:
        record["region"] = {"inside": int(inside.sum()), "fixed": int((~inside).sum())}
    log[-1].update(record)
    v_out = opt.vertices.detach().cpu().numpy().astype(np.float64)
    f_out = opt.faces.cpu().numpy().astype(np.int64)
    if p.untangle_rounds > 0 and p.iters > 0:
        movable = None if inside is None else inside.cpu().numpy()
        v_out, crossed, left = untangle(v_out, f_out, rounds=p.untangle_rounds, movable=movable)
        log[-1].update(self_intersections=crossed, after_untangle=left)
    return v_out.astype(np.float32), f_out, log
