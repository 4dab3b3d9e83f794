"""The ``masks`` stage: foreground masks of the six generated views (Segment Anything, box prompts).

For each of the six generated RGB views, the box around the coarse mesh's silhouette in that view
(``render/mask_XX.png``), enlarged by ``box_margin``, prompts SAM; the mask is cleaned (small
specks dropped, holes filled) and written to ``multiview/mask_XX.png`` (the segmentation itself
is pipelines/masks.py).

Without SAM weights the stage falls back to a white-background threshold (Wonder3D paints its
views on white) with morphological clean-up (scipy.ndimage), keeping only components that meet
the enlarged coarse box. The fallback is always reported: in the log, in a progress message and in
``job.json`` (``stages.masks.info.method = "threshold"``, ``fallback = true``, ``fallback_reason``).

Then the six masks are checked against each other and the coarse silhouettes (refine/robust.py
``mask_consistency``, docs/refine.md "Robustness to faulty views"): per view, ``iou_with_coarse``,
``unexplained`` (the share of its mask area outside the visual hull of the other five masks) and
``missing`` (the share, of its mask area, of background where the other views' hull and the coarse
silhouette both show the object). A view over ``distrust_share`` in either, or under
``distrust_iou``, is listed in ``info.distrusted`` (view names) and marked ``distrusted`` in
``info.views``; ``multiview/consistency_XX.png`` shows each view's mask (grey), its unexplained
pixels (red) and its missing ones (blue), framed in red when distrusted. Without ``cameras.json``
(a job made outside the pipeline) the check is skipped and ``info.consistency`` says so.

With a region (``region.npy``, mesh/region.py) the stage also writes stage 3's targets,
``multiview/target_normal_XX.png`` + ``target_mask_XX.png``: the generated normals and masks where
the region is seen, the coarse mesh's own renders (``render/normal_XX.png``) elsewhere, blended over
the band of ``region_falloff`` just inside the region's border (refine/region.py ``composite``);
without one it removes them. The refine stage reads them whenever the job has a region.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import ClassVar

import numpy as np

from ..job.cameras import N_VIEWS, VIEW_NAMES, CameraRig
from ..job.errors import InputError, ModelError
from ..job.folder import view_file
from ..job.images import (
    read_mask_png,
    read_normal_png,
    read_rgb_png,
    write_mask_png,
    write_normal_png,
    write_rgb_png,
)
from ..job.params import Params, bounded, choice
from ..pipelines.masks import box_mask, iou, load_sam, mask_box, sam_object_mask, threshold_mask

METHODS = ("auto", "sam", "threshold")


@dataclass
class MaskParams(Params):
    """Parameters of the masks stage (``job.params["masks"]``)."""

    SECTION: ClassVar[str] = "masks"

    #: auto: SAM if its weights are found, else the reported threshold fallback
    method: str = choice("auto", METHODS)
    sam_model: str = "sam"  # registry name: sam (ViT-B), sam-large, sam-huge
    box_margin: float = bounded(0.05, 0, 0.5)  # the coarse box grows by this share of the image side on each side
    #: fallback: a pixel is foreground when some channel is this far below white
    white_threshold: float = bounded(0.06, 0, 1)
    min_area: float = bounded(0.002, 0, 1)  # components smaller than this share of the image are dropped
    #: a view whose unexplained or missing share of its mask area is above this is distrusted
    distrust_share: float = bounded(0.02, 0, 1)
    #: ... and one whose mask's IoU with the coarse silhouette is below this
    distrust_iou: float = bounded(0.5, 0, 1)
    #: the consistency check's lengths in pixels of a 256² view (refine/robust.py mask_consistency)
    consistency_tolerance_px: int = bounded(1, 0, 64)
    consistency_inset_px: int = bounded(3, 0, 64)
    consistency_grow_px: int = bounded(6, 0, 64)
    #: ... missing parts inside the coarse silhouette are first looked for in the hull of all but this many
    #: of the other views, so that two views that drop the same part do not hide it from each other (0: off)
    consistency_spare_views: int = bounded(1, 0, 2)
    #: with a region: the band (units of the bbox diagonal) over which the composited targets blend
    #: from the generated views to the coarse renders (as refine.region_falloff blends the steps)
    region_falloff: float = bounded(0.05, 0, 1)


#: preview colours (RGB): the mask, its pixels the other views cannot explain, the missing ones, the frame
CONSISTENCY_COLOURS = {"mask": (0.6, 0.6, 0.6), "unexplained": (1.0, 0.15, 0.1), "missing": (0.1, 0.4, 1.0)}


def run(ctx) -> dict:
    """``masks`` stage: multiview/rgb_XX.png + render/mask_XX.png → multiview/mask_XX.png."""
    p = MaskParams.from_params(ctx.params)
    models = ctx.globals.get("models") or {}
    seg, reason = None, ""
    if p.method in ("auto", "sam"):
        try:
            seg = load_sam(p.sam_model, models, ctx.device, log=ctx.log)
        except ModelError as e:
            if p.method == "sam":
                raise
            reason = f"{e.message}"
            ctx.log(f"masks: FALLBACK to the white-background threshold, SAM is not available: {e.message}")
            ctx.report(0, N_VIEWS, "fallback: white-background threshold (no SAM weights)", fallback=True)
    method = "sam" if seg is not None else "threshold"
    per_view = []
    for i in range(N_VIEWS):
        ctx.check_cancel()
        rgb, alpha = read_rgb_png(ctx.path(f"multiview/{view_file('rgb', i)}"))
        rgb = rgb * alpha[..., None] + (1.0 - alpha[..., None])  # composite on white if the view has alpha
        sil = read_mask_png(ctx.path(f"render/{view_file('mask', i)}"))
        if sil.shape != rgb.shape[:2]:
            raise InputError(
                f"render/{view_file('mask', i)} is {sil.shape[1]}×{sil.shape[0]} but "
                f"multiview/{view_file('rgb', i)} is {rgb.shape[1]}×{rgb.shape[0]}",
                "rerun the render and multiview stages so the views share one resolution",
            )
        if seg is not None:
            mask, score = sam_object_mask(seg, rgb, sil, p.box_margin, p.min_area)
        else:
            region = box_mask(mask_box(sil, p.box_margin), sil.shape)
            mask, score = threshold_mask(rgb, region, p.white_threshold, p.min_area), None
        write_mask_png(ctx.path(f"multiview/{view_file('mask', i)}"), mask.astype(np.float32))
        per_view.append(
            {
                "coverage": round(float(mask.mean()), 5),
                "iou_with_coarse": round(iou(mask, sil > 0.5), 4),
                **({"sam_score": round(score, 4)} if score is not None else {}),
            }
        )
        ctx.report(
            i + 1,
            N_VIEWS,
            f"mask {i + 1}/{N_VIEWS} ({method})",
            preview=str(ctx.path(f"multiview/{view_file('mask', i)}")),
        )
    info = {"method": method, "fallback": seg is None, "params": asdict(p), "views": per_view}
    info.update(check_consistency(ctx, p, per_view))
    info.update(composite_region(ctx, p))
    if seg is None:
        info["fallback_reason"] = reason or "method = threshold was requested"
        info["fallback"] = p.method == "auto"
    else:
        info["sam_model"] = seg.name
    return info


def consistency_preview(mask: np.ndarray, extra: np.ndarray, missing: np.ndarray, distrusted: bool) -> np.ndarray:
    """(H, W, 3) RGB preview of one view's check (colours :data:`CONSISTENCY_COLOURS`; a red frame when distrusted)."""
    rgb = np.zeros((*mask.shape, 3), np.float32)
    rgb[mask > 0.5] = CONSISTENCY_COLOURS["mask"]
    rgb[extra] = CONSISTENCY_COLOURS["unexplained"]
    rgb[missing] = CONSISTENCY_COLOURS["missing"]
    if distrusted:
        b = max(2, mask.shape[0] // 64)
        for edge in (np.s_[:b], np.s_[-b:]):
            rgb[edge, :] = CONSISTENCY_COLOURS["unexplained"]
            rgb[:, edge] = CONSISTENCY_COLOURS["unexplained"]
    return rgb


def check_consistency(ctx, p: MaskParams, per_view: list[dict]) -> dict:
    """The cross-view check of the written masks (module docstring): fills ``per_view`` in place,
    writes ``multiview/consistency_XX.png``; returns the info keys ``distrusted`` and ``consistency``."""
    import torch

    from ..refine.robust import consistency_lengths, mask_consistency

    cams = ctx.path("cameras.json")
    if not cams.exists():
        ctx.log("masks: no cameras.json, the cross-view consistency check is skipped")
        return {"distrusted": [], "consistency": "skipped: no cameras.json"}
    rig = CameraRig.load(cams)
    masks = np.stack([read_mask_png(ctx.path(f"multiview/{view_file('mask', i)}")) for i in range(N_VIEWS)])
    coarse = np.stack([read_mask_png(ctx.path(f"render/{view_file('mask', i)}")) for i in range(N_VIEWS)])
    c = mask_consistency(
        torch.as_tensor(masks, dtype=torch.float32),
        torch.as_tensor(rig.mvp(), dtype=torch.float32),
        rig.ortho_scale,
        torch.as_tensor(coarse, dtype=torch.float32),
        **consistency_lengths(p, masks.shape[-1]),
    )
    extra, missing = c.shares(torch.as_tensor(masks))
    distrusted = []
    for i, view in enumerate(per_view):
        bad = extra[i] > p.distrust_share or missing[i] > p.distrust_share or view["iou_with_coarse"] < p.distrust_iou
        view.update(unexplained=round(extra[i], 4), missing=round(missing[i], 4), distrusted=bool(bad))
        if bad:
            distrusted.append(VIEW_NAMES[i])
        preview = consistency_preview(masks[i], c.extra[i].numpy(), c.missing[i].numpy(), bad)
        write_rgb_png(ctx.path(f"multiview/{view_file('consistency', i)}"), preview)
    if distrusted:
        ctx.log(f"masks: distrusted views (inconsistent with the others or the coarse mesh): {', '.join(distrusted)}")
    return {"distrusted": distrusted, "consistency": "checked"}


def composite_region(ctx, p: MaskParams) -> dict:
    """With a region, write stage 3's composited targets (module docstring); without one, remove
    stale ones. Returns the info key ``region``."""
    import torch

    from ..mesh.region import REGION_FILE, read_job_region
    from ..refine.region import composite, region_images
    from .prepare import load_coarse

    files = [ctx.path(f"multiview/target_{kind}") for kind in ("normal", "mask")]
    if not ctx.path(REGION_FILE).exists():
        for i in range(N_VIEWS):
            for f in files:
                f.with_name(view_file(f.name, i)).unlink(missing_ok=True)
        return {"region": None}
    verts, faces = load_coarse(ctx.job)
    weights = read_job_region(ctx.path(REGION_FILE), len(verts))
    rig = CameraRig.load(ctx.path("cameras.json"))
    gen_n, gen_m, coarse_n, coarse_m = [], [], [], []
    for i in range(N_VIEWS):
        n, _ = read_normal_png(ctx.path(f"multiview/{view_file('normal', i)}"))
        cn, ca = read_normal_png(ctx.path(f"render/{view_file('normal', i)}"))
        gen_n.append(n)
        gen_m.append(read_mask_png(ctx.path(f"multiview/{view_file('mask', i)}")))
        coarse_n.append(cn)
        coarse_m.append(read_mask_png(ctx.path(f"render/{view_file('mask', i)}")))
    t = lambda xs: torch.as_tensor(np.stack(xs), dtype=torch.float32)  # noqa: E731
    blend = region_images(verts, faces, weights, rig, gen_m[0].shape[0], p.region_falloff)
    normals, masks = composite(t(gen_n), t(gen_m), t(coarse_n), t(coarse_m), blend)
    for i in range(N_VIEWS):
        write_normal_png(ctx.path(f"multiview/{view_file('target_normal', i)}"), normals[i].numpy(), masks[i].numpy())
        write_mask_png(ctx.path(f"multiview/{view_file('target_mask', i)}"), masks[i].numpy())
    share = [round(float(b[m > 0.5].mean()) if (m > 0.5).any() else 0.0, 4) for b, m in zip(blend, masks)]
    ctx.log(f"masks: region targets composited (region share of each view's mask: {share})")
    return {"region": {"vertices": int((weights > 0).sum()), "view_share": share}}
