"""The vertex optimizer of continuous remeshing (Palfinger 2022).

An Adam-like update per vertex with a *scalar* second moment, a step measured in units of
the vertex's reference edge length, and an edge-length controller: the relative speed
``nu = |m1| / sqrt(m2)`` (1 = steady motion, ~0 = oscillation) grows the reference length
where the vertex moves steadily and shrinks it where it jitters (detail needed). A uniform
Laplacian, scaled by ``nu``, is added to the gradient. The state (m1, m2, nu, reference
length) is a row per vertex that follows the vertex through :func:`remesh`.

Use it like a torch optimizer::

    opt = MeshOptimizer(v, f)
    for _ in range(n):
        opt.zero_grad(); loss(opt.vertices, opt.faces).backward(); opt.step()
        opt.remesh()
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import ClassVar

import torch

from ..job.errors import InputError
from ..job.params import Params, bounded
from ..mesh.topology import build_topology
from .remesh import RemeshStats, remesh


@dataclass(frozen=True)
class MeshOptimizerParams(Params):
    """The optimizer's parameters, Palfinger's defaults. In a job they are stage 3's (job.json gives
    them flat in the ``refine`` section: ``refine.lr``), hence the messages' prefix."""

    SECTION: ClassVar[str] = "refine"

    lr: float = bounded(0.3, 0, 10, lo_open=True)
    #: m1, m2, nu (0: nu = current speed)
    betas: tuple[float, float, float] = bounded((0.8, 0.8, 0.0), 0, 1, hi_open=True)
    nu_ref: float = bounded(0.3, 0, 10, lo_open=True)  # reference relative speed of the edge-length controller
    edge_len_lims: tuple[float, float] = bounded((0.01, 0.15), 0, 1, lo_open=True)
    edge_len_tol: float = bounded(
        0.5, 0, 1, lo_open=True, hi_open=True
    )  # collapse below (1 - tol)·ref, split above (1 + tol)·ref
    gain: float = bounded(0.2, 0, 10)  # edge-length controller gain
    laplacian_weight: float = bounded(0.02, 0, 100)
    ramp: float = bounded(1.0, 0, 1000, lo_open=True)  # learning-rate warm-up, in units of 1 / (1 - betas[0]) steps
    grad_lim: float = bounded(10.0, 0, 1e6, lo_open=True)  # gradients clipped to grad_lim · |m1|
    local_edgelen: bool = True  # False: one global reference length
    max_vertices: int = bounded(1_000_000, 4, 100_000_000)

    def validate(self) -> None:
        lo, hi = self.edge_len_lims
        if lo > hi:
            raise InputError(
                f"{self.SECTION}.edge_len_lims = {list(self.edge_len_lims)}: the minimum is above the maximum",
                "give [min, max] with 0 < min <= max <= 1, e.g. [0.01, 0.15]",
            )


def _lerp_unbiased(avg: torch.Tensor, x: torch.Tensor, beta: float, step: int) -> None:
    """Exponential moving average with Adam's bias correction folded in (in place)."""
    c_prev = 1.0 - beta ** (step - 1)
    c = 1.0 - beta**step
    avg.mul_(beta * c_prev / c).add_(x, alpha=(1.0 - beta) / c)


class MeshOptimizer:
    """Optimises vertex positions with per-vertex state carried through remeshing."""

    def __init__(
        self,
        vertices: torch.Tensor,
        faces: torch.Tensor,
        params: MeshOptimizerParams | None = None,
        attributes: torch.Tensor | None = None,
        **overrides,
    ):
        """``attributes`` (V, K), optional: rows of the caller's own that follow the vertices
        through :meth:`remesh` (mean of the two source rows for a new or merged vertex), e.g. a
        region weight (refine/region.py); :attr:`attributes` holds the current ones."""
        p = replace(params or MeshOptimizerParams(), **overrides)
        if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
            raise InputError("vertices must be (V, 3) and faces (F, 3)", "pass a triangle mesh")
        if faces.numel() and (int(faces.min()) < 0 or int(faces.max()) >= vertices.shape[0]):
            raise InputError("faces index vertices that do not exist", "check the face array")
        build_topology(faces, vertices.shape[0], check=True)
        self.params = p
        V = vertices.shape[0]
        dt, dev = vertices.dtype, vertices.device
        self.vertices = vertices.detach().clone().requires_grad_()
        self.faces = faces.detach().clone().long()
        self.m1 = torch.zeros((V, 3), dtype=dt, device=dev)
        self.m2 = torch.zeros(V, dtype=dt, device=dev)
        self.nu = torch.zeros(V, dtype=dt, device=dev)
        self.ref_len = torch.full((V,), float(p.edge_len_lims[1]), dtype=dt, device=dev)
        self.attributes = None if attributes is None else attributes.detach().to(dt).reshape(V, -1).clone()
        self.step_count = 0
        self.last_stats = RemeshStats()
        self._update_laplacian_pairs()

    # -- state ------------------------------------------------------------------
    def zero_grad(self) -> None:
        self.vertices.grad = None

    def state(self) -> torch.Tensor:
        """(V, 6) rows [m1 (3), m2, nu, ref_len] aligned with :attr:`vertices`."""
        return torch.cat([self.m1, self.m2[:, None], self.nu[:, None], self.ref_len[:, None]], 1)

    def _update_laplacian_pairs(self) -> None:
        """Directed neighbour pairs (i ← j) of the Laplacian; boundary vertices use only
        their boundary neighbours, so open boundaries are smoothed as curves, not shrunk."""
        topo = build_topology(self.faces, self.vertices.shape[0])
        self.topology = topo  # the current faces' edge topology, for whoever needs it (stage 3's renderer)
        e = topo.edges
        bnd_v = topo.boundary_vertices()
        bnd_e = topo.is_boundary_edge
        i = torch.cat([e[:, 0], e[:, 1]])
        j = torch.cat([e[:, 1], e[:, 0]])
        keep = ~bnd_v[i] | torch.cat([bnd_e, bnd_e])
        self._lap_i, self._lap_j = i[keep], j[keep]
        V = self.vertices.shape[0]
        cnt = torch.bincount(self._lap_i, minlength=V).to(self.vertices.dtype)
        self._lap_inv = torch.where(cnt > 0, 1.0 / cnt.clamp_min(1), torch.zeros_like(cnt))[:, None]

    def laplacian(self, x: torch.Tensor) -> torch.Tensor:
        """(V, 3) x − mean of neighbours (0 at isolated vertices)."""
        mean = torch.zeros_like(x).index_add_(0, self._lap_i, x[self._lap_j]) * self._lap_inv
        return torch.where(self._lap_inv > 0, x - mean, torch.zeros_like(x))

    # -- update -----------------------------------------------------------------
    @torch.no_grad()
    def step(
        self, laplacian_scale: torch.Tensor | None = None, lr_scale: float = 1.0, step_scale: torch.Tensor | None = None
    ) -> None:
        """Apply one update from ``vertices.grad`` (missing gradient = zero).

        ``laplacian_scale`` (V,) optionally multiplies the Laplacian weight per vertex (e.g.
        more smoothing where the views see the surface poorly); ``lr_scale`` multiplies the
        learning rate (a decay schedule lets the vertices settle at the end). ``step_scale`` (V,)
        in [0, 1] multiplies each vertex's step: a vertex at 0 keeps its position bit for bit and
        its reference edge length.
        """
        p = self.params
        eps = 1e-8
        self.step_count += 1
        t = self.step_count
        v = self.vertices
        grad = v.grad if v.grad is not None else torch.zeros_like(v)
        w = self.nu if laplacian_scale is None else self.nu * laplacian_scale
        grad = torch.addcmul(grad, self.laplacian(v), w[:, None], value=p.laplacian_weight)
        if t > 1:
            lim = self.m1.abs() * p.grad_lim
            grad = torch.maximum(torch.minimum(grad, lim), -lim)
        _lerp_unbiased(self.m1, grad, p.betas[0], t)
        _lerp_unbiased(self.m2, (grad**2).sum(-1), p.betas[1], t)
        velocity = self.m1 / (self.m2.sqrt()[:, None] + eps)
        speed = velocity.norm(dim=-1)
        if p.betas[2]:
            _lerp_unbiased(self.nu, speed, p.betas[2], t)
        else:
            self.nu.copy_(speed)
        lr = p.lr * lr_scale * min(1.0, t * (1.0 - p.betas[0]) / p.ramp)
        nu = self.nu if p.local_edgelen else self.nu.mean()
        if step_scale is None:
            v.sub_(velocity * self.ref_len[:, None] * lr)
            self.ref_len.mul_(1.0 + (nu - p.nu_ref) * p.gain).clamp_(*p.edge_len_lims)
            return
        still = step_scale <= 0
        delta = velocity * self.ref_len[:, None] * (lr * step_scale)[:, None]
        v.sub_(torch.where(still[:, None], torch.zeros_like(delta), delta))
        ref = (self.ref_len * (1.0 + (nu - p.nu_ref) * p.gain)).clamp_(*p.edge_len_lims)
        self.ref_len = torch.where(still, self.ref_len, ref)

    @torch.no_grad()
    def remesh(self, flip: bool = True, movable: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Remesh toward the reference lengths; state rows (and :attr:`attributes`) follow their
        vertices. ``movable`` (V,) bool confines the operations (:func:`remesh`)."""
        cols = [self.m1, self.m2[:, None], self.nu[:, None]]
        if self.attributes is not None:
            cols.append(self.attributes)
        attrs = torch.cat(cols, 1)
        v, f, ref, attrs, self.last_stats = remesh(
            self.vertices.detach(),
            self.faces,
            self.ref_len,
            attributes=attrs,
            tol=self.params.edge_len_tol,
            flip=flip,
            max_vertices=self.params.max_vertices,
            movable=movable,
        )
        self.vertices = v.requires_grad_()
        self.faces = f
        self.m1, self.m2, self.nu = attrs[:, :3].contiguous(), attrs[:, 3].contiguous(), attrs[:, 4].contiguous()
        if self.attributes is not None:
            self.attributes = attrs[:, 5:].contiguous()
        self.ref_len = ref
        self._update_laplacian_pairs()
        return self.vertices, self.faces
