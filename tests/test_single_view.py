"""Stage 1 (SD 1.5 + depth ControlNet) end to end on tiny random models loaded from a models folder."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from sam_oracle import HalfPlaneOracle

from meshrefine_core.job.errors import Cancelled, InputError, ModelError
from meshrefine_core.job.folder import JobDir
from meshrefine_core.job.images import depth_to_control, read_depth_png, read_mask_png, read_rgb_png, write_depth_png
from meshrefine_core.job.progress import CancelToken
from meshrefine_core.job.runner import run_stages
from meshrefine_core.models.loading import clear_cache
from meshrefine_core.pipelines import single_view as sv
from meshrefine_core.pipelines.control import control_steps
from meshrefine_core.stages import single
from meshrefine_core.testing.tiny_sd import shared_tiny_models


@pytest.fixture(scope="module")
def tiny():
    return shared_tiny_models()


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see conftest


def sphere_depth(res: int = 512, radius: float = 0.3) -> np.ndarray:
    """Control depth of a sphere in front of the camera: near = white, background 0."""
    yy, xx = (np.mgrid[:res, :res] + 0.5) / res - 0.5
    r2 = (xx**2 + yy**2) / radius**2
    mask = r2 < 1.0
    return depth_to_control(2.0 - radius * np.sqrt(np.clip(1.0 - r2, 0.0, 1.0)), mask)


def make_job(root, models_dir, **single):
    job = JobDir.create(
        root,
        {
            "prompt": "a cute mouse",
            "seed": 3,
            "models": {"dir": str(models_dir)},
            "single": {"steps": 3, "resolution": 128, **single},
        },
    )
    write_depth_png(job.path("render/depth_start.png"), sphere_depth())
    return job


@pytest.fixture(scope="module")
def pipe(tiny):
    return sv.load_single_view_pipeline({"dir": str(tiny)}, "cpu")


def count_control_calls(pipe):
    """Forward hook on the ControlNet's first layer: counts the steps where the ControlNet really runs."""
    calls = []
    h = pipe.controlnet.conv_in.register_forward_hook(lambda m, i, o: calls.append(i[0].shape[0]))
    return calls, h


def test_stage_end_to_end_writes_job_files(tiny, tmp_path):
    job = make_job(tmp_path / "job", tiny, resolution=512, steps=2, mask="silhouette")
    events = []
    assert run_stages(job, ["single"], progress=events.append) == {"single": "ran"}
    rgb, alpha = read_rgb_png(job.path("single/image.png"))
    assert rgb.shape == (512, 512, 3) and np.all(alpha == 1.0)
    assert 0.0 <= rgb.min() and rgb.max() <= 1.0 and rgb.std() > 0.01  # an image, not a constant
    mask = read_mask_png(job.path("single/mask.png"))
    assert mask.shape == (512, 512) and set(np.unique(mask)) <= {0.0, 1.0}
    sil = sphere_depth() > 0
    assert mask[sil].all() and mask.sum() > sil.sum()  # the silhouette, dilated
    steps = [e.step for e in events if e.message == "denoising"]
    assert steps == [1, 2] and all(e.stage == "single" for e in events)
    assert events[-1].preview and events[-1].preview.endswith("single/image.png")
    job.reload()
    rec = job.data["stages"]["single"]
    assert rec["status"] == "done" and rec["info"]["mask_method"] == "silhouette"
    assert rec["info"]["params"]["prompt"] == "a cute mouse" and rec["info"]["timesteps"] == 2
    assert job.stage_times()["single"] > 0
    # unchanged inputs: skipped; a changed parameter reruns
    assert run_stages(job, ["single"]) == {"single": "skipped"}
    job.update_params({"single": {"control_fraction": 0.5}})
    assert run_stages(job, ["single"]) == {"single": "ran"}


def test_seed_determinism(pipe):
    depth = sphere_depth(128)
    p = single.SingleViewParams(prompt="a cute mouse", seed=7, steps=2, resolution=128)
    a, b = sv.generate(pipe, depth, p), sv.generate(pipe, depth, p)
    assert a.shape == (128, 128, 3) and a.dtype == np.float32
    assert np.array_equal(a, b)
    c = sv.generate(pipe, depth, single.SingleViewParams(prompt="a cute mouse", seed=8, steps=2, resolution=128))
    assert np.abs(a - c).mean() > 1e-3


@pytest.mark.parametrize("fraction", [0.0, 0.5, 0.75, 1.0])
def test_control_fraction_is_honoured(pipe, fraction):
    """The ControlNet runs on exactly the first ⌊fraction·n⌋ steps (diffusers' control_guidance_end rule)."""
    steps = 4
    calls, h = count_control_calls(pipe)
    try:
        sv.generate(
            pipe,
            sphere_depth(128),
            single.SingleViewParams(prompt="a mouse", steps=steps, resolution=128, control_fraction=fraction),
        )
    finally:
        h.remove()
    expected = control_steps(steps, fraction)
    assert len(calls) == sum(expected) == int(fraction * steps)
    assert all(b == 2 for b in calls)  # one call per step, on the CFG batch (uncond + cond)
    assert expected == [i < int(fraction * steps) for i in range(steps)]


def test_skipping_equals_diffusers_zero_scale(tiny, pipe):
    """Skipping the ControlNet off-schedule gives diffusers' own result (it multiplies by 0 instead)."""
    from diffusers import ControlNetModel

    p = single.SingleViewParams(prompt="a mouse", steps=4, resolution=128, control_fraction=0.5, seed=1)
    ours = sv.generate(pipe, sphere_depth(128), p)
    plain = ControlNetModel.from_pretrained(str(tiny / "controlnet-depth"))
    orig = pipe.controlnet
    pipe.controlnet = plain
    try:
        calls, h = count_control_calls(pipe)
        theirs = sv.generate(pipe, sphere_depth(128), p)
        h.remove()
    finally:
        pipe.controlnet = orig
    assert len(calls) == 4  # diffusers calls it on every step
    np.testing.assert_allclose(ours, theirs, atol=1e-5)
    # and the control does change the image
    free = sv.generate(pipe, sphere_depth(128), single.SingleViewParams(**{**p.__dict__, "control_fraction": 0.0}))
    assert np.abs(free - ours).mean() > 1e-3


def test_reduced_precision_and_memory_options(tiny, pipe):
    """models.dtype and the memory options reach the pipeline (bfloat16 runs on the CPU; CUDA float16 is the
    automatic choice on a GPU), and the bfloat16 image is the float32 one up to bfloat16's rounding: on the tiny
    models mean |Δ| ≈ 0.003, max ≈ 0.045 (bounds 0.01 and 0.1; another seed differs by ≈ 0.17 on average)."""
    p = sv.load_single_view_pipeline(
        {"dir": str(tiny), "dtype": "bfloat16", "attention_slicing": True, "vae_tiling": True}, "cpu"
    )
    assert p.unet.dtype == torch.bfloat16 and p.controlnet.dtype == torch.bfloat16 and p.vae.use_tiling
    assert pipe.unet.dtype == torch.float32
    params = single.SingleViewParams(prompt="a mouse", steps=2, resolution=128, seed=5)
    low, full = sv.generate(p, sphere_depth(128), params), sv.generate(pipe, sphere_depth(128), params)
    diff = np.abs(low - full)
    assert diff.mean() < 0.01 and diff.max() < 0.1, (diff.mean(), diff.max())
    assert diff.mean() > 1e-4  # not the float32 computation again
    clear_cache()


def test_stage_models_share_the_process_cache(tiny):
    """The single stage's pipeline and SAM (also the masks stage's) load once per process, until clear_cache()."""
    from meshrefine_core.pipelines.masks import load_sam

    clear_cache()
    pipe, sam = sv.load_single_view_pipeline({"dir": str(tiny)}, "cpu"), load_sam("sam", {"dir": str(tiny)}, "cpu")
    assert sv.load_single_view_pipeline({"dir": str(tiny)}, "cpu") is pipe
    assert load_sam("sam", {"dir": str(tiny)}, "cpu") is sam
    clear_cache()
    assert load_sam("sam", {"dir": str(tiny)}, "cpu") is not sam


def test_cancel_inside_denoising(tiny, tmp_path):
    job = make_job(tmp_path / "job", tiny, steps=5)
    token = CancelToken()
    seen = []

    def progress(ev):
        seen.append(ev.step)
        if ev.message == "denoising" and ev.step == 2:
            token.cancel()

    with pytest.raises(Cancelled):
        run_stages(job, ["single"], progress=progress, cancel=token)
    assert max(seen) == 2  # stopped at the next step's callback
    job.reload()
    assert job.data["stages"]["single"]["status"] == "cancelled"
    assert not job.path("single/image.png").exists()


def test_mask_auto_without_sam_is_reported(tiny, tmp_path, monkeypatch):
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hf"))
    models = tmp_path / "models"
    for name in ("sd15", "controlnet-depth"):
        shutil.copytree(tiny / name, models / name)
    job = make_job(tmp_path / "job", models)
    logs = []
    run_stages(job, ["single"], log=logs.append)
    info = json.loads(job.path("job.json").read_text())["stages"]["single"]["info"]
    assert info["mask_method"] == "silhouette" and info["mask_fallback"] is True
    assert "'sam'" in info["mask_fallback_reason"]
    assert any("FALLBACK" in m for m in logs)


@pytest.mark.parametrize("x0, used", [(80.0, True), (56.0, False)])
def test_mask_with_sam_takes_sams_mask(tiny, tmp_path, monkeypatch, x0, used):
    """SAM's mask (an oracle decoder's: exactly the pixels left of column x0) is kept within the box and the
    silhouette dilated by 4% of the frame, and recorded as ``sam``; when it overlaps the silhouette with
    IoU < min_sam_iou (x0 = 56: 0.38), the dilated silhouette is used instead and the fallback is recorded."""
    from meshrefine_core.pipelines import masks

    oracles = []

    def load_sam_with_oracle(*a, **k):
        seg = real_load_sam(*a, **k)
        scale = seg.processor.image_processor.size["longest_edge"] / 128  # model input pixels per image pixel
        oracles.append(HalfPlaneOracle(seg.model, seg.processor, x0 * scale))
        return seg

    real_load_sam = masks.load_sam
    monkeypatch.setattr(masks, "load_sam", load_sam_with_oracle)
    job = make_job(tmp_path / "job", tiny, mask="sam")
    try:
        run_stages(job, ["single"])
    finally:
        for o in oracles:
            o.remove()
    assert len(oracles) == 1 and oracles[0].calls == 1  # SAM really ran, once
    info = json.loads(job.path("job.json").read_text())["stages"]["single"]["info"]
    got = read_mask_png(job.path("single/mask.png")) > 0.5
    depth = read_depth_png(job.path("render/depth_start.png"))
    sil = single.silhouette_mask(depth, 128)
    left = np.arange(128)[None, :] + 0.5 < x0
    box = masks.box_mask(masks.mask_box(sil, 0.05), sil.shape)
    expect = left & box & single.silhouette_mask(depth, 128, round(0.04 * 128))
    assert info["sam_iou"] == pytest.approx(masks.iou(expect, sil), abs=1e-4)
    if used:
        assert info["mask_method"] == "sam" and "mask_fallback" not in info and info["sam_score"] == 1.0
        np.testing.assert_array_equal(got, expect)
    else:
        assert info["mask_method"] == "silhouette" and info["mask_fallback"] is True and info["sam_iou"] < 0.5
        np.testing.assert_array_equal(got, single.silhouette_mask(depth, 128, single.SingleViewParams.mask_dilate_px))


def test_missing_weights_fail_clearly(tmp_path, monkeypatch):
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hf"))
    monkeypatch.delenv("MESHREFINE_MODELS_DIR", raising=False)
    clear_cache()
    job = make_job(tmp_path / "job", tmp_path / "nothing-here")
    with pytest.raises(ModelError) as e:
        run_stages(job, ["single"])
    # both models of the stage named (not just the first), with the total and one command for both
    assert "'sd15'" in e.value.message and "'controlnet-depth'" in e.value.message
    assert "~5.8 GB in all" in e.value.message  # 4.3 + 1.45
    assert "meshrefine models download sd15 controlnet-depth" in e.value.hint
    job.reload()
    assert job.data["stages"]["single"]["status"] == "failed"


def test_mismatched_controlnet_is_rejected(tiny, tmp_path):
    from diffusers import ControlNetModel, UNet2DConditionModel

    models = tmp_path / "models"
    shutil.copytree(tiny / "sd15", models / "sd15")
    unet = UNet2DConditionModel.from_pretrained(str(tiny / "sd15"), subfolder="unet")
    other = ControlNetModel.from_unet(unet, conditioning_embedding_out_channels=(4, 8, 8, 16))
    other.register_to_config(cross_attention_dim=64)
    other.save_pretrained(models / "controlnet-depth")
    clear_cache()
    with pytest.raises(ModelError) as e:
        sv.load_single_view_pipeline({"dir": str(models)}, "cpu")
    assert (
        str(models / "controlnet-depth" / "config.json") in e.value.message and "cross_attention_dim" in e.value.message
    )


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"control_fraction": 1.5}, "control_fraction"),
        ({"steps": 0}, "steps"),
        ({"resolution": 500}, "resolution"),
        ({"stepz": 3}, "unknown"),
        ({"prompt": "  "}, "no prompt"),
        ({"mask": "magic"}, "mask"),
    ],
)
def test_bad_parameters(bad, match):
    with pytest.raises(InputError, match=match):
        single.SingleViewParams.from_params(bad, {"prompt": "a mouse"})


def test_empty_depth_is_an_input_error(tiny, tmp_path):
    job = make_job(tmp_path / "job", tiny)
    write_depth_png(job.path("render/depth_start.png"), np.zeros((512, 512)))
    with pytest.raises(InputError, match="empty"):
        run_stages(job, ["single"])


def test_control_tensor_and_silhouette():
    d = sphere_depth(512)
    t = sv.control_tensor(d, 128)
    assert t.shape == (1, 3, 128, 128) and t.dtype == torch.float32
    assert float(t.min()) >= 0.0 and abs(float(t.max()) - 1.0) < 0.01
    assert torch.equal(t[:, 0], t[:, 2])
    sil = single.silhouette_mask(d, 128)
    assert abs(sil.mean() - np.pi * 0.3**2) < 0.01
    assert single.silhouette_mask(d, 128, 3).sum() > sil.sum()


def count_text_encoder_calls(pipe):
    """Forward hook on the CLIP text encoder: one entry per pass (a prompt or a negative prompt)."""
    calls = []
    h = pipe.text_encoder.register_forward_hook(lambda m, i, o: calls.append(1))
    return calls, h


def test_prompt_embeddings_are_encoded_once_per_text(tiny):
    """A retry with the same prompts (another seed, other steps) skips the text encoder; a new prompt
    encodes that prompt only; the kept embeddings are diffusers' own; a reloaded pipeline starts empty."""
    clear_cache()
    pipe = sv.load_single_view_pipeline({"dir": str(tiny)}, "cpu")
    depth = sphere_depth(128)
    p = single.SingleViewParams(prompt="a cute mouse", negative_prompt="blurry", seed=1, steps=2, resolution=128)
    calls, h = count_text_encoder_calls(pipe)
    try:
        first = sv.generate(pipe, depth, p)
        assert len(calls) == 2  # the prompt and the negative prompt
        again = sv.generate(pipe, depth, single.SingleViewParams(**{**p.__dict__, "seed": 2, "steps": 3}))
        assert len(calls) == 2 and np.abs(first - again).mean() > 1e-3
        assert np.array_equal(sv.generate(pipe, depth, p), first)
        assert len(calls) == 2
        sv.generate(pipe, depth, single.SingleViewParams(**{**p.__dict__, "prompt": "a cat"}))
        assert len(calls) == 3  # the new prompt; the negative prompt is kept
        sv.generate(pipe, depth, single.SingleViewParams(**{**p.__dict__, "negative_prompt": "dark"}))
        assert len(calls) == 4
    finally:
        h.remove()
    with torch.no_grad():
        pos, neg = pipe.encode_prompt("a cute mouse", "cpu", 1, True, "blurry")
    assert torch.equal(sv.text_embeddings(pipe, "a cute mouse", "cpu"), pos)
    assert torch.equal(sv.text_embeddings(pipe, "blurry", "cpu"), neg)
    with torch.no_grad():
        _, empty = pipe.encode_prompt("a cute mouse", "cpu", 1, True, None)  # no negative prompt: ""
    assert torch.equal(sv.text_embeddings(pipe, "", "cpu"), empty)
    clear_cache()
    fresh = sv.load_single_view_pipeline({"dir": str(tiny)}, "cpu")
    assert fresh is not pipe
    calls, h = count_text_encoder_calls(fresh)
    try:
        assert np.array_equal(sv.generate(fresh, depth, p), first)
        assert len(calls) == 2  # nothing was carried over from the released pipeline
    finally:
        h.remove()
    clear_cache()


def test_fast_preset_encodes_no_negative_prompt(tiny):
    """Guidance 1 (the fast preset's default) runs no classifier-free guidance: one text-encoder pass."""
    pipe = sv.load_single_view_pipeline({"dir": str(tiny)}, "cpu")
    assert not sv.uses_cfg(pipe, 1.0) and sv.uses_cfg(pipe, 7.5)
    calls, h = count_text_encoder_calls(pipe)
    try:
        p = single.SingleViewParams(prompt="a red fox", negative_prompt="blurry", steps=2, resolution=128)
        sv.generate(pipe, sphere_depth(128), single.SingleViewParams(**{**p.__dict__, "guidance_scale": 1.0}))
        assert len(calls) == 1
    finally:
        h.remove()
