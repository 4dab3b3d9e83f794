"""Stage 3's algorithm: refine the coarse mesh against six normal images (the job-folder side is
``stages/refine.py``).

- :class:`RefineParams` — every knob, with the defaults the benchmark measured (the optimizer's
  nested as ``optimizer``, a :class:`~meshrefine_core.remesh.MeshOptimizerParams`).
- :class:`RefineTargets` — six start-frame normal images + masks (from a job folder or arrays).
- ``perturb.py`` — faults of generated views for robustness benchmarks (warp, rotate, noise,
  mask-drop, mask-blob), each kind a pure function with a :class:`Fault` record; ``perturb.perturb``
  combines them (not re-exported: the name is the module's).
- :func:`refine_mesh` — the pure optimisation: (verts, faces, targets, rig, params) →
  (verts, faces, log), with progress events, cancellation and mesh snapshots.
- :func:`render_targets` — six views of a mesh as targets (tests, benchmark).
- ``losses.py`` (with its compiled kernels, ``kernels.py``), ``views.py`` (the renderer), ``bound.py``.
"""

from .optimize import refine_mesh
from .params import RefineParams
from .perturb import KINDS as PERTURB_KINDS
from .perturb import Fault, PerturbParams, parse_kinds
from .targets import RefineTargets
from .views import ViewRenderer, render_targets

__all__ = [
    "PERTURB_KINDS",
    "Fault",
    "PerturbParams",
    "RefineParams",
    "RefineTargets",
    "ViewRenderer",
    "parse_kinds",
    "refine_mesh",
    "render_targets",
]
