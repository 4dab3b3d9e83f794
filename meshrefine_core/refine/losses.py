"""Stage 3's loss: L = w_n·L_n + w_g·L_∇n + w_s·L_sil, each an L1 over the six views.

- L_n: rendered vs target normal images (both normal·mask, so background is 0),
- L_∇n: their image gradients ∂/∂x, ∂/∂y (normalised Sobel, as kornia's ``spatial_gradient``;
  computed separably with slices, ~3× faster than kornia's depthwise conv on CPU, fwd + bwd),
- L_sil: rendered coverage vs the target foreground mask.
Each term is a per-view pixel mean, weighted by the per-view weights (normalised to sum 1).
"""

from __future__ import annotations

import torch

from ..mesh.backend import graph_backward, graph_forward, use_compiled
from . import kernels


def sobel(x: torch.Tensor, scale: float = 0.125) -> tuple[torch.Tensor, torch.Tensor]:
    """Sobel (∂/∂x, ∂/∂y) of a channel-first (B, C, H, W) image, each (B, C, H − 2, W − 2).

    ``scale`` 1/8 gives per-pixel derivatives (kornia's ``normalized=True``); the loss passes
    1 and folds the factor into its normalisation (one pass fewer, forward and backward).
    """
    dx = x[..., 2:] - x[..., :-2]
    gx = torch.add(dx[..., :-2, :] + dx[..., 2:, :], dx[..., 1:-1, :], alpha=2.0)
    dy = x[..., 2:, :] - x[..., :-2, :]
    gy = torch.add(dy[..., :-2] + dy[..., 2:], dy[..., 1:-1], alpha=2.0)
    if scale != 1.0:
        gx, gy = gx * scale, gy * scale
    return gx, gy


def image_gradients(img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, H, W, C) image → Sobel (∂/∂x, ∂/∂y), each (B, H − 2, W − 2, C), per pixel.

    Equal to kornia's ``spatial_gradient(mode="sobel", normalized=True)`` away from the
    border (the one-pixel frame, always background here, is dropped instead of padded).
    """
    gx, gy = sobel(img.permute(0, 3, 1, 2))
    return gx.permute(0, 2, 3, 1), gy.permute(0, 2, 3, 1)


def foreground_box(mask: torch.Tensor, margin: int = 2) -> tuple[int, int, int, int]:
    """(r0, r1, c0, c1): the rows/columns of (B, H, W) ``mask`` holding any nonzero pixel, plus ``margin``."""
    with torch.no_grad():
        m = mask != 0
        rows = m.any(0).any(1).nonzero()
        cols = m.any(0).any(0).nonzero()
    h, w = mask.shape[1:]
    if len(rows) == 0:
        return 0, 0, 0, 0
    return (
        max(int(rows[0]) - margin, 0),
        min(int(rows[-1]) + margin + 1, h),
        max(int(cols[0]) - margin, 0),
        min(int(cols[-1]) + margin + 1, w),
    )


def union_box(a, b) -> tuple[int, int, int, int]:
    if a[1] <= a[0]:
        return b
    if b[1] <= b[0]:
        return a
    return min(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), max(a[3], b[3])


def refine_losses(
    pred: torch.Tensor,
    target: torch.Tensor,
    view_weights: torch.Tensor,
    w_normal: float = 1.0,
    w_grad: float = 1.0,
    w_sil: float = 1.0,
    box: tuple[int, int, int, int] | None = None,
    full_size: tuple[int, int] | None = None,
    pixel_weights: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``pred``/``target`` (B, H, W, 4) [normal·mask, mask]; ``view_weights`` (B,). Returns (total, terms).

    ``pixel_weights`` (B, H, W), constants: ``pred`` is compared as w·pred, so with a ``target``
    already multiplied by the same w the terms are a weighted L1 (w·|p − t| = |w·p − w·t|; the
    robust weights, refine/robust.py); folded into the compiled kernel (no extra pass per step).

    Terms are means over the whole image, computed inside ``box`` (r0, r1, c0, c1) only, which
    must hold every pixel where either image is nonzero with a 2-pixel margin (outside it both
    images are 0, and so are their gradients); by default it is found from the images.
    ``full_size`` (H, W): the images are a window of larger ones (with that same margin), and
    the means are over the larger images.
    """
    b, h, w, _ = pred.shape
    if full_size is not None:
        h, w = full_size
    vw = view_weights / view_weights.sum().clamp_min(1e-12)
    if box is None:
        box = union_box(foreground_box(pred[..., 3]), foreground_box(target.abs().sum(-1)))
    whole = tuple(box) == (0, pred.shape[1], 0, pred.shape[2])
    rs, cs = slice(box[0], box[1]), slice(box[2], box[3])
    if pixel_weights is not None and not whole:
        pixel_weights = pixel_weights[:, rs, cs]
    sums = L1Sums.apply(
        pred if whole else pred[:, rs, cs], target if whole else target[:, rs, cs], bool(w_grad), pixel_weights
    )
    l_n = (sums[:, 0] * vw).sum() / (3 * h * w)
    l_s = (sums[:, 1] * vw).sum() / (h * w)
    terms = {"normal": l_n, "sil": l_s}
    total = w_normal * l_n + w_sil * l_s
    if w_grad:
        l_g = (sums[:, 2] * vw).sum() * (0.125 / (2 * 3 * (h - 2) * (w - 2)))
        terms["grad"] = l_g
        total = total + w_grad * l_g
    return total, terms


def _l1_sums_torch(
    pred: torch.Tensor, target: torch.Tensor, with_sobel: bool, weight: torch.Tensor | None = None
) -> torch.Tensor:
    """The torch formula of :class:`L1Sums`."""
    if weight is not None:
        pred = pred * weight[..., None]
    d = (pred - target).permute(0, 3, 1, 2)  # (B, 4, h', w'): slices stay contiguous
    dn = d[:, :3].contiguous()
    s_n = dn.abs().sum(dim=(1, 2, 3))
    s_s = d[:, 3].abs().sum(dim=(1, 2))
    if with_sobel:
        gx, gy = sobel(dn, scale=1.0)
        s_g = gx.abs().sum(dim=(1, 2, 3)) + gy.abs().sum(dim=(1, 2, 3))
    else:
        s_g = torch.zeros_like(s_n)
    return torch.stack([s_n, s_s, s_g], 1)


class L1Sums(torch.autograd.Function):
    """Per-view sums (B, 3) of |Δn|, |Δmask| and |Sobel_x Δn| + |Sobel_y Δn| (unnormalised, interior
    pixels; 0 unless ``with_sobel``) for w·``pred`` vs ``target`` (B, H, W, 4), w the optional
    (B, H, W) ``weight`` (a constant: no gradient flows to it). Compiled on CPU (one pass, forward
    and backward; the Sobel sums always), else the torch formula."""

    @staticmethod
    def forward(ctx, pred, target, with_sobel, weight=None):
        ctx.compiled = use_compiled(pred)
        if not ctx.compiled:
            return graph_forward(ctx, _l1_sums_torch, pred, target, with_sobel, weight)
        sums, diff = kernels.l1_sums_forward(pred, target, weight)
        ctx.weight = weight
        ctx.save_for_backward(diff)
        return sums

    @staticmethod
    def backward(ctx, g):
        if not ctx.compiled:
            return graph_backward(ctx, g)
        (diff,) = ctx.saved_tensors
        return kernels.l1_sums_backward(diff, g, ctx.weight), None, None, None
