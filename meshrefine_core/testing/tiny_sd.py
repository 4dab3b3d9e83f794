"""Tiny random models with the real classes and folder layouts, for tests and offline runs.

Each builder makes a model with the same class, config keys and ``save_pretrained`` layout as
the public checkpoint it stands in for (SD 1.5, the depth ControlNet, SAM, CLIP ViT-B/32), but a
few thousand parameters and random weights, so the whole pipeline can run end to end on a CPU in
seconds and load through the very ``from_pretrained`` path the real weights use.
:func:`build_tiny_models` writes them under a models folder in the registry's layout
(``<dir>/<name>/``), ready for ``--models-dir`` / ``MESHREFINE_MODELS_DIR``.

Outputs of random models are noise: they test plumbing, shapes, files and control flow, not quality.
"""

from __future__ import annotations

from pathlib import Path

import torch

#: The SD 1.5 scheduler config (PNDM, scaled-linear betas) as published with the model.
SD15_SCHEDULER = dict(
    beta_start=0.00085,
    beta_end=0.012,
    beta_schedule="scaled_linear",
    num_train_timesteps=1000,
    skip_prk_steps=True,
    steps_offset=1,
    set_alpha_to_one=False,
    prediction_type="epsilon",
)
TEXT_DIM = 32


def tiny_clip_tokenizer(max_length: int = 77):
    """A byte-level CLIP BPE tokenizer with no merges: one token per byte, CLIP's special tokens."""
    from tokenizers import pre_tokenizers
    from transformers import CLIPTokenizer

    chars = sorted(pre_tokenizers.ByteLevel.alphabet())
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for suffix in ("", "</w>"):
        for c in chars:
            vocab[c + suffix] = len(vocab)
    return CLIPTokenizer(vocab=vocab, merges=[], model_max_length=max_length)


def _text_config(vocab_size: int):
    from transformers import CLIPTextConfig

    return CLIPTextConfig(
        vocab_size=vocab_size,
        hidden_size=TEXT_DIM,
        intermediate_size=37,
        num_hidden_layers=2,
        num_attention_heads=4,
        max_position_embeddings=77,
        projection_dim=TEXT_DIM,
        bos_token_id=0,
        eos_token_id=1,
        pad_token_id=1,
    )


def tiny_sd15_components(seed: int = 0) -> dict:
    """UNet, VAE (8× down-sampling, as SD's), CLIP text encoder, tokenizer and PNDM scheduler."""
    from diffusers import AutoencoderKL, PNDMScheduler, UNet2DConditionModel
    from transformers import CLIPTextModel

    torch.manual_seed(seed)
    unet = UNet2DConditionModel(
        sample_size=64,
        in_channels=4,
        out_channels=4,
        layers_per_block=1,
        block_out_channels=(16, 32),
        down_block_types=("DownBlock2D", "CrossAttnDownBlock2D"),
        up_block_types=("CrossAttnUpBlock2D", "UpBlock2D"),
        cross_attention_dim=TEXT_DIM,
        attention_head_dim=2,
        norm_num_groups=8,
    )
    vae = AutoencoderKL(
        in_channels=3,
        out_channels=3,
        latent_channels=4,
        layers_per_block=1,
        block_out_channels=(4, 8, 8, 16),
        down_block_types=("DownEncoderBlock2D",) * 4,
        up_block_types=("UpDecoderBlock2D",) * 4,
        norm_num_groups=4,
        sample_size=512,
    )
    tokenizer = tiny_clip_tokenizer()
    text_encoder = CLIPTextModel(_text_config(len(tokenizer)))
    return dict(
        unet=unet, vae=vae, text_encoder=text_encoder, tokenizer=tokenizer, scheduler=PNDMScheduler(**SD15_SCHEDULER)
    )


def tiny_depth_controlnet(unet, seed: int = 1, zero_init: bool = False):
    """A ControlNet matching ``unet``; its zero convolutions are randomised unless ``zero_init``,
    so the control visibly changes the output (a trained ControlNet's are not zero either)."""
    from diffusers import ControlNetModel

    torch.manual_seed(seed)
    cn = ControlNetModel.from_unet(unet, conditioning_embedding_out_channels=(4, 8, 8, 16))
    if not zero_init:
        with torch.no_grad():
            for conv in [*cn.controlnet_down_blocks, cn.controlnet_mid_block, cn.controlnet_cond_embedding.conv_out]:
                conv.weight.normal_(0.0, 0.3)
                conv.bias.normal_(0.0, 0.1)
    return cn


def save_tiny_sd15(folder: str | Path, seed: int = 0) -> Path:
    """Write a tiny SD 1.5 pipeline folder (model_index.json, unet/, vae/, text_encoder/, tokenizer/, scheduler/)."""
    from diffusers import StableDiffusionPipeline

    pipe = StableDiffusionPipeline(
        **tiny_sd15_components(seed), safety_checker=None, feature_extractor=None, requires_safety_checker=False
    )
    pipe.save_pretrained(folder)
    return Path(folder)


def save_tiny_controlnet(folder: str | Path, sd15_folder: str | Path | None = None, seed: int = 1) -> Path:
    """Write a tiny depth ControlNet folder matching the tiny SD 1.5 UNet (built fresh or read from ``sd15_folder``)."""
    from diffusers import UNet2DConditionModel

    if sd15_folder is not None:
        unet = UNet2DConditionModel.from_pretrained(sd15_folder, subfolder="unet")
    else:
        unet = tiny_sd15_components()["unet"]
    tiny_depth_controlnet(unet, seed).save_pretrained(folder)
    return Path(folder)


#: The UNet layers the tiny LoRA adapts: attention, feed-forward, the transformers' projections, the ResNet convs.
LORA_TARGETS = (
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
)


def save_tiny_lora(
    folder: str | Path,
    sd15_folder: str | Path | None = None,
    rank: int = 4,
    seed: int = 4,
    scale: float = 0.5,
    targets: tuple[str, ...] = LORA_TARGETS,
    dtype: torch.dtype = torch.float32,
) -> Path:
    """Write a random LoRA for the tiny SD 1.5 UNet in diffusers' LoRA format (``pytorch_lora_weights.safetensors``
    by ``save_lora_weights``, as the LCM-LoRA's folder holds it); both LoRA matrices are random (``scale``), so
    it changes the UNet's output (a fresh peft LoRA's up-matrices are zero)."""
    from diffusers import StableDiffusionPipeline, UNet2DConditionModel
    from peft import LoraConfig
    from peft.utils import get_peft_model_state_dict

    from ..models.registry import LORA_WEIGHTS

    if sd15_folder is not None:
        unet = UNet2DConditionModel.from_pretrained(sd15_folder, subfolder="unet")
    else:
        unet = tiny_sd15_components()["unet"]
    unet.add_adapter(LoraConfig(r=rank, lora_alpha=rank, target_modules=list(targets)))
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in unet.named_parameters():
            if "lora_" in name:
                p.copy_(torch.randn(p.shape, generator=gen) * scale)
    layers = {k: v.to(dtype) for k, v in get_peft_model_state_dict(unet).items()}
    StableDiffusionPipeline.save_lora_weights(
        folder, unet_lora_layers=layers, weight_name=LORA_WEIGHTS, safe_serialization=True
    )
    return Path(folder)


def tiny_sam(image_size: int = 128, seed: int = 2):
    """A SAM (ViT image encoder, prompt encoder, mask decoder) with 32 channels and its processor at ``image_size``."""
    from transformers import SamConfig, SamModel, SamProcessor
    from transformers.models.sam.configuration_sam import SamMaskDecoderConfig, SamPromptEncoderConfig, SamVisionConfig
    from transformers.models.sam.image_processing_pil_sam import SamImageProcessorPil

    torch.manual_seed(seed)
    hidden = 32
    cfg = SamConfig(
        vision_config=SamVisionConfig(
            hidden_size=hidden,
            output_channels=hidden,
            num_hidden_layers=2,
            num_attention_heads=2,
            image_size=image_size,
            patch_size=16,
            window_size=4,
            global_attn_indexes=[1],
            num_pos_feats=hidden // 2,
            mlp_dim=64,
        ),
        prompt_encoder_config=SamPromptEncoderConfig(
            hidden_size=hidden, image_size=image_size, patch_size=16, mask_input_channels=4
        ),
        mask_decoder_config=SamMaskDecoderConfig(
            hidden_size=hidden, mlp_dim=64, num_hidden_layers=2, num_attention_heads=2, iou_head_hidden_dim=32
        ),
    )
    model = SamModel(cfg).eval()
    proc = SamProcessor(
        SamImageProcessorPil(
            size={"longest_edge": image_size},
            pad_size={"height": image_size, "width": image_size},
            mask_size={"longest_edge": image_size // 4},
            mask_pad_size={"height": image_size // 4, "width": image_size // 4},
        )
    )
    return model, proc


def save_tiny_sam(folder: str | Path, seed: int = 2) -> Path:
    model, proc = tiny_sam(seed=seed)
    model.save_pretrained(folder)
    proc.save_pretrained(folder)
    return Path(folder)


def tiny_clip(image_size: int = 32, seed: int = 3):
    """A CLIP (text + vision towers, 32-d projection) and its processor (image side ``image_size``)."""
    from transformers import CLIPConfig, CLIPImageProcessor, CLIPModel, CLIPProcessor, CLIPVisionConfig

    torch.manual_seed(seed)
    tok = tiny_clip_tokenizer()
    vision = CLIPVisionConfig(
        hidden_size=TEXT_DIM,
        intermediate_size=37,
        num_hidden_layers=2,
        num_attention_heads=4,
        image_size=image_size,
        patch_size=8,
        projection_dim=TEXT_DIM,
    )
    cfg = CLIPConfig(
        text_config=_text_config(len(tok)).to_dict(), vision_config=vision.to_dict(), projection_dim=TEXT_DIM
    )
    model = CLIPModel(cfg).eval()
    ip = CLIPImageProcessor(size={"shortest_edge": image_size}, crop_size={"height": image_size, "width": image_size})
    return model, CLIPProcessor(image_processor=ip, tokenizer=tok)


def save_tiny_clip(folder: str | Path, seed: int = 3) -> Path:
    model, proc = tiny_clip(seed=seed)
    model.save_pretrained(folder)
    proc.save_pretrained(folder)
    return Path(folder)


def _tiny_mv_controlnet(make_tiny_wonder3d, folder: Path) -> Path:
    """The tiny multi-view ControlNet (matching the tiny Wonder3D UNet) as a model folder of its own."""
    import shutil
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        make_tiny_wonder3d(Path(tmp) / "w", controlnet=True)
        shutil.copytree(Path(tmp) / "w" / "controlnet", folder)
    return Path(folder)


_SHARED: dict[tuple, Path] = {}


def shared_tiny_models(names: tuple[str, ...] = ("sd15", "controlnet-depth", "sam", "clip")) -> Path:
    """A models folder holding tiny ``names``, built once per process in a temporary folder (tests share it).
    Treat it as read-only: copy what you want to damage."""
    import atexit
    import shutil
    import tempfile

    key = tuple(names)
    if key not in _SHARED:
        root = Path(tempfile.mkdtemp(prefix="meshrefine-tiny-models-"))
        atexit.register(shutil.rmtree, root, True)
        build_tiny_models(root, list(names))
        _SHARED[key] = root
    return _SHARED[key]


def build_tiny_models(models_dir: str | Path, names: list[str] | None = None) -> dict[str, Path]:
    """Write tiny stand-ins of the registry's models under ``models_dir/<name>/``; returns {name: folder}.

    ``names`` defaults to every model this module can build (sd15, controlnet-depth, lcm-lora-sd15, sam, clip), plus
    ``wonder3d`` and ``mv-controlnet`` through :func:`meshrefine_core.testing.wonder3d_tiny.make_tiny_wonder3d`.
    """
    root = Path(models_dir)
    builders = {
        "sd15": lambda f: save_tiny_sd15(f),
        "controlnet-depth": lambda f: save_tiny_controlnet(f, root / "sd15" if (root / "sd15").is_dir() else None),
        "lcm-lora-sd15": lambda f: save_tiny_lora(f, root / "sd15" if (root / "sd15").is_dir() else None),
        "sam": save_tiny_sam,
        "clip": save_tiny_clip,
    }
    try:  # the multi-view models have their own tiny builder (meshrefine_core.testing.wonder3d_tiny)
        from .wonder3d_tiny import make_tiny_wonder3d

        builders["wonder3d"] = lambda f: make_tiny_wonder3d(f)
        builders["mv-controlnet"] = lambda f: _tiny_mv_controlnet(make_tiny_wonder3d, f)
    except ImportError:
        pass
    wanted = names or list(builders)
    unknown = [n for n in wanted if n not in builders]
    if unknown:
        raise ValueError(f"no tiny builder for {unknown}; available: {list(builders)}")
    out = {}
    for name in ["sd15", *[n for n in wanted if n != "sd15"]] if "sd15" in wanted else wanted:
        out[name] = Path(builders[name](root / name))
    return out
