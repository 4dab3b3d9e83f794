"""The faults of generated views (meshrefine_core/refine/perturb.py): each kind's areas and regions,
the warp's displacement bounds, unit normals, untouched inputs, seeds, the combination order, bad names."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh
from scipy import ndimage

from meshrefine_core.job.cameras import CameraRig
from meshrefine_core.job.errors import InputError
from meshrefine_core.refine import RefineTargets, render_targets
from meshrefine_core.refine import perturb as P

SEEDS = range(6)


@pytest.fixture(scope="module")
def views():
    """An ellipsoid's six 96² targets (soft-edged masks, zero normals on the background)."""
    mesh = trimesh.creation.icosphere(3, radius=0.35)
    mesh.apply_scale([1.0, 0.6, 1.4])
    n, m = render_targets(mesh.vertices, mesh.faces, CameraRig.fit(mesh.vertices), 96)
    return n, m


def _copy(views):
    return views[0].clone(), views[1].clone()


def _one_pixel(m: torch.Tensor) -> float:
    return 1.5 / float(m.sum())  # area fractions are exact up to a pixel (or a tie) of the mask


@pytest.mark.parametrize("kind", P.KINDS)
def test_inputs_are_left_alone_and_normals_stay_unit(views, kind):
    n, m = _copy(views)
    out = P.FUNCTIONS[kind](n, m, 3)
    assert torch.equal(n, views[0]) and torch.equal(m, views[1])
    assert out.normals.data_ptr() != n.data_ptr() and out.masks.data_ptr() != m.data_ptr()
    fg = out.masks > 0.5
    assert torch.allclose(out.normals[fg].norm(dim=-1), torch.ones(int(fg.sum())), atol=1e-5)
    assert float(out.masks.min()) >= 0 and float(out.masks.max()) <= 1
    assert out.fault.kind == kind and out.fault.regions.shape == m.shape and out.fault.regions.dtype == torch.bool
    assert len(out.fault.views) == len(out.fault.areas)
    assert not out.fault.regions[[i for i in range(6) if i not in out.fault.views]].any()


@pytest.mark.parametrize("kind", P.KINDS)
def test_deterministic_per_seed_and_seeds_differ(views, kind):
    a, b, c = (P.FUNCTIONS[kind](*views, s) for s in (4, 4, 5))
    assert torch.equal(a.normals, b.normals) and torch.equal(a.masks, b.masks)
    assert a.fault.summary() == b.fault.summary() and torch.equal(a.fault.regions, b.fault.regions)
    assert not torch.equal(a.normals, c.normals)
    # a generator works as well as a seed, and draws on
    g = torch.Generator().manual_seed(4)
    assert torch.equal(P.FUNCTIONS[kind](*views, g).normals, a.normals)
    assert not torch.equal(P.FUNCTIONS[kind](*views, g).normals, a.normals)


@pytest.mark.parametrize("seed", SEEDS)
def test_mask_drop_removes_a_part_touching_the_silhouette(views, seed):
    n, m = views
    out = P.mask_drop(n, m, seed)
    f = out.fault
    assert 1 <= len(f.views) <= 2
    for v, area in zip(f.views, f.areas):
        support, region = m[v] > 0, f.regions[v]
        assert 0.05 - _one_pixel(m[v]) <= area <= 0.15 + _one_pixel(m[v])
        assert area == pytest.approx(float(m[v][region].sum() / m[v].sum()))
        assert not (region & ~support).any()  # only mask pixels are removed
        assert (region & P.dilate(~support)).any()  # it reaches the silhouette
        assert (out.masks[v][region] == 0).all() and (out.normals[v][region] == 0).all()
        assert torch.equal(out.masks[v][~region], m[v][~region]) and torch.equal(out.normals[v][~region], n[v][~region])
    untouched = [i for i in range(6) if i not in f.views]
    assert torch.equal(out.masks[untouched], m[untouched]) and torch.equal(out.normals[untouched], n[untouched])


@pytest.mark.parametrize("seed", SEEDS)
def test_mask_blob_adds_background_touching_the_object(views, seed):
    n, m = views
    out = P.mask_blob(n, m, seed)
    f = out.fault
    axes = P.view_axes()
    assert 1 <= len(f.views) <= 2
    for v, area in zip(f.views, f.areas):
        support, region = m[v] > 0, f.regions[v]
        assert 0.03 - _one_pixel(m[v]) <= area <= 0.08 + _one_pixel(m[v])
        assert not (region & support).any()  # outside the original mask
        labels, count = ndimage.label(region.numpy(), structure=np.ones((3, 3)))
        near = P.dilate(support).numpy()
        assert count >= 1 and all(near[labels == k].any() for k in range(1, count + 1))  # every piece touches it
        assert (out.masks[v][region] == 1).all()
        facing = out.normals[v][region] @ axes[v, 2]  # a dome facing the camera, tilted at most 60°
        assert float(facing.min()) >= math.cos(math.radians(60)) - 1e-4
        assert torch.equal(out.masks[v][~region], m[v][~region]) and torch.equal(out.normals[v][~region], n[v][~region])


def test_view_axes_are_the_rigs_camera_axes_in_the_start_frame():
    rig = CameraRig.fit(np.random.default_rng(0).normal(size=(50, 3)) * 0.2)
    for axes, view in zip(P.view_axes(torch.float64).numpy(), rig.views):
        assert np.allclose(axes, rig.world_to_start_normals(view.rotation), atol=1e-7)


def _coordinate_views(res: int, a: float = 0.004):
    """Normals that encode the pixel position: n ∝ (a·col, a·row, 1), mask 1 everywhere."""
    rows, cols = torch.meshgrid(torch.arange(float(res)), torch.arange(float(res)), indexing="ij")
    c = (res - 1) / 2
    n = torch.stack([a * (cols - c), a * (rows - c), torch.ones_like(cols)], -1)
    n = torch.nn.functional.normalize(n, dim=-1).expand(6, res, res, 3).clone()
    return n, torch.ones(6, res, res), (cols, rows, c, a)


@pytest.mark.parametrize("res", [64, 128])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_warp_moves_views_1_to_5_by_1_to_3_px_at_256(res, seed):
    n, m, (cols, rows, c, a) = _coordinate_views(res)
    out = P.warp(n, m, seed)
    assert torch.equal(out.normals[0], n[0]) and torch.equal(out.masks[0], m[0])
    assert out.fault.views == (1, 2, 3, 4, 5)
    field, amp = P.displacement(res, res, seed)
    scale = res / 256
    assert ((amp >= 1.0 * scale - 1e-5) & (amp <= 3.0 * scale + 1e-5)).all()
    assert out.fault.info["max_px"] == [round(float(x), 3) for x in amp]
    assert torch.allclose(field.norm(dim=-1).amax((1, 2)), amp, rtol=1e-5)
    # measured displacement: where each output pixel took its normal from
    got = out.normals[1:]
    dx = got[..., 0] / got[..., 2] / a + c - cols
    dy = got[..., 1] / got[..., 2] / a + c - rows
    measured = torch.stack([dx, dy], -1)
    inside = (cols + field[..., 0] >= 0) & (cols + field[..., 0] <= res - 1)
    inside &= (rows + field[..., 1] >= 0) & (rows + field[..., 1] <= res - 1)
    assert float((measured - field)[inside].abs().max()) < 0.02
    assert float(measured.norm(dim=-1).amax()) <= 3.0 * scale + 0.02
    assert float(measured.norm(dim=-1).amax()) >= 1.0 * scale - 0.02


def test_warp_moves_the_mask_with_the_normals(views):
    n, m = views
    out = P.warp(n, m, 7)
    for v in range(1, 6):
        assert 0 < out.fault.areas[v - 1] < 0.3
        assert out.fault.regions[v].any() and not out.fault.regions[0].any()
        # the normals are the premultiplied resample, renormalised: background stays zero
        assert (out.normals[v][out.masks[v] == 0] == 0).all()
    assert torch.equal(out.masks[0], m[0])


def test_rotate_turns_each_view_by_its_recorded_angle(views):
    n, m = views
    out = P.rotate(n, m, 2)
    fg = m > 0.5
    for v, deg in enumerate(out.fault.info["degrees"]):
        assert 5.0 <= deg <= 10.0
        cos = (out.normals[v][fg[v]] * n[v][fg[v]]).sum(-1).clamp(-1, 1)
        angles = torch.rad2deg(torch.acos(cos))
        assert float(angles.max()) == pytest.approx(deg, abs=0.3)  # normals perpendicular to the axis turn fully
    assert torch.equal(out.masks, m)


def test_noise_replaces_a_tenth_with_normals_facing_each_camera(views):
    n, m = views
    out = P.noise(n, m, 2)
    axes = P.view_axes()
    for v, area in enumerate(out.fault.areas):
        assert 0.07 <= area <= 0.13
        changed = (out.normals[v] != n[v]).any(-1)
        assert torch.equal(changed & (m[v] > 0), out.fault.regions[v])
        assert float((out.normals[v][changed] @ axes[v, 2]).min()) >= 0


def test_perturb_applies_the_kinds_in_the_fixed_order_each_with_its_own_seed(views):
    n, m = views
    assert P.parse_kinds("mask-blob, warp,noise") == ("warp", "noise", "mask-blob")
    assert P.parse_kinds("all") == P.parse_kinds(["rotate", "all"]) == P.KINDS
    assert P.parse_kinds("rotate,rotate") == ("rotate",) and P.parse_kinds(None) == () and P.parse_kinds("") == ()
    both = P.perturb(n, m, "all", seed=3)
    x, y = n, m
    for kind in P.KINDS:
        x, y, _ = P.FUNCTIONS[kind](x, y, P.kind_seed(3, kind))
    assert torch.equal(both.normals, x) and torch.equal(both.masks, y)
    assert [f.kind for f in both.faults] == list(P.KINDS)
    swapped = P.perturb(n, m, "noise,rotate", seed=3)
    assert torch.equal(swapped.normals, P.perturb(n, m, "rotate,noise", seed=3).normals)
    # a kind's fault does not depend on the others being on
    alone = P.perturb(n, m, "mask-drop", seed=3).faults[0]
    assert alone.views == both.faults[3].views
    assert P.perturb(n, m, "rotate", seed=3).faults[0].info == swapped.faults[0].info
    assert P.perturb(n, m, "rotate", seed=4).faults[0].info != swapped.faults[0].info
    none = P.perturb(n, m, (), seed=3)
    assert none.faults == () and torch.equal(none.normals, n) and none.normals is not n


def test_bad_kinds_seeds_and_ranges_are_refused(views):
    with pytest.raises(InputError) as e:
        P.parse_kinds("rotate,blur,Warp2")
    assert "blur" in e.value.message and "warp2" in e.value.message
    assert all(k in e.value.hint for k in P.KINDS) and "all" in e.value.hint
    with pytest.raises(InputError, match="seed"):
        P.perturb(*views, "rotate", seed=-1)
    with pytest.raises(InputError, match="perturb.rotate.degrees"):
        P.RotateParams(degrees=(10.0, 5.0))
    with pytest.raises(InputError, match="perturb.mask_drop.views"):
        P.MaskDropParams(views=(0, 2))
    with pytest.raises(InputError, match="perturb.warp.grid"):
        P.WarpParams(grid=1)
    with pytest.raises(InputError, match="normals must be"):
        P.warp(views[0][:3], views[1][:3], 0)


def test_parameters_are_used(views):
    n, m = views
    big = P.mask_drop(n, m, 1, P.MaskDropParams(views=(3, 3), area=(0.4, 0.4)))
    assert len(big.fault.views) == 3 and all(a == pytest.approx(0.4, abs=0.01) for a in big.fault.areas)
    still = P.warp(n, m, 1, P.WarpParams(max_px=(0.0, 0.0)))
    fg = m > 0  # (normals on the background, here zero vectors, are not kept: they are premultiplied away)
    assert torch.allclose(still.masks, m, atol=1e-5) and torch.allclose(still.normals[fg], n[fg], atol=1e-5)


def test_refine_targets_perturbed_delegates(views):
    t = RefineTargets(*views)
    same = t.perturbed(seed=1, rotation_deg=(0.0, 0.0), noise_fraction=0.0)
    assert torch.allclose(same.normals, t.normals, atol=1e-6) and torch.equal(same.masks, t.masks)
    noisy = t.perturbed(seed=1)
    expected = P.perturb(t.normals, t.masks, "rotate,noise", seed=1)
    assert torch.equal(noisy.normals, expected.normals)
    faulty, faults = t.with_faults("mask-drop,warp", seed=2)
    assert [f.kind for f in faults] == ["warp", "mask-drop"] and float(faulty.masks.sum()) < float(t.masks.sum())
