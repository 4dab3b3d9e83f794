"""The fast single-view preset: the LCM-LoRA on the SD 1.5 + depth ControlNet pipeline, on a tiny random LoRA
saved in diffusers' LoRA format (meshrefine_core/testing/tiny_sd.py) and loaded through the stage's own code."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from meshrefine_core.job.errors import InputError, ModelError
from meshrefine_core.job.folder import JobDir
from meshrefine_core.job.images import depth_to_control, write_depth_png
from meshrefine_core.job.runner import run_stages
from meshrefine_core.models.loading import clear_cache
from meshrefine_core.models.registry import LORA_WEIGHTS, MODELS
from meshrefine_core.pipelines import single_view as sv
from meshrefine_core.stages import single
from meshrefine_core.testing.tiny_sd import save_tiny_lora, shared_tiny_models

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see conftest
NAMES = ("sd15", "controlnet-depth", "lcm-lora-sd15")


@pytest.fixture(scope="module")
def tiny():
    return shared_tiny_models(NAMES)


@pytest.fixture
def offline(tmp_path, monkeypatch):
    """No Hugging Face cache and no downloads: only the models folder counts."""
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hf"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.delenv("MESHREFINE_MODELS_DIR", raising=False)


def box_depth(res: int = 128) -> np.ndarray:
    mask = np.zeros((res, res), bool)
    mask[res // 4 : 3 * res // 4, res // 3 : 2 * res // 3] = True
    return depth_to_control(np.full((res, res), 1.5), mask)


def unet_calls(pipe):
    """Forward hook on the UNet: the batch size of every call (2 with CFG, 1 without)."""
    calls = []
    return calls, pipe.unet.register_forward_hook(lambda m, i, o: calls.append(i[0].shape[0]))


def test_registry_entry():
    spec = MODELS["lcm-lora-sd15"]
    assert spec.hub_id == "latent-consistency/lcm-lora-sdv1-5" and spec.licence == "openrail++"
    assert spec.size_text == "~135 MB" and LORA_WEIGHTS in spec.extra_files and spec.stage == "single"


def test_fast_stage_runs_four_lcm_steps_without_cfg(tiny, tmp_path):
    clear_cache()
    job = JobDir.create(
        tmp_path / "job",
        {"prompt": "a mouse", "seed": 2, "models": {"dir": str(tiny)}, "single": {"preset": "fast", "resolution": 128}},
    )
    write_depth_png(job.path("render/depth_start.png"), box_depth(512))
    pipe = sv.load_single_view_pipeline({"dir": str(tiny)}, "cpu", preset="fast")
    calls, hook = unet_calls(pipe)
    try:
        assert run_stages(job, ["single"]) == {"single": "ran"}
    finally:
        hook.remove()
    info = job.data["stages"]["single"]["info"]
    assert info["preset"] == "fast" and info["timesteps"] == 4
    assert calls == [1, 1, 1, 1]  # guidance 1: one UNet pass per step, no unconditional half
    assert type(pipe.scheduler).__name__ == "LCMScheduler"
    assert job.path("single/image.png").is_file()


def test_lora_is_on_for_fast_and_exactly_off_for_standard(tiny):
    """The LoRA changes the UNet; switched off, the shared pipeline gives the LoRA-free pipeline's image
    bit for bit, also after a fast run (its scheduler config does not leak into the standard run)."""
    clear_cache()
    depth = box_depth()
    std = single.SingleViewParams(prompt="a mouse", steps=2, resolution=128, seed=4)
    base = sv.generate(sv.load_single_view_pipeline({"dir": str(tiny)}, "cpu"), depth, std)
    clear_cache()
    pipe = sv.load_single_view_pipeline({"dir": str(tiny)}, "cpu", preset="fast")
    assert sv.load_single_view_pipeline({"dir": str(tiny)}, "cpu") is pipe  # one copy of SD 1.5 for both presets
    fast = single.SingleViewParams(prompt="a mouse", resolution=128, seed=4, preset="fast")
    sv.generate(pipe, depth, fast)
    np.testing.assert_array_equal(sv.generate(pipe, depth, std), base)

    x = torch.randn(1, 4, 16, 16, generator=torch.Generator().manual_seed(0))
    text = torch.randn(1, 77, 32, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        pipe.enable_lora()
        on = pipe.unet(x, 500, text).sample
        pipe.disable_lora()
        off = pipe.unet(x, 500, text).sample
    assert (on - off).abs().mean() > 1e-3 * off.abs().mean()
    clear_cache()


def test_standard_pipeline_refuses_the_fast_preset(tiny):
    clear_cache()
    pipe = sv.load_single_view_pipeline({"dir": str(tiny)}, "cpu")
    with pytest.raises(ModelError, match="LCM-LoRA"):
        sv.generate(pipe, box_depth(), single.SingleViewParams(prompt="a", resolution=128, preset="fast"))
    clear_cache()


def test_missing_lora_names_the_model(tiny, tmp_path, offline):
    models = tmp_path / "models"
    for name in ("sd15", "controlnet-depth"):
        shutil.copytree(tiny / name, models / name)
    clear_cache()
    with pytest.raises(ModelError) as e:
        sv.load_single_view_pipeline({"dir": str(models)}, "cpu", preset="fast")
    assert "'lcm-lora-sd15'" in e.value.message and "latent-consistency/lcm-lora-sdv1-5" in e.value.message
    assert "meshrefine models download lcm-lora-sd15" in e.value.hint


def test_damaged_lora_is_refused(tiny, tmp_path, offline):
    models = tmp_path / "models"
    shutil.copytree(tiny, models)
    file = models / "lcm-lora-sd15" / LORA_WEIGHTS
    file.write_bytes(file.read_bytes()[:100])
    clear_cache()
    with pytest.raises(ModelError, match="corrupt or truncated") as e:
        sv.load_single_view_pipeline({"dir": str(models)}, "cpu", preset="fast")
    assert str(file) in e.value.message


def test_lora_for_another_unet_is_refused(tiny, tmp_path, offline):
    """A LoRA made for other layer sizes (another base model) is a ModelError naming the file."""
    from diffusers import UNet2DConditionModel

    models = tmp_path / "models"
    for name in ("sd15", "controlnet-depth"):
        shutil.copytree(tiny / name, models / name)
    other = UNet2DConditionModel.from_pretrained(str(tiny / "sd15"), subfolder="unet")
    cfg = {**other.config, "block_out_channels": (24, 48), "norm_num_groups": 8}
    UNet2DConditionModel.from_config(cfg).save_pretrained(tmp_path / "other" / "unet")
    save_tiny_lora(models / "lcm-lora-sd15", tmp_path / "other")
    clear_cache()
    with pytest.raises(ModelError) as e:
        sv.load_single_view_pipeline({"dir": str(models)}, "cpu", preset="fast")
    assert str(models / "lcm-lora-sd15" / LORA_WEIGHTS) in e.value.message
    clear_cache()


def test_bad_preset_is_an_input_error():
    with pytest.raises(InputError, match="preset"):
        single.SingleViewParams.from_params({"preset": "turbo"}, {"prompt": "a mouse"})
    with pytest.raises(InputError, match="preset"):
        sv.load_single_view_pipeline({}, "cpu", preset="turbo")
