"""Fitting a picture's object onto a silhouette: the similarity transform that maximises mask IoU.

The single stage's image-guided branch (stages/guide_image.py) puts the user's picture where the
coarse mesh's start-view silhouette is. A :class:`Similarity` maps picture pixels to target
pixels, ``dst = scale · M(θ) · src + t`` in continuous pixel coordinates (x right, y down, pixel
``(row i, col j)`` has its centre at ``(j + 0.5, i + 0.5)``); ``θ > 0`` turns the picture
counter-clockwise as seen.

:func:`fit_similarity` starts from the masks' moments (area → scale, centroid → translation,
principal axis → rotation when the shapes are elongated enough to have one), then refines by one
of two local methods (measured against each other by ``meshrefine bench imagefit``, docs/multiview.md):

- ``search``: a compass search on (log scale, tx, ty, θ), steps expressed as the displacement they
  cause at the silhouette's radius, halved when no move improves the soft IoU;
- ``gradient``: Adam on the same parameters, the soft IoU made differentiable by ``grid_sample``.

The soft IoU compares the bilinearly sampled (and, when shrinking, Gaussian-prefiltered) picture
mask with the target mask; :func:`warp_plane` samples any plane (mask, RGB channel) the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy import ndimage

FIT_METHODS = ("search", "gradient", "moments")
#: grid_sample mode: bilinear makes the IoU piecewise linear in a shift, flat between whole-pixel alignments
MODE = "bicubic"


@dataclass(frozen=True)
class Similarity:
    """``dst = scale · M(θ) · src + (tx, ty)``, M(θ) = [[cos, sin], [−sin, cos]] (counter-clockwise as seen)."""

    scale: float = 1.0
    rotation_deg: float = 0.0
    tx: float = 0.0
    ty: float = 0.0

    def matrix(self) -> np.ndarray:
        """The 2×3 affine matrix of src → dst."""
        c, s = math.cos(math.radians(self.rotation_deg)), math.sin(math.radians(self.rotation_deg))
        return np.array([[self.scale * c, self.scale * s, self.tx], [-self.scale * s, self.scale * c, self.ty]])

    def apply(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) picture points (x, y) → target points."""
        a = self.matrix()
        return np.asarray(xy, np.float64) @ a[:, :2].T + a[:, 2]

    def as_dict(self) -> dict:
        return {
            "scale": round(self.scale, 6),
            "rotation_deg": round(self.rotation_deg, 4),
            "translation": [round(self.tx, 4), round(self.ty, 4)],
        }


@dataclass
class FitOptions:
    """How :func:`fit_similarity` searches (the single stage's ``image_*`` parameters set them)."""

    method: str = "search"  # one of FIT_METHODS
    max_rotation_deg: float = 10.0  # 0: scale and translation only
    min_step_px: float = 1 / 32  # search: stop when a step moves the silhouette's edge less than this
    max_evaluations: int = 400  # search: per level (a picture of another shape drifts on and on)
    #: both masks blurred by this σ (target pixels) for the soft IoU: without it bilinear sampling is
    #: sharper at whole-pixel offsets than between them, and the IoU's optimum is pulled toward them
    smooth_px: float = 1.0
    gradient_iters: int = 200


@dataclass
class FitResult:
    transform: Similarity
    iou: float  # hard IoU of the warped mask (> 0.5) with the target
    iou_moments: float  # the same for the moments' start
    method: str
    evaluations: int = 0
    history: list = field(default_factory=list)


# --------------------------------------------------------------------------- moments
def moments(mask: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(area, centroid (x, y), 2×2 covariance) of a soft mask, in continuous pixel coordinates."""
    w = np.asarray(mask, np.float64)
    area = float(w.sum())
    if area <= 0:
        raise ValueError("empty mask")
    rows, cols = np.indices(w.shape, dtype=np.float64)
    x, y = cols + 0.5, rows + 0.5
    cx, cy = (w * x).sum() / area, (w * y).sum() / area
    dx, dy = x - cx, y - cy
    cov = np.array([[(w * dx * dx).sum(), (w * dx * dy).sum()], [(w * dx * dy).sum(), (w * dy * dy).sum()]]) / area
    return area, np.array([cx, cy]), cov


def principal_angle(cov: np.ndarray, min_elongation: float = 1.2) -> float | None:
    """Angle (radians, from +x toward +y) of the covariance's major axis; None when the shape is
    too round to have one (eigenvalue ratio below ``min_elongation``)."""
    ev = np.linalg.eigvalsh(cov)
    if ev[0] <= 0 or ev[1] / ev[0] < min_elongation:
        return None
    return 0.5 * math.atan2(2 * cov[0, 1], cov[0, 0] - cov[1, 1])


def moments_start(src: np.ndarray, tgt: np.ndarray, max_rotation_deg: float = 10.0) -> Similarity:
    """The similarity that matches the masks' areas, centroids and (within ±``max_rotation_deg``) major axes."""
    a_s, c_s, cov_s = moments(src)
    a_t, c_t, cov_t = moments(tgt)
    scale = math.sqrt(a_t / a_s)
    theta = 0.0
    if max_rotation_deg > 0:
        phi_s, phi_t = principal_angle(cov_s), principal_angle(cov_t)
        if phi_s is not None and phi_t is not None:
            d = (phi_s - phi_t + math.pi / 2) % math.pi - math.pi / 2  # axes have no direction
            theta = float(np.clip(math.degrees(d), -max_rotation_deg, max_rotation_deg))
    rot = Similarity(scale, theta).matrix()[:, :2]
    t = c_t - rot @ c_s
    return Similarity(scale, theta, float(t[0]), float(t[1]))


# --------------------------------------------------------------------------- sampling
def prefilter(plane: np.ndarray, scale: float, blur_px: float = 0.0) -> np.ndarray:
    """Gaussian antialiasing of a plane about to be shrunk by ``scale`` (σ = (1/scale − 1)/2 pixels),
    and a blur of ``blur_px`` pixels of the result (σ = blur_px / scale here) on top."""
    alias = (1.0 / scale - 1.0) / 2.0 if scale < 1 else 0.0
    sigma = math.hypot(alias, blur_px / scale)
    a = np.asarray(plane, np.float32)
    if sigma <= 0.05:
        return a
    return ndimage.gaussian_filter(a, sigma=(sigma, sigma, 0) if a.ndim == 3 else sigma, mode="nearest")


def _grid(params: torch.Tensor, src_shape: tuple[int, int], dst_shape: tuple[int, int]) -> torch.Tensor:
    """grid_sample's (1, H, W, 2) grid: each target pixel centre mapped back into the picture.
    ``params`` = (log scale, tx, ty, θ in radians), a tensor so the gradient method can differentiate it."""
    log_s, tx, ty, th = params[0], params[1], params[2], params[3]
    h, w = dst_shape
    dev, dt = params.device, params.dtype
    y, x = torch.meshgrid(
        torch.arange(h, device=dev, dtype=dt) + 0.5, torch.arange(w, device=dev, dtype=dt) + 0.5, indexing="ij"
    )
    u, v = x - tx, y - ty
    c, s, inv = torch.cos(th), torch.sin(th), torch.exp(-log_s)
    xs = inv * (c * u - s * v)  # M(θ)^T (dst − t) / scale
    ys = inv * (s * u + c * v)
    sh, sw = src_shape
    return torch.stack([2 * xs / sw - 1, 2 * ys / sh - 1], dim=-1)[None]


def _params(sim: Similarity) -> torch.Tensor:
    return torch.tensor([math.log(sim.scale), sim.tx, sim.ty, math.radians(sim.rotation_deg)], dtype=torch.float32)


def _similarity(p) -> Similarity:
    p = [float(v) for v in p]
    return Similarity(math.exp(p[0]), math.degrees(p[3]), p[1], p[2])


def _sample(src: torch.Tensor, params: torch.Tensor, dst_shape: tuple[int, int], fill: float = 0.0) -> torch.Tensor:
    """(C, H, W) picture planes sampled at the target grid (bilinear; ``fill`` outside the picture)."""
    g = _grid(params, tuple(src.shape[-2:]), dst_shape)
    out = torch.nn.functional.grid_sample((src - fill)[None], g, mode=MODE, padding_mode="zeros", align_corners=False)
    return out[0] + fill


def warp_plane(plane: np.ndarray, sim: Similarity, shape: tuple[int, int], fill: float = 0.0) -> np.ndarray:
    """(H, W) or (H, W, C) picture plane → ``shape`` target plane through ``sim`` (prefiltered when shrinking)."""
    a = prefilter(plane, sim.scale)
    t = torch.from_numpy(np.ascontiguousarray(a[None] if a.ndim == 2 else np.moveaxis(a, -1, 0)))
    with torch.no_grad():
        out = _sample(t, _params(sim), shape, fill).numpy()
    return out[0] if a.ndim == 2 else np.moveaxis(out, 0, -1)


def soft_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    inter = (a * b).sum()
    return inter / (a.sum() + b.sum() - inter).clamp_min(1e-9)


def hard_iou(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a) > 0.5, np.asarray(b) > 0.5
    union = (a | b).sum()
    return float((a & b).sum() / union) if union else 1.0


# --------------------------------------------------------------------------- refinement
def _compass(score, p: torch.Tensor, unit: torch.Tensor, coords, lim: float, step: float, stop: float, most: int):
    """Pattern search (Hooke–Jeeves) of ``score`` from ``p``: a sweep tries each coordinate ± ``step`` ×
    its ``unit`` and keeps what improves; after an improving sweep the same overall move is tried
    again from there (the pattern move, so a diagonal ridge is climbed in strides, not a zigzag); a
    sweep that improves nothing halves the step, down to ``stop`` or ``most`` evaluations. (p, evaluations)."""
    n = 0

    def value(q: torch.Tensor) -> float:
        nonlocal n
        n += 1
        return -math.inf if abs(float(q[3])) > lim + 1e-12 else score(q)

    def sweep(q: torch.Tensor, sq: float) -> tuple[torch.Tensor, float]:
        for k in coords:
            for sign in (1.0, -1.0):
                r = q.clone()
                r[k] += sign * step * unit[k]
                sr = value(r)
                if sr > sq + 1e-9:
                    q, sq = r, sr
                    break
        return q, sq

    best = value(p)
    while step >= stop and n < most:
        q, sq = sweep(p, best)
        if sq <= best:
            step /= 2
            continue
        while n < most:  # pattern moves while they pay
            r = q + (q - p)
            p, best = q, sq
            q, sq = sweep(r, value(r))
            if sq <= best:
                break
    return p, n


def _planes(src_mask: np.ndarray, tgt: np.ndarray, scale: float, factor: int, smooth: float):
    """(1, h, w) picture and (H/factor, W/factor) target tensors for the soft IoU at 1/factor size."""
    t = _shrink(tgt, factor)
    if smooth > 0:
        t = ndimage.gaussian_filter(t, smooth, mode="constant")
    return torch.from_numpy(prefilter(src_mask, scale / factor, smooth))[None], torch.from_numpy(t)


def _search(src_mask: np.ndarray, tgt: np.ndarray, start: Similarity, radius: float, opts: FitOptions):
    """Compass search from ``start``, steps in edge pixels (at ``radius``): from 4 px to 0.5 px on the
    half-size target, then to ``min_step_px`` at full size."""
    p = _params(start).double()
    unit = torch.tensor([1 / radius, 1.0, 1.0, 1 / radius], dtype=torch.float64)  # one edge pixel
    coords = [0, 1, 2, 3] if opts.max_rotation_deg > 0 else [0, 1, 2]
    lim = math.radians(opts.max_rotation_deg)
    n = 0
    for factor, step, stop in ((2, 4.0, 0.5), (1, 0.5, opts.min_step_px)):
        src, t = _planes(src_mask, tgt, start.scale, factor, opts.smooth_px)
        half = torch.tensor([0.0, math.log(factor), 0.0, 0.0], dtype=torch.float64)
        level = torch.tensor([1.0, 1 / factor, 1 / factor, 1.0], dtype=torch.float64)

        def score(q: torch.Tensor, src=src, t=t, half=half, level=level) -> float:
            q = torch.cat([q[:1] - half[1:2], q[1:] * level[1:]])
            return float(soft_iou(_sample(src, q.float(), tuple(t.shape))[0], t))

        p, k = _compass(score, p, unit, coords, lim, step, stop, opts.max_evaluations)
        n += k
    return _similarity(p), n


def _shrink(plane: np.ndarray, factor: int) -> np.ndarray:
    """(H, W) plane averaged over factor × factor blocks (H and W multiples of factor)."""
    a = np.asarray(plane, np.float32)
    if factor == 1:
        return a
    h, w = a.shape
    return a[: h - h % factor, : w - w % factor].reshape(h // factor, factor, w // factor, factor).mean(axis=(1, 3))


def _gradient(src: torch.Tensor, tgt: torch.Tensor, start: Similarity, radius: float, opts: FitOptions):
    """Adam on the soft IoU, parameters scaled to edge pixels, learning rate 1 px → 0.01 px (cosine)."""
    shape = tuple(tgt.shape)
    unit = torch.tensor([1 / radius, 1.0, 1.0, 1 / radius])
    u = (_params(start) / unit).clone().requires_grad_(True)
    mask = torch.tensor([1.0, 1.0, 1.0, 1.0 if opts.max_rotation_deg > 0 else 0.0])
    opt = torch.optim.Adam([u], lr=1.0)
    n = max(1, opts.gradient_iters)
    lim = math.radians(opts.max_rotation_deg) * radius
    for i in range(n):
        for g in opt.param_groups:
            g["lr"] = 0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * i / n))
        opt.zero_grad()
        loss = -soft_iou(_sample(src, u * unit, shape)[0], tgt)
        loss.backward()
        u.grad *= mask
        opt.step()
        with torch.no_grad():
            u[3].clamp_(-lim, lim)
    return _similarity((u * unit).detach()), n


def fit_similarity(src_mask: np.ndarray, tgt_mask: np.ndarray, opts: FitOptions | None = None) -> FitResult:
    """The similarity putting the picture's (soft) mask ``src_mask`` on ``tgt_mask`` with the largest IoU."""
    opts = opts or FitOptions()
    if opts.method not in FIT_METHODS:
        raise ValueError(f"unknown fit method {opts.method!r} (one of {', '.join(FIT_METHODS)})")
    start = moments_start(src_mask, tgt_mask, opts.max_rotation_deg)
    tgt = np.asarray(tgt_mask, np.float32)
    iou0 = hard_iou(warp_plane(src_mask, start, tgt.shape), tgt)
    if opts.method == "moments":
        return FitResult(start, iou0, iou0, "moments", 1)
    radius = max(1.0, math.sqrt(float(tgt.sum()) / math.pi))
    if opts.method == "search":
        with torch.no_grad():
            sim, n = _search(src_mask, tgt, start, radius, opts)
    else:
        sim, n = _gradient(*_planes(src_mask, tgt, start.scale, 1, opts.smooth_px), start, radius, opts)
    src, t = _planes(src_mask, tgt, start.scale, 1, opts.smooth_px)
    with torch.no_grad():
        soft = [float(soft_iou(_sample(src, _params(s), tgt.shape)[0], t)) for s in (start, sim)]
    if soft[1] < soft[0]:  # never worse than the start
        sim = start
    return FitResult(sim, hard_iou(warp_plane(src_mask, sim, tgt.shape), tgt), iou0, opts.method, n + 1)


def corner_error(fitted: Similarity, truth: Similarity, mask: np.ndarray) -> float:
    """The largest distance (target pixels) between where ``fitted`` and ``truth`` put the corners of
    the picture mask's bounding box: a bound on the error of every object pixel (both maps are affine)."""
    rows, cols = np.nonzero(np.asarray(mask) > 0.5)
    x0, x1, y0, y1 = cols.min(), cols.max() + 1.0, rows.min(), rows.max() + 1.0
    corners = np.array([[x0, y0], [x1, y0], [x0, y1], [x1, y1]], np.float64)
    return float(np.linalg.norm(fitted.apply(corners) - truth.apply(corners), axis=1).max())
