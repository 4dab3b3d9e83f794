"""Localized refinement: the pure functions of stage 3 with a region (docs/refine.md "Localized refinement").

The region is (V,) weights in [0, 1] on the coarse mesh (mesh/region.py). A vertex of weight 0 is
*fixed*: it never moves and no remeshing operation touches a face whose corners are all fixed
(remesh/remesh.py ``movable``). The others move, each step scaled by :func:`step_scale`: the
weight times a smooth falloff from 0 at the fixed part to 1 at ``falloff`` (units of the bbox
diagonal) inside it, so no step or crease appears at the border. The border is measured from
:func:`border_points`: the fixed vertices and points along the edges between them, which never
move. The loss counts the pixels where the region is visible (:func:`pixel_weights`), and the
targets outside it are the coarse mesh's own renders (:func:`composite`).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy import ndimage
from scipy.spatial import cKDTree

from ..job.errors import InputError


def border_points(vertices, faces, fixed, per_edge: int = 8) -> np.ndarray:
    """(N, 3) the ``fixed`` (V,) bool vertices and ``per_edge`` points along every edge between two
    of them (the fixed part of the surface, to measure distances from); (0, 3) when none is fixed."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fixed = np.asarray(fixed, bool)
    e = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1), axis=0)
    e = e[fixed[e[:, 0]] & fixed[e[:, 1]]]
    t = (np.arange(1, per_edge + 1) / (per_edge + 1))[None, :, None]
    along = (v[e[:, 0], None] * (1 - t) + v[e[:, 1], None] * t).reshape(-1, 3)
    return np.concatenate([v[fixed], along])


def falloff(distance: torch.Tensor, width: float) -> torch.Tensor:
    """Smoothstep from 0 at distance 0 to 1 at ``width`` (1 everywhere past 0 when ``width`` is 0)."""
    if width <= 0:
        return (distance > 0).to(distance.dtype)
    x = (distance / width).clamp(0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


class BorderDistance:
    """Distance from points to the fixed part of the surface (:func:`border_points`; a KD-tree)."""

    def __init__(self, points: np.ndarray):
        self.tree = cKDTree(points) if len(points) else None

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if self.tree is None:  # nothing is fixed: every point is far inside
            return torch.full((x.shape[0],), float("inf"), dtype=x.dtype, device=x.device)
        d, _ = self.tree.query(x.detach().cpu().double().numpy(), workers=1)
        return torch.as_tensor(d, dtype=x.dtype, device=x.device)


def step_scale(weights: torch.Tensor, distance: torch.Tensor, width: float) -> torch.Tensor:
    """(V,) each vertex's step multiplier: its weight times :func:`falloff` of its distance to the
    border; exactly 0 where the weight is 0."""
    s = weights * falloff(distance, width)
    return torch.where(weights > 0, s, torch.zeros_like(s))


def fixed_edge_lengths(vertices, faces, fixed, lims: tuple[float, float]) -> np.ndarray:
    """(V,) each vertex's mean edge length, clamped to ``lims`` (where ``fixed``; else 0): the
    reference length a fixed vertex keeps, so the edges from it split toward the region's
    lengths gradually (remesh/optimizer.py averages the two ends)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    e = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1), axis=0)
    length = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    total = np.bincount(e.reshape(-1), np.repeat(length, 2), minlength=len(v))
    count = np.bincount(e.reshape(-1), minlength=len(v))
    mean = np.clip(total / np.maximum(count, 1), *lims)
    return np.where(np.asarray(fixed, bool), mean, 0.0)


def fill_background(values: torch.Tensor, covered: torch.Tensor) -> torch.Tensor:
    """(B, H, W) ``values`` where ``covered``, elsewhere the value of the nearest covered pixel
    (a view with no covered pixel: 0). Lets a region's silhouette grow or shrink: the background
    around the region counts, the background around the fixed part does not."""
    vals = values.detach().cpu().numpy()
    cov = covered.detach().cpu().numpy().astype(bool)
    out = np.zeros_like(vals)
    for i in range(len(vals)):
        if not cov[i].any():
            continue
        _, (r, c) = ndimage.distance_transform_edt(~cov[i], return_indices=True)
        out[i] = vals[i][r, c]
    return torch.as_tensor(out, dtype=values.dtype, device=values.device)


def pixel_weights(region: torch.Tensor, covered: torch.Tensor, background: torch.Tensor) -> torch.Tensor:
    """(B, H, W) loss weights: the rendered region weight where the mesh covers the pixel, the
    coarse mesh's filled-in region (:func:`fill_background`) elsewhere."""
    return torch.where(covered, region, background)


def composite(
    generated_normals: torch.Tensor,
    generated_masks: torch.Tensor,
    coarse_normals: torch.Tensor,
    coarse_masks: torch.Tensor,
    weight: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The targets of a localized refinement: generated (6, H, W, 3) unit normals and (6, H, W)
    masks where ``weight`` (6, H, W) is 1, the coarse mesh's own where it is 0, blended between
    (premultiplied by the masks, then renormalised). Returns (normals, masks)."""
    if weight.shape != generated_masks.shape or coarse_masks.shape != generated_masks.shape:
        raise InputError(
            f"region compositing needs images of one size: weights {tuple(weight.shape)}, generated "
            f"{tuple(generated_masks.shape)}, coarse {tuple(coarse_masks.shape)}",
            "rerun the render stage so the coarse renders have the generated views' size",
        )
    w = weight.clamp(0.0, 1.0)
    mask = w * generated_masks + (1.0 - w) * coarse_masks
    n = (w * generated_masks)[..., None] * generated_normals + ((1.0 - w) * coarse_masks)[..., None] * coarse_normals
    n = torch.nn.functional.normalize(n, dim=-1, eps=1e-12)
    return n, mask


def check_region(weights, vertices: int) -> torch.Tensor:
    """``weights`` as a (V,) float32 tensor, checked (mesh/region.py ``check_weights``)."""
    from ..mesh.region import check_weights

    w = weights.detach().cpu().numpy() if torch.is_tensor(weights) else weights
    return torch.as_tensor(check_weights(w, vertices))


@torch.no_grad()
def region_images(vertices, faces, weights, rig, resolution: int, width: float, device="cpu") -> torch.Tensor:
    """(6, R, R) how much of each pixel of the rig's views is the region, the compositing weights of
    :func:`composite`: on the coarse mesh's faces with a region corner, :func:`falloff` of the
    distance from the pixel's surface point to the border (:func:`border_points`, the distance the
    steps fade over in stage 3) times the region's weight there (the interpolated weight over the
    interpolated share of region corners: the corners' own weight, however near a fixed corner); 0
    on the fixed faces; filled into the background (:func:`fill_background`).

    Per pixel, not per coarse vertex: interpolating the vertices' blend over the coarse faces
    would spread the band over a whole ring of coarse faces (0.06-0.09 of the diagonal on the
    benchmark's 500-face meshes) however narrow ``width`` is (docs/refine.md "Region runs measured
    on what a job fits")."""
    from .views import ViewRenderer

    w = check_region(weights, len(vertices))
    border = BorderDistance(border_points(vertices, faces, (w <= 0).numpy()))
    v = torch.as_tensor(np.asarray(vertices), dtype=torch.float32, device=device)
    f = torch.as_tensor(np.asarray(faces), dtype=torch.int64, device=device)
    renderer = ViewRenderer(rig, device)
    # one render interpolates, per pixel: the region corners' share (0 on the fixed faces), the weight, the point
    renderer.render(
        v, f, resolution, attribute=torch.cat([(w > 0).float()[:, None], w[:, None], v.cpu()], 1).to(device)
    )
    px = renderer.last_attribute
    share, points = px[..., 0], px[..., 2:]
    weight = px[..., 1] / share.clamp_min(1e-12)
    covered = renderer.last_covered
    near = falloff(border(points.reshape(-1, 3)).reshape(share.shape), width)
    blend = torch.where(covered & (share > 0), weight.clamp(0.0, 1.0) * near, torch.zeros_like(share))
    return fill_background(blend, covered)
