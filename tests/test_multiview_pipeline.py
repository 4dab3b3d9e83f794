"""Multi-view pipeline end to end on tiny random models, saved (in this project's layout and in the
hub repo's own, tests/data/wonder3d_hub_layout) and loaded back through the product's loaders."""

from __future__ import annotations

import json
import os
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from diffusers import DDIMScheduler
from PIL import Image

from meshrefine_core.job.errors import Cancelled, InputError, ModelError
from meshrefine_core.job.images import read_normal_png, read_rgb_png
from meshrefine_core.job.progress import CancelToken
from meshrefine_core.models.mv_controlnet import MVControlNetModel, control_images_from_normals
from meshrefine_core.models.wonder3d_unet import UNetMV2DConditionModel
from meshrefine_core.pipelines import structural_guidance as sg
from meshrefine_core.pipelines.control import control_steps
from meshrefine_core.pipelines.multiview import (
    Wonder3DMVPipeline,
    as_pil_clip_processor,
    load_multiview_pipeline,
    pil_clip_processor_class,
    prepare_condition_image,
)
from meshrefine_core.stages.multiview import write_multiview
from meshrefine_core.testing.wonder3d_tiny import (
    HUB_LEGACY_UNET_KEYS,
    make_tiny_wonder3d,
    make_tiny_wonder3d_hub,
    tiny_clip,
    tiny_scheduler,
    tiny_unet,
    tiny_vae,
)

STEPS = 4
HUB_LAYOUT = Path(__file__).parent / "data" / "wonder3d_hub_layout"  # the hub repo's own files (see its README)
CLIP_MEAN, CLIP_STD = (0.48145466, 0.4578275, 0.40821073), (0.26862954, 0.26130258, 0.27577711)


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see conftest


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return make_tiny_wonder3d(tmp_path_factory.mktemp("w3d") / "wonder3d", controlnet=True)


@pytest.fixture(scope="module")
def pipe(folder):
    return Wonder3DMVPipeline.from_pretrained(folder)


@pytest.fixture(scope="module")
def pipe_no_cn(folder):
    return Wonder3DMVPipeline.from_pretrained(folder, controlnet=False)


def _sphere(size=256):
    """Coarse renders: a sphere's normals (start-view frame) in a disc mask, the same for every view."""
    c = (np.arange(size) + 0.5) / size * 2 - 1
    x, y = np.meshgrid(c, -c)
    r2 = x**2 + y**2
    mask = (r2 < 0.6**2).astype(np.float32)
    z = np.sqrt(np.clip(0.6**2 - r2, 0, None)) / 0.6
    n = np.stack([x / 0.6, y / 0.6, z], -1) * mask[..., None] + np.array([0, 0, 1.0]) * (1 - mask[..., None])
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return np.repeat(n[None], 6, 0).astype(np.float32), np.repeat(mask[None], 6, 0)


@pytest.fixture(scope="module")
def inputs():
    img = np.zeros((512, 512, 4), np.float32)
    img[128:384, 160:352] = (0.8, 0.3, 0.1, 1.0)  # an orange box on a transparent background
    normals, masks = _sphere()
    return img, normals, masks


@pytest.fixture(scope="module")
def plain(pipe, inputs):
    img, _, _ = inputs
    return pipe(img, num_inference_steps=STEPS, seed=1, control_mode="none")


def test_folder_layout_and_loading(folder, pipe):
    for sub in ("unet", "vae", "image_encoder", "feature_extractor", "scheduler", "controlnet"):
        assert (folder / sub).is_dir(), sub
    index = json.loads((folder / "model_index.json").read_text())
    assert index["_class_name"] == "Wonder3DMVPipeline"
    assert index["unet"] == ["meshrefine_core.models.wonder3d_unet", "UNetMV2DConditionModel"]
    assert isinstance(pipe.unet, UNetMV2DConditionModel) and isinstance(pipe.controlnet, MVControlNetModel)
    assert pipe.vae_scale_factor == 32 and pipe.unet.config.sample_size * pipe.vae_scale_factor == 256
    assert pipe.scheduler.__class__.__name__ == "DDIMScheduler"


def test_output_shapes_ranges_and_determinism(pipe, inputs, plain):
    img, _, _ = inputs
    out = plain
    assert out.normals.shape == out.rgb.shape == out.normal_images.shape == (6, 256, 256, 3)
    assert out.normals.dtype == np.float32 and out.rgb.dtype == np.float32
    assert out.rgb.min() >= 0 and out.rgb.max() <= 1
    lengths = np.linalg.norm(out.normals, axis=-1)
    assert np.allclose(lengths[lengths > 0], 1, atol=1e-5)
    assert out.control_mode == "none" and out.controlled_steps == [] and len(out.timesteps) == STEPS
    again = pipe(img, num_inference_steps=STEPS, seed=1, control_mode="none")
    np.testing.assert_array_equal(again.rgb, out.rgb)
    np.testing.assert_array_equal(again.normals, out.normals)
    other = pipe(img, num_inference_steps=STEPS, seed=2, control_mode="none")
    assert np.abs(other.rgb - out.rgb).max() > 1e-3


def test_cfg_batch_order(pipe, inputs):
    """[norm_uc, norm_c, rgb_uc, rgb_c]: zero CLIP embedding and zero latents for uc, shared noisy latents."""
    img, _, _ = inputs
    seen = []
    h = pipe.unet.register_forward_pre_hook(lambda m, a: seen.append([x.clone() for x in a[:4] if torch.is_tensor(x)]))
    try:
        pipe(img, num_inference_steps=1, seed=0, guidance_scale=3.0, control_mode="none")
        pipe(img, num_inference_steps=1, seed=0, guidance_scale=1.0, control_mode="none")
    finally:
        h.remove()
    (x, _, ehs, labels), (x1, _, ehs1, labels1) = seen
    assert x.shape[0] == 24 and x1.shape[0] == 12
    blocks = lambda t: t.split(6)  # noqa: E731
    norm_uc, norm_c, rgb_uc, rgb_c = blocks(x)
    assert not norm_uc[:, 4:].any() and not rgb_uc[:, 4:].any()  # zero condition latents
    assert norm_c[:, 4:].abs().sum() > 0 and torch.equal(norm_c[:, 4:], rgb_c[:, 4:])
    torch.testing.assert_close(norm_uc[:, :4], norm_c[:, :4])  # same noisy latents for both branches
    torch.testing.assert_close(rgb_uc[:, :4], rgb_c[:, :4])
    e = blocks(ehs)
    assert not e[0].any() and not e[2].any() and e[1].abs().sum() > 0 and torch.equal(e[1], e[3])
    assert ehs.shape[1:] == (1, 32)  # one CLIP token
    lab = blocks(labels)
    assert torch.equal(lab[0], lab[1]) and torch.equal(lab[2], lab[3])
    assert (lab[0][:, 3] > 0.8).all() and (lab[2][:, 4] > 0.8).all()  # sin(1) of the task one-hot
    torch.testing.assert_close(x1[:6, 4:], norm_c[:, 4:])
    torch.testing.assert_close(labels1, torch.cat([lab[0], lab[2]]))


def _count_calls(module):
    calls = []
    hook = module.register_forward_pre_hook(lambda m, a: calls.append(int(a[1])))
    return calls, hook


@pytest.mark.parametrize("fraction,expected", [(0.5, 2), (0.6, 2), (0.74, 2), (0.75, 3), (1.0, 4), (0.0, 0)])
def test_control_steps(fraction, expected):
    """diffusers' control_guidance_end rule (pipelines/control.py, shared with stage 1): the first ⌊f·n⌋ steps."""
    assert control_steps(4, fraction) == [i < expected for i in range(4)]
    with pytest.raises(InputError, match="control fraction"):
        control_steps(4, fraction + 1.01)


def test_controlnet_called_on_expected_steps(pipe, inputs, plain):
    img, normals, masks = inputs
    calls, hook = _count_calls(pipe.controlnet)
    try:
        out = pipe(
            img, coarse_normals=normals, coarse_masks=masks, num_inference_steps=STEPS, seed=1, control_fraction=0.6
        )  # floor(2.4) = 2 steps
        first = list(calls)
        calls.clear()
        zero = pipe(
            img,
            coarse_normals=normals,
            coarse_masks=masks,
            num_inference_steps=STEPS,
            seed=1,
            control_fraction=0.0,
            control_mode="controlnet",
        )
    finally:
        hook.remove()
    assert out.control_mode == "controlnet"
    assert out.controlled_steps == [0, 1] and first == out.timesteps[:2]
    assert calls == [] and zero.controlled_steps == []
    np.testing.assert_array_equal(zero.rgb, plain.rgb)  # 0 % control reduces to plain Wonder3D
    assert np.abs(out.normals - plain.normals).max() > 1e-3  # the (randomised) control acts


def test_zero_initialised_controlnet_changes_nothing(pipe, inputs, plain):
    img, normals, masks = inputs
    fresh = MVControlNetModel.from_unet(pipe.unet)
    p = Wonder3DMVPipeline(
        unet=pipe.unet,
        vae=pipe.vae,
        image_encoder=pipe.image_encoder,
        feature_extractor=pipe.feature_extractor,
        scheduler=pipe.scheduler,
        controlnet=fresh,
    )
    out = p(img, coarse_normals=normals, coarse_masks=masks, num_inference_steps=STEPS, seed=1, control_fraction=1.0)
    assert out.controlled_steps == list(range(STEPS))
    np.testing.assert_allclose(out.rgb, plain.rgb, atol=1e-6)


def test_guidance_applied_on_expected_steps_and_pulls_toward_reference(pipe_no_cn, inputs):
    img, normals, masks = inputs
    applied = []
    original = sg.StructuralGuidance.apply

    def spy(self, latents, t, generator=None):
        applied.append(int(t))
        return original(self, latents, t, generator)

    events = []
    sg.StructuralGuidance.apply = spy
    try:
        out = pipe_no_cn(
            img,
            coarse_normals=normals,
            coarse_masks=masks,
            num_inference_steps=STEPS,
            seed=1,
            control_fraction=0.5,
            progress=events.append,
            return_latents=True,
        )
        full = pipe_no_cn(
            img,
            coarse_normals=normals,
            coarse_masks=masks,
            num_inference_steps=STEPS,
            seed=1,
            control_fraction=1.0,
            return_latents=True,
        )
    finally:
        sg.StructuralGuidance.apply = original
    none = pipe_no_cn(img, num_inference_steps=STEPS, seed=1, return_latents=True)
    assert out.control_mode == "guidance" and any("structural guidance" in n for n in out.notes)
    assert out.controlled_steps == [0, 1]
    assert applied[:2] == out.timesteps[:2] and applied[2:] == full.timesteps
    assert [e.data["controlled"] for e in events if e.step > 0] == [True, True, False, False]
    assert any("ControlNet" in e.message for e in events if e.step == 0)
    # the low band of the final normal latents moves to the reference's
    ref = sg.encode_images(pipe_no_cn.vae, control_images_from_normals(normals, masks))
    lp = lambda z: sg.lowpass(z, 4)  # noqa: E731

    def err(o):
        return (lp(o.latents[:6]) - lp(ref)).norm().item()

    assert err(full) < 0.5 * err(none)
    assert err(full) < err(out) < err(none)


def test_lowpass_is_a_projection_and_replacement_exact_on_the_low_band():
    g = torch.Generator().manual_seed(0)
    x, ref = torch.randn(6, 4, 32, 32, generator=g), torch.randn(6, 4, 32, 32, generator=g)
    lp = lambda z: sg.lowpass(z, 4)  # noqa: E731
    torch.testing.assert_close(lp(lp(x)), lp(x), atol=1e-5, rtol=0)  # idempotent
    torch.testing.assert_close(lp(torch.full_like(x, 0.3)), torch.full_like(x, 0.3), atol=1e-6, rtol=0)
    # orthogonal: <lp(x), ref - lp(ref)> = 0
    assert abs((lp(x) * (ref - lp(ref))).sum().item()) < 1e-2

    # DCT-II basis images: frequencies 0..7 per axis are kept (32 / 4), 8 and above removed
    def basis(ky, kx):
        c = lambda k: torch.cos(torch.pi * k * (torch.arange(32) + 0.5) / 32)  # noqa: E731
        return (c(ky)[:, None] * c(kx)[None, :]).expand(1, 1, 32, 32)

    for ky, kx in [(1, 0), (7, 3), (0, 7)]:
        torch.testing.assert_close(lp(basis(ky, kx)), basis(ky, kx), atol=1e-5, rtol=0)
    for ky, kx in [(8, 0), (2, 8), (31, 31)]:
        assert lp(basis(ky, kx)).abs().max() < 1e-5
    y = sg.replace_low_frequency(x, ref, 4)
    torch.testing.assert_close(lp(y), lp(ref), atol=1e-5, rtol=0)  # low band = the reference's
    torch.testing.assert_close(y - lp(y), x - lp(x), atol=1e-5, rtol=0)  # high band kept
    torch.testing.assert_close(sg.replace_low_frequency(x, ref, 4, weight=0.0), x)


def _ddim_timesteps(scheduler_folder, steps: int) -> list[int]:
    """The expected schedule: diffusers' own DDIMScheduler.set_timesteps on the folder's config."""
    sched = DDIMScheduler.from_pretrained(scheduler_folder)
    sched.set_timesteps(steps)
    return [int(t) for t in sched.timesteps]


def test_sdedit_start(pipe_no_cn, inputs, folder):
    img, normals, masks = inputs
    params = sg.StructuralGuidanceParams(sdedit_strength=0.5)
    out = pipe_no_cn(
        img,
        coarse_normals=normals,
        coarse_masks=masks,
        num_inference_steps=STEPS,
        seed=1,
        control_fraction=0.5,
        guidance=params,
    )
    full_schedule = _ddim_timesteps(folder / "scheduler", STEPS)
    assert len(full_schedule) == STEPS
    assert out.timesteps == full_schedule[2:]
    assert out.controlled_steps == [0]  # floor(0.5 · 2 executed steps)
    assert any("SDEdit" in n for n in out.notes)
    assert sg.sdedit_start_index(50, 0.8) == 10 and sg.sdedit_start_index(50, None) == 0


def test_progress_and_cancel(pipe, inputs):
    img, _, _ = inputs
    token = CancelToken()
    events = []

    def on_event(e):
        events.append(e)
        if e.step == 2:
            token.cancel()

    with pytest.raises(Cancelled):
        pipe(img, num_inference_steps=STEPS, seed=0, control_mode="none", progress=on_event, cancel=token)
    assert [e.step for e in events] == [1, 2]
    assert all(e.stage == "multiview" and e.total == STEPS for e in events)


def test_write_multiview(plain, inputs, tmp_path):
    _, _, masks = inputs
    written = write_multiview(tmp_path, plain, masks)
    names = sorted(p.name for p in (tmp_path / "multiview").iterdir())
    assert names == sorted([f"normal_{i:02d}.png" for i in range(6)] + [f"rgb_{i:02d}.png" for i in range(6)])
    assert len(written) == 12
    n, a = read_normal_png(tmp_path / "multiview" / "normal_03.png")
    assert n.shape == (256, 256, 3)
    fg = masks[3] > 0.5
    assert np.abs(n[fg] - plain.normals[3][fg]).max() < 0.02
    np.testing.assert_allclose(a, masks[3], atol=1 / 255)
    rgb, alpha = read_rgb_png(tmp_path / "multiview" / "rgb_03.png")
    assert np.abs(rgb - plain.rgb[3]).max() <= 0.5 / 255 + 1e-6 and (alpha == 1).all()
    write_multiview(tmp_path / "nomask", plain)
    _, a = read_normal_png(tmp_path / "nomask" / "multiview" / "normal_00.png")
    assert (a == 1).all()
    with pytest.raises(InputError):
        write_multiview(tmp_path, plain, masks[:, :128])


def test_prepare_condition_image():
    img = np.zeros((512, 512, 4), np.float32)
    img[100:200, 300:400] = (0.0, 0.0, 1.0, 1.0)
    pil = prepare_condition_image(img)
    a = np.asarray(pil)
    assert pil.size == (256, 256) and pil.mode == "RGB"
    assert tuple(a[0, 0]) == (255, 255, 255)  # transparent → white
    assert tuple(a[75, 175]) == (0, 0, 255)  # resized, not re-cropped: the box stays at half its coordinates
    blue = (a[..., 2] > 128) & (a[..., 0] < 128)
    rows, cols = np.nonzero(blue)
    assert abs(rows.min() - 50) <= 1 and abs(rows.max() - 99) <= 1 and abs(cols.min() - 150) <= 1
    rgb = np.full((256, 256, 3), 0.2, np.float32)
    mask = np.zeros((256, 256), np.float32)
    a2 = np.asarray(prepare_condition_image(rgb, mask))
    assert (a2 == 255).all()  # the mask removes the background
    with pytest.raises(InputError):
        prepare_condition_image(np.zeros((256, 200, 3)))


def test_bad_inputs(pipe, pipe_no_cn, inputs):
    img, normals, masks = inputs
    with pytest.raises(InputError, match="coarse_normals"):
        pipe(img, coarse_normals=normals[:5], num_inference_steps=1)
    with pytest.raises(InputError, match="coarse normal renders"):
        pipe(img, control_mode="guidance", num_inference_steps=1)
    with pytest.raises(InputError, match="no multi-view ControlNet"):
        pipe_no_cn(img, coarse_normals=normals, control_mode="controlnet", num_inference_steps=1)
    with pytest.raises(InputError, match="control fraction"):
        pipe(img, coarse_normals=normals, control_fraction=1.5, num_inference_steps=1)
    with pytest.raises(InputError, match="control mode"):
        pipe(img, control_mode="sometimes", num_inference_steps=1)


def test_corrupt_or_incomplete_folder(folder, tmp_path):
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(folder, broken)
    shutil.rmtree(broken / "vae")
    with pytest.raises(ModelError, match="vae"):
        Wonder3DMVPipeline.from_pretrained(broken)
    shutil.copytree(folder / "vae", broken / "vae")
    weights = broken / "unet" / "diffusion_pytorch_model.safetensors"
    weights.write_bytes(b"\0" * 64)
    with pytest.raises(ModelError, match=str(weights)):
        Wonder3DMVPipeline.from_pretrained(broken)
    shutil.copy(folder / "unet" / "diffusion_pytorch_model.safetensors", weights)
    # a VAE checkpoint with a tensor missing is refused (diffusers alone would fill it randomly)
    from safetensors.torch import load_file, save_file

    vae_file = broken / "vae" / "diffusion_pytorch_model.safetensors"
    sd = load_file(vae_file)
    sd.pop(sorted(sd)[0])
    save_file(sd, vae_file)
    with pytest.raises(ModelError, match="vae"):
        Wonder3DMVPipeline.from_pretrained(broken)


# --- the reference's arithmetic ------------------------------------------------------------


def _reference_condition(rgba_u8: np.ndarray) -> np.ndarray:
    """Wonder3D's condition image: float RGBA / 255 composited on white (SingleImageDataset), then
    torchvision's to_pil_image, which for a float tensor is ``mul(255).byte()``."""
    img = rgba_u8.astype(np.float32) / 255.0
    alpha = img[..., 3:4]
    composite = img[..., :3] * alpha + np.array([1.0, 1.0, 1.0], np.float32) * (1 - alpha)
    return torch.from_numpy(composite).permute(2, 0, 1).mul(255).byte().permute(1, 2, 0).numpy()


def test_condition_image_composite_truncates_like_the_reference():
    rng = np.random.default_rng(0)
    rgba = rng.integers(0, 256, (256, 256, 4), dtype=np.uint8)  # soft alpha everywhere
    want = _reference_condition(rgba)
    for given in (rgba, Image.fromarray(rgba, "RGBA"), rgba.astype(np.float32) / 255.0):
        np.testing.assert_array_equal(np.asarray(prepare_condition_image(given)), want)
    f = rgba.astype(np.float32) / 255.0
    rounded = np.floor((f[..., :3] * f[..., 3:] + (1 - f[..., 3:])) * 255 + 0.5)
    assert (rounded != want).mean() > 0.2  # rounding would move many soft-alpha pixels by one step


def test_guidance_combination_on_unet_output_and_scheduler_input(pipe, inputs, monkeypatch):
    """eps = uc + s·(c − uc) per domain, from the UNet's [norm_uc, norm_c, rgb_uc, rgb_c] output to the scheduler."""
    img, _, _ = inputs
    scale = 3.0
    unet_out, step_in = [], []
    hook = pipe.unet.register_forward_hook(lambda m, a, o: unet_out.append(o.sample.clone()))
    step = pipe.scheduler.step

    def spy(model_output, t, sample, **kw):
        step_in.append(model_output.clone())
        return step(model_output, t, sample, **kw)

    monkeypatch.setattr(pipe.scheduler, "step", spy)
    try:
        pipe(img, num_inference_steps=2, seed=0, guidance_scale=scale, control_mode="none")
    finally:
        hook.remove()
    assert len(unet_out) == len(step_in) == 2
    for eps, given in zip(unet_out, step_in):
        n_uc, n_c, r_uc, r_c = eps.split(6)
        assert (n_c - n_uc).abs().max() > 1e-3 and (r_c - r_uc).abs().max() > 1e-3  # the branches differ
        want = torch.cat([n_uc + scale * (n_c - n_uc), r_uc + scale * (r_c - r_uc)])
        assert given.shape == (12, 4, 8, 8)
        torch.testing.assert_close(given, want, atol=1e-6, rtol=1e-6)


def test_latents_argument(pipe, inputs):
    img, _, _ = inputs
    latents = torch.randn(12, 4, 8, 8, generator=torch.Generator().manual_seed(5))
    seen = []
    hook = pipe.unet.register_forward_pre_hook(lambda m, a: seen.append(a[0][:, :4].clone()))
    try:
        a = pipe(img, num_inference_steps=2, seed=0, latents=latents, eta=0.0, guidance_scale=1.0, control_mode="none")
        b = pipe(img, num_inference_steps=2, seed=9, latents=latents, eta=0.0, guidance_scale=1.0, control_mode="none")
    finally:
        hook.remove()
    torch.testing.assert_close(seen[0], latents * pipe.scheduler.init_noise_sigma, atol=0, rtol=0)
    np.testing.assert_array_equal(a.rgb, b.rgb)  # eta 0: the given latents alone decide the result
    c = pipe(img, num_inference_steps=2, seed=0, eta=0.0, guidance_scale=1.0, control_mode="none")
    assert np.abs(c.rgb - a.rgb).max() > 1e-3
    with pytest.raises(InputError, match="latents must be"):
        pipe(img, num_inference_steps=1, latents=latents[:6])


# --- the hub repo's own layout --------------------------------------------------------------


@pytest.fixture(scope="module")
def hub_folder(tmp_path_factory):
    return make_tiny_wonder3d_hub(tmp_path_factory.mktemp("hub") / "wonder3d-v1.0", HUB_LAYOUT, seed=0)


@pytest.fixture(scope="module")
def hub_pipe(hub_folder):
    return Wonder3DMVPipeline.from_pretrained(hub_folder)


def test_hub_layout_is_the_hub_repos(hub_folder):
    for rel in ("model_index.json", "scheduler/scheduler_config.json", "feature_extractor/preprocessor_config.json"):
        assert (hub_folder / rel).read_bytes() == (HUB_LAYOUT / rel).read_bytes(), rel
    index = json.loads((hub_folder / "model_index.json").read_text())
    assert index["_class_name"] == "MVDiffusionImagePipeline" and "controlnet" not in index
    assert index["unet"] == ["mvdiffusion.models.unet_mv2d_condition", "UNetMV2DConditionModel"]
    assert not list(hub_folder.rglob("*.safetensors"))
    for rel in (
        "unet/diffusion_pytorch_model.bin",
        "vae/diffusion_pytorch_model.bin",
        "image_encoder/pytorch_model.bin",
    ):
        sd = torch.load(hub_folder / rel, weights_only=True)
        assert {v.dtype for v in sd.values()} == {torch.float16}, rel
    cfg = json.loads((hub_folder / "unet" / "config.json").read_text())
    assert all(cfg[k] == v for k, v in HUB_LEGACY_UNET_KEYS.items())


def _hub_models_in_memory(seed=0):
    """The models make_tiny_wonder3d_hub saves, rounded to float16 as stored and back to float32."""
    encoder, _ = tiny_clip(seed, image_size=224, patch_size=32)
    models = [tiny_unet(seed), tiny_vae(seed), encoder]
    with torch.no_grad():
        for m in models:
            for t in m.state_dict().values():
                t.copy_(t.half().float())
    return models


def _pil_clip_pixels(pil: Image.Image) -> torch.Tensor:
    """The hub feature extractor's preprocessing done by hand with PIL: shortest edge 224 (bicubic), centre
    crop 224, /255, CLIP mean/std — what the reference's CLIPImageProcessor (transformers 4) computes."""
    w, h = pil.size
    s = 224 / min(w, h)
    r = pil.resize((round(w * s), round(h * s)), Image.Resampling.BICUBIC)
    left, top = (r.width - 224) // 2, (r.height - 224) // 2
    x = np.asarray(r.crop((left, top, left + 224, top + 224)), np.float32) / 255.0
    x = (x - np.array(CLIP_MEAN, np.float32)) / np.array(CLIP_STD, np.float32)
    return torch.from_numpy(x).permute(2, 0, 1)[None]


def test_hub_layout_loads_float32_and_computes_what_its_weights_say(hub_pipe, hub_folder, inputs):
    """Loaded without a dtype, every model is float32 (the files are float16); the legacy config keys change
    nothing; the result equals the same weights assembled in memory; CLIP sees the PIL preprocessing."""
    pipe = hub_pipe
    for name in ("unet", "vae", "image_encoder"):
        assert {p.dtype for p in getattr(pipe, name).parameters()} == {torch.float32}, name
    assert type(pipe.feature_extractor) is pil_clip_processor_class()
    assert pipe.controlnet is None and isinstance(pipe.unet, UNetMV2DConditionModel)
    assert pipe.unet.config.cd_attention_mid is True and pipe.unet.config.cross_domain_attention is False
    unet, vae, encoder = _hub_models_in_memory()
    for a, b in zip(unet.state_dict().values(), pipe.unet.state_dict().values()):
        assert torch.equal(a, b)
    ref = Wonder3DMVPipeline(
        unet=unet, vae=vae, image_encoder=encoder, feature_extractor=pipe.feature_extractor, scheduler=tiny_scheduler()
    )
    img = inputs[0]
    clip_in = []
    hook = pipe.image_encoder.register_forward_pre_hook(lambda m, a: clip_in.append(a[0].clone()))
    try:
        got = pipe(img, num_inference_steps=1, seed=3)
    finally:
        hook.remove()
    want = ref(img, num_inference_steps=1, seed=3)
    np.testing.assert_allclose(got.rgb, want.rgb, atol=1e-6, rtol=0)
    np.testing.assert_allclose(got.normal_images, want.normal_images, atol=1e-6, rtol=0)
    assert got.timesteps == _ddim_timesteps(HUB_LAYOUT / "scheduler", 1)
    torch.testing.assert_close(clip_in[0], _pil_clip_pixels(prepare_condition_image(img)), atol=2e-6, rtol=0)
    half = Wonder3DMVPipeline.from_pretrained(hub_folder, torch_dtype=torch.float16)
    assert {half.unet.dtype, half.vae.dtype, half.image_encoder.dtype} == {torch.float16}


def test_hub_layout_through_the_registry(hub_folder):
    """The stage's own loader (models.paths → registry check → from_pretrained) takes the hub folder."""
    from meshrefine_core.models.loading import clear_cache

    clear_cache()
    try:
        pipe = load_multiview_pipeline({"paths": {"wonder3d": str(hub_folder)}}, "cpu")
        assert load_multiview_pipeline({"paths": {"wonder3d": str(hub_folder)}}, "cpu") is pipe  # loaded once
    finally:
        clear_cache()
    assert pipe.image_encoder.dtype == torch.float32 and pipe.controlnet is None
    assert type(pipe.feature_extractor) is pil_clip_processor_class()


class _TorchvisionCLIPStandIn:
    """Stands for transformers 5's torchvision-backed CLIPImageProcessor (its pixels differ from PIL's)."""

    def __init__(self, settings):
        self.settings = settings

    @classmethod
    def from_pretrained(cls, folder, subfolder="", **kw):
        return cls(json.loads((Path(folder) / subfolder / "preprocessor_config.json").read_text()))

    def to_dict(self):
        return dict(self.settings)

    def __call__(self, images, return_tensors="pt"):
        raise AssertionError("the torchvision CLIP preprocessing was used")


def test_clip_preprocessing_is_pinned_to_pil(hub_folder, monkeypatch):
    import transformers

    monkeypatch.setattr(transformers, "CLIPImageProcessor", _TorchvisionCLIPStandIn)
    pipe = Wonder3DMVPipeline.from_pretrained(hub_folder)
    assert type(pipe.feature_extractor) is pil_clip_processor_class()
    converted = as_pil_clip_processor(_TorchvisionCLIPStandIn.from_pretrained(HUB_LAYOUT, "feature_extractor"))
    assert type(converted) is pil_clip_processor_class()
    for k in ("size", "crop_size", "image_mean", "image_std", "resample", "do_center_crop"):
        assert converted.to_dict()[k] == pipe.feature_extractor.to_dict()[k], k
    assert converted.crop_size == {"height": 224, "width": 224}
    p = Wonder3DMVPipeline(
        unet=pipe.unet,
        vae=pipe.vae,
        image_encoder=pipe.image_encoder,
        feature_extractor=_TorchvisionCLIPStandIn.from_pretrained(HUB_LAYOUT, "feature_extractor"),
        scheduler=pipe.scheduler,
    )
    assert type(p.feature_extractor) is pil_clip_processor_class()


def test_model_index_of_another_pipeline_refused(hub_folder, tmp_path):
    other = tmp_path / "sd"
    shutil.copytree(hub_folder, other)
    index = json.loads((other / "model_index.json").read_text())
    (other / "model_index.json").write_text(json.dumps({**index, "_class_name": "StableDiffusionPipeline"}))
    with pytest.raises(ModelError, match="StableDiffusionPipeline"):
        Wonder3DMVPipeline.from_pretrained(other)


class _RunsCode:
    """A pickle that would create a file when unpickled without weights_only=True."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize(
    "rel", ["image_encoder/pytorch_model.bin", "vae/diffusion_pytorch_model.bin", "unet/diffusion_pytorch_model.bin"]
)
def test_pickled_bin_that_would_run_code_is_a_model_error(hub_folder, tmp_path, rel):
    broken = tmp_path / "w3d"
    shutil.copytree(hub_folder, broken)
    marker = tmp_path / "code_ran"
    with open(broken / rel, "wb") as f:
        pickle.dump({"weight": _RunsCode(marker)}, f)
    with pytest.raises(ModelError) as e:
        Wonder3DMVPipeline.from_pretrained(broken)
    assert str(broken / rel) in e.value.message and "plain tensors" in e.value.message
    assert "weights_only" in e.value.hint
    assert not marker.exists()


def _count_forward(module):
    calls = []
    return calls, module.register_forward_hook(lambda m, i, o: calls.append(1))


def test_a_retry_reuses_the_condition_and_the_guidance_references(folder, inputs):
    """A second call with the same image and renders (another seed) runs neither the CLIP image
    encoder nor the VAE encoder, and a repeated call gives the first one's result; a new image
    encodes only the image; a new pipeline keeps nothing of another."""
    img, normals, masks = inputs
    pipe = Wonder3DMVPipeline.from_pretrained(folder, controlnet=False)
    clip_calls, h1 = _count_forward(pipe.image_encoder)
    vae_calls, h2 = _count_forward(pipe.vae.encoder)
    kw = dict(coarse_normals=normals, coarse_masks=masks, num_inference_steps=STEPS, control_mode="guidance")
    try:
        first = pipe(img, seed=1, **kw)
        assert len(clip_calls) == 1 and len(vae_calls) == 3  # the condition, the normal and grey references
        pipe(img, seed=2, **kw)
        again = pipe(img, seed=1, **kw)
        assert len(clip_calls) == 1 and len(vae_calls) == 3
        np.testing.assert_array_equal(again.rgb, first.rgb)
        other = img.copy()
        other[200:220, 200:220, :3] = 0.1
        pipe(other, seed=1, **kw)
        assert len(clip_calls) == 2 and len(vae_calls) == 4
        pipe(img, seed=1, **{**kw, "coarse_masks": masks * 0.5})
        assert len(clip_calls) == 2 and len(vae_calls) == 6  # new renders: the references again
    finally:
        h1.remove()
        h2.remove()
    fresh = Wonder3DMVPipeline.from_pretrained(folder, controlnet=False)
    np.testing.assert_array_equal(fresh(img, seed=1, **kw).rgb, first.rgb)
