"""The ``single`` stage: ``render/depth_start.png`` + the prompt → ``single/image.png``, ``single/mask.png``.

The image comes from pipelines/single_view.py (SD 1.5 + depth ControlNet). ``single/image.png``
is RGB, ``resolution``² (default 512), made with the ``preset``'s settings (``standard``, or ``fast``:
the LCM-LoRA in ``fast_steps`` steps, pipelines/single_view.py); ``single/mask.png`` is the object's mask in that image
(255 = object), made as follows (``mask`` parameter):

- ``silhouette``: the start view's coarse silhouette (depth > 0) dilated by ``mask_dilate_px``; the
  depth ControlNet keeps the generated object on that silhouette, but not to the pixel.
- ``sam``: Segment Anything prompted with the silhouette's box (grown by 5%), kept within the
  silhouette dilated by 4% of the frame and cleaned; if SAM's mask overlaps the silhouette with
  IoU < ``min_sam_iou`` (SAM took a part, or the background) the silhouette mask is used and that is reported.
- ``auto`` (default): ``sam`` when SAM's weights are found, else ``silhouette``, reported in the log
  and in job.json (``stages.single.info.mask_method``).

With ``image`` (``meshrefine run --image PICTURE``) the user's picture replaces the generation: cut
out, fitted onto the start view's silhouette and written to the same two files (stages/guide_image.py).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
from scipy import ndimage

from ..job.errors import InputError, ModelError
from ..job.images import read_depth_png, write_mask_png, write_rgb_png
from ..job.params import Params, bounded, choice
from ..pipelines import masks as seg
from ..pipelines.control import control_steps
from ..pipelines.image_fit import FIT_METHODS
from ..pipelines.single_view import PRESETS, SCHEDULERS, generate, load_single_view_pipeline, resize_plane
from .masks import MaskParams

MASK_METHODS = ("auto", "sam", "silhouette")
IMAGE_MASKS = ("auto", "alpha", "sam", "threshold")


@dataclass
class SingleViewParams(Params):
    """Parameters of stage 1 (job.params["single"]; prompt, negative_prompt and seed also from the top level)."""

    SECTION: ClassVar[str] = "single"
    GLOBALS: ClassVar[tuple[str, ...]] = ("prompt", "negative_prompt", "seed")

    prompt: str = ""
    negative_prompt: str = ""
    seed: int = bounded(0, 0, 2**63 - 1)
    steps: int = bounded(20, 1, 1000)
    guidance_scale: float = bounded(7.5, 0, 100)  # classifier-free guidance (CFG) scale
    control_scale: float = bounded(1.0, 0, 10)  # ControlNet conditioning scale
    #: share of the denoising steps that use the depth (diffusers' control_guidance_end)
    control_fraction: float = bounded(1.0, 0, 1)
    resolution: int = bounded(512, 64, 2048, help="a multiple of 64; 512 for SD 1.5")
    scheduler: str = choice("unipc", SCHEDULERS)
    #: standard: the fields above; fast: the LCM-LoRA preview (fast_steps, fast_guidance_scale, LCM scheduler)
    preset: str = choice("standard", PRESETS)
    fast_steps: int = bounded(4, 1, 50)  # the LCM-LoRA works in 2-8 steps
    fast_guidance_scale: float = bounded(1.0, 0, 100)  # 1 = no CFG (one UNet pass a step); its card: off or 1-2
    mask: str = choice("auto", MASK_METHODS)
    mask_dilate_px: int = bounded(2, 0, 64)
    min_sam_iou: float = bounded(0.5, 0, 1)
    #: the user's picture instead of the generation (a path, relative to the job folder or absolute;
    #: its bytes are part of the stage's hash); "" generates (stages/guide_image.py)
    image: str = ""
    image_mask: str = choice("auto", IMAGE_MASKS)  # how the picture's object is cut out
    image_fit: str = choice("search", FIT_METHODS)  # the fit's refinement (pipelines/image_fit.py)
    image_max_rotation_deg: float = bounded(10.0, 0, 45)  # 0: scale and translation only
    #: a fitted IoU with the start-view silhouette below this is a warning (log and job.json)
    image_min_iou: float = bounded(0.7, 0, 1)

    def validate(self) -> None:
        if self.image:
            if Path(self.image).is_absolute() and not Path(self.image).is_file():
                raise InputError(f"the picture {self.image} does not exist", "check the path given to --image")
        elif not self.prompt.strip():
            raise InputError(
                "no prompt for the single view", "give one, e.g. --prompt 'a cute mouse', or a picture: --image FILE"
            )
        if self.resolution % 64:
            raise InputError(
                f"single.resolution = {self.resolution} is not a multiple of 64",
                "use a multiple of 64 in [64, 2048] (512 for SD 1.5)",
            )


def silhouette_mask(depth: np.ndarray, resolution: int, dilate_px: int = 0) -> np.ndarray:
    """Boolean R×R mask of the depth's foreground (depth > 0), dilated by ``dilate_px``."""
    m = resize_plane((np.asarray(depth) > 0).astype(np.float32), resolution, "area") > 0.5
    if dilate_px > 0:
        m = ndimage.binary_dilation(m, structure=ndimage.generate_binary_structure(2, 1), iterations=int(dilate_px))
    return m


def object_mask(
    image: np.ndarray,
    depth: np.ndarray,
    p: SingleViewParams,
    models_params: dict | None,
    device: str,
    log=lambda m: None,
) -> tuple[np.ndarray, dict]:
    """The object's mask in the generated ``image`` (see the module docstring); returns (mask, info)."""
    res = image.shape[0]
    sil = silhouette_mask(depth, res)
    fallback = silhouette_mask(depth, res, p.mask_dilate_px)
    info: dict = {"mask_method": "silhouette"}
    if p.mask == "silhouette":
        return fallback, info
    box = MaskParams()  # the masks stage's SAM model and box settings
    try:
        sam = seg.load_sam(box.sam_model, models_params, device, log=log)
    except ModelError as e:
        if p.mask == "sam":
            raise
        log(f"single: mask from the dilated silhouette (FALLBACK): SAM is not available: {e.message}")
        return fallback, {**info, "mask_fallback": True, "mask_fallback_reason": e.message}
    mask, score = seg.sam_object_mask(sam, image, sil, box.box_margin, box.min_area)
    near = silhouette_mask(depth, res, max(1, round(0.04 * res)))
    mask &= near
    overlap = seg.iou(mask, sil)
    if overlap < p.min_sam_iou:
        log(
            f"single: SAM's mask overlaps the silhouette with IoU {overlap:.2f} < {p.min_sam_iou}: "
            "using the dilated silhouette (FALLBACK)"
        )
        return fallback, {
            **info,
            "mask_fallback": True,
            "sam_iou": overlap,
            "mask_fallback_reason": f"SAM mask IoU {overlap:.2f} with the silhouette",
        }
    return mask, {"mask_method": "sam", "sam_iou": round(overlap, 4), "sam_score": round(score, 4)}


def run(ctx) -> dict:
    """``single`` stage: render/depth_start.png + prompt → single/image.png, single/mask.png."""
    p = SingleViewParams.from_params(ctx.params, ctx.globals)
    depth = read_depth_png(ctx.path("render/depth_start.png"))
    if not (depth > 0).any():
        raise InputError(
            "render/depth_start.png is empty (no foreground)",
            "rerun the render stage; check that the coarse mesh is in front of the start camera",
        )
    if p.image:
        from .guide_image import run_image

        return {"params": asdict(p), "device": ctx.device, **run_image(ctx, p)}
    models = ctx.globals.get("models") or {}
    ctx.check_cancel()
    steps = p.fast_steps if p.preset == "fast" else p.steps
    what = " + LCM-LoRA" if p.preset == "fast" else ""
    ctx.report(0, int(steps), f"loading SD 1.5 + depth ControlNet{what}")
    pipe = load_single_view_pipeline(models, ctx.device, log=ctx.log, preset=p.preset)
    ctx.check_cancel()

    def on_step(i: int, n: int) -> None:
        ctx.check_cancel()  # raises Cancelled inside the denoising loop
        ctx.report(i, n, "denoising")

    t0 = time.perf_counter()
    image = generate(pipe, depth, p, on_step)
    seconds = time.perf_counter() - t0
    write_rgb_png(ctx.path("single/image.png"), image)
    ctx.check_cancel()
    mask, mask_info = object_mask(image, depth, p, models, ctx.device, log=ctx.log)
    write_mask_png(ctx.path("single/mask.png"), mask.astype(np.float32))
    n = len(pipe.scheduler.timesteps)
    ctx.report(n, n, "done", preview=str(ctx.path("single/image.png")))
    return {
        "params": asdict(p),
        "denoise_seconds": round(seconds, 3),
        "control_steps": sum(control_steps(n, p.control_fraction)),
        "timesteps": n,
        "preset": p.preset,
        "device": ctx.device,
        **mask_info,
    }
