"""Faults of generated target views, for robustness benchmarks (``meshrefine bench refine --perturb``).

Generated views are never one consistent rendering: Segment Anything cuts a leg off in one view or
takes a blob of background in another, Wonder3D's six views disagree by a few pixels in shape, and
its normals are a little rotated and noisy. Each kind below is one pure function over the targets'
tensors — ``(6, H, W, 3)`` start-frame normals (zero vectors on the background, as
:func:`~meshrefine_core.refine.render_targets` writes them) and ``(6, H, W)`` masks in [0, 1] — with a
generator (or seed) and its parameters (a :class:`~meshrefine_core.job.params.Params` dataclass whose
defaults are the issue's ranges). It returns new tensors (the inputs are never modified) and a
:class:`Fault`: which views, the area of each as a fraction of that view's mask, and the faulty pixels
per view (to measure errors "near the fault" later).

Kinds, in the order :func:`perturb` applies them (``all`` = every one):

- ``warp``      — views 1–5 (not the start view) moved by a smooth random displacement field,
  normals and mask together (:class:`WarpParams`);
- ``rotate``    — every view's normals rotated by a random angle about a random axis (:class:`RotateParams`);
- ``noise``     — a share of each view's pixels replaced by random unit normals facing that view's
  camera (:class:`NoiseParams`);
- ``mask-drop`` — in one or two views, the part of the mask beyond a random straight cut removed
  (mask 0, normals background), as when SAM misses a limb (:class:`MaskDropParams`);
- ``mask-blob`` — in one or two views, a blob of background touching the object added to the mask,
  with the normals of a dome facing the camera (:class:`MaskBlobParams`).

Warp comes first because misregistration is the generator's, before its normals are wrong; the mask
faults come last because segmentation comes last, so their recorded regions are exact in the final
images. Each kind draws from its own generator, seeded by (seed, kind), so a kind's fault does not
depend on which other kinds are on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar, NamedTuple, Sequence

import torch
import torch.nn.functional as tf

from ..job.cameras import N_VIEWS, VIEW_OFFSETS_DEG
from ..job.errors import InputError
from ..job.params import Params, bounded

#: the kinds in the order :func:`perturb` applies them
KINDS: tuple[str, ...] = ("warp", "rotate", "noise", "mask-drop", "mask-blob")
#: today's ``--perturb`` (and :meth:`RefineTargets.perturbed`): rotated, noisy normals
DEFAULT_KINDS: tuple[str, ...] = ("rotate", "noise")
#: warp amplitudes are given in pixels of a view this size, and scaled to the targets' resolution
REFERENCE_RESOLUTION = 256
MAX_SEED = 2**48


# --------------------------------------------------------------------------- parameters
class _RangeParams(Params):
    """Every ``(lo, hi)`` field of a subclass must have lo <= hi."""

    def validate(self) -> None:
        for name, value in vars(self).items():
            if isinstance(value, tuple) and len(value) == 2 and value[0] > value[1]:
                raise InputError(
                    f"{self.SECTION}.{name} = {list(value)}: the low end is above the high end",
                    "give a range as [low, high]",
                )


@dataclass(frozen=True)
class RotateParams(_RangeParams):
    """Each view's normals rotated about a uniform random axis by an angle uniform in ``degrees``
    (a generator's normals are consistently a little off, per view)."""

    SECTION: ClassVar[str] = "perturb.rotate"
    degrees: tuple[float, float] = bounded((5.0, 10.0), 0.0, 180.0)


@dataclass(frozen=True)
class NoiseParams(_RangeParams):
    """Each pixel, with probability ``fraction``, gets a random unit normal facing its view's camera."""

    SECTION: ClassVar[str] = "perturb.noise"
    fraction: float = bounded(0.1, 0.0, 1.0)


@dataclass(frozen=True)
class MaskDropParams(_RangeParams):
    """In ``views`` (a count range: 1 or 2) random views, the mask beyond a straight cut in a uniform
    random direction is removed: the mask's extreme part that way, ``area`` (uniform in the range) of
    its area. The part can be in pieces (a cut across four legs takes four feet)."""

    SECTION: ClassVar[str] = "perturb.mask_drop"
    views: tuple[int, int] = bounded((1, 2), 1, N_VIEWS)
    area: tuple[float, float] = bounded((0.05, 0.15), 0.0, 0.9)


@dataclass(frozen=True)
class MaskBlobParams(_RangeParams):
    """In ``views`` (1 or 2) random views, a blob of ``area`` (uniform in the range) of the mask's area
    is added outside the mask, centred on a random silhouette pixel: a star-shaped region (an ellipse
    of axis ratio up to ``elongation``, its radius modulated by ±``wobble`` in two low angular
    frequencies) grown until its part outside the mask has that area. Its normals are a dome facing
    the view's camera, tilting outward to ``tilt_deg`` at the blob's rim."""

    SECTION: ClassVar[str] = "perturb.mask_blob"
    views: tuple[int, int] = bounded((1, 2), 1, N_VIEWS)
    area: tuple[float, float] = bounded((0.03, 0.08), 0.0, 0.9)
    tilt_deg: float = bounded(60.0, 0.0, 89.0)
    elongation: float = bounded(2.0, 1.0, 10.0)
    wobble: float = bounded(0.3, 0.0, 0.9)


@dataclass(frozen=True)
class WarpParams(_RangeParams):
    """Views 1–5 each displaced by a smooth random field: a ``grid``×``grid`` lattice of Gaussian
    2-D vectors, bicubically upsampled to the view and scaled so that its largest displacement is
    uniform in ``max_px`` pixels of a 256² view (proportionally more or fewer at other sizes).
    ``grid`` sets the smoothness: the field's features are about 1/(grid − 1) of the view apart."""

    SECTION: ClassVar[str] = "perturb.warp"
    max_px: tuple[float, float] = bounded((1.0, 3.0), 0.0, 32.0)
    grid: int = bounded(4, 2, 64)


@dataclass(frozen=True)
class PerturbParams(Params):
    """The parameters of every kind, nested (``--perturb`` uses the defaults)."""

    SECTION: ClassVar[str] = "perturb"
    warp: WarpParams = field(default_factory=WarpParams)
    rotate: RotateParams = field(default_factory=RotateParams)
    noise: NoiseParams = field(default_factory=NoiseParams)
    mask_drop: MaskDropParams = field(default_factory=MaskDropParams)
    mask_blob: MaskBlobParams = field(default_factory=MaskBlobParams)

    def of(self, kind: str) -> Params:
        return getattr(self, kind.replace("-", "_"))


# --------------------------------------------------------------------------- results
@dataclass(frozen=True, eq=False)
class Fault:
    """What one kind did: ``views`` it changed, ``areas`` (per changed view, the fault's area as a
    fraction of the original mask's area), ``regions`` ((6, H, W) bool, the faulty pixels; all False
    in untouched views) and ``info`` (JSON-ready numbers of the kind: angles, displacements).
    Compared by identity (it holds a tensor); compare :meth:`summary` and ``regions`` instead."""

    kind: str
    views: tuple[int, ...]
    areas: tuple[float, ...]
    regions: torch.Tensor
    info: dict = field(default_factory=dict)

    def summary(self) -> dict:
        """JSON-ready: kind, views, areas and info (not the pixel regions)."""
        return {"kind": self.kind, "views": list(self.views), "areas": [round(a, 4) for a in self.areas], **self.info}


class Perturbed(NamedTuple):
    normals: torch.Tensor
    masks: torch.Tensor
    fault: Fault


class PerturbedAll(NamedTuple):
    normals: torch.Tensor
    masks: torch.Tensor
    faults: tuple[Fault, ...]


# --------------------------------------------------------------------------- helpers
def _generator(g: torch.Generator | int) -> torch.Generator:
    if isinstance(g, torch.Generator):
        return g
    return torch.Generator().manual_seed(_seed(g))


def _seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < MAX_SEED:
        raise InputError(f"perturbation seed {seed!r} is not an integer in [0, 2^48)", "use e.g. --perturb-seed 0")
    return seed


def _check(normals: torch.Tensor, masks: torch.Tensor) -> None:
    if normals.ndim != 4 or normals.shape[0] != N_VIEWS or normals.shape[-1] != 3:
        raise InputError(f"normals must be (6, H, W, 3), got {tuple(normals.shape)}", "pass RefineTargets.normals")
    if tuple(masks.shape) != tuple(normals.shape[:3]):
        raise InputError(
            f"masks {tuple(masks.shape)} do not match the normals {tuple(normals.shape[:3])}",
            "pass RefineTargets.masks",
        )


def _uniform(g: torch.Generator, lo_hi: tuple[float, float], n: int | None = None):
    lo, hi = lo_hi
    u = torch.rand(n or 1, generator=g, dtype=torch.float64)
    out = lo + (hi - lo) * u
    return out if n else float(out)


def _pick_views(g: torch.Generator, count: tuple[int, int]) -> list[int]:
    k = int(torch.randint(count[0], count[1] + 1, (1,), generator=g))
    return sorted(int(i) for i in torch.randperm(N_VIEWS, generator=g)[:k])


def view_axes(dtype=torch.float32) -> torch.Tensor:
    """(6, 3, 3): rows are view i's camera x (right), y (up) and z (toward the camera) axes in the
    start-view camera frame (the views turn about the up axis by ``VIEW_OFFSETS_DEG``, job/cameras.py)."""
    out = []
    for deg in VIEW_OFFSETS_DEG:
        c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
        out.append([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])
    return torch.tensor(out, dtype=dtype)


def _pixel_grid(h: int, w: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    """(H, W) column and row coordinates of the pixel centres."""
    rows, cols = torch.meshgrid(
        torch.arange(h, dtype=torch.float32, device=device),
        torch.arange(w, dtype=torch.float32, device=device),
        indexing="ij",
    )
    return cols, rows


def dilate(region: torch.Tensor, radius: int = 1, rows_only: bool = False) -> torch.Tensor:
    """(..., H, W) bool grown by ``radius`` pixels (square neighbourhood, or along the rows only);
    a new tensor, ``radius`` <= 0 a copy."""
    if radius <= 0:
        return region.clone()
    x = region.float().reshape(-1, 1, *region.shape[-2:])
    size, pad = ((1, 2 * radius + 1), (0, radius)) if rows_only else (2 * radius + 1, radius)
    y = tf.max_pool2d(x, size, stride=1, padding=pad)
    return (y > 0).reshape(region.shape)


def silhouette(support: torch.Tensor) -> torch.Tensor:
    """(..., H, W) bool: the pixels of ``support`` with a pixel outside it among their 8 neighbours."""
    return support & dilate(~support)


def _fault(kind, views, areas, regions, **info) -> Fault:
    return Fault(kind, tuple(views), tuple(float(a) for a in areas), regions, info)


# --------------------------------------------------------------------------- the kinds
def rotate(normals, masks, g: torch.Generator | int = 0, params: RotateParams | None = None) -> Perturbed:
    """Every view's normals rotated by an angle in ``params.degrees`` about a random axis (Rodrigues)."""
    _check(normals, masks)
    p, g = params or RotateParams(), _generator(g)
    out, degrees = normals.clone(), []
    for i in range(N_VIEWS):
        axis = tf.normalize(torch.randn(3, generator=g), dim=0)
        deg = _uniform(g, p.degrees)
        out[i] = normals[i] @ rotation_matrix(axis, math.radians(deg)).to(normals).T
        degrees.append(round(deg, 3))
    regions = masks > 0
    return Perturbed(out, masks.clone(), _fault("rotate", range(N_VIEWS), [1.0] * N_VIEWS, regions, degrees=degrees))


def rotation_matrix(axis: torch.Tensor, angle: float) -> torch.Tensor:
    """Rodrigues' rotation matrix about the unit ``axis``."""
    x, y, z = axis.tolist()
    k = torch.tensor([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return torch.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def noise(normals, masks, g: torch.Generator | int = 0, params: NoiseParams | None = None) -> Perturbed:
    """``params.fraction`` of each view's pixels (background too, where it does not matter) replaced
    by random unit normals in the hemisphere facing that view's camera (normals a surface seen by
    the view could have)."""
    _check(normals, masks)
    p, g = params or NoiseParams(), _generator(g)
    h, w = normals.shape[1:3]
    out, regions, areas = normals.clone(), torch.zeros_like(masks, dtype=torch.bool), []
    axes = view_axes().to(normals)
    for i in range(N_VIEWS):
        noisy = (torch.rand(h, w, generator=g) < p.fraction).to(normals.device)
        rnd = tf.normalize(torch.randn(h, w, 3, generator=g), dim=-1).to(normals)
        facing = (rnd @ axes[i, 2]) < 0
        rnd = torch.where(facing[..., None], -rnd, rnd)
        out[i] = torch.where(noisy[..., None], rnd, normals[i])
        regions[i] = noisy & (masks[i] > 0)
        areas.append(_share(masks[i], regions[i]))
    return Perturbed(out, masks.clone(), _fault("noise", range(N_VIEWS), areas, regions))


def _share(mask: torch.Tensor, region: torch.Tensor) -> float:
    """The mask's area inside ``region``, as a fraction of the whole mask's area."""
    total = float(mask.sum())
    return float(mask[region].sum()) / total if total > 0 else 0.0


def mask_drop(normals, masks, g: torch.Generator | int = 0, params: MaskDropParams | None = None) -> Perturbed:
    """In one or two views, remove the mask's extreme part in a random direction (mask 0, normals
    the background's zero vector): the pixels beyond a straight cut, the cut placed so the part holds
    a random share in ``params.area`` of the mask's area. The part always reaches the silhouette
    (the mask's farthest pixel that way is on it)."""
    _check(normals, masks)
    p, g = params or MaskDropParams(), _generator(g)
    h, w = masks.shape[1:]
    cols, rows = _pixel_grid(h, w, masks.device)
    out_n, out_m = normals.clone(), masks.clone()
    regions = torch.zeros_like(masks, dtype=torch.bool)
    views, areas = _pick_views(g, p.views), []
    for i in views:
        theta = 2.0 * math.pi * _uniform(g, (0.0, 1.0))
        share = _uniform(g, p.area)
        m = masks[i]
        proj = cols * math.cos(theta) + rows * math.sin(theta)
        regions[i] = _top_share(proj, m, m > 0, share)
        out_m[i][regions[i]] = 0.0
        out_n[i][regions[i]] = 0.0
        areas.append(_share(m, regions[i]))
    return Perturbed(out_n, out_m, _fault("mask-drop", views, areas, regions))


def _top_share(score: torch.Tensor, weight: torch.Tensor, allowed: torch.Tensor, share: float) -> torch.Tensor:
    """The ``allowed`` pixels of highest ``score`` whose ``weight`` sums to ``share`` of the mask's
    weight (the smallest such prefix, ties broken by pixel order)."""
    idx = allowed.flatten().nonzero().squeeze(1)
    order = idx[torch.argsort(score.flatten()[idx], descending=True, stable=True)]
    cum = torch.cumsum(weight.flatten()[order].double(), 0)
    k = int(torch.searchsorted(cum, share * float(weight.sum()))) + 1
    out = torch.zeros(score.numel(), dtype=torch.bool, device=score.device)
    out[order[:k]] = True
    return out.reshape(score.shape)


def mask_blob(normals, masks, g: torch.Generator | int = 0, params: MaskBlobParams | None = None) -> Perturbed:
    """In one or two views, add a blob of background touching the object (see :class:`MaskBlobParams`).

    Its normals are a dome facing the camera (tilt 0 at the silhouette pixel it grows from, up to
    ``tilt_deg`` at its rim, tilting away from that pixel): the simplest surface consistent with
    being seen, as a bump glued to the object would be. The nearest object normals are not used:
    at the silhouette they are edge-on to the view and would describe a surface that covers no area.
    """
    _check(normals, masks)
    p, g = params or MaskBlobParams(), _generator(g)
    h, w = masks.shape[1:]
    cols, rows = _pixel_grid(h, w, masks.device)
    axes = view_axes().to(normals)
    out_n, out_m = normals.clone(), masks.clone()
    regions = torch.zeros_like(masks, dtype=torch.bool)
    views, done, areas = _pick_views(g, p.views), [], []
    for i in views:
        m = masks[i]
        support = m > 0
        edge = silhouette(support).flatten().nonzero().squeeze(1)
        share = _uniform(g, p.area)
        pick = int(torch.randint(len(edge), (1,), generator=g)) if len(edge) else 0
        alpha = 2.0 * math.pi * _uniform(g, (0.0, 1.0))
        stretch = _uniform(g, (1.0, p.elongation))
        amp = (torch.rand(2, generator=g, dtype=torch.float64) * 2 - 1) * p.wobble / 2
        phase = torch.rand(2, generator=g, dtype=torch.float64) * 2 * math.pi
        if not len(edge):
            continue
        c = int(edge[pick])
        dx, dy = cols - float(c % w), rows - float(c // w)
        along = dx * math.cos(alpha) + dy * math.sin(alpha)
        across = -dx * math.sin(alpha) + dy * math.cos(alpha)
        phi = torch.atan2(dy, dx)
        radius = (
            1.0
            + amp[0].item() * torch.cos(2 * phi + phase[0].item())
            + amp[1].item() * torch.cos(3 * phi + phase[1].item())
        )
        dist = torch.sqrt((along / stretch) ** 2 + across**2) / radius
        region = _lowest(dist, ~support, share * float(m.sum()))
        regions[i] = region
        rim = float(dist[region].max()) if region.any() else 1.0
        tilt = torch.deg2rad(torch.tensor(p.tilt_deg)) * (dist / max(rim, 1e-6)).clamp(0, 1)
        r = torch.sqrt(dx**2 + dy**2).clamp_min(1e-6)
        n_cam = torch.stack([torch.sin(tilt) * dx / r, -torch.sin(tilt) * dy / r, torch.cos(tilt)], -1)
        dome = n_cam.to(normals) @ axes[i]
        out_n[i] = torch.where(region[..., None], dome, normals[i])
        out_m[i] = torch.where(region, torch.ones_like(m), m)
        done.append(i)
        areas.append(float(region.sum()) / float(m.sum()))
    return Perturbed(out_n, out_m, _fault("mask-blob", done, areas, regions))


def _lowest(score: torch.Tensor, allowed: torch.Tensor, count: float) -> torch.Tensor:
    """The ``round(count)`` ``allowed`` pixels of lowest ``score`` (at least one)."""
    idx = allowed.flatten().nonzero().squeeze(1)
    k = max(1, min(len(idx), round(count)))
    order = idx[torch.argsort(score.flatten()[idx], stable=True)[:k]]
    out = torch.zeros(score.numel(), dtype=torch.bool, device=score.device)
    out[order] = True
    return out.reshape(score.shape)


def displacement(
    h: int, w: int, g: torch.Generator | int = 0, params: WarpParams | None = None, views: int = N_VIEWS - 1
):
    """(views, H, W, 2) smooth displacements in pixels (column, row), and each one's largest length
    (see :class:`WarpParams`)."""
    p, g = params or WarpParams(), _generator(g)
    coarse = torch.randn(views, 2, p.grid, p.grid, generator=g)
    amp = _uniform(g, p.max_px, views).float() * (h / REFERENCE_RESOLUTION)
    fine = tf.interpolate(coarse, size=(h, w), mode="bicubic", align_corners=True)
    peak = fine.norm(dim=1).amax((1, 2)).clamp_min(1e-12)
    fine = fine * (amp / peak)[:, None, None, None]
    return fine.permute(0, 2, 3, 1).contiguous(), amp


def warp_images(
    images: torch.Tensor, disp: torch.Tensor, padding: str = "border", rows: torch.Tensor | None = None
) -> torch.Tensor:
    """(N, H, W, C) images resampled bilinearly at pixel + ``disp`` ((N, H, W, 2) pixels, column and
    row): ``out[p] = images[p + disp[p]]``; outside, the border repeated (``padding`` "border") or
    zeros ("zeros": a registered view must not repeat an edge pixel of its mask). Differentiable.
    With ``rows`` (R,) only those image rows' pixels are resampled: ``disp`` (N, R, W, 2), out (N, R, W, C)."""
    n, h, w, _ = images.shape
    cols, rows = (g if rows is None else g[rows] for g in _pixel_grid(h, w, images.device))
    x = (2.0 * (cols + disp[..., 0]) + 1.0) / w - 1.0
    y = (2.0 * (rows + disp[..., 1]) + 1.0) / h - 1.0
    grid = torch.stack([x, y], -1).to(images)
    out = tf.grid_sample(images.permute(0, 3, 1, 2), grid, mode="bilinear", padding_mode=padding, align_corners=False)
    return out.permute(0, 2, 3, 1)


def warp_weights(weights: torch.Tensor, disp: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
    """(N, H, W) per-pixel weights moved as :func:`warp_images` moves their images (``rows`` likewise),
    1 where they come from outside the frame: what lies beyond a view was never distrusted."""
    return warp_images(weights[..., None] - 1.0, disp, "zeros", rows)[..., 0] + 1.0


def warp(normals, masks, g: torch.Generator | int = 0, params: WarpParams | None = None) -> Perturbed:
    """Views 1–5 (the start view 0 is the reference the others disagree with) moved by smooth random
    displacement fields, normals and mask together: the premultiplied [normal·mask, mask] is
    resampled and the normals renormalised (the background stays zero). The region is where the
    mask changed by more than 0.25; the area the mask's total change over its area."""
    _check(normals, masks)
    h, w = masks.shape[1:]
    disp, amp = displacement(h, w, g, params)
    img = torch.cat([normals[1:] * masks[1:, ..., None], masks[1:, ..., None]], -1)
    moved = warp_images(img, disp.to(img))
    m = moved[..., 3].clamp(0.0, 1.0)
    n = tf.normalize(moved[..., :3], dim=-1, eps=1e-12)
    out_n = torch.cat([normals[:1], n])
    out_m = torch.cat([masks[:1], m])
    change = (out_m - masks).abs()
    regions = change > 0.25
    regions[0] = False
    areas = [float(change[i].sum()) / max(float(masks[i].sum()), 1e-12) for i in range(1, N_VIEWS)]
    return Perturbed(
        out_n, out_m, _fault("warp", range(1, N_VIEWS), areas, regions, max_px=[round(float(a), 3) for a in amp])
    )


FUNCTIONS = {"warp": warp, "rotate": rotate, "noise": noise, "mask-drop": mask_drop, "mask-blob": mask_blob}


# --------------------------------------------------------------------------- combining
def parse_kinds(spec: str | Sequence[str] | None) -> tuple[str, ...]:
    """``"noise,rotate"`` / ``["all"]`` / ``None`` → the kinds in application order (``all``: every kind;
    repeats are one). An unknown name is an :class:`InputError` listing the valid ones."""
    if spec is None:
        return ()
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    names = {s.strip().lower() for s in items if s.strip()}
    bad = sorted(names - set(KINDS) - {"all"})
    if bad:
        raise InputError(
            f"unknown perturbation kind(s): {', '.join(bad)}",
            f"valid kinds: {', '.join(KINDS)} or all; combine them with commas, e.g. --perturb warp,mask-drop",
        )
    return KINDS if "all" in names else tuple(k for k in KINDS if k in names)


def kind_seed(seed: int, kind: str) -> int:
    """The seed of ``kind``'s own generator under the perturbation seed ``seed``."""
    return _seed(seed) * 16 + KINDS.index(kind)


def perturb(
    normals: torch.Tensor,
    masks: torch.Tensor,
    kinds: str | Sequence[str] | None = DEFAULT_KINDS,
    seed: int = 0,
    params: PerturbParams | None = None,
) -> PerturbedAll:
    """Apply ``kinds`` (see :func:`parse_kinds`) in the fixed order of :data:`KINDS`, each with its
    own generator (:func:`kind_seed`); returns the new normals and masks and one :class:`Fault` per kind."""
    _check(normals, masks)
    p = params or PerturbParams()
    faults = []
    for kind in parse_kinds(kinds):
        normals, masks, fault = FUNCTIONS[kind](normals, masks, kind_seed(seed, kind), p.of(kind))
        faults.append(fault)
    if not faults:
        normals, masks = normals.clone(), masks.clone()
    return PerturbedAll(normals, masks, tuple(faults))
