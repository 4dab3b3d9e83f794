"""The single stage with the user's picture (``single.image``) instead of generation.

The picture (any format Pillow reads; EXIF orientation applied) is cut out (``image_mask``):
``alpha`` takes an RGBA picture's alpha; ``sam`` and ``threshold`` are the masks stage's segmentation
(pipelines/masks.py: Segment Anything prompted with the box of the white-background threshold's
mask, or the whole picture; the threshold alone offline); ``auto`` (default) is ``alpha`` when the
picture has transparent pixels, else ``sam`` when its weights are found, else ``threshold``
(reported as a fallback). The object is fitted onto the start view's coarse silhouette
(``render/depth_start.png`` > 0) by the similarity of pipelines/image_fit.py, and the picture warped
with it is written as stage 1 writes its image: ``single/image.png`` (RGB, ``resolution``², an RGBA
picture composited on white, white outside the picture) and ``single/mask.png``. The fit and its
IoU go to ``job.json`` (``stages.single.info.fit``); an IoU under ``image_min_iou`` is a warning
(log and ``info.warnings``): the picture does not show this shape from the start view.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..job.errors import InputError, ModelError
from ..job.images import read_depth_png, write_mask_png, write_rgb_png
from ..pipelines import masks as seg
from ..pipelines.image_fit import FitOptions, Similarity, fit_similarity, warp_plane
from .masks import MaskParams
from .single import silhouette_mask

#: the picture's longer side is box-reduced below this many times the stage's resolution first
MAX_PICTURE_FACTOR = 4
#: a cut-out covering less than this share of the picture, or more than 1 − it, found no object
MIN_OBJECT_SHARE = 0.001


def read_picture(path: str | Path, max_side: int) -> tuple[np.ndarray, np.ndarray | None, int]:
    """(H, W, 3) RGB in [0, 1], (H, W) alpha or None (no alpha channel), and the integer factor the
    picture was reduced by so that its longer side is at most ``max_side`` (1: as it is)."""
    from PIL import Image, ImageOps

    p = Path(path)
    if not p.is_file():
        raise InputError(f"the picture {p} does not exist", "check the path given to --image (single.image)")
    try:
        img = Image.open(p)
        img = ImageOps.exif_transpose(img)
        img.load()
    except Exception as e:  # Pillow raises many types
        raise InputError(
            f"cannot read the picture {p}: {e}", "give a PNG, JPEG, WebP or another image file Pillow reads"
        ) from e
    has_alpha = img.mode in ("RGBA", "LA", "PA") or "transparency" in img.info
    img = img.convert("RGBA" if has_alpha else "RGB")
    factor = max(1, -(-max(img.size) // max_side))
    if factor > 1:
        w, h = img.size
        img = img.crop((0, 0, w - w % factor, h - h % factor)).reduce(factor)
    a = np.asarray(img).astype(np.float32) / 255.0
    return a[..., :3], (a[..., 3] if has_alpha else None), factor


def cut_out(rgb: np.ndarray, alpha, method: str, models: dict, device: str, log=lambda m: None):
    """The picture's object mask (H, W) float and the info (``cutout``: alpha, sam or threshold; see the module docstring)."""
    transparent = alpha is not None and bool((alpha < 0.5).any())
    if method == "alpha" or (method == "auto" and transparent):
        if not transparent:
            raise InputError(
                "single.image_mask = alpha but the picture has no transparent pixels",
                "give a picture with a transparent background, or set single.image_mask to auto",
            )
        return np.asarray(alpha, np.float32), {"cutout": "alpha"}
    if alpha is not None:  # an opaque alpha says nothing: cut the colours out
        rgb = rgb * alpha[..., None] + (1.0 - alpha[..., None])
    box = MaskParams()  # the masks stage's SAM model, box margin and threshold
    rough = seg.threshold_mask(rgb, np.ones(rgb.shape[:2], bool), box.white_threshold, box.min_area)
    info: dict = {"cutout": "threshold"}
    if method in ("auto", "sam"):
        try:
            sam = seg.load_sam(box.sam_model, models, device, log=log)
        except ModelError as e:
            if method == "sam":
                raise
            log(
                f"single: picture cut out by the white-background threshold (FALLBACK): SAM is not available: {e.message}"
            )
            return rough.astype(np.float32), {**info, "cutout_fallback": True, "cutout_fallback_reason": e.message}
        h, w = rough.shape
        share = float(rough.mean())
        prompt = (
            rough
            if MIN_OBJECT_SHARE < share < 1 - MIN_OBJECT_SHARE
            else seg.box_mask((0.02 * w, 0.02 * h, 0.98 * w, 0.98 * h), (h, w))
        )
        mask, score = seg.sam_object_mask(sam, rgb, prompt, box.box_margin, box.min_area)
        return mask.astype(np.float32), {"cutout": "sam", "sam_score": round(score, 4)}
    return rough.astype(np.float32), info


def run_image(ctx, p) -> dict:
    """The single stage with ``p.image`` (see the module docstring); returns the stage's info."""
    depth = read_depth_png(ctx.path("render/depth_start.png"))
    target = silhouette_mask(depth, p.resolution).astype(np.float32)
    path = ctx.path(p.image)
    ctx.report(0, 3, "reading the picture")
    rgb, alpha, factor = read_picture(path, MAX_PICTURE_FACTOR * p.resolution)
    ctx.check_cancel()
    ctx.report(1, 3, "cutting the object out")
    mask, cut_info = cut_out(rgb, alpha, p.image_mask, ctx.globals.get("models") or {}, ctx.device, log=ctx.log)
    share = float((mask > 0.5).mean())
    if not MIN_OBJECT_SHARE < share < 1 - MIN_OBJECT_SHARE:
        raise InputError(
            f"no object found in the picture {path} (its cut-out, by {cut_info['cutout']}, covers "
            f"{100 * share:.2f}% of it)",
            "give the object on a transparent background (RGBA) or on plain white, or get SAM "
            "(meshrefine models download sam) to cut it out of other backgrounds",
        )
    ctx.check_cancel()
    ctx.report(2, 3, "fitting the picture to the start view's silhouette")
    fit = fit_similarity(mask, target, FitOptions(method=p.image_fit, max_rotation_deg=p.image_max_rotation_deg))
    shape = target.shape
    if cut_info["cutout"] == "alpha":
        rgb = rgb * alpha[..., None] + (1.0 - alpha[..., None])
    image = np.clip(warp_plane(rgb, fit.transform, shape, fill=1.0), 0, 1)
    warped = warp_plane(mask, fit.transform, shape) > 0.5
    write_rgb_png(ctx.path("single/image.png"), image)
    write_mask_png(ctx.path("single/mask.png"), warped.astype(np.float32))
    t = fit.transform
    in_picture = Similarity(t.scale / factor, t.rotation_deg, t.tx, t.ty)  # the picture's own pixels
    info = {
        "source": "image",
        "image": str(p.image),
        "picture_size": [int(rgb.shape[1] * factor), int(rgb.shape[0] * factor)],
        "picture_reduced_by": factor,
        **cut_info,
        "mask_method": "image",
        "fit": {
            **in_picture.as_dict(),
            "iou": round(fit.iou, 4),
            "iou_moments": round(fit.iou_moments, 4),
            "method": fit.method,
            "evaluations": fit.evaluations,
        },
        "warnings": [],
    }
    if fit.iou < p.image_min_iou:
        msg = (
            f"WARNING: the picture fits the coarse mesh's start-view silhouette with IoU {fit.iou:.2f} "
            f"< single.image_min_iou {p.image_min_iou}: it does not show this shape from the start view "
            "(another object, another view, or a bad cut-out; see single/mask.png)"
        )
        ctx.log(msg)
        info["warnings"].append(msg)
    ctx.report(3, 3, "done", preview=str(ctx.path("single/image.png")))
    return info
