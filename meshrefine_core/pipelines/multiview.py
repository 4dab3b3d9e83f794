"""Stage 2's pipeline: Wonder3D multi-view generation with structural control (docs/wonder3d_facts.md §3–8).

:class:`Wonder3DMVPipeline` turns the single-view image into six normal images (in the start-view
camera frame, as Wonder3D generates them) and six RGB images of the views front, front_right,
right, back, left, front_left. Control by the coarse mesh's normal renders comes from

- the paper's multi-view ControlNet (:class:`~meshrefine_core.models.mv_controlnet.MVControlNetModel`)
  when trained weights are configured, applied on the first ``control_fraction`` of the steps; or
- the training-free structural guidance (:mod:`.structural_guidance`) on the same steps otherwise.

Wonder3D's conventions kept exactly: the condition image composited on white at 256² (no
re-crop: the camera rig already frames the object at 192/256), one CLIP image token, the VAE
latent ``mode · scaling_factor`` concatenated to the noisy latent, the float16 camera/task table
with sin/cos, CFG with zero unconditional embeddings and latents in the batch order
[norm_uc, norm_c, rgb_uc, rgb_c], DDIM with eta 1. The stage around it (job files, parameters) is
stages/multiview.py.

What a call encodes before its first step depends on its inputs only, not on the seed or the
steps: the condition image's CLIP embedding and VAE latent, and the coarse renders' control images
and their VAE latents (the structural guidance's references). They are kept with the pipeline
(pipelines/memo.py), keyed by a digest of the image or the renders, so a retry skips them.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from diffusers import AutoencoderKL, DDIMScheduler, DiffusionPipeline
from diffusers.utils.torch_utils import randn_tensor
from PIL import Image

from ..job import images as img_io
from ..job.cameras import N_VIEWS
from ..job.errors import InputError, MeshRefineError, ModelError
from ..job.progress import CancelToken, ProgressCallback, ProgressEvent, no_progress
from ..models.loading import LoadOptions, cached, load_pretrained, place_pipeline, resolve_dtype
from ..models.mv_controlnet import MVControlNetModel, check_controlnet_fits, control_images_from_normals
from ..models.registry import ModelSettings, locate, resolve
from ..models.wonder3d_camera import camera_class_labels
from ..models.wonder3d_unet import UNetMV2DConditionModel
from .control import control_steps
from .memo import digest, memo_of, module_identity
from .structural_guidance import StructuralGuidance, StructuralGuidanceParams, encode_images, sdedit_start_index

__all__ = [
    "Wonder3DMVPipeline",
    "MultiViewOutput",
    "prepare_condition_image",
    "load_multiview_pipeline",
    "pil_clip_processor_class",
    "as_pil_clip_processor",
    "CONTROL_MODES",
    "STAGE",
    "PIPELINE_CLASS_NAMES",
]

STAGE = "multiview"
ControlMode = Literal["auto", "controlnet", "guidance", "none"]
CONTROL_MODES = ("auto", "controlnet", "guidance", "none")
#: ``_class_name`` values of a Wonder3D folder's model_index.json: the hub repo's (the reference's own
#: pipeline) and this class's. They are mapped to this class, never imported by name.
PIPELINE_CLASS_NAMES = ("MVDiffusionImagePipeline", "Wonder3DMVPipeline")
_LOAD_HINT = (
    "download the model (meshrefine models download wonder3d) or point --models-dir at a folder with "
    "unet/, vae/, image_encoder/, feature_extractor/, scheduler/"
)


def pil_clip_processor_class():
    """transformers' CLIP image processor on the PIL path, the one the reference ran (transformers 4.36).

    From transformers 5, ``CLIPImageProcessor`` is the torchvision backend whenever torchvision is
    installed (pixels up to 0.015 apart) and ``CLIPImageProcessorPil`` is the PIL one; before 5,
    ``CLIPImageProcessor`` is PIL.
    """
    import transformers

    return getattr(transformers, "CLIPImageProcessorPil", None) or transformers.CLIPImageProcessor


def as_pil_clip_processor(processor):
    """``processor`` if it is on the PIL path, else the PIL processor with the same settings."""
    cls = pil_clip_processor_class()
    if isinstance(processor, cls) or not hasattr(processor, "to_dict"):
        return processor
    return cls.from_dict(processor.to_dict())


def _check_model_index(root) -> None:
    """Refuse a local folder whose model_index.json names another pipeline (absent: nothing to check)."""
    index = Path(os.fspath(root)) / "model_index.json"
    if not index.is_file():
        return
    try:
        data = json.loads(index.read_text())
        name, unet = data.get("_class_name"), data.get("unet")
    except (ValueError, OSError, AttributeError) as e:
        raise ModelError(f"cannot read {index}: {e}", _LOAD_HINT) from e
    unet_class = unet[-1] if isinstance(unet, list) and unet else None
    if name not in PIPELINE_CLASS_NAMES or unet_class != UNetMV2DConditionModel.__name__:
        raise ModelError(
            f"{index} describes a {name} with a {unet_class} UNet, not Wonder3D "
            f"({' or '.join(PIPELINE_CLASS_NAMES)} with a {UNetMV2DConditionModel.__name__})",
            "point to a flamehaze1115/wonder3d-v1.0 folder; " + _LOAD_HINT,
        )


def prepare_condition_image(image: Any, mask: np.ndarray | None = None, size: int = 256) -> Image.Image:
    """The single-view image as Wonder3D's condition: RGB uint8 ``size``², composited on white.

    ``image``: PIL image, path, or (H, W, 3|4) array (uint8, or float in [0, 1]); an alpha channel
    or ``mask`` (H, W) in [0, 1] gives the foreground. The float composite rgb·α + (1 − α) is
    truncated to uint8 as the reference does. Square images are resized, never re-cropped:
    the camera rig already frames the object at 192/256, so the outputs stay aligned with the mesh.
    """
    if isinstance(image, (str, os.PathLike)):
        rgb, alpha = img_io.read_rgb_png(image)
        arr = np.concatenate([rgb, alpha[..., None]], axis=-1)
    elif isinstance(image, Image.Image):
        arr = np.asarray(image.convert("RGBA")).astype(np.float32) / 255.0
    else:
        a = np.asarray(image)
        if a.ndim != 3 or a.shape[-1] not in (3, 4):
            raise InputError(
                f"condition image must be (H, W, 3) or (H, W, 4), got {a.shape}",
                "pass the single-view image (single/image.png)",
            )
        arr = a.astype(np.float32) / 255.0 if a.dtype == np.uint8 else a.astype(np.float32)
    if arr.shape[0] != arr.shape[1]:
        raise InputError(
            f"condition image must be square (the rig's frame), got {arr.shape[1]}×{arr.shape[0]}",
            "use the single-view image rendered by the camera rig",
        )
    rgb = np.clip(arr[..., :3], 0.0, 1.0)
    alpha = np.clip(arr[..., 3], 0.0, 1.0) if arr.shape[-1] == 4 else np.ones(arr.shape[:2], np.float32)
    if mask is not None:
        m = np.asarray(mask, dtype=np.float32)
        if m.shape != arr.shape[:2]:
            raise InputError(f"mask shape {m.shape} differs from the image's {arr.shape[:2]}", "pass the image's mask")
        alpha = alpha * np.clip(m, 0.0, 1.0)
    composite = rgb * alpha[..., None] + (1.0 - alpha[..., None])
    # truncated, not rounded: Wonder3D converts its float composite with torchvision's to_pil_image,
    # i.e. ``mul(255).byte()``
    pil = Image.fromarray((composite.astype(np.float32) * np.float32(255.0)).astype(np.uint8), "RGB")
    if pil.size != (size, size):
        pil = pil.resize((size, size), Image.Resampling.BICUBIC)
    return pil


@dataclass
class MultiViewOutput:
    """Six views in Wonder3D's order (front, front_right, right, back, left, front_left).

    ``normals`` (6, H, W, 3) unit vectors in the start-view camera frame; ``normal_images`` the
    decoded normal-domain images (6, H, W, 3) in [0, 1]; ``rgb`` (6, H, W, 3) in [0, 1].
    """

    normals: np.ndarray
    normal_images: np.ndarray
    rgb: np.ndarray
    control_mode: str
    timesteps: list[int]
    controlled_steps: list[int] = field(default_factory=list)  # indices into ``timesteps``
    notes: list[str] = field(default_factory=list)
    latents: torch.Tensor | None = None  # final (12, 4, h, w) latents [normal, colour] if asked for


def _to_numpy_images(x: torch.Tensor) -> np.ndarray:
    return x.float().clamp(0, 1).permute(0, 2, 3, 1).cpu().numpy()


def _images_to_normals(rgb: np.ndarray) -> np.ndarray:
    n = rgb.astype(np.float64) * 2.0 - 1.0
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    return np.where(norm > 1e-6, n / np.maximum(norm, 1e-6), 0.0).astype(np.float32)


class Wonder3DMVPipeline(DiffusionPipeline):
    """Wonder3D v1.0 (``flamehaze1115/wonder3d-v1.0``) with multi-view ControlNet or structural guidance."""

    model_cpu_offload_seq = "image_encoder->controlnet->unet->vae"
    _optional_components = ["controlnet"]

    def __init__(
        self,
        unet: UNetMV2DConditionModel,
        vae: AutoencoderKL,
        image_encoder,
        feature_extractor,
        scheduler: DDIMScheduler,
        controlnet: MVControlNetModel | None = None,
    ):
        super().__init__()
        if unet.config.num_views != N_VIEWS or unet.config.in_channels != 2 * unet.config.out_channels:
            raise ModelError(
                f"this UNet (num_views {unet.config.num_views}, in_channels {unet.config.in_channels}) "
                f"is not a {N_VIEWS}-view Wonder3D UNet with an image-latent input",
                "use flamehaze1115/wonder3d-v1.0 (joint normal + colour, 6 views)",
            )
        if controlnet is not None:
            check_controlnet_fits(unet, controlnet)
        feature_extractor = as_pil_clip_processor(feature_extractor)
        self.register_modules(
            unet=unet,
            vae=vae,
            image_encoder=image_encoder,
            feature_extractor=feature_extractor,
            scheduler=scheduler,
            controlnet=controlnet,
        )
        self.vae_scale_factor = 2 ** (len(vae.config.block_out_channels) - 1)

    # --- loading -----------------------------------------------------------------------------

    @classmethod
    def from_pretrained(cls, pretrained_model_name_or_path, controlnet: Any = None, torch_dtype=None, **kwargs):
        """Load each component from its subfolder (hub id or local folder).

        Reads the hub repo's own layout (model_index.json naming the reference's classes, legacy
        ``.bin`` weights, read with ``weights_only=True`` only) and the one ``save_pretrained`` writes.
        Every model loads in ``torch_dtype``, float32 if None (whatever dtype the files store); the
        CLIP preprocessing is the PIL one (:func:`pil_clip_processor_class`).
        ``controlnet``: None loads ``controlnet/`` if the folder has one; a path or hub id loads
        MV ControlNet weights from there; a model is used as is; False means none. Every failure is
        a :class:`ModelError` naming the component and its folder.
        """
        from transformers import CLIPVisionModelWithProjection

        root = pretrained_model_name_or_path
        common = {k: kwargs.pop(k) for k in ("cache_dir", "local_files_only", "revision", "token") if k in kwargs}
        if kwargs:
            raise TypeError(f"unexpected arguments: {sorted(kwargs)}")
        if os.path.isdir(os.fspath(root)):
            _check_model_index(root)
        dt = {"torch_dtype": torch.float32 if torch_dtype is None else torch_dtype}

        def load(name, loader, **kw):
            try:
                if name in ("vae", "image_encoder"):  # diffusers/transformers only warn on missing weights
                    return load_pretrained(loader.__self__, root, "wonder3d", name, **common, **kw)
                return loader(root, subfolder=name, **common, **kw)
            except MeshRefineError:
                raise
            except Exception as e:
                raise ModelError(
                    f"cannot load the Wonder3D {name} from {os.path.join(str(root), name)}: {e}", _LOAD_HINT
                ) from e

        unet = load("unet", UNetMV2DConditionModel.from_pretrained, **dt)
        vae = load("vae", AutoencoderKL.from_pretrained, **dt)
        image_encoder = load("image_encoder", CLIPVisionModelWithProjection.from_pretrained, **dt)
        feature_extractor = load("feature_extractor", pil_clip_processor_class().from_pretrained)
        scheduler = load("scheduler", DDIMScheduler.from_pretrained)
        cn = None
        if controlnet is None:
            if os.path.isdir(os.path.join(str(root), "controlnet")):
                cn = load("controlnet", MVControlNetModel.from_pretrained, **dt)
        elif controlnet is not False:
            if isinstance(controlnet, MVControlNetModel):
                cn = controlnet
            else:
                try:
                    cn = MVControlNetModel.from_pretrained(controlnet, **common, **dt)
                except MeshRefineError:
                    raise
                except Exception as e:
                    raise ModelError(
                        f"cannot load multi-view ControlNet weights from {controlnet}: {e}",
                        "check the path, or run without trained control weights (structural guidance)",
                    )
        return cls(
            unet=unet,
            vae=vae,
            image_encoder=image_encoder,
            feature_extractor=feature_extractor,
            scheduler=scheduler,
            controlnet=cn,
        )

    # --- conditioning ------------------------------------------------------------------------

    def _encode_condition(self, pil: Image.Image, device, dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """(1, 1, D) CLIP image embedding and (1, 4, h, w) VAE latent of the condition image."""
        pixel = self.feature_extractor(images=pil, return_tensors="pt").pixel_values
        enc_dtype = next(self.image_encoder.parameters()).dtype
        embeds = self.image_encoder(pixel.to(device=device, dtype=enc_dtype)).image_embeds.unsqueeze(1)
        x = torch.from_numpy(np.asarray(pil, dtype=np.float32) / 255.0).permute(2, 0, 1)[None]
        latents = encode_images(self.vae, x, device)
        return embeds.to(dtype), latents.to(dtype)

    def _condition(self, pil: Image.Image, device, dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`_encode_condition`'s result, kept in the ``condition`` memo by the image's digest."""
        key = (digest(pil), module_identity(self.image_encoder), module_identity(self.vae), str(device), str(dtype))
        return memo_of(self, "condition", 4).get(key, lambda: self._encode_condition(pil, device, dtype))

    def _control(self, normals, masks, params: StructuralGuidanceParams, size: int, device, dtype, refs: bool):
        """(control images (V, 3, size, size), their normal and grey VAE latents or None when ``refs`` is
        False), kept in the ``control`` memo by a digest of the renders and the blur settings."""
        key = (
            digest(normals, masks, params.blur_kernel_size, params.blur_sigma, size),
            module_identity(self.vae) if refs else None,
            str(device),
            str(dtype),
        )

        def compute():
            images = control_images_from_normals(normals, masks, params.blur_kernel_size, params.blur_sigma)
            if tuple(images.shape[-2:]) != (size, size):
                images = torch.nn.functional.interpolate(
                    images, size=(size, size), mode="bilinear", align_corners=False, antialias=True
                )
            images = images.to(device=device, dtype=dtype)
            if not refs:
                return images, None, None
            normal_ref = encode_images(self.vae, images, device).to(dtype)
            grey = 0.299 * images[:, 0:1] + 0.587 * images[:, 1:2] + 0.114 * images[:, 2:3]
            colour_ref = encode_images(self.vae, grey.expand(-1, 3, -1, -1), device).to(dtype)
            return images, normal_ref, colour_ref

        return memo_of(self, "control", 2).get(key, compute)

    @staticmethod
    def _cfg_batch(cond: torch.Tensor, cfg: bool) -> torch.Tensor:
        """(1, ...) → (12, ...) [normal 6, colour 6], or (24, ...) [norm_uc, norm_c, rgb_uc, rgb_c] with zero uc."""
        c = cond.expand(N_VIEWS, *cond.shape[1:])
        if not cfg:
            return torch.cat([c, c], dim=0)
        u = torch.zeros_like(c)
        return torch.cat([u, c, u, c], dim=0)

    def _resolve_mode(self, mode: str, has_control: bool) -> tuple[str, list[str]]:
        if mode not in CONTROL_MODES:
            raise InputError(f"unknown control mode {mode!r}", f"use one of {CONTROL_MODES}")
        notes = []
        if mode == "auto":
            if not has_control:
                mode = "none"
            elif self.controlnet is not None:
                mode = "controlnet"
            else:
                mode = "guidance"
                notes.append(
                    "no trained multi-view ControlNet weights are configured (the paper's are not "
                    "public): using the training-free structural guidance"
                )
        if mode in ("controlnet", "guidance") and not has_control:
            raise InputError(
                f"control mode {mode!r} needs the coarse normal renders",
                "pass coarse_normals (render/normal_XX.png) or use control mode 'none'",
            )
        if mode == "controlnet" and self.controlnet is None:
            raise InputError(
                "control mode 'controlnet' but no multi-view ControlNet weights are loaded",
                "load weights with controlnet=PATH, or use 'guidance' (training-free)",
            )
        return mode, notes

    # --- generation --------------------------------------------------------------------------

    @torch.no_grad()
    def __call__(
        self,
        image: Any,
        image_mask: np.ndarray | None = None,
        coarse_normals: np.ndarray | torch.Tensor | None = None,
        coarse_masks: np.ndarray | torch.Tensor | None = None,
        num_inference_steps: int = 50,
        guidance_scale: float = 3.0,
        control_fraction: float = 0.5,
        control_mode: ControlMode = "auto",
        controlnet_conditioning_scale: float = 1.0,
        guidance: StructuralGuidanceParams | None = None,
        generator: torch.Generator | None = None,
        seed: int | None = None,
        latents: torch.Tensor | None = None,
        eta: float = 1.0,
        progress: ProgressCallback | None = None,
        cancel: CancelToken | None = None,
        return_latents: bool = False,
    ) -> MultiViewOutput:
        """Generate six normal and six RGB views.

        ``coarse_normals`` (6, H, W, 3) in [-1, 1] in the start-view frame and ``coarse_masks``
        (6, H, W) are the coarse mesh's renders; with them the first
        floor(control_fraction · steps) executed steps (diffusers' control_guidance_end rule) are controlled (ControlNet or guidance).
        ``latents``: the starting noise (12, 4, h, w) [normal 6, colour 6] instead of drawing it from
        ``generator``, scaled by the scheduler's ``init_noise_sigma`` as in diffusers' pipelines.
        """
        steps = int(num_inference_steps)
        if steps < 1:
            raise InputError(f"num_inference_steps must be >= 1, got {num_inference_steps}", "use e.g. 50")
        if guidance_scale < 0:
            raise InputError(f"guidance_scale must be >= 0, got {guidance_scale}", "Wonder3D uses 1 or 3")
        params = guidance or StructuralGuidanceParams()
        params.validate()
        progress = progress or no_progress
        mode, notes = self._resolve_mode(control_mode, coarse_normals is not None)
        if generator is None and seed is not None:
            generator = torch.Generator(device="cpu").manual_seed(int(seed))

        device = self._execution_device
        dtype = self.unet.dtype
        size = int(self.unet.config.sample_size) * self.vae_scale_factor
        latent_hw = size // self.vae_scale_factor
        cfg = guidance_scale != 1.0

        pil = prepare_condition_image(image, image_mask, size)
        embeds, cond_latents = self._condition(pil, device, dtype)
        embeds = self._cfg_batch(embeds, cfg)
        cond_latents = self._cfg_batch(cond_latents, cfg)
        class_labels = camera_class_labels(dtype, device, cfg=cfg)

        control_images = None
        guide = None
        if mode in ("controlnet", "guidance") or params.sdedit_strength is not None and coarse_normals is not None:
            cn = torch.as_tensor(np.asarray(coarse_normals) if not torch.is_tensor(coarse_normals) else coarse_normals)
            if cn.ndim != 4 or cn.shape[0] != N_VIEWS or cn.shape[-1] != 3:
                raise InputError(
                    f"coarse_normals must be ({N_VIEWS}, H, W, 3), got {tuple(cn.shape)}",
                    "pass the six coarse normal renders in view order",
                )
            refs = mode == "guidance" or params.sdedit_strength is not None
            control_images, normal_ref, colour_ref = self._control(cn, coarse_masks, params, size, device, dtype, refs)
            if refs:
                guide = StructuralGuidance(params, self.scheduler, normal_ref, colour_ref)

        self.scheduler.set_timesteps(steps, device=device)
        all_timesteps = self.scheduler.timesteps
        start = sdedit_start_index(steps, params.sdedit_strength if guide is not None else None)
        timesteps = all_timesteps[start:]
        on = control_steps(len(timesteps), control_fraction) if mode != "none" else [False] * len(timesteps)

        shape = (2 * N_VIEWS, self.unet.config.out_channels, latent_hw, latent_hw)
        if latents is not None and tuple(latents.shape) != shape:
            raise InputError(
                f"latents must be {shape} ([normal 6, colour 6] at the UNet's sample size), got {tuple(latents.shape)}",
                "pass latents of that shape, or none (drawn from the seed)",
            )
        if start > 0:
            if latents is not None:
                raise InputError(
                    "latents and an SDEdit start (sdedit_strength) both give the starting latents", "pass one of them"
                )
            latents = guide.sdedit_latents(timesteps[0], generator).to(dtype)
            notes.append(f"SDEdit start at step {start} of {steps} (strength {params.sdedit_strength})")
        else:
            if latents is None:
                latents = randn_tensor(shape, generator=generator, device=device, dtype=dtype)
            latents = latents.to(device=device, dtype=dtype) * self.scheduler.init_noise_sigma
        for note in notes:
            progress(ProgressEvent(STAGE, 0, len(timesteps), message=note))

        controlled: list[int] = []
        for i, t in enumerate(timesteps):
            if cancel is not None:
                cancel.check()
            is_controlled = on[i]
            if is_controlled and mode == "guidance":
                latents = guide.apply(latents, t, generator)
            if cfg:
                model_in = torch.cat(
                    [latents[:N_VIEWS], latents[:N_VIEWS], latents[N_VIEWS:], latents[N_VIEWS:]], dim=0
                )
            else:
                model_in = latents
            model_in = torch.cat([self.scheduler.scale_model_input(model_in, t), cond_latents], dim=1)
            down = mid = None
            if is_controlled and mode == "controlnet":
                down, mid = self.controlnet(
                    model_in,
                    t,
                    embeds,
                    class_labels,
                    control_images,
                    conditioning_scale=controlnet_conditioning_scale,
                    return_dict=False,
                )
            eps = self.unet(
                model_in,
                t,
                embeds,
                class_labels,
                down_block_additional_residuals=down,
                mid_block_additional_residual=mid,
            ).sample
            if cfg:
                n_uc, n_c, r_uc, r_c = eps.chunk(4)
                eps = torch.cat([n_uc + guidance_scale * (n_c - n_uc), r_uc + guidance_scale * (r_c - r_uc)])
            latents = self.scheduler.step(eps, t, latents, eta=eta, generator=generator).prev_sample
            if is_controlled:
                controlled.append(i)
            progress(
                ProgressEvent(
                    STAGE,
                    i + 1,
                    len(timesteps),
                    message="denoising",
                    data={"t": int(t), "controlled": is_controlled, "control_mode": mode},
                )
            )

        decoded = torch.cat(
            [self.vae.decode(chunk / self.vae.config.scaling_factor).sample for chunk in latents.split(N_VIEWS)], dim=0
        )
        images = _to_numpy_images((decoded + 1.0) * 0.5)
        normal_images, rgb = images[:N_VIEWS], images[N_VIEWS:]
        self.maybe_free_model_hooks()
        return MultiViewOutput(
            normals=_images_to_normals(normal_images),
            normal_images=normal_images,
            rgb=rgb,
            control_mode=mode,
            timesteps=[int(t) for t in timesteps],
            controlled_steps=controlled,
            notes=notes,
            latents=latents.detach().cpu() if return_latents else None,
        )


def load_multiview_pipeline(models_params: dict | None, device: str = "cpu", log=lambda m: None) -> Wonder3DMVPipeline:
    """Wonder3D (+ the multi-view ControlNet if one is configured) on ``device`` with the ``models``
    parameters' dtype and memory options; cached (models/loading.py), so a rerun in one process does
    not reload."""
    settings = ModelSettings.from_params(models_params)
    opts = LoadOptions.from_params(models_params)
    dtype = resolve_dtype(opts, device)
    w3d = resolve("wonder3d", settings, log=log)
    cn = locate("mv-controlnet", settings)  # optional: never downloaded (no public weights)
    key = (str(w3d.path), str(cn.path) if cn else None, device, str(dtype), tuple(sorted(opts.to_dict().items())))

    def build() -> Wonder3DMVPipeline:
        t0 = time.perf_counter()
        pipe = Wonder3DMVPipeline.from_pretrained(w3d.path, controlnet=cn.path if cn else False, torch_dtype=dtype)
        pipe.set_progress_bar_config(disable=True)
        place_pipeline(pipe, opts, device)
        log(
            f"multiview: Wonder3D from {w3d.path} [{w3d.origin}], "
            + (f"multi-view ControlNet from {cn.path} [{cn.origin}]" if cn else "no multi-view ControlNet")
            + f" on {device} ({str(dtype).replace('torch.', '')}) in {time.perf_counter() - t0:.1f} s"
        )
        return pipe

    return cached("multiview", key, build)
