"""Tiny random Wonder3D models for tests and offline end-to-end runs (no weights download).

:func:`make_tiny_wonder3d` writes the folder ``Wonder3DMVPipeline.save_pretrained`` makes (this
project's class names in model_index.json, float32 safetensors), loadable with
:meth:`Wonder3DMVPipeline.from_pretrained`; with ``controlnet=True`` it adds ``controlnet/`` (an
:class:`MVControlNetModel` copied from the tiny UNet, its zero convs given small random values so it
has an effect).

:func:`make_tiny_wonder3d_hub` writes the same kind of tiny model in the hub repo's own layout
(``flamehaze1115/wonder3d-v1.0``, described in tests/data/wonder3d_hub_layout/README.md): its
model_index.json, scheduler and feature-extractor configs copied verbatim, float16 pickled ``.bin``
weights, CLIP as ``pytorch_model.bin``, the legacy UNet config keys.

The models run the real code paths at 256² input in well under a second per step on a CPU:
the VAE downsamples by 32 (latent 8²), the UNet has two levels of 32/64 channels.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import torch

__all__ = [
    "TINY_UNET_CONFIG",
    "HUB_LEGACY_UNET_KEYS",
    "HUB_LAYOUT_FILES",
    "tiny_unet",
    "tiny_vae",
    "tiny_clip",
    "tiny_scheduler",
    "make_tiny_wonder3d",
    "save_hub_layout",
    "make_tiny_wonder3d_hub",
]

#: The tiny UNet config of ``wonder3d_tiny_fingerprint.json`` (two levels, 8² latent, 6 views).
TINY_UNET_CONFIG = {
    "sample_size": 8,
    "in_channels": 8,
    "out_channels": 4,
    "block_out_channels": [32, 64],
    "layers_per_block": 1,
    "cross_attention_dim": 32,
    "attention_head_dim": 8,
    "norm_num_groups": 32,
    "down_block_types": ["CrossAttnDownBlockMV2D", "DownBlock2D"],
    "mid_block_type": "UNetMidBlockMV2DCrossAttn",
    "up_block_types": ["UpBlock2D", "CrossAttnUpBlockMV2D"],
    "class_embed_type": "projection",
    "projection_class_embeddings_input_dim": 10,
    "num_views": 6,
    "multiview_attention": True,
    "cd_attention_mid": True,
    "cd_attention_last": False,
    "sparse_mv_attention": False,
    "mvcd_attention": False,
}


#: Fields of the hub repo's unet/config.json that are no arguments of the model (saved by an older
#: Wonder3D): accepted and ignored on load.
HUB_LEGACY_UNET_KEYS = {
    "cross_domain_attention": False,
    "joint_attention": False,
    "joint_attention_twice": True,
    "_name_or_path": "/home/authors/Wonder3D/ckpts/unet",
}

#: The hub repo's own small files, copied verbatim by :func:`save_hub_layout`.
HUB_LAYOUT_FILES = ("model_index.json", "scheduler/scheduler_config.json", "feature_extractor/preprocessor_config.json")


def _randomise_zero_init(model: torch.nn.Module, generator: torch.Generator, scale: float = 0.05) -> None:
    """Give zero-initialised tensors (joint-attention out projections, zero convs) small random values."""
    with torch.no_grad():
        for name, p in model.named_parameters():
            if p.ndim >= 2 and not p.any():
                p.copy_(torch.randn(p.shape, generator=generator) * scale)


def tiny_unet(seed: int = 0):
    from ..models.wonder3d_unet import UNetMV2DConditionModel

    torch.manual_seed(seed)
    unet = UNetMV2DConditionModel.from_config(TINY_UNET_CONFIG)
    _randomise_zero_init(unet, torch.Generator().manual_seed(seed + 1))
    return unet.eval()


def tiny_vae(seed: int = 0):
    """AutoencoderKL with 6 levels: 256² → 8² latents (factor 32), 4 latent channels."""
    from diffusers import AutoencoderKL

    torch.manual_seed(seed)
    return AutoencoderKL(
        in_channels=3,
        out_channels=3,
        latent_channels=4,
        down_block_types=("DownEncoderBlock2D",) * 6,
        up_block_types=("UpDecoderBlock2D",) * 6,
        block_out_channels=(8, 8, 8, 16, 16, 16),
        layers_per_block=1,
        norm_num_groups=4,
        sample_size=256,
        scaling_factor=0.18215,
    ).eval()


def tiny_clip(seed: int = 0, projection_dim: int = 32, image_size: int = 32, patch_size: int = 8):
    """(CLIPVisionModelWithProjection, PIL CLIP image processor) at ``image_size``² input,
    ``projection_dim`` image embeds."""
    from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection

    from ..pipelines.multiview import pil_clip_processor_class

    torch.manual_seed(seed)
    cfg = CLIPVisionConfig(
        hidden_size=32,
        intermediate_size=37,
        num_hidden_layers=2,
        num_attention_heads=4,
        image_size=image_size,
        patch_size=patch_size,
        projection_dim=projection_dim,
    )
    encoder = CLIPVisionModelWithProjection(cfg).eval()
    processor = pil_clip_processor_class()(
        size={"shortest_edge": image_size}, crop_size={"height": image_size, "width": image_size}
    )
    return encoder, processor


def tiny_scheduler():
    """DDIM with SD's noise schedule (the HF Wonder3D scheduler config is not verified here)."""
    from diffusers import DDIMScheduler

    return DDIMScheduler(
        num_train_timesteps=1000,
        beta_start=0.00085,
        beta_end=0.012,
        beta_schedule="scaled_linear",
        clip_sample=False,
        set_alpha_to_one=False,
        steps_offset=1,
        prediction_type="epsilon",
    )


def make_tiny_wonder3d(folder: str | Path, seed: int = 0, controlnet: bool = False) -> Path:
    """Build tiny random Wonder3D components and save them into ``folder`` (hub layout). Returns the folder."""
    from ..pipelines.multiview import Wonder3DMVPipeline

    folder = Path(folder)
    unet = tiny_unet(seed)
    encoder, processor = tiny_clip(seed)
    cn = None
    if controlnet:
        from ..models.mv_controlnet import MVControlNetModel

        cn = MVControlNetModel.from_unet(unet, conditioning_embedding_out_channels=(8, 16, 16, 32))
        _randomise_zero_init(cn, torch.Generator().manual_seed(seed + 2))
    pipe = Wonder3DMVPipeline(
        unet=unet,
        vae=tiny_vae(seed),
        image_encoder=encoder,
        feature_extractor=processor,
        scheduler=tiny_scheduler(),
        controlnet=cn,
    )
    pipe.save_pretrained(folder)
    return folder


def _save_half_bin(model: torch.nn.Module, path: Path, dtype: torch.dtype) -> None:
    """The state dict in ``dtype`` as a pickled ``.bin`` (torch.save), as the hub repo stores it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({k: v.detach().to(dtype).contiguous() for k, v in model.state_dict().items()}, path)


def _save_half_safetensors(model: torch.nn.Module, path: Path, dtype: torch.dtype) -> None:
    """The state dict in ``dtype`` as safetensors (the name diffusers and transformers look for)."""
    from safetensors.torch import save_file

    path.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.detach().to(dtype).contiguous() for k, v in model.state_dict().items()}, str(path))


def save_hub_layout(
    folder: str | Path,
    layout: str | Path,
    unet,
    vae,
    image_encoder,
    dtype: torch.dtype = torch.float16,
    safetensors: bool = False,
) -> Path:
    """Save the models into ``folder`` as the hub repo lays them out; returns ``folder``.

    ``layout``: a folder holding the hub repo's :data:`HUB_LAYOUT_FILES` (tests/data/wonder3d_hub_layout),
    copied verbatim. Weights are ``dtype`` pickled ``.bin`` files (``safetensors``: safetensors files of
    the same names' stems instead); the UNet config gets :data:`HUB_LEGACY_UNET_KEYS`, the CLIP config the
    stored dtype.
    """
    folder, layout = Path(folder), Path(layout)
    for rel in HUB_LAYOUT_FILES:
        (folder / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(layout / rel, folder / rel)
    unet.save_config(folder / "unet")
    cfg_file = folder / "unet" / "config.json"
    cfg_file.write_text(json.dumps({**json.loads(cfg_file.read_text()), **HUB_LEGACY_UNET_KEYS}, indent=2))
    save, ext = (_save_half_safetensors, "safetensors") if safetensors else (_save_half_bin, "bin")
    save(unet, folder / "unet" / f"diffusion_pytorch_model.{ext}", dtype)
    vae.save_config(folder / "vae")
    save(vae, folder / "vae" / f"diffusion_pytorch_model.{ext}", dtype)
    image_encoder.config.save_pretrained(folder / "image_encoder")
    cfg_file = folder / "image_encoder" / "config.json"
    cfg = json.loads(cfg_file.read_text())
    cfg.pop("dtype", None)
    cfg["torch_dtype"] = str(dtype).replace("torch.", "")  # the key transformers 4 wrote
    cfg_file.write_text(json.dumps(cfg, indent=2))
    save(image_encoder, folder / "image_encoder" / ("model.safetensors" if safetensors else "pytorch_model.bin"), dtype)
    return folder


def make_tiny_wonder3d_hub(folder: str | Path, layout: str | Path, seed: int = 0) -> Path:
    """Tiny random Wonder3D (the models of :func:`make_tiny_wonder3d` with ``seed``, CLIP at the hub
    feature extractor's 224² input) saved in the hub repo's layout by :func:`save_hub_layout`."""
    encoder, _ = tiny_clip(seed, image_size=224, patch_size=32)
    return save_hub_layout(folder, layout, tiny_unet(seed), tiny_vae(seed), encoder)
