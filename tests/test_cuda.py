"""The GPU subset (scripts/gpu_check.sh): rasteriser, remesher, stage 3 on a shared mesh and the pipelines on
tiny models in half precision, on CUDA against the CPU. Skipped without CUDA; ``MESHREFINE_GPU_TESTS=cpu``
runs the same code on the CPU (bfloat16 for the pipelines) so the script's dry run proves it."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from meshrefine_core.job.cameras import CameraRig
from meshrefine_core.models.loading import clear_cache

DRY = os.environ.get("MESHREFINE_GPU_TESTS") == "cpu"
DEVICE = "cpu" if DRY else "cuda"
HALF = "bfloat16" if DRY else "float16"
pytestmark = pytest.mark.skipif(not DRY and not torch.cuda.is_available(), reason="needs CUDA")


def sphere(faces: int = 5000):
    from meshrefine_core.cli.bench.render import icosphere

    return icosphere(faces)


def test_rasteriser_matches_the_cpu():
    from meshrefine_core.render.views import render_views

    v, f = sphere()
    v = v * (1.0 + 0.05 * torch.randn(len(v), 1, generator=torch.Generator().manual_seed(0)))
    rig = CameraRig.fit(v.numpy(), resolution=128)
    cpu = render_views(v, f, rig, 128, depth=False)
    vg = v.to(DEVICE).requires_grad_(True)
    dev = render_views(vg, f.to(DEVICE), rig, 128, depth=False)
    for key in ("normals", "mask"):
        diff = (dev[key].float().cpu() - cpu[key].float()).abs()
        assert diff.mean() < 1e-4 and (diff > 1e-3).float().mean() < 1e-3, key
    (dev["normals"].sum() + dev["mask"].sum()).backward()
    assert torch.isfinite(vg.grad).all() and vg.grad.abs().sum() > 0


def test_stage3_on_a_shared_mesh():
    from meshrefine_core.cli.bench.refine import bench_refine

    mesh = next(p for p in _shared_meshes() if p.stem == "spot")
    rows = bench_refine([mesh], iters=50, device=DEVICE, log=lambda m: None)
    assert len(rows) == 1 and not rows[0].get("error"), rows


def _shared_meshes():
    from pathlib import Path

    import meshrefine_core

    return sorted((Path(meshrefine_core.__file__).parent / "data" / "meshes").glob("*.obj"))


@pytest.fixture(scope="module")
def tiny():
    from meshrefine_core.testing.tiny_sd import shared_tiny_models

    return shared_tiny_models(("sd15", "controlnet-depth", "lcm-lora-sd15", "wonder3d"))


@pytest.mark.parametrize("preset", ["standard", "fast"])
def test_single_view_in_half_precision(tiny, preset):
    from meshrefine_core.pipelines import single_view as sv
    from meshrefine_core.stages.single import SingleViewParams

    clear_cache()
    pipe = sv.load_single_view_pipeline({"dir": str(tiny), "dtype": HALF}, DEVICE, preset=preset)
    assert pipe.unet.dtype == getattr(torch, HALF) and pipe.unet.device.type == DEVICE
    depth = np.zeros((128, 128), np.float32)
    depth[32:96, 40:88] = 0.8
    img = sv.generate(pipe, depth, SingleViewParams(prompt="a mouse", steps=2, resolution=128, preset=preset))
    assert img.shape == (128, 128, 3) and np.isfinite(img).all()
    clear_cache()


def test_multiview_in_half_precision(tiny):
    from meshrefine_core.pipelines.multiview import load_multiview_pipeline

    clear_cache()
    pipe = load_multiview_pipeline({"dir": str(tiny), "dtype": HALF}, DEVICE)
    assert pipe.unet.dtype == getattr(torch, HALF)
    image = np.random.default_rng(0).random((256, 256, 3)).astype(np.float32)
    out = pipe(image, num_inference_steps=2, seed=0)
    assert out.normals.shape[0] == 6 and np.isfinite(out.normals).all() and np.isfinite(out.rgb).all()
    clear_cache()
