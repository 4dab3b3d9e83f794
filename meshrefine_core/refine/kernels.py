"""Compiled CPU kernels (numba) of stage 3's loss: per-view L1 sums of the normal, mask and Sobel differences.

Chosen by :func:`~meshrefine_core.mesh.backend.use_compiled` in :class:`.losses.L1Sums`; they
compute what its torch backend computes (tests/test_cpu_kernels.py).
"""

from __future__ import annotations

import numpy as np
import torch

from ..mesh.backend import as_numpy, njit, numba, prange

if numba is not None:

    @njit(cache=True, nogil=True)
    def _diff_cf(pred, target, weight, b, d):  # pragma: no cover - compiled
        """d (4, H, W) = w·pred[b] − target[b], channel-first (the stencils below run along rows);
        w = weight[b] per pixel, or 1 when ``weight`` is empty."""
        weighted = weight.shape[0] > 0
        for i in range(pred.shape[1]):
            for j in range(pred.shape[2]):
                if weighted:
                    wij = weight[b, i, j]
                    for c in range(4):
                        d[c, i, j] = wij * pred[b, i, j, c] - target[b, i, j, c]
                else:
                    for c in range(4):
                        d[c, i, j] = pred[b, i, j, c] - target[b, i, j, c]

    @njit(inline="always")
    def _sobel_at(up, mid, dn, j):  # pragma: no cover - compiled
        """Unnormalised Sobel (x, y) at column j of the middle of three rows (as ``losses.sobel``)."""
        gx = (up[j + 1] - up[j - 1]) + 2.0 * (mid[j + 1] - mid[j - 1]) + (dn[j + 1] - dn[j - 1])
        gy = (dn[j - 1] - up[j - 1]) + 2.0 * (dn[j] - up[j]) + (dn[j + 1] - up[j + 1])
        return gx, gy

    @njit(cache=True, parallel=True, nogil=True, fastmath=True)
    def _l1_sums_kernel(pred, target, weight, sums, diff):  # pragma: no cover - compiled
        nb, h, w = pred.shape[0], pred.shape[1], pred.shape[2]
        for b in prange(nb):
            d = diff[b]
            _diff_cf(pred, target, weight, b, d)
            sn = ss = sg = 0.0
            for c in range(4):
                for i in range(h):
                    acc = 0.0
                    for j in range(w):
                        acc += abs(d[c, i, j])
                    if c < 3:
                        sn += acc
                    else:
                        ss += acc
            for c in range(3):
                for i in range(1, h - 1):
                    up, mid, dn = d[c, i - 1], d[c, i], d[c, i + 1]
                    acc = 0.0
                    for j in range(1, w - 1):
                        gx, gy = _sobel_at(up, mid, dn, j)
                        acc += abs(gx) + abs(gy)
                    sg += acc
            sums[b, 0], sums[b, 1], sums[b, 2] = sn, ss, sg

    @njit(cache=True, parallel=True, nogil=True, fastmath=True)
    def _l1_sums_bwd_kernel(diff, g, weight, out, grad):  # pragma: no cover - compiled
        nb, h, w = diff.shape[0], diff.shape[2], diff.shape[3]
        for b in prange(nb):
            d = diff[b]
            o = out[b]
            for c in range(4):
                k = diff.dtype.type(g[b, 0] if c < 3 else g[b, 1])
                for i in range(h):
                    for j in range(w):
                        o[c, i, j] = k * ((d[c, i, j] > 0.0) - (d[c, i, j] < 0.0))
            gg = diff.dtype.type(g[b, 2])
            if gg == 0.0:
                continue
            # signs of the Sobel responses at the interior centres, zero-padded by one pixel
            # (sx[i + 1, j + 1] belongs to centre (i, j)); then each pixel gathers what the
            # stencils it feeds send back (the transposed stencils: reads only, one write)
            sx = np.zeros((h + 2, w + 2), diff.dtype)
            sy = np.zeros((h + 2, w + 2), diff.dtype)
            for c in range(3):
                for i in range(1, h - 1):
                    up, mid, dn = d[c, i - 1], d[c, i], d[c, i + 1]
                    for j in range(1, w - 1):
                        gx, gy = _sobel_at(up, mid, dn, j)
                        sx[i + 1, j + 1] = gg * ((gx > 0.0) - (gx < 0.0))
                        sy[i + 1, j + 1] = gg * ((gy > 0.0) - (gy < 0.0))
                for i in range(h):
                    xu, xm, xd = sx[i], sx[i + 1], sx[i + 2]  # centre rows i - 1, i, i + 1
                    yu, yd = sy[i], sy[i + 2]
                    oc = o[c, i]
                    for j in range(w):  # padded column j + 1 is column j
                        oc[j] += (
                            (xd[j] - xd[j + 2])
                            + 2.0 * (xm[j] - xm[j + 2])
                            + (xu[j] - xu[j + 2])
                            + (yu[j + 2] - yd[j + 2])
                            + 2.0 * (yu[j + 1] - yd[j + 1])
                            + (yu[j] - yd[j])
                        )
        weighted = weight.shape[0] > 0
        for b in prange(nb):  # channel-last, as the image it is the gradient of; times w (d = w·pred − t)
            for i in range(h):
                for j in range(w):
                    if weighted:
                        wij = weight[b, i, j]
                        for c in range(4):
                            grad[b, i, j, c] = wij * out[b, c, i, j]
                    else:
                        for c in range(4):
                            grad[b, i, j, c] = out[b, c, i, j]


def _weight_array(weight: torch.Tensor | None, like: np.ndarray) -> np.ndarray:
    """``weight`` (B, H, W) as the kernels take it: contiguous, ``like``'s dtype; empty for none."""
    if weight is None:
        return np.empty((0, 1, 1), like.dtype)
    return np.ascontiguousarray(weight.detach().numpy(), like.dtype)


def l1_sums_forward(
    pred: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 3) per view: sum |w·pred − target| over the normal channels, over the mask channel, and
    sum |Sobel_x| + |Sobel_y| (unnormalised) of the normal channels' difference (interior pixels);
    and that difference (B, 4, H, W), channel-first, for :func:`l1_sums_backward`. ``weight``
    (B, H, W) multiplies ``pred`` per pixel (a weighted L1 when ``target`` is weighted the same);
    None: 1."""
    p = as_numpy(pred)
    sums = np.zeros((pred.shape[0], 3), np.float64)
    diff = np.empty((p.shape[0], 4, p.shape[1], p.shape[2]), p.dtype)
    _l1_sums_kernel(p, target.detach().numpy(), _weight_array(weight, p), sums, diff)
    return torch.from_numpy(sums).to(pred.dtype), torch.from_numpy(diff)


def l1_sums_backward(diff: torch.Tensor, g: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """Gradient (B, H, W, 4) of pred from that of the (B, 3) sums (``weight`` as the forward's)."""
    out = np.zeros(tuple(diff.shape), diff.numpy().dtype)
    b, _, h, w = diff.shape
    grad = np.empty((b, h, w, 4), out.dtype)
    _l1_sums_bwd_kernel(diff.numpy(), as_numpy(g.to(torch.float64)), _weight_array(weight, out), out, grad)
    return torch.from_numpy(grad)
