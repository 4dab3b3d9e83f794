"""Full-size random-weight stand-ins of the pipeline's models, built once into a cache folder.

The benchmarks need the compute and memory of the real checkpoints without their weights:
:func:`full_size_models` writes models with the published architectures (SD 1.5's UNet, VAE and
CLIP ViT-L/14 text encoder; the depth ControlNet; a rank-64 LoRA on the UNet's layers like the
LCM-LoRA; Wonder3D's multi-view UNet, VAE and CLIP ViT-L/14 image encoder in the hub repo's layout;
SAM ViT-B) and deterministic random weights (torch's default initialisation under a fixed seed) into
``<root>/<registry name>/``, as safetensors in the dtypes the published files have (float32; float16
for Wonder3D and the LoRA). A models folder, then: pass ``root`` as ``models.dir`` and the real
loading code (models/registry.py, models/loading.py) reads it.

Stand-ins where the real files cannot be made: the SD tokenizer is the byte-level one of
testing/tiny_sd.py (every prompt is padded to 77 tokens, so the text encoder's compute is the same);
the ControlNet is copied from the UNet (zero convs zero, as a fresh ControlNet's). The outputs are noise.
"""

from __future__ import annotations

import gc
import json
import os
import shutil
import time
from pathlib import Path
from typing import Callable

import torch

from .tiny_sd import SD15_SCHEDULER, tiny_clip_tokenizer

#: Bump when a builder changes: folders of another version are rebuilt.
VERSION = 1
MARKER = ".meshrefine_full_size.json"
ENV_CACHE = "MESHREFINE_BENCH_CACHE"
NAMES = ("sd15", "controlnet-depth", "lcm-lora-sd15", "wonder3d", "sam")
HUB_LAYOUT = Path(__file__).resolve().parents[2] / "tests" / "data" / "wonder3d_hub_layout"

#: The layers the LCM-LoRA adapts (rank 64): attention, feed-forward, projections, ResNet and resampling convs.
LCM_LORA_TARGETS = (
    "to_q",
    "to_k",
    "to_v",
    "to_out.0",
    "proj_in",
    "proj_out",
    "ff.net.0.proj",
    "ff.net.2",
    "conv1",
    "conv2",
    "conv_shortcut",
    "downsamplers.0.conv",
    "upsamplers.0.conv",
    "time_emb_proj",
)


def default_cache() -> Path:
    """``$MESHREFINE_BENCH_CACHE``, else ``~/.cache/meshrefine/bench``."""
    return Path(os.environ.get(ENV_CACHE) or Path.home() / ".cache" / "meshrefine" / "bench").expanduser()


# --------------------------------------------------------------------------- the models
def sd15_unet():
    from diffusers import UNet2DConditionModel

    return UNet2DConditionModel(sample_size=64, cross_attention_dim=768, attention_head_dim=8)


def sd_vae():
    """SD's KL autoencoder (8× down-sampling, 4 latent channels), used by SD 1.5 and Wonder3D."""
    from diffusers import AutoencoderKL

    return AutoencoderKL(
        block_out_channels=(128, 256, 512, 512),
        down_block_types=("DownEncoderBlock2D",) * 4,
        up_block_types=("UpDecoderBlock2D",) * 4,
        layers_per_block=2,
        latent_channels=4,
        sample_size=512,
        scaling_factor=0.18215,
    )


def clip_text_l14(vocab_size: int = 49408):
    """CLIP ViT-L/14's text tower (SD 1.5's text encoder)."""
    from transformers import CLIPTextConfig, CLIPTextModel

    return CLIPTextModel(
        CLIPTextConfig(
            vocab_size=vocab_size,
            hidden_size=768,
            intermediate_size=3072,
            num_hidden_layers=12,
            num_attention_heads=12,
            max_position_embeddings=77,
            projection_dim=768,
            hidden_act="quick_gelu",
            bos_token_id=0,
            eos_token_id=1,
            pad_token_id=1,
        )
    )


def clip_vision_l14():
    """CLIP ViT-L/14's image tower with its projection (Wonder3D's image encoder)."""
    from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection

    return CLIPVisionModelWithProjection(
        CLIPVisionConfig(
            hidden_size=1024,
            intermediate_size=4096,
            num_hidden_layers=24,
            num_attention_heads=16,
            image_size=224,
            patch_size=14,
            projection_dim=768,
            hidden_act="quick_gelu",
        )
    )


def wonder3d_unet():
    """Wonder3D v1.0's UNet: its class defaults are the published config (docs/wonder3d_facts.md §1)."""
    from ..models.wonder3d_unet import UNetMV2DConditionModel

    return UNetMV2DConditionModel(sample_size=32)


# --------------------------------------------------------------------------- builders (one per folder)
def _save_sd15(folder: Path, root: Path) -> None:
    from diffusers import PNDMScheduler, StableDiffusionPipeline

    tok = tiny_clip_tokenizer()
    pipe = StableDiffusionPipeline(
        unet=sd15_unet(),
        vae=sd_vae(),
        text_encoder=clip_text_l14(),
        tokenizer=tok,
        scheduler=PNDMScheduler(**SD15_SCHEDULER),
        safety_checker=None,
        feature_extractor=None,
        requires_safety_checker=False,
    )
    pipe.save_pretrained(folder, safe_serialization=True)


def _save_controlnet(folder: Path, root: Path) -> None:
    from diffusers import ControlNetModel, UNet2DConditionModel

    unet = UNet2DConditionModel.from_pretrained(root / "sd15", subfolder="unet")
    ControlNetModel.from_unet(unet).save_pretrained(folder, safe_serialization=True)


def _save_lcm_lora(folder: Path, root: Path) -> None:
    from .tiny_sd import save_tiny_lora

    save_tiny_lora(folder, root / "sd15", rank=64, scale=0.01, targets=LCM_LORA_TARGETS, dtype=torch.float16)


def _save_wonder3d(folder: Path, root: Path) -> None:
    from .wonder3d_tiny import save_hub_layout

    if not HUB_LAYOUT.is_dir():
        raise FileNotFoundError(f"the Wonder3D hub layout files are missing: {HUB_LAYOUT}")
    save_hub_layout(folder, HUB_LAYOUT, wonder3d_unet(), sd_vae(), clip_vision_l14(), safetensors=True)


def _save_sam(folder: Path, root: Path) -> None:
    from transformers import SamConfig, SamModel, SamProcessor
    from transformers.models.sam.image_processing_pil_sam import SamImageProcessorPil

    SamModel(SamConfig()).save_pretrained(folder)  # transformers' SamConfig() is ViT-B (facebook/sam-vit-base)
    SamProcessor(SamImageProcessorPil()).save_pretrained(folder)


BUILDERS: dict[str, Callable[[Path, Path], None]] = {
    "sd15": _save_sd15,
    "controlnet-depth": _save_controlnet,
    "lcm-lora-sd15": _save_lcm_lora,
    "wonder3d": _save_wonder3d,
    "sam": _save_sam,
}
NEEDS = {"controlnet-depth": ("sd15",), "lcm-lora-sd15": ("sd15",)}


# --------------------------------------------------------------------------- the cache
def is_built(folder: Path, seed: int = 0) -> bool:
    """Whether ``folder`` holds a complete build of this :data:`VERSION` and ``seed`` (the marker is written last)."""
    try:
        mark = json.loads((folder / MARKER).read_text())
    except (OSError, ValueError):
        return False
    return mark.get("version") == VERSION and mark.get("seed") == seed


def build_one(name: str, root: Path, seed: int = 0) -> float:
    """Build model ``name`` into ``root/name`` (through a temporary folder, then renamed); returns seconds."""
    if name not in BUILDERS:
        raise ValueError(f"no full-size builder for {name!r}; available: {', '.join(BUILDERS)}")
    t0 = time.perf_counter()
    final, tmp = root / name, root / f".{name}.building"
    shutil.rmtree(tmp, ignore_errors=True)
    torch.manual_seed(seed)
    with torch.no_grad():
        BUILDERS[name](tmp, root)
    seconds = time.perf_counter() - t0
    (tmp / MARKER).write_text(json.dumps({"version": VERSION, "seed": seed, "build_seconds": round(seconds, 1)}))
    shutil.rmtree(final, ignore_errors=True)
    tmp.rename(final)
    gc.collect()
    return seconds


def full_size_models(
    root: str | Path | None = None,
    names: tuple[str, ...] | list[str] = NAMES,
    seed: int = 0,
    log: Callable[[str], None] = lambda m: None,
) -> dict[str, Path]:
    """The full-size models folder's ``{name: folder}`` for ``names``, building what is missing (once:
    minutes and about 9 GB for all of :data:`NAMES`). ``root`` defaults to :func:`default_cache`;
    use it as ``models.dir`` (``{"dir": str(root)}``) so the registry finds the models there."""
    root = Path(root).expanduser() if root is not None else default_cache()
    unknown = [n for n in names if n not in BUILDERS]
    if unknown:
        raise ValueError(f"no full-size builder for {unknown}; available: {', '.join(BUILDERS)}")
    wanted = [n for n in NAMES if n in names or any(n in NEEDS.get(m, ()) for m in names)]
    root.mkdir(parents=True, exist_ok=True)
    for name in wanted:
        if not is_built(root / name, seed):
            log(f"building the full-size random {name} into {root / name} ...")
            log(f"  {name}: {build_one(name, root, seed):.0f} s")
    return {n: root / n for n in names}
