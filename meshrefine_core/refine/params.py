"""Parameters of stage 3 (refinement against six normal images)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from ..job.errors import InputError
from ..job.params import Params, bounded, nest_flat
from ..remesh.optimizer import MeshOptimizerParams


@dataclass
class RefineParams(Params):
    """Everything :func:`~meshrefine_core.refine.refine_mesh` reads. Lengths are in the
    normalised frame (bounding-box diagonal 1) unless they say pixels. Ranges are what the
    optimiser can run with on a workstation (``resolution`` 2048 already needs several GB)."""

    SECTION: ClassVar[str] = "refine"

    iters: int = bounded(2000, 0, 100_000)
    seed: int = bounded(0, 0, 2**63 - 1)
    # loss L = w_normal·L_n + w_grad·L_∇n + w_sil·L_sil (L1 each), per-view weights
    w_normal: float = bounded(1.0, 0, 1000)
    w_grad: float = bounded(1.0, 0, 1000)
    #: 2 until the tenth session; 1 fits clean targets closer on all five benchmark meshes and lets a
    #: view's warped outline bend the mesh less (docs/refine.md, "The silhouette weight halved")
    w_sil: float = bounded(1.0, 0, 1000)
    view_weights: tuple[float, float, float, float, float, float] = bounded((1.0,) * 6, 0, 1000)
    #: loss multiplier: per-vertex gradients of a pixel-mean loss are tiny; this sets their
    #: scale against the optimizer's Laplacian term (Adam normalises everything else away).
    loss_scale: float = bounded(0.1, 0, 1e6, lo_open=True)
    #: share of the flat face normal blended into the rendered (interpolated vertex) normal:
    #: makes saw-tooth noise, invisible in vertex normals, cost something
    face_normal_weight: float = bounded(0.6, 0, 1)
    #: the continuous-remeshing optimizer (Palfinger 2022 defaults); job.json gives its keys flat
    #: (``refine.lr``, ``refine.betas``, ...) or as an object (``refine.optimizer``). Stage 3 sets its
    #: ``max_vertices`` from ``max_faces`` and raises the lower edge length limit to ``min_edge_px``.
    optimizer: MeshOptimizerParams = field(default_factory=MeshOptimizerParams)
    #: target edges never shorter than this many pixels of the current resolution
    #: (shorter edges than the images resolve crumple the surface)
    min_edge_px: float = bounded(3.0, 0, 100)
    remesh_interval: int = bounded(4, 1, 10_000)
    #: the learning rate decays (cosine) from ``lr`` to ``lr_final``·``lr`` over the steps after
    #: ``decay_start`` (a fraction of ``iters``), so the vertices settle instead of jittering
    decay_start: float = bounded(0.6, 0, 1)
    lr_final: float = bounded(0.1, 0, 1)
    #: during the decay the remeshing interval is multiplied by this (1: unchanged)
    settle_remesh_factor: int = bounded(5, 1, 1000)
    max_faces: int = bounded(200_000, 100, 2_000_000)
    # schedule: the first ``coarse_fraction`` of the iterations run at ``coarse_resolution``
    resolution: int = bounded(0, 0, 2048, help="0: the targets' resolution; else 32..2048 pixels")
    coarse_resolution: int = bounded(128, 32, 2048)
    coarse_fraction: float = bounded(0.5, 0, 1)
    views_per_step: int = bounded(3, 1, 6, help="< 6: a seeded random subset of the views each step (6: all)")
    # structure keeping: vertices stay within ``max_offset`` of the coarse surface (0: off)
    max_offset: float = bounded(0.08, 0, 1)
    # extra Laplacian where the six horizontal views see the surface poorly (top, bottom)
    unseen_smoothing: float = bounded(4.0, 0, 1000)
    #: at the end, smooth the surface locally where faces cross (pleats), at most this many rounds
    #: (it stops sooner when none cross or 20 rounds in a row remove none: remesh/repair.py untangle)
    untangle_rounds: int = bounded(200, 0, 1000)
    # robustness to faulty views (refine/robust.py, docs/refine.md "Robustness to faulty views"):
    # per-view, per-pixel weights on both images of the loss, computed at the start (IRLS: every
    # ``irls_every`` steps). On by default: what the benchmark found to help under faulty views
    # without costing clean runs or time (consistency, sil_band_px, align_normals)
    #: cross-view consistency of the masks: weight 0 on mask pixels outside the other views' visual
    #: hull, and on background the other views' hull and the coarse mesh's render both call object
    consistency: bool = True
    #: ... within this many pixels (of a 256² view) of the hull / inside the outlines
    consistency_tolerance_px: int = bounded(1, 0, 64)
    consistency_inset_px: int = bounded(3, 0, 64)
    #: ... and a missing part may reach this many pixels (of a 256² view) beyond the coarse
    #: silhouette, inside the other views' hull (the coarse mesh draws limbs thinner than they are)
    consistency_grow_px: int = bounded(6, 0, 64)
    #: ... missing parts inside the coarse silhouette are first looked for in the hull of all but this many
    #: of the other views, so that two views that drop the same part do not hide it from each other (0: off)
    consistency_spare_views: int = bounded(1, 0, 2)
    #: a missing part inside the coarse silhouette gets the coarse mesh's render as its target, at this
    #: weight (0: weight 0, the part left to the other views; refine/robust.py ``fill_missing``)
    missing_fill: float = bounded(0.3, 0, 1)
    #: where a target mask disagrees with the coarse mesh's silhouette, full weight within this
    #: many pixels (of a 256² view) of the coarse outline, then exp(-(d - band)/band) (0: off)
    sil_band_px: float = bounded(4.0, 0, 1000)
    #: iteratively reweighted: every this many steps (0: off), per-pixel Cauchy weights of the
    #: blurred residual (scale ``irls_scale``) times per-view weights (median view error over the
    #: view's), from ``irls_start`` of the steps on
    irls_every: int = bounded(0, 0, 100_000)
    irls_scale: float = bounded(0.3, 0, 10, lo_open=True)
    irls_start: float = bounded(0.3, 0, 1)
    #: per-view rotation of the target normals: each view's normals are rotated onto the render's
    #: (least squares over the foreground, refine/robust.py ``normal_rotations``): the coarse mesh's
    #: at the start, the current mesh's at the switch to full resolution
    align_normals: bool = True
    #: isolated wrong normals: a target pixel more than this many degrees from the normal of every
    #: foreground neighbour is filled in from its neighbours at the start (refine/robust.py
    #: ``speckles``: a generator's normal maps have lone wrong pixels; 0: off)
    despeckle_deg: float = bounded(20.0, 0, 180)
    #: warp-tolerant comparison: both images low-passed by a Gaussian of this many pixels (of a
    #: 256² view) during the full-resolution steps (0: off)
    warp_blur_px: float = bounded(0.0, 0, 16)
    #: at the start, each view but the start view is moved by the affine map that makes the six
    #: silhouettes most consistent with each other (refine/robust.py ``register_silhouettes``: from the
    #: masks alone, before the mesh has bent to follow a view that disagrees; the masks' known faults,
    #: ``consistency``, mended first); the registrations of ``register_at`` start from it. Off: better
    #: on the cow's warp, worse under ``all`` on the fandisk and spot (docs/refine.md "Registering
    #: the views from their silhouettes alone")
    register_silhouettes: bool = False
    #: per-view registration: at these fractions of the steps each view but the start view is moved
    #: onto the current mesh's render by an affine map (refine/robust.py ``register_views``: a
    #: generator's views disagree by a few pixels), the targets and their weights resampled with
    #: it; each registration starts from the last, so they converge as the mesh does (empty: off)
    register_at: tuple[float, ...] = bounded((0.5, 0.625, 0.75, 0.875), 0, 1, lo_open=True, hi_open=True)
    #: ... each map at most this many pixels (of a 256² view) at the view's corners
    register_max_px: float = bounded(4.0, 0, 64)
    #: ... matching the normals too, not only the masks (better under the warp alone, worse when
    #: the normals are rotated or noisy: docs/refine.md "Registering each view")
    register_normals: bool = False
    #: localized refinement (refine/region.py; only with a region): the width, in units of the bbox
    #: diagonal, of the band just inside the region's border over which the step fades to 0
    region_falloff: float = bounded(0.05, 0, 1)
    # reporting
    log_every: int = bounded(10, 1, 1_000_000)
    snapshot_every: int = bounded(100, 0, 1_000_000, help="0: no previews")
    extra: dict = field(default_factory=dict)  # free-form, recorded in the log

    @classmethod
    def from_params(cls, params: dict | None = None, globals_: dict | None = None):
        if isinstance(params, dict):  # the optimizer's keys as job folders have always given them: flat
            params = nest_flat(params, "optimizer", MeshOptimizerParams)
        return super().from_params(params, globals_)

    def validate(self) -> None:
        if self.optimizer.max_vertices != MeshOptimizerParams.max_vertices:
            raise InputError(
                f"refine.max_vertices = {self.optimizer.max_vertices}: stage 3 sets it from refine.max_faces",
                "set refine.max_faces instead",
            )
        if 0 < self.resolution < 32:
            raise InputError(
                f"refine.resolution = {self.resolution} is too small",
                "use 0 (the targets' resolution) or 32..2048 pixels",
            )
