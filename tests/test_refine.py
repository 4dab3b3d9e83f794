"""Stage 3: losses, targets, refinement on a small case, robustness, cancel, determinism, the stage."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh
from mesh_cases import bumpy_sphere

from meshrefine_core.cli.bench.refine import surface_metrics
from meshrefine_core.job.cameras import CameraRig
from meshrefine_core.job.errors import Cancelled, InputError, JobDirError
from meshrefine_core.job.progress import CancelToken
from meshrefine_core.mesh.checks import mesh_report
from meshrefine_core.refine import RefineParams, RefineTargets, refine_mesh, render_targets
from meshrefine_core.refine.losses import image_gradients, refine_losses
from meshrefine_core.remesh.remesh import folded_faces

RES = 64


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see conftest


@pytest.fixture(scope="module")
def case():
    vg, fg = bumpy_sphere()
    rig = CameraRig.fit(vg)
    normals, masks = render_targets(vg, fg, rig, RES)
    coarse = trimesh.creation.icosphere(2)
    return {
        "gt": (vg, fg),
        "rig": rig,
        "targets": RefineTargets(normals, masks),
        "coarse": (np.asarray(coarse.vertices) * 0.35, np.asarray(coarse.faces)),
    }


def _params(**kw) -> RefineParams:
    base = dict(iters=150, coarse_resolution=RES, edge_len_lims=(0.02, 0.15), log_every=10, snapshot_every=50)
    base.update(kw)
    return RefineParams.from_params(base)


# -- losses and targets -------------------------------------------------------------------
def test_image_gradients_of_a_ramp_and_as_kornia():
    x = (0.5 * torch.arange(16.0)).expand(16, 16)[None, :, :, None]  # value 0.5·column: a ramp along x
    gx, gy = image_gradients(x.contiguous())
    assert torch.allclose(gx, torch.full((1, 14, 14, 1), 0.5)) and torch.allclose(gy, torch.zeros(1, 14, 14, 1))
    from kornia.filters import spatial_gradient

    img = torch.rand(2, 12, 10, 3)
    ref = spatial_gradient(img.permute(0, 3, 1, 2), mode="sobel", normalized=True)  # (B, C, 2, H, W)
    gx, gy = image_gradients(img)
    assert torch.allclose(gx, ref[:, :, 0, 1:-1, 1:-1].permute(0, 2, 3, 1), atol=1e-6)
    assert torch.allclose(gy, ref[:, :, 1, 1:-1, 1:-1].permute(0, 2, 3, 1), atol=1e-6)


def test_losses_zero_on_identical_and_weighted_per_view():
    a = torch.rand(6, 8, 8, 4)
    total, terms = refine_losses(a, a, torch.ones(6))
    assert float(total) == 0.0 and set(terms) == {"normal", "sil", "grad"}
    b = a.clone()
    b[2, ..., 3] += 1.0  # only view 2's mask differs
    w = torch.ones(6)
    _, t1 = refine_losses(b, a, w)
    w[2] = 0.0
    _, t0 = refine_losses(b, a, w)
    assert float(t1["sil"]) == pytest.approx(1.0 / 6.0) and float(t0["sil"]) == 0.0


def test_targets_validate_and_downsample(case):
    t = case["targets"]
    img = t.image(RES // 2)
    assert img.shape == (6, RES // 2, RES // 2, 4)
    assert abs(float(img[..., 3].mean()) - float(t.masks.mean())) < 1e-4  # area mean keeps coverage
    with pytest.raises(InputError):
        RefineTargets(t.normals[:5], t.masks[:5])
    with pytest.raises(InputError):
        RefineTargets(t.normals, torch.zeros_like(t.masks))
    with pytest.raises(InputError, match="unknown refine parameter"):
        RefineParams.from_params({"itres": 5})
    assert RefineParams.from_params(RefineParams(iters=7).to_dict()).iters == 7


def test_optimizer_parameters_are_nested_and_flat_keys_still_work(case, monkeypatch):
    """RefineParams.optimizer is the MeshOptimizerParams refine_mesh hands on (no copies); job.json's
    flat keys (refine.lr, as old job folders and --set write them) fold into it."""
    from dataclasses import replace

    from meshrefine_core.refine import optimize
    from meshrefine_core.remesh import MeshOptimizer, MeshOptimizerParams

    flat = {"lr": 0.5, "betas": [0.7, 0.7, 0.0], "edge_len_lims": [0.02, 0.1], "ramp": 2.0}
    p = RefineParams.from_params(flat)
    assert p.optimizer == MeshOptimizerParams(lr=0.5, betas=(0.7, 0.7, 0.0), edge_len_lims=(0.02, 0.1), ramp=2.0)
    assert RefineParams.from_params({"optimizer": {"lr": 0.5}}).optimizer.lr == 0.5
    assert RefineParams.from_params({"optimizer": {"lr": 0.5}, "lr": 0.25}).optimizer.lr == 0.25  # flat (--set) wins
    assert RefineParams.from_params(p.to_dict()) == p and "lr" in p.to_dict()["optimizer"]
    with pytest.raises(InputError, match=r"refine.lr = -1 is outside \(0, 10\]"):
        RefineParams.from_params({"lr": -1})
    with pytest.raises(InputError, match="the minimum is above the maximum"):
        RefineParams.from_params({"edge_len_lims": [0.2, 0.1]})
    with pytest.raises(InputError, match="set refine.max_faces instead"):
        RefineParams.from_params({"max_vertices": 10})
    with pytest.raises(InputError, match="unknown refine parameter"):
        RefineParams.from_params({"optimizer": {"lrr": 1}})
    seen = []

    class Spy(MeshOptimizer):
        def __init__(self, v, f, params=None, **kw):
            seen.append(params)
            super().__init__(v, f, params, **kw)

    monkeypatch.setattr(optimize, "MeshOptimizer", Spy)
    vc, fc = case["coarse"]
    run = RefineParams.from_params(dict(flat, iters=1, coarse_resolution=RES, max_faces=5000, snapshot_every=0))
    refine_mesh(vc, fc, case["targets"], case["rig"], run)
    floor = max(0.02, min(0.1, run.min_edge_px * case["rig"].ortho_scale / RES))  # edges of min_edge_px pixels
    assert seen == [replace(p.optimizer, edge_len_lims=(floor, 0.1), max_vertices=2500)]


def test_rendered_targets_match_the_conventions(case):
    """Front view (camera on -Y): a sphere's normal at the image centre points at the camera,
    +x right, +y up, in the start frame."""
    n, m = case["targets"].normals, case["targets"].masks
    c = RES // 2
    assert float(m[0, c, c]) == 1.0 and float(m[0, 0, 0]) == 0.0
    assert float(n[0, c, c, 2]) > 0.85
    q = RES // 4
    assert float(n[0, c, c + q, 0]) > 0.3 and float(n[0, c, c - q, 0]) < -0.3  # right of centre: +x
    assert float(n[0, c - q, c, 1]) > 0.3 and float(n[0, c + q, c, 1]) < -0.3  # above (smaller row): +y
    # the right view (camera on +X) sees the sphere's +X side: in the start frame that is +x
    assert float(n[2, c, c, 0]) > 0.85


# -- refinement ---------------------------------------------------------------------------
def test_refinement_reduces_chamfer(case):
    vg, fg = case["gt"]
    vc, fc = case["coarse"]
    events = []
    v, f, log = refine_mesh(vc, fc, case["targets"], case["rig"], _params(), progress=events.append)
    before = surface_metrics(vg, fg, vc, fc, samples=20000)
    after = surface_metrics(vg, fg, v, f, samples=20000)
    assert after["chamfer"] < 0.55 * before["chamfer"], (before, after)  # measured: 0.47
    assert after["nc"] > before["nc"]
    rep = mesh_report(v, f)
    assert rep.watertight and rep.euler == 2 and rep.degenerate_faces == 0
    assert int(folded_faces(torch.as_tensor(v), torch.as_tensor(f)).sum()) == 0
    assert log[-1]["step"] == 150 and log[0]["loss"] > log[-1]["loss"]
    assert [e.step for e in events] == [r["step"] for r in log] and events[-1].data["loss"] == log[-1]["loss"]
    assert all(e.stage == "refine" and e.total == 150 for e in events)


def test_noisy_targets_do_not_blow_up(case):
    vg, fg = case["gt"]
    vc, fc = case["coarse"]
    noisy = case["targets"].perturbed(seed=1)
    assert float((noisy.normals - case["targets"].normals).norm(dim=-1).mean()) > 0.1
    p = _params(max_offset=0.05)
    v, f, _ = refine_mesh(vc, fc, noisy, case["rig"], p)
    before = surface_metrics(vg, fg, vc, fc, samples=20000)
    after = surface_metrics(vg, fg, v, f, samples=20000)
    assert after["chamfer"] < 0.75 * before["chamfer"], (before, after)  # measured: 0.53
    assert mesh_report(v, f).watertight
    assert int(folded_faces(torch.as_tensor(v), torch.as_tensor(f)).sum()) == 0
    r = np.linalg.norm(v, axis=1)
    assert r.max() < 0.35 + 0.03 + 0.05 + 0.01 and r.min() > 0.35 - 0.03 - 0.05 - 0.01  # no spikes, stays in the band


def test_cancel_stops_within_one_step(case):
    vc, fc = case["coarse"]
    token = CancelToken()
    steps = []

    def on_progress(e):
        steps.append(e.step)
        if e.step == 3:
            token.cancel()

    with pytest.raises(Cancelled):
        refine_mesh(vc, fc, case["targets"], case["rig"], _params(log_every=1), progress=on_progress, cancel=token)
    assert steps == [1, 2, 3]


def test_deterministic_for_a_seed(case):
    vc, fc = case["coarse"]
    p = _params(iters=12, remesh_interval=3, views_per_step=3)
    a = refine_mesh(vc, fc, case["targets"], case["rig"], p)
    b = refine_mesh(vc, fc, case["targets"], case["rig"], p)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    c = refine_mesh(
        vc, fc, case["targets"], case["rig"], _params(iters=12, remesh_interval=3, views_per_step=3, seed=1)
    )
    assert not (c[0].shape == a[0].shape and np.array_equal(c[0], a[0]))  # another seed, other view subsets


def test_inputs_are_not_modified(case):
    vc, fc = case["coarse"]
    v0, f0 = vc.copy(), fc.copy()
    refine_mesh(vc, fc, case["targets"], case["rig"], _params(iters=2))
    assert np.array_equal(vc, v0) and np.array_equal(fc, f0)


# -- the stage ----------------------------------------------------------------------------
def test_refine_stage_writes_outputs(tmp_path, case):
    from meshrefine_core.job.images import write_mask_png, write_normal_png
    from meshrefine_core.job.runner import StageContext
    from meshrefine_core.stages.prepare import job_normalisation, prepare_job
    from meshrefine_core.stages.refine import run as run_refine_stage

    vc, fc = case["coarse"]
    job, _ = prepare_job(tmp_path / "job", trimesh.Trimesh(vc, fc, process=False))
    rig = CameraRig.load(job.path("cameras.json"))
    vg, fg = case["gt"]
    n, m = render_targets(job_normalisation(job).apply(vg), fg, rig, RES)
    (job.path("multiview")).mkdir()
    ctx = StageContext(
        job=job,
        stage="refine",
        params={"iters": 20, "coarse_resolution": RES, "snapshot_every": 10},
        globals=job.params,
    )
    with pytest.raises(JobDirError, match="normal_00"):
        run_refine_stage(ctx)
    for i in range(6):
        write_normal_png(job.path(f"multiview/normal_{i:02d}.png"), n[i].numpy(), m[i].numpy())
        write_mask_png(job.path(f"multiview/mask_{i:02d}.png"), m[i].numpy())
    events = []
    ctx.progress = events.append
    from meshrefine_core.stages import refine as refine_stage

    ready = refine_stage.kernels_ready()  # False only when some CPU kernel is not yet in numba's cache
    info = run_refine_stage(ctx)
    assert (events[0].message == refine_stage.COMPILING) == (not ready)
    out = trimesh.load(job.path("refine/refined.ply"), process=False, force="mesh")
    assert len(out.faces) == info["faces"] and out.is_watertight
    world = trimesh.load(job.path("refine/refined_world.ply"), process=False, force="mesh")
    assert np.allclose(job_normalisation(job).apply(world.vertices), out.vertices, atol=1e-5)
    rows = [json.loads(line) for line in job.path("refine/log.jsonl").read_text().splitlines()]
    assert rows[-1]["step"] == 20 and "loss" in rows[-1]
    assert job.path("refine/previews/preview.ply").exists()
    assert any(e.preview for e in events)


def test_a_cropped_render_is_the_window_of_the_full_render():
    """ViewRenderer(crop_to=...) renders only the window holding the mesh and the box: the same
    pixels, values and vertex gradients as the full image."""
    from meshrefine_core.refine.views import ViewRenderer

    m = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    v0 = torch.tensor(m.vertices, dtype=torch.float32) + torch.tensor([0.1, 0.0, -0.05])
    f = torch.tensor(m.faces)
    rig = CameraRig.fit(np.asarray(m.vertices) * 1.5)
    r = ViewRenderer(rig)
    views = torch.tensor([0, 2, 5])
    weights = torch.randn(3, 96, 96, 4, generator=torch.Generator().manual_seed(0))
    v = v0.clone().requires_grad_(True)
    full = r.render(v, f, 96, views, face_weight=0.5)
    (full * weights).sum().backward()
    g_full = v.grad.clone()
    v.grad = None
    crop = r.render(v, f, 96, views, face_weight=0.5, crop_to=(40, 60, 10, 30))
    r0, r1, c0, c1 = r.last_box
    assert (r1 - r0, c1 - c0) == tuple(crop.shape[1:3]) and (r1 - r0) * (c1 - c0) < 0.7 * 96 * 96
    assert r0 <= 40 and r1 >= 60 and c0 <= 10 and c1 >= 30
    # the window's pixel coordinates round differently: a pixel centre on an edge may flip (≤ 0.2 %)
    differs = (crop - full[:, r0:r1, c0:c1]).abs().amax(-1) > 1e-5
    assert differs.sum() <= max(2, int(0.002 * (full[..., 3] > 0).sum()))
    assert full[:, :r0].abs().sum() == 0 and full[:, r1:].abs().sum() == 0
    assert full[:, :, :c0].abs().sum() == 0 and full[:, :, c1:].abs().sum() == 0
    (crop * weights[:, r0:r1, c0:c1]).sum().backward()
    cos = torch.nn.functional.cosine_similarity(v.grad.reshape(1, -1), g_full.reshape(1, -1))
    off = ((v.grad - g_full).abs() > 0.05 * float(g_full.abs().max())).any(1)
    assert float(cos) > 0.99 and off.float().mean() < 0.02  # only the flipped pixels' vertices differ


def test_refine_stage_says_when_it_compiles(tmp_path, case, monkeypatch):
    """The first refinement after an install compiles the CPU kernels for 1-2 minutes: its first
    progress event says so (and how to do it ahead: ``meshrefine warmup``)."""
    from meshrefine_core.job.images import write_mask_png, write_normal_png
    from meshrefine_core.job.runner import StageContext
    from meshrefine_core.mesh import backend
    from meshrefine_core.stages import refine as refine_stage
    from meshrefine_core.stages.prepare import prepare_job

    vc, fc = case["coarse"]
    job, _ = prepare_job(tmp_path / "job", trimesh.Trimesh(vc, fc, process=False))
    n, m = render_targets(vc, fc, CameraRig.load(job.path("cameras.json")), 64)
    for i in range(6):
        write_normal_png(job.path(f"multiview/normal_{i:02d}.png"), n[i].numpy(), m[i].numpy())
        write_mask_png(job.path(f"multiview/mask_{i:02d}.png"), m[i].numpy())
    state = backend.kernel_cache_state()
    assert state["kernels"] >= 20 and state["cached"] is not None  # numba's cache index is readable
    monkeypatch.setattr(backend, "kernel_cache_state", lambda: dict(state, cached=state["kernels"] - 1))
    events = []
    ctx = StageContext(job=job, stage="refine", params={"iters": 1}, globals=job.params, progress=events.append)
    refine_stage.run(ctx)
    assert events[0].message == refine_stage.COMPILING and "meshrefine warmup" in events[0].message
