"""Robust stage 3: how far to trust each target pixel when the generated views are faulty.

Generated masks are wrong in ways one view cannot tell (``perturb.py`` models them: a leg cut off,
a blob of background taken for the object, views that disagree by a few pixels). Each function
below turns the targets (and what else stage 3 knows: the rig, the coarse mesh's renders, the
current renders) into per-view, per-pixel weights in [0, 1], ``(6, H, W)``; :func:`optimize.refine_mesh`
multiplies both images of the loss by their product (a weighted L1: w·|p − t| = |w·p − w·t|),
so the loss and its compiled kernel are unchanged. Which are on is :class:`RefineParams`'s
``consistency``, ``missing_fill``, ``sil_band_px``, ``irls_every``, ``warp_blur_px``, ``despeckle_deg``,
``register_at`` and ``register_silhouettes`` (docs/refine.md,
"Robustness to faulty views").

- :func:`mask_consistency` — cross-view consistency of the masks: a mask pixel of view i is
  *extra* when its ray misses the visual hull of the other five views' silhouettes, and
  *missing* when it is background although the other views' hull and the coarse mesh's render
  both show the object there;
- :func:`band_weights` — where a target mask disagrees with the coarse silhouette, trust it
  less the farther it is from the coarse silhouette's outline;
- :func:`residual_weights` — iteratively reweighted: per-pixel (Cauchy) and per-view confidence
  from the current residual;
- :func:`speckles`, :func:`fill_speckles` — isolated wrong normals found and filled in from their
  neighbours (the targets themselves, not a weight);
- :func:`fill_missing` — a missing part inside the coarse silhouette takes the coarse mesh's render
  as its target, at a low weight;
- :func:`blur` — a Gaussian low-pass of both images (a warp of a few pixels costs less);
- :func:`register_views` — each view moved by an affine map onto the current mesh's render;
  :func:`register_silhouettes` — each view moved so that the six silhouettes agree, from the masks alone.

All are pure: new tensors, inputs untouched, no gradients (the weights are constants of the loss).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as tf

from .perturb import REFERENCE_RESOLUTION, dilate, warp_images, warp_weights


def erode(region: torch.Tensor, radius: int = 1) -> torch.Tensor:
    """(..., H, W) bool shrunk by ``radius`` pixels (square neighbourhood; outside the image counts as in)."""
    return ~dilate(~region, radius) if radius > 0 else region.clone()


def flood(seed: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
    """(..., H, W) bool: ``seed`` and every pixel of ``region`` 8-connected to it through ``region``,
    image by image (scipy's ``binary_propagation``)."""
    from scipy.ndimage import binary_propagation

    s, r = seed.reshape(-1, *seed.shape[-2:]).cpu().numpy(), region.reshape(-1, *region.shape[-2:]).cpu().numpy()
    out = np.stack([binary_propagation(a, structure=np.ones((3, 3), bool), mask=a | b) for a, b in zip(s, r)])
    return torch.as_tensor(out, device=seed.device).reshape(seed.shape)


# --------------------------------------------------------------------------- visual hull
def slice_positions(mvp: torch.Tensor, ortho_scale: float, grid: int, w: int) -> torch.Tensor:
    """(B, grid²) float64 image column (pixel-centre coordinates: pixel c spans [c − ½, c + ½]) of each
    point of a ``grid``² lattice filling the frame's square in the horizontal plane (side
    ``ortho_scale``, centred on the origin), in each view of ``mvp`` (B, 4, 4). The rig's views are
    orthographic at elevation 0 (docs/conventions.md): a point's image row depends on its height alone,
    the same in every view, and its column on its horizontal place alone, so the visual hull can be
    carved one image row (one horizontal slice) at a time."""
    lin = (torch.arange(grid, dtype=torch.float64) + 0.5) / grid * ortho_scale - ortho_scale / 2
    x, y = torch.meshgrid(lin, lin, indexing="ij")
    m = mvp.double().cpu()
    cx = m[:, 0, 0, None] * x.flatten() + m[:, 0, 1, None] * y.flatten() + m[:, 0, 3, None]
    return ((cx / m[:, 3, 3, None] + 1.0) * (0.5 * w) - 0.5).to(mvp.device)  # float64: exact pixel borders


def slice_columns(mvp: torch.Tensor, ortho_scale: float, grid: int, w: int) -> torch.Tensor:
    """(B, grid²) the image column (int64) holding each lattice point of :func:`slice_positions`; −1 off the frame."""
    col = torch.floor(slice_positions(mvp, ortho_scale, grid, w) + 0.5).long()
    return torch.where((col >= 0) & (col < w), col, torch.full_like(col, -1))


def check_rig(mvp: torch.Tensor) -> None:
    """The slice carving's assumption: every view's clip x ignores height, clip y is height alone,
    and both are the same affine map of it in every view (orthographic, elevation 0, one scale)."""
    m = mvp.double()
    ok = (
        bool((m[:, 0, 2].abs() < 1e-6).all())
        and bool((m[:, 1, :2].abs() < 1e-6).all())
        and bool(torch.allclose(m[:, 1], m[:1, 1].expand_as(m[:, 1]), atol=1e-6))
        and bool(torch.allclose(m[:, 3], torch.tensor([0.0, 0, 0, 1], dtype=m.dtype, device=m.device)))
    )
    if not ok:
        raise ValueError("mask consistency needs the rig's views: orthographic, elevation 0, one ortho scale")


def others_hull(
    masks: torch.Tensor, mvp: torch.Tensor, ortho_scale: float, grid: int = 0, carve_px: int = 1, spare: int = 0
):
    """(6, H, W) bool: pixel p of view i sees the visual hull of the *other* views' silhouettes
    (``masks`` > 0.5, each grown by ``carve_px`` along its rows so that the hull is conservative).
    Carved per horizontal slice (:func:`slice_columns`) on a ``grid``² lattice (0: half the image
    width, cells 2 pixels wide); each cell is splatted into view i with its footprint. ``spare``: a
    cell is in the hull when at most that many of the other views leave it out (1: a hull that one
    faulty view cannot carve)."""
    check_rig(mvp)
    b, h, w = masks.shape
    grid = grid or max(16, w // 2)
    need = b - 1 - int(spare)
    fg = dilate(masks > 0.5, carve_px, rows_only=True)
    rows = fg.any(2).sum(0) >= need  # elsewhere no cell is inside that many views
    fg = fg[:, rows]
    cols = slice_columns(mvp, ortho_scale, grid, w)  # (B, G²)
    inside = torch.stack([(c >= 0) & fg[j][:, c.clamp_min(0)] for j, c in enumerate(cols)])  # (B, H', G²)
    count = inside.sum(0, dtype=torch.int8)
    out = torch.zeros(b, int(rows.sum()), w + 1, device=masks.device)
    for i in range(b):
        occ = ((count - inside[i].to(torch.int8)) >= need).float()
        idx = torch.where(cols[i] >= 0, cols[i], torch.full_like(cols[i], w)).expand(len(occ), -1)
        out[i].scatter_reduce_(1, idx, occ, "amax")
    full = torch.zeros(b, h, w, dtype=torch.bool, device=masks.device)
    full[:, rows] = out[..., :w] > 0
    foot = max(1, math.ceil(0.75 * w / grid - 0.5))  # a cell seen at 45° is √2 cells wide
    return dilate(full, foot, rows_only=True)


@dataclass(frozen=True)
class Consistency:
    """:func:`mask_consistency`'s result: ``weights`` (6, H, W) in {0, 1}; ``extra`` (mask pixels the
    other views cannot explain) and ``missing`` (background where the other views and the coarse
    mesh show the object), (6, H, W) bool; ``hull`` the other views' hull seen by each view."""

    weights: torch.Tensor
    extra: torch.Tensor
    missing: torch.Tensor
    hull: torch.Tensor

    def shares(self, masks: torch.Tensor) -> tuple[list[float], list[float]]:
        """Per view, the extra and the missing pixels as a share of the view's mask area."""
        area = (masks > 0.5).flatten(1).sum(1).clamp_min(1).double()
        extra = (self.extra.flatten(1).sum(1) / area).tolist()
        missing = (self.missing.flatten(1).sum(1) / area).tolist()
        return extra, missing


def missing_parts(
    fg: torch.Tensor, hull: torch.Tensor, coarse: torch.Tensor, inset_px: int, grow_px: int
) -> torch.Tensor:
    """(6, H, W) bool: background of the masks ``fg`` that the other views' ``hull`` and the coarse
    silhouette ``coarse`` both call object (:func:`mask_consistency`'s *missing*). A core is such
    background ``inset_px`` inside both outlines and ``inset_px`` from the mask, or, for a part too thin
    for that (a coarse leg a few pixels wide), a pixel inside both by one pixel and ``2·inset_px`` from
    the mask: either way a coarse outline lying a few pixels off the true one holds no core. The cores
    are grown back to the coarse outline, flood the background the hull covers and the coarse
    silhouette covers by more than a pixel, and (``grow_px``) reach that far past the coarse silhouette
    through background the hull covers."""
    core = (erode(coarse, inset_px) & erode(hull, inset_px) & ~dilate(fg, inset_px)) | (
        erode(coarse, 1) & erode(hull, 1) & ~dilate(fg, 2 * inset_px)
    )
    missing = dilate(core, 2 * inset_px) & ~fg & coarse
    if grow_px > 0:  # also past the coarse silhouette, through background the other views' hull covers
        allowed = ~fg & hull & dilate(coarse, grow_px)
        grown = flood(core & allowed, ~fg & hull & erode(coarse, 1))
        for _ in range(2 * inset_px + grow_px):
            grown = dilate(grown, 1) & allowed
        missing |= grown
    return missing


@torch.no_grad()
def mask_consistency(
    masks: torch.Tensor,
    mvp: torch.Tensor,
    ortho_scale: float,
    coarse_masks: torch.Tensor | None = None,
    grid: int = 0,
    tolerance_px: int = 1,
    inset_px: int = 3,
    grow_px: int = 0,
    spare: int = 0,
) -> Consistency:
    """Cross-view consistency of the six ``masks`` (6, H, W) seen by the rig's views ``mvp`` (6, 4, 4).

    *Missing* (only with ``coarse_masks``, the coarse mesh's coverage in the same views): background
    that both the coarse silhouette and the other views' hull (:func:`others_hull`) call object,
    found from cores far enough inside both that a coarse outline a few pixels off the truth holds
    none (:func:`missing_parts`). It is found twice: the second time against the hull of the other
    views with their own missing parts filled in, since a view that lacks a leg carves it out of the
    others' hull too (two views dropping the cow's front legs hid each other's). *Extra*: mask pixels
    of view i farther than ``tolerance_px`` from the hull of the other views' masks with their missing
    parts filled in (else a leg one view lacks would make the leg of the opposite view unexplained),
    and, with ``coarse_masks``, farther than ``inset_px`` outside the coarse silhouette (a missing part
    the check did not find must not cost the other views theirs). Both get weight 0, every other pixel 1.
    ``spare``: first, missing parts inside the coarse silhouette are looked for in the hull of all but
    that many of the other views (:func:`others_hull`), so that two views dropping the same part (the
    cow's head and front legs in both 45° views) do not hide it from each other; the passes above then
    run against the whole hull of the masks with those parts filled in (growing past the coarse
    silhouette through the spare hull flagged true background around a part one view dropped).
    Extra pixels are judged against the whole hull.
    """
    fg = masks > 0.5

    def hull_of(m: torch.Tensor, spare_views: int = 0) -> torch.Tensor:
        return others_hull(m.to(masks.dtype), mvp, ortho_scale, grid, spare=spare_views)

    hull = hull_of(fg)
    missing = torch.zeros_like(fg)
    if coarse_masks is not None:
        coarse = coarse_masks > 0.5
        if spare:  # inside the coarse silhouette only (no growing past it): the spare hull is wide
            missing = missing_parts(fg, hull_of(fg, spare), coarse, inset_px, 0)
            if missing.any():
                hull = hull_of(fg | missing)
        found = missing_parts(fg, hull, coarse, inset_px, grow_px) & ~missing
        if found.any():  # again, against the hull of the other views with their missing parts filled in
            missing |= found
            hull = hull_of(fg | missing)
            more = missing_parts(fg, hull, coarse, inset_px, grow_px) & ~missing
            if more.any():
                missing |= more
                hull = hull_of(fg | missing)
    extra = fg & ~dilate(hull, tolerance_px)
    if coarse_masks is not None:  # what the coarse mesh covers too is never distrusted: a part one
        extra &= ~dilate(coarse, inset_px)  # view lacks and the check missed must not cost the others theirs
    weights = (~(extra | missing)).to(masks.dtype)
    return Consistency(weights, extra, missing, hull)


def consistency_lengths(p, resolution: int) -> dict:
    """:func:`mask_consistency`'s pixel lengths for ``resolution``² views from ``p``'s
    ``consistency_tolerance_px``, ``consistency_inset_px`` and ``consistency_grow_px``, which are given
    in pixels of a 256² view, and ``consistency_spare_views`` as it is (stage 3's RefineParams and the masks
    stage's MaskParams both carry them)."""
    px = resolution / REFERENCE_RESOLUTION
    return {
        "tolerance_px": round(p.consistency_tolerance_px * px),
        "inset_px": max(1, round(p.consistency_inset_px * px)),
        "grow_px": round(p.consistency_grow_px * px),
        "spare": p.consistency_spare_views,
    }


# --------------------------------------------------------------------------- coarse silhouette band
def outline_distance(coarse_masks: torch.Tensor) -> torch.Tensor:
    """(6, H, W) distance in pixels from each pixel to the outline of the coarse silhouette
    (``coarse_masks`` > 0.5), inside and outside alike (scipy's exact Euclidean transform)."""
    from scipy.ndimage import distance_transform_edt

    fg = (coarse_masks > 0.5).cpu().numpy()
    out = np.stack([np.where(f, distance_transform_edt(f), distance_transform_edt(~f)) for f in fg])
    return torch.as_tensor(out, dtype=coarse_masks.dtype, device=coarse_masks.device)


@torch.no_grad()
def band_weights(masks: torch.Tensor, coarse_masks: torch.Tensor, band_px: float) -> torch.Tensor:
    """(6, H, W): 1 where the target mask agrees with the coarse silhouette; where they disagree,
    1 within ``band_px`` of the coarse outline, then exp(−(d − band)/band) with the distance d."""
    d = outline_distance(coarse_masks)
    agree = (masks > 0.5) == (coarse_masks > 0.5)
    far = torch.exp(-(d - band_px).clamp_min(0) / max(band_px, 1e-6))
    return torch.where(agree, torch.ones_like(far), far)


# --------------------------------------------------------------------------- iteratively reweighted
def box_blur(x: torch.Tensor, radius: int) -> torch.Tensor:
    """(B, H, W) mean over a (2r + 1)² square (zeros outside)."""
    if radius <= 0:
        return x.clone()
    k = 2 * radius + 1
    return tf.avg_pool2d(x[:, None], k, stride=1, padding=radius, count_include_pad=True)[:, 0]


@torch.no_grad()
def residual_weights(
    pred: torch.Tensor, target: torch.Tensor, scale: float = 0.3, radius: int = 2, view_floor: float = 0.25
) -> torch.Tensor:
    """(6, H, W) confidence from the residual of ``pred`` vs ``target`` ((6, H, W, 4) [n·m, m]).

    Per pixel: r = |Δmask| + mean |Δn|, averaged over a (2·``radius`` + 1)² square (one noisy pixel
    is not a fault, a region is), weight 1 / (1 + (r/``scale``)²) (Cauchy, as IRLS for a robust
    loss). Per view: the median of the six views' mean r over their foreground, divided by this
    view's (at most 1, at least ``view_floor``): a view that disagrees with the mesh more than the
    others counts less. The product of the two."""
    d = (pred - target).abs()
    r = box_blur(d[..., 3] + d[..., :3].mean(-1), radius)
    pixel = 1.0 / (1.0 + (r / max(scale, 1e-6)) ** 2)
    fg = (pred[..., 3] > 0.5) | (target[..., 3] > 0.5)
    per_view = (r * fg).flatten(1).sum(1) / fg.flatten(1).sum(1).clamp_min(1)
    view = ((per_view.median() + 1e-3) / (per_view + 1e-3)).clamp(view_floor, 1.0)  # all 1 when none errs
    return pixel * view[:, None, None]


# --------------------------------------------------------------------------- isolated wrong normals
_NEIGHBOURS = tuple((dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx)


def _shifted(x: torch.Tensor, dy: int, dx: int) -> torch.Tensor:
    """(B, H, W, ...) ``x`` seen from each pixel's neighbour at (dy, dx); zeros past the border."""
    h, w = x.shape[1:3]
    out = torch.zeros_like(x)
    out[:, max(0, -dy) : h - max(0, dy), max(0, -dx) : w - max(0, dx)] = x[
        :, max(0, dy) : h - max(0, -dy), max(0, dx) : w - max(0, -dx)
    ]
    return out


@torch.no_grad()
def speckles(normals: torch.Tensor, masks: torch.Tensor, max_deg: float, min_neighbours: int = 8) -> torch.Tensor:
    """(6, H, W) bool: foreground pixels whose normal is more than ``max_deg`` from the normal of
    every one of their foreground 8-neighbours (at least ``min_neighbours`` of them: by default
    interior pixels only).

    A generator's normal maps have isolated wrong pixels (perturb.py's ``noise``); a true normal
    map is smooth or creased, and a pixel on a crease has neighbours on its own side or along it,
    so it is never alone. At the outline the true normal turns fast (it grazes), and a pixel at a
    corner or a thin tip can differ from all its few neighbours: filling those in cost the cow
    (docs/refine.md, "Lone wrong normals"), so they are not tested. ``normals`` (6, H, W, 3) unit,
    ``masks`` (6, H, W)."""
    fg = masks > 0.5
    best = torch.full(fg.shape, -2.0, dtype=normals.dtype, device=normals.device)
    count = torch.zeros(fg.shape, dtype=torch.int32, device=normals.device)
    for dy, dx in _NEIGHBOURS:
        nb, nb_fg = _shifted(normals, dy, dx), _shifted(fg, dy, dx)
        best = torch.where(nb_fg, torch.maximum(best, (normals * nb).sum(-1)), best)
        count += nb_fg.int()
    return fg & (count >= min_neighbours) & (best < math.cos(math.radians(max_deg)))


@torch.no_grad()
def fill_speckles(normals: torch.Tensor, masks: torch.Tensor, flagged: torch.Tensor, rounds: int = 4) -> torch.Tensor:
    """(6, H, W, 3) ``normals`` with each ``flagged`` pixel replaced by the normalised mean of its
    foreground 8-neighbours that are not flagged (a flagged cluster fills from its rim, ``rounds``
    times at most; what is left keeps its normal). New tensor; the input is untouched."""
    out, bad, fg = normals.clone(), flagged.clone(), masks > 0.5
    for _ in range(rounds):
        if not bool(bad.any()):
            break
        good = (fg & ~bad).to(out.dtype)[..., None]
        total = torch.zeros_like(out)
        for dy, dx in _NEIGHBOURS:
            total += _shifted(out * good, dy, dx)
        fill = bad & (total.norm(dim=-1) > 1e-6)
        out = torch.where(fill[..., None], tf.normalize(total, dim=-1, eps=1e-12), out)
        bad = bad & ~fill
    return out


# --------------------------------------------------------------------------- per-view normal rotation
@torch.no_grad()
def fill_missing(
    normals: torch.Tensor,
    masks: torch.Tensor,
    weights: torch.Tensor,
    missing: torch.Tensor,
    coarse_img: torch.Tensor,
    weight: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[int]]:
    """New normals, masks and weights where a :func:`mask_consistency` missing part lies inside the
    coarse silhouette: the coarse mesh's render (``coarse_img`` (6, H, W, 4) [normal·mask, mask]) as the
    target, at ``weight``. A part that every view able to see it lost (the cow's front legs in both 45°
    views) is then held where the coarse mesh has it instead of left to the views that cannot place it;
    and per view, the pixels filled."""
    where = missing & (coarse_img[..., 3] > 0.5)
    unit = tf.normalize(coarse_img[..., :3], dim=-1, eps=1e-12)
    return (
        torch.where(where[..., None], unit, normals),
        torch.where(where, coarse_img[..., 3], masks),
        torch.where(where, torch.full_like(weights, weight), weights),
        [int(x) for x in where.flatten(1).sum(1)],
    )


def normal_rotations(pred: torch.Tensor, target: torch.Tensor, inset_px: int = 2) -> torch.Tensor:
    """(6, 3, 3) per view, the rotation R that best maps the target's normals onto the render's,
    R·t ≈ p in least squares (Kabsch: the SVD of Σ p tᵀ, a proper rotation) over the pixels both
    ``pred`` and ``target`` ((6, H, W, 4) [n·m, m]) cover, ``inset_px`` inside both outlines.
    A generator's views are each a little rotated (perturb.py's ``rotate``); the shape's detail
    the render lacks averages out over a view. Identity for a view with under 16 such pixels."""
    both = erode((pred[..., 3] > 0.5) & (target[..., 3] > 0.5), inset_px)
    p = pred[..., :3] / pred[..., 3:].clamp_min(1e-6)
    t = target[..., :3] / target[..., 3:].clamp_min(1e-6)
    out = torch.eye(3, dtype=pred.dtype, device=pred.device).repeat(len(pred), 1, 1)
    for i in range(len(pred)):
        if int(both[i].sum()) < 16:
            continue
        m = p[i][both[i]].double().t() @ t[i][both[i]].double()  # Σ p tᵀ
        u, _, vt = torch.linalg.svd(m)
        d = torch.sign(torch.det(u @ vt))
        out[i] = (u @ torch.diag(torch.stack([torch.ones_like(d), torch.ones_like(d), d])) @ vt).to(pred.dtype)
    return out


def rotation_degrees(rot: torch.Tensor) -> list[float]:
    """Each (3, 3) rotation's angle in degrees."""
    cos = ((torch.diagonal(rot, dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    return torch.rad2deg(torch.acos(cos)).tolist()


# --------------------------------------------------------------------------- warp-tolerant comparison
def gaussian_kernel(sigma: float) -> torch.Tensor:
    """1-D normalised Gaussian of ``sigma`` pixels, radius ⌈2σ⌉."""
    r = max(1, math.ceil(2 * sigma))
    x = torch.arange(-r, r + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def blur(img: torch.Tensor, sigma: float) -> torch.Tensor:
    """(B, H, W, C) image low-passed by a separable Gaussian of ``sigma`` pixels (zeros outside),
    differentiable; ``sigma`` <= 0 returns the image itself."""
    if sigma <= 0:
        return img
    k = gaussian_kernel(sigma).to(img)
    r = (len(k) - 1) // 2
    b, h, w, c = img.shape
    x = img.permute(0, 3, 1, 2).reshape(b * c, 1, h, w)
    x = tf.conv2d(x, k.view(1, 1, 1, -1), padding=(0, r))
    x = tf.conv2d(x, k.view(1, 1, -1, 1), padding=(r, 0))
    return x.view(b, c, h, w).permute(0, 2, 3, 1)


def resample(weights: torch.Tensor, resolution: int) -> torch.Tensor:
    """(6, H, W) weights at ``resolution``² (area mean down, bilinear up), as ``RefineTargets.image``."""
    if weights.shape[-1] == resolution:
        return weights
    mode = "area" if resolution < weights.shape[-1] else "bilinear"
    return tf.interpolate(weights[:, None], size=(resolution, resolution), mode=mode)[:, 0]


# --------------------------------------------------------------------------- per-view registration
def affine_field(theta: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """(B, H, W, 2) displacements in pixels (column, row) of per-view affine maps ``theta`` (B, 6):
    e(q) = t + M·u, u the pixel's position in [-1, 1]² about the view's centre, t = theta[:, :2]
    and M = theta[:, 2:] as a 2×2 (row-major), both in pixels."""
    ys = torch.linspace(-1.0, 1.0, h, dtype=theta.dtype, device=theta.device)
    xs = torch.linspace(-1.0, 1.0, w, dtype=theta.dtype, device=theta.device)
    u = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), -1)  # (H, W, 2): column, row
    m = theta[:, 2:].view(-1, 2, 2)
    return theta[:, None, None, :2] + torch.einsum("bij,hwj->bhwi", m, u)


@torch.no_grad()
def clamp_maps_(theta: torch.Tensor, max_px: float) -> None:
    """Shrink each affine map of ``theta`` (B, 6, :func:`affine_field`) in place so that it moves no
    corner of its view farther than ``max_px``: |t| + |M|·√2 bounds the corner displacement."""
    reach = theta[:, :2].norm(dim=1) + theta[:, 2:].abs().sum(1)
    theta.mul_((max_px / reach.clamp_min(max_px))[:, None])


def register_views(
    pred: torch.Tensor,
    target: torch.Tensor,
    weights: torch.Tensor | None = None,
    fixed: Sequence[int] = (0,),
    levels: Sequence[int] = (64, 128),
    steps: int = 40,
    max_px: float = 4.0,
    init: torch.Tensor | None = None,
    channels: Sequence[int] = (0, 1, 2, 3),
) -> torch.Tensor:
    """(6, 6) per-view affine maps (:func:`affine_field`, pixels of the targets' resolution) that move
    each ``target`` view onto ``pred`` ((6, H, W, 4) [n·m, m]): minimise the L1 of the two, both
    area-downsampled to each of ``levels`` in turn (coarse to fine: a wider basin first, and cheap),
    ``weights`` (6, H, W) on the target's pixels moved with them (where they are 0, neither image
    counts); the ``fixed`` views (the start view: the reference the others disagree with) stay put,
    and every map is clamped to ``max_px`` at the view's corners."""
    b, h, w, _ = target.shape
    theta = torch.zeros(b, 6, dtype=torch.float32) if init is None else init.detach().clone().float()
    theta.requires_grad_(True)
    free = torch.ones(b, 1)
    free[list(fixed)] = 0.0
    # weighted L1, w·|T − P| at the target's moved pixels: the weights move with the target
    ch = list(channels)
    target, pred = target[..., ch], pred[..., ch]
    tgt = target if weights is None else torch.cat([target * weights[..., None], weights[..., None]], -1)

    def down(img: torch.Tensor, r: int) -> torch.Tensor:
        if r >= h:
            return img.float()
        return tf.interpolate(img.permute(0, 3, 1, 2).float(), size=(r, r), mode="area").permute(0, 2, 3, 1)

    adam = torch.optim.Adam([theta], lr=0.05)
    with torch.enable_grad():
        for r in levels:
            p, t, k = down(pred.detach(), r), down(tgt.detach(), r), min(r, h) / h
            for _ in range(steps):
                adam.zero_grad()
                moved = warp_images(t, affine_field(theta * free * k, t.shape[1], t.shape[2]), "zeros")
                if weights is not None:  # [w·T, w] moved: w·T − w·P
                    loss = (moved[..., :-1] - moved[..., -1:] * p).abs().mean()
                else:
                    loss = (moved - p).abs().mean()
                loss.backward()
                adam.step()
                clamp_maps_(theta, max_px)
    return (theta * free).detach()


def silhouette_deficit(masks: torch.Tensor, positions: torch.Tensor, weights: torch.Tensor | None = None):
    """(B,) per view, the share of its mask that the *other* views' silhouettes cannot explain: mask
    pixels whose ray misses the visual hull of the others (``masks`` (B, H', W) soft, in [0, 1], the
    same H' image rows of every view; ``positions`` (B, G²) the lattice's columns, :func:`slice_positions`).
    Soft and differentiable: a lattice point lies inside view j as much as view j's mask, linearly
    interpolated along the row, covers it; inside the others' hull as the product over them; and a pixel
    is explained by 1 − Π(1 − inside) over the points it sees (each point counted in the pixel that holds
    it). ``weights`` (B, H', W) weigh each view's unexplained pixels (its area stays the whole mask).
    Consistent silhouettes of one object score 0, up to their antialiased edges."""
    b, h, w = masks.shape
    c0 = positions.floor()
    a = (positions - c0).to(masks.dtype)[:, None]
    on = ((c0 >= 0) & (c0 < w - 1)).to(masks.dtype)[:, None]
    idx = c0.long().clamp(0, w - 2)[:, None].expand(b, h, -1)
    inside = (torch.gather(masks, 2, idx) * (1 - a) + torch.gather(masks, 2, idx + 1) * a) * on
    logs = torch.log(inside.clamp_min(1e-6))
    others = torch.exp(logs.sum(0, keepdim=True) - logs)  # (B, H', G²): inside every other view
    pixel = torch.floor(positions + 0.5).long().clamp(0, w - 1)[:, None].expand(b, h, -1)
    missed = torch.zeros_like(masks).scatter_add_(2, pixel, torch.log1p(-others.clamp(max=1 - 1e-6)))
    unexplained = masks * torch.exp(missed)  # exp(Σ log(1 − inside)): no point of the ray inside
    if weights is not None:
        unexplained = unexplained * weights
    return unexplained.sum((1, 2)) / masks.sum((1, 2)).clamp_min(1.0)


def register_silhouettes(
    masks: torch.Tensor,
    mvp: torch.Tensor,
    ortho_scale: float,
    weights: torch.Tensor | None = None,
    fixed: Sequence[int] = (0,),
    levels: Sequence[int] = (64, 128),
    steps: int = 40,
    rows: int = 32,
    pull: float = 1e-3,
    max_px: float = 4.0,
    seed: int = 0,
) -> torch.Tensor:
    """(B, 6) per-view affine maps (:func:`affine_field`, pixels of the masks' resolution) that make the
    ``masks`` (B, H, W) of the rig's views ``mvp`` consistent with each other, from the masks alone:
    minimise the summed :func:`silhouette_deficit` of the moved masks, area-downsampled to each of
    ``levels`` in turn, over ``rows`` random object rows a step (seeded by ``seed``), plus ``pull`` × the
    squared maps in pixels of a 256² view. Silhouettes pin a view's map only where the slices they cut are
    not convex (legs, gaps, concave sides), and views 1 and 5, which no other view mirrors, least; where
    they cannot, the pull keeps the view where it is. The ``fixed`` views stay put, and every map is
    clamped to ``max_px`` (of a 256² view) at the view's corners. Unlike :func:`register_views` no mesh is
    needed, so it can run before the mesh has bent to follow a view that disagrees. ``weights`` (B, H, W):
    how much each mask pixel's own deficit counts (0 on pixels known to be wrong); the masks carve the
    hull as they are, so pass them with their known faults mended."""
    check_rig(mvp)
    b, h, _ = masks.shape
    ref = REFERENCE_RESOLUTION / h  # the maps are optimised in pixels of a 256² view
    dev = masks.device
    theta = torch.zeros(b, 6, dtype=torch.float32, device=dev, requires_grad=True)
    free = torch.ones(b, 1, device=dev)
    free[list(fixed)] = 0.0
    gen = torch.Generator().manual_seed(int(seed))  # on the CPU: the same rows on every device
    adam = torch.optim.Adam([theta], lr=0.05)
    with torch.enable_grad():
        for r in levels:
            r = min(r, h)
            down = (lambda x: x) if r == h else (lambda x: tf.interpolate(x[:, None], size=(r, r), mode="area")[:, 0])
            m = down(masks.float())
            wt = None if weights is None else down(weights.float())
            pos = slice_positions(mvp, ortho_scale, r, r)
            object_rows = (m > 0.5).any(2).any(0).nonzero().squeeze(1)
            for _ in range(steps):
                pick = object_rows[torch.randperm(len(object_rows), generator=gen)[:rows].to(dev)].sort().values
                adam.zero_grad()
                e = affine_field(theta * free * (r / REFERENCE_RESOLUTION), r, r)[:, pick]
                moved = warp_images(m[..., None], e, "zeros", pick)[..., 0]
                deficit = silhouette_deficit(moved, pos, None if wt is None else warp_weights(wt, e, pick))
                loss = deficit.sum() + pull * (theta * free).square().sum()
                loss.backward()
                adam.step()
                clamp_maps_(theta, max_px)
    return (theta * free / ref).detach().cpu()  # as register_views': the maps live on the CPU
