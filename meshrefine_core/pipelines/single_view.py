"""Stage 1's pipeline: control depth + prompt → one RGB image (SD 1.5 + depth ControlNet).

Diffusers' ``StableDiffusionControlNetPipeline`` with ``lllyasviel/control_v11f1p_sd15_depth``.
The control image is the start view's depth (16-bit, near = white, background black), read at
full precision and passed as a tensor. The control fraction is diffusers'
``control_guidance_end``: the ControlNet steers the first ``control_fraction`` of the denoising
steps (:func:`.control.control_steps`). Diffusers calls a ControlNet on every step and multiplies
its output by 0 outside that range; :class:`ScheduledControlNet` skips the computation there
instead (same result, less work). The stage around it (job files, the object's mask) is
stages/single.py.

Presets (:data:`PRESETS`): ``standard`` runs the parameters as given; ``fast`` is the 4-step
preview: the public LCM-LoRA (registry model ``lcm-lora-sd15``) on the same UNet, diffusers'
``LCMScheduler`` and guidance 1 (no classifier-free guidance, so one UNet pass per step; the
LoRA's model card asks for guidance off or 1-2). The LoRA is attached once to the cached pipeline
(:func:`attach_lcm_lora`) and switched on or off per call, so both presets share one copy of SD 1.5.

The CLIP text encoder's embeddings of the prompt and the negative prompt (two 77-token passes, the
most of a warm request's time before its first denoising step on a CPU) are kept with the cached
pipeline (:func:`text_embeddings`, pipelines/memo.py), so a retry with another seed or other
settings starts denoising at once.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
from diffusers import ControlNetModel

from ..job.errors import InputError, ModelError
from ..models.loading import LoadOptions, cached, load_pretrained, make_generator, place_pipeline, resolve_dtype
from ..models.registry import LORA_WEIGHTS, ModelSettings, resolve, resolve_all
from .memo import memo_of, module_identity

SCHEDULERS = ("unipc", "ddim", "pndm", "euler_a", "dpm")
PRESETS = ("standard", "fast")
LCM_LORA = "lcm-lora-sd15"  # the registry's name of the LCM-LoRA (models/registry.py)
LCM_ADAPTER = "lcm"  # its adapter name inside the pipeline
PROMPT_MEMO = 16  # text embeddings kept per pipeline (each 77 × 768 floats)


class ScheduledControlNet(ControlNetModel):
    """A ``ControlNetModel`` that returns no residuals, without computing them, when its
    ``conditioning_scale`` is 0, as diffusers passes outside [control_guidance_start, control_guidance_end].
    The UNet treats missing residuals as zero residuals, so results are those of ``ControlNetModel``."""

    def forward(
        self,
        sample,
        timestep,
        encoder_hidden_states,
        controlnet_cond,
        conditioning_scale=1.0,
        *args,
        return_dict: bool = True,
        **kwargs,
    ):
        if not torch.is_tensor(conditioning_scale) and float(conditioning_scale) == 0.0:
            if return_dict:
                from diffusers.models.controlnets.controlnet import ControlNetOutput

                return ControlNetOutput(down_block_res_samples=None, mid_block_res_sample=None)
            return None, None
        return super().forward(
            sample,
            timestep,
            encoder_hidden_states,
            controlnet_cond,
            conditioning_scale,
            *args,
            return_dict=return_dict,
            **kwargs,
        )


class Generation(Protocol):
    """What :func:`generate` reads (stages/single.py's ``SingleViewParams`` has all of it)."""

    prompt: str
    negative_prompt: str
    seed: int
    steps: int
    guidance_scale: float  # classifier-free guidance (CFG) scale
    control_scale: float  # ControlNet conditioning scale
    control_fraction: float  # share of the denoising steps that use the depth (control_guidance_end)
    resolution: int
    scheduler: str
    preset: str  # "standard" or "fast" (PRESETS)
    fast_steps: int  # the fast preset's steps
    fast_guidance_scale: float  # the fast preset's CFG scale (1 = none)


@dataclass(frozen=True)
class Denoising:
    """What one run denoises with, after the preset: steps, CFG scale, scheduler, whether the LCM-LoRA is on."""

    steps: int
    guidance_scale: float
    scheduler: str
    lora: bool

    @classmethod
    def of(cls, p: Generation) -> "Denoising":
        preset = getattr(p, "preset", "standard")
        if preset == "fast":
            return cls(int(p.fast_steps), float(p.fast_guidance_scale), "lcm", True)
        if preset != "standard":
            raise InputError(f"unknown single-view preset {preset!r}", f"use one of {', '.join(PRESETS)}")
        return cls(int(p.steps), float(p.guidance_scale), p.scheduler, False)


# --------------------------------------------------------------------------- images in and out
def resize_plane(x: np.ndarray, size: int, mode: str = "bilinear") -> np.ndarray:
    """(H, W) float plane resized to size² (antialiased when shrinking)."""
    if x.shape == (size, size):
        return np.asarray(x, np.float32)
    t = torch.as_tensor(np.asarray(x, np.float32))[None, None]
    kw = {"align_corners": False, "antialias": True} if mode == "bilinear" else {}
    return torch.nn.functional.interpolate(t, size=(size, size), mode=mode, **kw)[0, 0].numpy()


def control_tensor(depth: np.ndarray, resolution: int) -> torch.Tensor:
    """Control depth (H, W) in [0, 1] → (1, 3, R, R) float tensor in [0, 1], as the depth ControlNet takes."""
    d = np.clip(resize_plane(depth, resolution), 0.0, 1.0)
    return torch.from_numpy(d)[None, None].repeat(1, 3, 1, 1)


# --------------------------------------------------------------------------- the pipeline
def _scheduler(name: str, config):
    from diffusers import (
        DDIMScheduler,
        DPMSolverMultistepScheduler,
        EulerAncestralDiscreteScheduler,
        LCMScheduler,
        PNDMScheduler,
        UniPCMultistepScheduler,
    )

    cls = {
        "unipc": UniPCMultistepScheduler,
        "ddim": DDIMScheduler,
        "pndm": PNDMScheduler,
        "euler_a": EulerAncestralDiscreteScheduler,
        "dpm": DPMSolverMultistepScheduler,
        "lcm": LCMScheduler,  # only with the LCM-LoRA (the fast preset)
    }[name]
    return cls.from_config(config)


def _scheduler_config(sd_path) -> dict:
    from diffusers import PNDMScheduler

    try:
        return PNDMScheduler.load_config(str(sd_path), subfolder="scheduler")
    except (OSError, ValueError) as e:
        raise ModelError(
            f"model 'sd15': cannot read {sd_path / 'scheduler' / 'scheduler_config.json'}: {e}",
            "get the model again (`meshrefine models download sd15`)",
        ) from e


def _check_pair(sd_path, cn_path) -> None:
    """The ControlNet must be made for this UNet (same channels and text width)."""
    import json

    unet = json.loads((sd_path / "unet" / "config.json").read_text())
    cn = json.loads((cn_path / "config.json").read_text())
    for key in ("block_out_channels", "cross_attention_dim", "in_channels"):
        if key in unet and key in cn and list(np.atleast_1d(unet[key])) != list(np.atleast_1d(cn[key])):
            raise ModelError(
                f"the depth ControlNet {cn_path / 'config.json'} does not fit the SD UNet "
                f"{sd_path / 'unet' / 'config.json'}: {key} {cn[key]} vs {unet[key]}",
                "use a ControlNet trained for this base model (SD 1.5: lllyasviel/control_v11f1p_sd15_depth)",
            )


def load_single_view_pipeline(
    models_params: dict | None, device: str = "cpu", log=lambda m: None, preset: str = "standard"
):
    """SD 1.5 + depth ControlNet as a ``StableDiffusionControlNetPipeline`` on ``device``, with the
    ``models`` parameters' dtype and memory options; cached (models/loading.py), so a rerun in one
    process does not reload. ``preset`` ``fast`` also attaches the LCM-LoRA (:func:`attach_lcm_lora`)."""
    if preset not in PRESETS:
        raise InputError(f"unknown single-view preset {preset!r}", f"use one of {', '.join(PRESETS)}")
    if preset == "fast":  # both models' errors at once, before any loading
        resolve_all(["sd15", "controlnet-depth", LCM_LORA], ModelSettings.from_params(models_params), log=log)
    pipe = _base_pipeline(models_params, device, log)
    return attach_lcm_lora(pipe, models_params, log) if preset == "fast" else pipe


def _base_pipeline(models_params: dict | None, device: str, log):
    """The cached SD 1.5 + depth ControlNet pipeline (no LoRA attached by this call)."""
    from diffusers import AutoencoderKL, StableDiffusionControlNetPipeline, UNet2DConditionModel
    from transformers import CLIPTextModel, CLIPTokenizer

    settings = ModelSettings.from_params(models_params)
    opts = LoadOptions.from_params(models_params)
    dtype = resolve_dtype(opts, device)
    found = resolve_all(["sd15", "controlnet-depth"], settings, log=log)  # one error naming every missing one
    sd, cn = found["sd15"], found["controlnet-depth"]
    key = (str(sd.path), str(cn.path), device, str(dtype), tuple(sorted(opts.to_dict().items())))

    def build():
        _check_pair(sd.path, cn.path)
        t0 = time.perf_counter()
        kw = {"torch_dtype": dtype}
        pipe = StableDiffusionControlNetPipeline(
            vae=load_pretrained(AutoencoderKL, sd.path, "sd15", "vae", **kw),
            text_encoder=load_pretrained(CLIPTextModel, sd.path, "sd15", "text_encoder", **kw),
            tokenizer=load_pretrained(CLIPTokenizer, sd.path, "sd15", "tokenizer"),
            unet=load_pretrained(UNet2DConditionModel, sd.path, "sd15", "unet", **kw),
            controlnet=load_pretrained(ScheduledControlNet, cn.path, "controlnet-depth", **kw),
            scheduler=_scheduler("pndm", _scheduler_config(sd.path)),
            safety_checker=None,
            feature_extractor=None,
            requires_safety_checker=False,
        )
        pipe.set_progress_bar_config(disable=True)
        pipe._base_scheduler_config = pipe.scheduler.config  # each run's scheduler is made from it
        place_pipeline(pipe, opts, device)
        # where it computes (with CPU offload too), so a call needs no walk over the modules to find it
        pipe._meshrefine_device = torch.device(device)
        log(
            f"single: SD 1.5 from {sd.path} [{sd.origin}], depth ControlNet from {cn.path} [{cn.origin}] on {device} "
            f"({str(dtype).replace('torch.', '')}) in {time.perf_counter() - t0:.1f} s"
        )
        return pipe

    return cached("single", key, build)


def attach_lcm_lora(pipe, models_params: dict | None, log=lambda m: None):
    """Load the LCM-LoRA (registry ``lcm-lora-sd15``: a LoRA in diffusers' format) into ``pipe`` as the
    adapter :data:`LCM_ADAPTER` with diffusers' ``load_lora_weights``, once per pipeline and folder;
    unfused, so :func:`generate` turns it on for the fast preset and off for the standard one. Returns ``pipe``."""
    loc = resolve(LCM_LORA, ModelSettings.from_params(models_params), log=log)
    if getattr(pipe, "_lcm_lora_path", None) == str(loc.path):
        return pipe
    if getattr(pipe, "_lcm_lora_path", None) is not None:  # another folder's LoRA: replace it
        pipe.delete_adapters(LCM_ADAPTER)
        pipe._lcm_lora_path = None
    file = loc.path / LORA_WEIGHTS
    t0 = time.perf_counter()
    try:
        pipe.load_lora_weights(str(loc.path), weight_name=LORA_WEIGHTS, adapter_name=LCM_ADAPTER)
    except ImportError as e:
        raise ModelError(f"cannot load the LoRA {file}: {e}", "install peft (pip install peft)") from e
    except (ValueError, OSError, RuntimeError, KeyError, TypeError) as e:
        first = str(e).strip().splitlines()[0][:300] if str(e).strip() else type(e).__name__
        raise ModelError(
            f"model '{LCM_LORA}': cannot load the LoRA {file} onto SD 1.5: {first}",
            f"the file is damaged or made for another base model; delete {loc.path} and get it again "
            f"(`meshrefine models download {LCM_LORA}`)",
        ) from e
    pipe._lcm_lora_path = str(loc.path)
    log(f"single: LCM-LoRA from {loc.path} [{loc.origin}] in {time.perf_counter() - t0:.1f} s")
    return pipe


def _switch_lora(pipe, on: bool) -> None:
    """Turn the attached LCM-LoRA on or off; on without one attached is a ModelError."""
    attached = getattr(pipe, "_lcm_lora_path", None) is not None
    if on and not attached:
        raise ModelError(
            "the fast preset needs the LCM-LoRA, and this pipeline has none attached",
            "load the pipeline with load_single_view_pipeline(..., preset='fast')",
        )
    if attached:
        (pipe.enable_lora if on else pipe.disable_lora)()


def uses_cfg(pipe, guidance_scale: float) -> bool:
    """Whether diffusers runs classifier-free guidance (and so needs the negative prompt): its own rule."""
    return guidance_scale > 1 and getattr(pipe.unet.config, "time_cond_proj_dim", None) is None


def text_embeddings(pipe, text: str, device, lora: bool = False) -> torch.Tensor:
    """(1, 77, D) CLIP embedding of ``text`` as diffusers' ``encode_prompt`` makes it (a missing negative
    prompt is ``""``, as there), kept in the pipeline's ``prompt`` memo (pipelines/memo.py) by the text,
    the text encoder (object, dtype, device), the device and whether a LoRA of the text encoder is on."""
    encoder_lora = lora and bool(getattr(pipe.text_encoder, "peft_config", None))
    key = (text, module_identity(pipe.text_encoder), str(device), encoder_lora)

    def encode() -> torch.Tensor:
        with torch.no_grad():
            return pipe.encode_prompt(text, device, 1, False)[0]

    return memo_of(pipe, "prompt", PROMPT_MEMO).get(key, encode)


def generate(pipe, depth: np.ndarray, p: Generation, on_step=None) -> np.ndarray:
    """Run the ControlNet pipeline on control depth (H, W) in [0, 1]; returns (R, R, 3) float32 in [0, 1].

    ``on_step(i, n)`` is called after each denoising step (it may raise :class:`Cancelled`). The preset
    (:class:`Denoising`) chooses steps, CFG scale, scheduler and whether the LCM-LoRA is on. The prompts'
    embeddings come from :func:`text_embeddings` (encoded once per pipeline and text)."""
    d = Denoising.of(p)
    _switch_lora(pipe, d.lora)
    pipe.scheduler = _scheduler(d.scheduler, getattr(pipe, "_base_scheduler_config", pipe.scheduler.config))
    ctrl = control_tensor(depth, p.resolution)

    def callback(pipeline, i, t, kwargs):  # noqa: ARG001
        if on_step is not None:
            on_step(i + 1, len(pipeline.scheduler.timesteps))
        return kwargs

    # diffusers needs start < end: fraction 0 (no depth at all) is scale 0 on every step instead
    fraction, scale = float(p.control_fraction), float(p.control_scale)
    if fraction <= 0.0:
        fraction, scale = 1.0, 0.0
    device = getattr(pipe, "_meshrefine_device", None) or pipe._execution_device
    cfg = uses_cfg(pipe, d.guidance_scale)
    out = pipe(
        prompt_embeds=text_embeddings(pipe, p.prompt, device, d.lora),
        negative_prompt_embeds=text_embeddings(pipe, p.negative_prompt or "", device, d.lora) if cfg else None,
        image=ctrl,
        height=p.resolution,
        width=p.resolution,
        num_inference_steps=d.steps,
        guidance_scale=d.guidance_scale,
        controlnet_conditioning_scale=scale,
        control_guidance_start=0.0,
        control_guidance_end=fraction,
        generator=make_generator(p.seed),
        output_type="np",
        callback_on_step_end=callback,
    )
    img = np.asarray(out.images[0], np.float32)
    if not np.isfinite(img).all():
        raise ModelError(
            "the single view came out as NaN/inf (half precision overflow)",
            'set models.dtype = float32 (e.g. --set models.dtype="float32")',
        )
    return np.clip(img, 0.0, 1.0)
