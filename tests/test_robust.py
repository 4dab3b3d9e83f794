"""Robust stage 3 (refine/robust.py): cross-view mask consistency, the coarse silhouette band, IRLS
weights, the warp-tolerant blur, and a short refinement under a background blob."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from meshrefine_core.job.cameras import CameraRig
from meshrefine_core.job.errors import InputError
from meshrefine_core.refine import RefineParams, RefineTargets, refine_mesh, render_targets
from meshrefine_core.refine import perturb as P
from meshrefine_core.refine import robust as R

RES = 128

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see conftest


def _ellipsoid(sub: int = 4, axes=(0.45, 0.3, 0.25)):
    m = trimesh.creation.icosphere(sub)
    return np.asarray(m.vertices) * np.asarray(axes), np.asarray(m.faces)


@pytest.fixture(scope="module")
def case():
    v, f = _ellipsoid()
    rig = CameraRig.fit(v)
    normals, masks = render_targets(v, f, rig, RES)
    vc, fc = _ellipsoid(2, (0.44, 0.31, 0.24))  # a coarse mesh a little off the truth
    coarse = render_targets(vc, fc, rig, RES)[1]
    mvp = torch.as_tensor(rig.mvp(), dtype=torch.float32)
    return {"gt": (v, f), "rig": rig, "normals": normals, "masks": masks, "coarse": coarse, "mvp": mvp}


def _consistency(case, masks):  # the pixel lengths refine_mesh uses at 128² (scaled from 256²)
    return R.mask_consistency(masks, case["mvp"], case["rig"].ortho_scale, case["coarse"], 0, 1, 2)


def test_clean_masks_keep_full_weight(case):
    own = R.mask_consistency(case["masks"], case["mvp"], case["rig"].ortho_scale, case["masks"])
    assert bool((own.weights == 1).all())  # the truth's own silhouettes as the coarse renders
    c = _consistency(case, case["masks"])  # a coarser mesh's silhouettes, a pixel or two off
    fg = case["masks"] > 0.5
    assert float(c.weights[fg].mean()) >= 0.99 and float(c.weights.mean()) >= 0.995


@pytest.mark.parametrize("seed", [0, 1, 3])
def test_consistency_flags_a_blob_and_a_dropped_part(case, seed):
    n, m = case["normals"], case["masks"]
    before = m.clone()
    for kind in ("mask-blob", "mask-drop"):
        out = P.perturb(n, m, kind, seed)
        region = out.faults[0].regions
        c = _consistency(case, out.masks)
        flagged = c.weights < 1
        caught = float((flagged & region).sum()) / float(region.sum())
        false = float((flagged & ~region & (out.masks > 0.5)).sum()) / float((out.masks > 0.5).sum())
        assert caught > 0.7, (kind, caught)
        assert false < 0.01, (kind, false)
        assert (c.extra if kind == "mask-blob" else c.missing)[region].float().mean() > 0.7
    assert torch.equal(m, before)  # inputs unmodified


@pytest.mark.parametrize("seed", [0, 1])
def test_grow_finds_a_dropped_part_beyond_a_thinner_coarse_silhouette(case, seed):
    rig = case["rig"]
    thin = render_targets(*_ellipsoid(2, (0.4, 0.26, 0.22)), rig, RES)[1]  # the coarse mesh draws it thinner
    out = P.perturb(case["normals"], case["masks"], "mask-drop", seed)
    region = out.faults[0].regions
    beyond = region & (thin <= 0.5) & R.dilate(thin > 0.5, 2)  # outside the coarse silhouette, within reach
    assert int(beyond.sum()) > 30  # the case: part of what SAM dropped lies outside the coarse silhouette
    args = (out.masks, case["mvp"], rig.ortho_scale, thin, 0, 1, 2)
    plain, grown = R.mask_consistency(*args), R.mask_consistency(*args, grow_px=2)
    assert not bool((plain.missing & beyond).any())  # without growing, only inside the coarse silhouette
    assert float(grown.missing[beyond].float().mean()) > 0.5
    assert int((grown.missing & region).sum()) > int((plain.missing & region).sum())
    assert int((grown.missing & ~region).sum()) < 0.25 * int(region.sum())  # neighbours, not the background
    clean = R.mask_consistency(case["masks"], case["mvp"], rig.ortho_scale, thin, 0, 1, 2, grow_px=2)
    assert bool((clean.weights == 1).all())  # consistent masks: nothing is missing, grown or not


def _legs(radius: float, at=((0.15, 0.0),)):
    """A body and legs of ``radius`` at each (x, y) of ``at``: (body, [legs])."""
    v, f = _ellipsoid(3, (0.3, 0.2, 0.15))
    body = trimesh.Trimesh(v + (0.0, 0.0, 0.1), f, process=False)
    legs = []
    for x, y in at:
        leg = trimesh.creation.cylinder(radius=radius, height=0.4, sections=24)
        leg.apply_translation((x, y, -0.12))
        legs.append(leg)
    return body, legs


def test_a_dropped_leg_is_found_whole_though_the_coarse_leg_is_too_thin_for_a_core():
    """The cow's decimated legs are too thin to hold a core inset from their outline, so only the top
    of a leg SAM dropped used to be found; the core now floods down the coarse leg."""
    body, (leg,) = _legs(0.03)
    truth = trimesh.util.concatenate([body, leg])
    rig = CameraRig.fit(truth.vertices)
    normals, masks = render_targets(truth.vertices, truth.faces, rig, RES)
    coarse_body, coarse_legs = _legs(0.012)
    coarse_mesh = trimesh.util.concatenate([coarse_body, *coarse_legs])
    coarse = render_targets(coarse_mesh.vertices, coarse_mesh.faces, rig, RES)[1]
    leg_only = render_targets(leg.vertices, leg.faces, rig, RES)[1] > 0.5
    view = 2
    dropped = (masks[view] > 0.5) & R.dilate(leg_only[view], 4)  # the leg and a little of the body
    below = dropped & ~R.dilate(render_targets(body.vertices, body.faces, rig, RES)[1][view] > 0.5, 8)
    assert int(below.sum()) > 50  # the case: a long part of the leg lies well away from the body
    out = masks.clone()
    out[view][dropped] = 0.0
    mvp = torch.as_tensor(rig.mvp(), dtype=torch.float32)
    c = R.mask_consistency(out, mvp, rig.ortho_scale, coarse, 0, 1, 2, grow_px=3)
    assert float(c.missing[view][below].float().mean()) > 0.85  # down to the tip (the old rule: 0)
    assert float(c.missing[view][dropped].float().mean()) > 0.85
    assert int((c.missing[view] & ~dropped).sum()) < 0.25 * int(dropped.sum())  # no leak into the background
    assert bool((c.missing[torch.arange(6) != view] == 0).all())
    clean = R.mask_consistency(masks, mvp, rig.ortho_scale, coarse, 0, 1, 2, grow_px=3)
    assert not bool(clean.missing.any())  # nothing dropped: nothing missing


def _silhouettes(rig, *meshes) -> torch.Tensor:
    m = trimesh.util.concatenate(list(meshes))
    return render_targets(m.vertices, m.faces, rig, RES)[1]


def test_a_dropped_leg_tip_is_found_though_no_core_reaches_it():
    """SAM cuts a leg across and drops its lower part: the part touches the view's own mask above the
    cut and no background core in the body, and the coarse leg is too thin to hold a core inset from
    its outline; a pixel one inside the coarse leg, far from the mask, holds one now (the old rule
    found none of it)."""
    body, legs = _legs(0.03)
    rig = CameraRig.fit(trimesh.util.concatenate([body, *legs]).vertices)
    masks = _silhouettes(rig, body, *legs)
    coarse_body, coarse_legs = _legs(0.012)  # the coarse leg a third as thick
    coarse = _silhouettes(rig, coarse_body, *coarse_legs)
    view = 2
    below = ~R.dilate(_silhouettes(rig, body)[view] > 0.5, 10)
    tip = (masks[view] > 0.5) & (_silhouettes(rig, *legs)[view] > 0.5) & below
    assert int(tip.sum()) > 40  # the case: the leg's lower part, well away from the body
    out = masks.clone()
    out[view][tip] = 0.0
    mvp = torch.as_tensor(rig.mvp(), dtype=torch.float32)
    c = R.mask_consistency(out, mvp, rig.ortho_scale, coarse, 0, 1, 2, grow_px=3)
    assert float(c.missing[view][tip].float().mean()) > 0.85
    assert int((c.missing[view] & ~tip).sum()) < 0.25 * int(tip.sum())  # no leak into the background
    assert bool((c.missing[torch.arange(6) != view] == 0).all())
    assert not bool(R.mask_consistency(masks, mvp, rig.ortho_scale, coarse, 0, 1, 2, grow_px=3).missing.any())


def test_a_leg_hidden_by_another_views_fault_is_found_the_second_time():
    """Two legs one behind the other in the front view (0). View 0 drops both (they are one patch
    there) and view 2 drops the far one: the front view's fault carves the far leg out of the hull
    view 2 is checked against, so the first pass finds only view 0's part; the check is run again with
    that part filled in, and finds view 2's leg too (one pass found none of it)."""
    body, legs = _legs(0.03, ((0.15, 0.08), (0.15, -0.08)))
    rig = CameraRig.fit(trimesh.util.concatenate([body, *legs]).vertices)
    masks = _silhouettes(rig, body, *legs)
    near, far = (_silhouettes(rig, leg) > 0.5 for leg in legs)
    assert bool((near[0] == far[0]).all()) and not bool((near[2] & far[2]).any())  # the case
    clear = ~R.dilate(_silhouettes(rig, body) > 0.5, 2)
    dropped = torch.zeros_like(masks, dtype=torch.bool)
    dropped[0], dropped[2] = near[0] & clear[0], far[2] & clear[2]
    out = torch.where(dropped, torch.zeros_like(masks), masks)
    mvp = torch.as_tensor(rig.mvp(), dtype=torch.float32)
    c = R.mask_consistency(out, mvp, rig.ortho_scale, masks, 0, 1, 2, grow_px=3)
    for view in (0, 2):
        assert float(c.missing[view][dropped[view]].float().mean()) > 0.85, view
    assert not bool((c.missing & ~R.dilate(dropped, 5)).any())  # a few pixels around what was dropped at most
    assert float(c.weights[out > 0.5].mean()) > 0.99  # the other views' legs stay trusted


def test_a_part_both_45_degree_views_drop_is_found_in_the_hull_of_all_but_one_other_view():
    """The cow's head and front legs cut off in both 45° views (1 and 5): each view's fault carves the
    part out of the hull the other is checked against, in both passes, so the strict hull finds none
    of it; the hull of all but one of the other views (``spare`` 1) finds it in both."""
    body, legs = _legs(0.03)
    rig = CameraRig.fit(trimesh.util.concatenate([body, *legs]).vertices)
    masks = _silhouettes(rig, body, *legs)
    leg = _silhouettes(rig, *legs) > 0.5
    clear = ~R.dilate(_silhouettes(rig, body) > 0.5, 2)
    dropped = torch.zeros_like(masks, dtype=torch.bool)
    for view in (1, 5):
        dropped[view] = leg[view] & clear[view]
    assert int(dropped[1].sum()) > 40 and int(dropped[5].sum()) > 40  # the case
    out = torch.where(dropped, torch.zeros_like(masks), masks)
    mvp = torch.as_tensor(rig.mvp(), dtype=torch.float32)
    args = (out, mvp, rig.ortho_scale, masks, 0, 1, 2)
    strict, spare = R.mask_consistency(*args, grow_px=3), R.mask_consistency(*args, grow_px=3, spare=1)
    for view in (1, 5):
        assert float(strict.missing[view][dropped[view]].float().mean()) < 0.2, view  # hidden from each other
        assert float(spare.missing[view][dropped[view]].float().mean()) > 0.85, view
    # no farther from what was dropped than a missing part may grow (2·inset + grow pixels), and not much of it
    assert not bool((spare.missing & ~R.dilate(dropped, 2 * 2 + 3)).any())
    assert int(spare.missing.sum()) < 2 * int(dropped.sum())
    assert float(spare.weights[out > 0.5].mean()) > 0.99  # the other views' legs stay trusted
    clean = R.mask_consistency(masks, mvp, rig.ortho_scale, masks, 0, 1, 2, grow_px=3, spare=1)
    assert bool((clean.weights == 1).all())  # consistent masks: nothing missing or extra


def test_fill_missing_takes_the_coarse_render_inside_the_coarse_silhouette_only():
    g = torch.Generator().manual_seed(0)
    normals = torch.nn.functional.normalize(torch.randn(6, 8, 8, 3, generator=g), dim=-1)
    masks = torch.zeros(6, 8, 8)
    masks[:, 2:6, 2:6] = 1.0
    coarse = torch.zeros(6, 8, 8, 4)
    coarse[..., 2] = -0.5  # normal (0, 0, -1) at coverage 0.5: premultiplied
    coarse[..., 3] = 0.5
    coarse[:, :, :4, 2], coarse[:, :, :4, 3] = -1.0, 1.0  # the coarse mesh covers the left half
    missing = torch.zeros(6, 8, 8, dtype=torch.bool)
    missing[1, 0, :] = True  # a missing row across both halves of view 1
    weights = torch.ones(6, 8, 8)
    weights[missing] = 0.0
    before = (normals.clone(), masks.clone(), weights.clone())
    out_n, out_m, w, filled = R.fill_missing(normals, masks, weights, missing, coarse, 0.3)
    assert filled == [0, 4, 0, 0, 0, 0]  # inside the coarse silhouette only (coverage > 0.5)
    inside = torch.zeros_like(missing)
    inside[1, 0, :4] = True
    assert torch.allclose(out_n[inside], torch.tensor([0.0, 0.0, -1.0]).expand(4, 3))
    assert bool((out_m[inside] == 1.0).all()) and bool((w[inside] == 0.3).all())
    assert bool((w[missing & ~inside] == 0.0).all()) and bool((out_m[missing & ~inside] == 0.0).all())
    assert torch.equal(out_n[~inside], normals[~inside]) and torch.equal(w[~inside], weights[~inside])
    for a, b in zip(before, (normals, masks, weights)):
        assert torch.equal(a, b)  # inputs untouched


def test_shares_name_the_faulty_view(case):
    out = P.perturb(case["normals"], case["masks"], "mask-blob", 0)
    (view,) = out.faults[0].views
    extra, missing = _consistency(case, out.masks).shares(out.masks)
    assert max(range(6), key=extra.__getitem__) == view and extra[view] > 0.03
    assert max(missing) < 0.005


def test_the_hull_needs_the_rigs_views(case):
    tilted = case["mvp"].clone()
    tilted[0, 0, 2] = 0.3  # a camera that sees height in its columns: not an elevation-0 view
    with pytest.raises(ValueError, match="elevation 0"):
        R.others_hull(case["masks"], tilted, case["rig"].ortho_scale)


def test_band_weights(case):
    m, coarse = case["masks"], case["coarse"]
    assert bool((R.band_weights(m, m, 4.0) == 1).all())
    out = P.perturb(case["normals"], m, "mask-blob", 1)
    w = R.band_weights(out.masks, m, 2.0)
    d = R.outline_distance(m)
    region = out.faults[0].regions
    assert bool((w[~region] == 1).all())  # agreement everywhere else
    far, near = region & (d > 8), region & (d <= 2)
    assert float(w[far].max()) < 0.1 and bool((w[near] == 1).all())
    assert float(R.band_weights(m, coarse, 4.0)[m > 0.5].mean()) > 0.99  # a coarse mesh a bit off: kept


def test_residual_weights(case):
    img = torch.cat([case["normals"] * case["masks"][..., None], case["masks"][..., None]], -1)
    assert torch.allclose(R.residual_weights(img, img), torch.ones(6, RES, RES))
    bad = img.clone()
    bad[2, 40:60, 40:60, 3] = 1 - bad[2, 40:60, 40:60, 3]  # a block of wrong mask in view 2
    w = R.residual_weights(img, bad)
    assert float(w[2, 45:55, 45:55].max()) < 0.2  # the block is distrusted
    assert float(w[2].mean()) < float(w[0].mean())  # and so, a little, is its view
    assert float(w[0].min()) == 1.0 and torch.equal(bad[0], img[0])


def test_normal_rotations_undo_a_rotated_view(case):
    n, m = case["normals"], case["masks"]
    img = torch.cat([n * m[..., None], m[..., None]], -1)
    assert max(R.rotation_degrees(R.normal_rotations(img, img))) < 0.05  # consistent views: identity
    out = P.rotate(n, m, 4)
    rotated = torch.cat([out.normals * m[..., None], m[..., None]], -1)
    rot = R.normal_rotations(img, rotated)
    got = R.rotation_degrees(rot)
    assert got == pytest.approx(out.fault.info["degrees"], abs=0.1)
    back = torch.einsum("vij,vhwj->vhwi", rot, out.normals)
    assert float((back - n)[m > 0.5].abs().max()) < 1e-3
    assert torch.equal(out.normals, P.rotate(n, m, 4).normals)  # inputs unmodified


def test_blur_is_linear_differentiable_and_keeps_the_mean():
    x = torch.zeros(1, 32, 32, 4)
    x[0, 14:18, 13:17] = 1.0
    x.requires_grad_(True)
    y = R.blur(x, 1.5)
    assert abs(float(y.detach().sum()) - float(x.detach().sum())) < 1e-3 and float(y.detach().max()) < 0.7
    y.sum().backward()
    assert torch.allclose(x.grad[0, 8:24, 8:24], torch.ones(16, 16, 4), atol=1e-5)
    assert R.blur(x, 0) is x
    w = torch.rand(6, 64, 64)
    assert R.resample(w, 32).shape == (6, 32, 32) and torch.allclose(R.resample(w, 32).mean(), w.mean(), atol=1e-5)


def test_affine_field_and_zero_padded_warp():
    theta = torch.tensor([[1.0, -2.0, 0.5, 0.0, 0.0, -1.0]])  # t = (1, -2), M = [[0.5, 0], [0, -1]]
    e = R.affine_field(theta, 5, 9)
    assert torch.allclose(e[0, 2, 4], torch.tensor([1.0, -2.0]))  # the centre moves by t
    assert torch.allclose(e[0, 0, 8], torch.tensor([1.5, -1.0]))  # top right: u = (1, -1)
    img = torch.zeros(1, 16, 16, 2)
    img[0, 5, 7] = torch.tensor([1.0, 2.0])
    shift = torch.zeros(1, 16, 16, 2)
    shift[..., 0], shift[..., 1] = 2.0, -1.0  # out[p] = img[p + (2, -1)]: the dot moves left 2, down 1
    out = P.warp_images(img, shift, "zeros")
    assert torch.allclose(out[0, 6, 5], torch.tensor([1.0, 2.0])) and float(out.abs().sum()) == pytest.approx(3.0)
    ones = torch.ones(1, 16, 16, 1)
    assert float(P.warp_images(ones, shift, "zeros")[0, 4:, -2:].abs().max()) == 0.0  # nothing comes from outside
    assert torch.allclose(P.warp_images(ones, shift), ones)  # the perturbation's default repeats the border


def test_register_views_undoes_an_affine_warp_of_all_but_the_start_view(case):
    n, m = case["normals"], case["masks"]
    img = torch.cat([n * m[..., None], m[..., None]], -1)
    still = R.register_views(img, img)
    assert float(still.abs().max()) < 0.02  # consistent views stay put
    true = torch.zeros(6, 6)
    true[1:, :2] = torch.tensor([[1.5, -1.0], [-2.0, 0.5], [0.8, 1.2], [-1.0, -1.5], [2.0, 0.0]])
    true[1:, 2] = torch.linspace(-0.8, 0.8, 5)  # and a little scale along the columns
    moved = P.warp_images(img, R.affine_field(true, RES, RES), "zeros")  # target(q) = render(q + e(q))
    before = img.clone()
    got = R.register_views(img, moved, max_px=4.0)
    assert torch.equal(img, before)
    assert float(got[0].abs().max()) == 0.0  # the start view is the reference
    e = R.affine_field(got, RES, RES) + R.affine_field(true, RES, RES)  # moved(q + ê) = img(q): ê ≈ −e
    fg = m > 0.5
    left = e.norm(dim=-1)[fg].mean()
    assert left < 0.2 * R.affine_field(true, RES, RES).norm(dim=-1)[fg].mean(), float(left)
    capped = R.register_views(img, moved, max_px=0.5)
    assert float((capped[:, :2].norm(dim=1) + capped[:, 2:].abs().sum(1)).max()) <= 0.5 + 1e-5


def _four_legs():
    """A body on four legs (slices through the legs are not convex, so silhouettes pin every view):
    the mesh, its rig and its (normals, masks) at ``RES``²."""
    body, legs = _legs(0.03, [(x, y) for x in (-0.15, 0.15) for y in (-0.1, 0.1)])
    truth = trimesh.util.concatenate([body, *legs])
    rig = CameraRig.fit(truth.vertices)
    return truth, rig, render_targets(truth.vertices, truth.faces, rig, RES)


def test_silhouette_deficit_is_zero_for_one_objects_silhouettes_and_has_true_gradients():
    _, rig, (_, masks) = _four_legs()
    mvp = torch.as_tensor(rig.mvp(), dtype=torch.float64)
    pos = R.slice_positions(mvp, rig.ortho_scale, RES, RES)
    rows = torch.arange(40, 90)
    clean = R.silhouette_deficit(masks[:, rows].double(), pos)
    assert float(clean.max()) < 3e-3, clean  # only the antialiased edges: measured 0.0012
    theta = torch.zeros(6, 6, dtype=torch.float64)
    theta[2, 0] = 1.7  # view 2 off to the side (not a whole pixel: bilinear sampling has kinks there)
    moved = P.warp_images(masks.double()[..., None], R.affine_field(theta, RES, RES)[:, rows], "zeros", rows)[..., 0]
    off = R.silhouette_deficit(moved, pos)
    assert float(off[2]) > 5 * float(clean[2]) and float(off[4]) > 5 * float(clean[4]), (off, clean)

    def total(t):
        return R.silhouette_deficit(
            P.warp_images(masks.double()[..., None], R.affine_field(t, RES, RES)[:, rows], "zeros", rows)[..., 0], pos
        ).sum()

    theta[1, 1], theta[5, 2] = 0.3, 0.2  # off the kinks of every map checked
    t = theta.clone().requires_grad_(True)
    total(t).backward()
    for view, k in ((2, 0), (1, 1), (5, 2)):
        step = torch.zeros_like(theta)
        step[view, k] = 1e-4
        fd = (total(theta + step) - total(theta - step)) / 2e-4
        assert float(t.grad[view, k]) == pytest.approx(float(fd), rel=0.02, abs=1e-5), (view, k)


def test_register_silhouettes_undoes_a_shift_of_each_view_from_the_masks_alone():
    _, rig, (_, masks) = _four_legs()
    mvp = torch.as_tensor(rig.mvp(), dtype=torch.float32)
    fg = masks > 0.5
    still = R.register_silhouettes(masks, mvp, rig.ortho_scale)
    assert float(R.affine_field(still, RES, RES).norm(dim=-1)[fg].mean()) < 0.05  # consistent views stay put
    true = torch.zeros(6, 6)  # pixels at 128², within the 4 px (of 256²) the maps may reach
    true[1:, :2] = torch.tensor([[1.0, -0.6], [-1.2, 0.4], [0.6, 0.8], [-0.8, -1.0], [1.2, 0.0]])
    moved = P.warp_images(masks[..., None], R.affine_field(true, RES, RES), "zeros")[..., 0]
    before = moved.clone()
    got = R.register_silhouettes(moved, mvp, rig.ortho_scale)
    assert torch.equal(moved, before) and float(got[0].abs().max()) == 0.0  # the start view is the reference
    left = (R.affine_field(got, RES, RES) + R.affine_field(true, RES, RES)).norm(dim=-1)
    was = R.affine_field(true, RES, RES).norm(dim=-1)
    # measured: 1.17 / 1.27 / 1.00 / 1.28 / 1.20 px → 0.36 / 0.51 / 0.21 / 0.11 / 0.58
    for i in range(1, 6):
        assert left[i][fg[i]].mean() < 0.6 * was[i][fg[i]].mean(), (i, float(left[i][fg[i]].mean()))


def test_refine_moves_a_view_by_its_silhouettes_before_the_first_step():
    # the four-legged body seen as it is but for view 1, 1.5 px to the side: with register_silhouettes
    # the targets are moved at the start, from the masks alone (the coarse mesh is the truth itself)
    truth, rig, (n, m) = _four_legs()
    theta = torch.zeros(6, 6)
    theta[1, 0] = 1.5
    img = P.warp_images(torch.cat([n * m[..., None], m[..., None]], -1), R.affine_field(theta, RES, RES), "zeros")
    targets = RefineTargets(torch.nn.functional.normalize(img[..., :3], dim=-1, eps=1e-12), img[..., 3].clamp(0, 1))
    params = _short(iters=10, register_at=[], register_silhouettes=True)
    px = refine_mesh(truth.vertices, truth.faces, targets, rig, params)[2][-1]["silhouette_registration_px"]
    # measured: 0.76 px for view 1 (the pull toward no move takes half), the others 0.27 or less
    assert len(px) == 1 and px[0][0] == 0.0 and px[0][1] > 0.5 and px[0][1] > 2 * max(px[0][2:]), px
    off = refine_mesh(truth.vertices, truth.faces, targets, rig, replace(params, iters=1, register_silhouettes=False))
    assert "silhouette_registration_px" not in off[2][-1]


def test_params_switch_the_options():
    p = RefineParams()  # the defaults docs/refine.md's measurements chose
    assert p.consistency and p.sil_band_px == 4 and p.align_normals
    assert p.irls_every == 0 and p.warp_blur_px == 0
    assert p.register_at == (0.5, 0.625, 0.75, 0.875) and not p.register_normals and not p.register_silhouettes
    assert p.despeckle_deg == 20 and RefineParams.from_params({"despeckle_deg": 0}).despeckle_deg == 0
    assert RefineParams.from_params({"register_at": []}).register_at == ()  # off
    with pytest.raises(InputError, match="refine.register_at"):
        RefineParams.from_params({"register_at": [0.5, 1.0]})  # fractions of the steps, inside (0, 1)
    off = RefineParams.from_params({"consistency": False, "sil_band_px": 0, "align_normals": False})
    assert not off.consistency and off.sil_band_px == 0
    q = RefineParams.from_params({"consistency": True, "irls_every": 25, "sil_band_px": 3})
    assert q.consistency and q.irls_every == 25
    with pytest.raises(InputError, match="refine.consistency"):
        RefineParams.from_params({"consistency": "yes"})
    with pytest.raises(InputError, match="refine.irls_scale"):
        RefineParams.from_params({"irls_scale": 0})


def _short(**kw) -> RefineParams:
    base = dict(iters=200, coarse_resolution=64, edge_len_lims=(0.02, 0.15), snapshot_every=0, log_every=50)
    return RefineParams.from_params({**base, **kw})


def test_a_short_refine_under_a_blob_stays_closer_with_the_robust_options(case):
    # a large background blob in views 1 and 5 (the 45° views, which no opposite view contradicts),
    # from a coarse mesh on the truth: the plain refinement grows a bump toward it
    v, f = case["gt"]
    blob = P.PerturbParams(mask_blob=P.MaskBlobParams(views=(2, 2), area=(0.15, 0.2)))
    targets, faults = RefineTargets(case["normals"], case["masks"]).with_faults("mask-blob", 9, blob)
    assert faults[0].views == (1, 5)
    before = targets.masks.clone()
    vc, fc = _ellipsoid(3)
    gt = cKDTree(trimesh.sample.sample_surface(trimesh.Trimesh(v, f), 20000, seed=0)[0])

    def worst(params):
        vr, fr, log = refine_mesh(vc, fc, targets, case["rig"], params)
        pts = trimesh.sample.sample_surface(trimesh.Trimesh(vr, fr), 20000, seed=1)[0]
        return float(np.percentile(gt.query(pts)[0], 99)), log

    # at the silhouette weight of before the tenth session (2): at today's 1 the plain run grows no
    # bump toward this blob (0.010 against 0.010), so the test would not see what the options do
    plain, _ = worst(_short(w_sil=2.0, consistency=False, sil_band_px=0, align_normals=False))
    robust, log = worst(_short(w_sil=2.0, consistency=True, sil_band_px=4.0, align_normals=False))
    assert robust < 0.5 * plain, (robust, plain)  # measured: 0.022 against 0.063
    record = next(r["consistency"] for r in log if "consistency" in r)
    assert record["extra"][5] > 0.05 and max(record["missing"]) < 0.01
    assert torch.equal(targets.masks, before)


def test_refine_registers_a_view_that_disagrees_by_a_shift(case):
    # view 2 shifted up by 2 px (a generator's views disagree by a few pixels): every other view
    # sees the height too, so stage 3's mesh mostly holds its place and the registration finds the shift
    n, m = case["normals"], case["masks"]
    theta = torch.zeros(6, 6)
    theta[2, 1] = 2.0
    img = P.warp_images(torch.cat([n * m[..., None], m[..., None]], -1), R.affine_field(theta, RES, RES), "zeros")
    targets = RefineTargets(torch.nn.functional.normalize(img[..., :3], dim=-1, eps=1e-12), img[..., 3].clamp(0, 1))
    vc, fc = _ellipsoid(3)
    log = refine_mesh(vc, fc, targets, case["rig"], _short(register_at=(0.5, 0.75)))[2]
    px = log[-1]["registration_px"]
    assert len(px) == 2 and px[-1][0] == 0.0
    # measured (masks only, the default): 0.92 then 1.34 px (the mesh has followed the view a little
    # by then; each registration takes back more of it), the mirror view 4 0.62, the others under 0.25
    others = max(px[-1][i] for i in (1, 3, 4, 5))
    assert px[0][2] < px[-1][2] < 2.5 and px[-1][2] > 1.0 and px[-1][2] > 2 * others, px
    assert "registration_px" not in refine_mesh(vc, fc, targets, case["rig"], _short(iters=20, register_at=[]))[2][-1]


def test_speckles_find_lone_wrong_normals_and_fill_them_from_their_neighbours(case):
    n, m = case["normals"], case["masks"]
    fg = m > 0.5
    clean = R.speckles(n, m, 20.0)
    assert float(clean.sum()) / float(fg.sum()) < 0.002  # a smooth shape's own normals are not lone
    noisy_t, faults = RefineTargets(n, m).with_faults("noise", 3)
    noisy = faults[0].regions
    got = R.speckles(noisy_t.normals, noisy_t.masks, 20.0)
    inner = R.erode(fg, 1)  # all 8 neighbours foreground: the outline's pixels are not tested
    recall = float((got & noisy & inner).sum()) / float((noisy & inner).sum())
    false = float((got & ~noisy).sum()) / float(fg.sum())
    assert recall > 0.8 and false < 0.005, (recall, false)  # measured at 128²: 0.87, 0
    assert not bool((got & ~inner).any())

    def err(x):
        return float(torch.rad2deg(torch.acos((x * n).sum(-1).clamp(-1, 1)))[fg].mean())

    before = noisy_t.normals.clone()
    filled = R.fill_speckles(noisy_t.normals, noisy_t.masks, got)
    assert torch.equal(noisy_t.normals, before)  # a new tensor
    assert err(filled) < 0.25 * err(noisy_t.normals), (err(filled), err(noisy_t.normals))
    assert torch.allclose(filled.norm(dim=-1)[fg], torch.ones(()), atol=1e-5)
    assert torch.equal(filled[~got], noisy_t.normals[~got])  # only the flagged pixels change


def test_a_crease_and_an_outline_are_not_speckles():
    # two planes meeting at 90° down the middle of a square mask: every interior pixel has
    # neighbours on its own side; and a one-pixel-wide line facing another way, whose pixels have
    # neighbours along it even when outline pixels are tested (min_neighbours=3)
    n = torch.zeros(6, 16, 16, 3)
    n[..., :8, :] = torch.tensor([0.0, 0.0, -1.0])
    n[..., 8:, :] = torch.tensor([-1.0, 0.0, 0.0])
    m = torch.zeros(6, 16, 16)
    m[:, 2:14, 2:14] = 1.0
    m[:, 8, 14:16] = 1.0  # a thin line sticking out of the square, facing another way
    n[:, 8, 14:16] = torch.tensor([0.0, -0.6, -0.8])
    assert not bool(R.speckles(n, m, 20.0).any())
    assert not bool(R.speckles(n, m, 20.0, min_neighbours=3).any())
    # a corner pixel (3 foreground neighbours) that differs from all of them: an outline pixel is
    # not tested by default (the true normal turns fast there), only when asked to
    corner = n.clone()
    corner[0, 2, 2] = torch.tensor([0.0, 1.0, 0.0])
    assert not bool(R.speckles(corner, m, 20.0).any())
    assert R.speckles(corner, m, 20.0, min_neighbours=3).nonzero().tolist() == [[0, 2, 2]]
    n2 = n.clone()
    n2[0, 5, 5] = torch.tensor([0.0, 1.0, 0.0])  # one lone wrong pixel
    assert R.speckles(n2, m, 20.0).nonzero().tolist() == [[0, 5, 5]]
    assert torch.allclose(R.fill_speckles(n2, m, R.speckles(n2, m, 20.0))[0, 5, 5], torch.tensor([0.0, 0.0, -1.0]))


def test_refine_fills_lone_wrong_normals_and_records_their_share(case):
    targets, faults = RefineTargets(case["normals"], case["masks"]).with_faults("noise", 1)
    vc, fc = _ellipsoid(3)
    log = refine_mesh(vc, fc, targets, case["rig"], _short(iters=10))[2]
    share, noisy = log[-1]["speckles"], faults[0].areas  # each view's noisy share of its mask, ~0.1
    assert all(0.75 * a < s <= a for s, a in zip(share, noisy)), (share, noisy)
    clean = refine_mesh(vc, fc, RefineTargets(case["normals"], case["masks"]), case["rig"], _short(iters=10))[2]
    assert max(clean[-1]["speckles"]) < 0.002
    assert "speckles" not in refine_mesh(vc, fc, targets, case["rig"], _short(iters=10, despeckle_deg=0))[2][-1]
