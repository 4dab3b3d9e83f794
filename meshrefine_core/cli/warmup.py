"""``meshrefine warmup``: compile the CPU kernels now, so the first refinement does not.

The rasteriser, the normals and stage 3's loss run as numba kernels (mesh/backend.py) that numba
compiles the first time each runs and then keeps in its disk cache. On 2 cores the first
compilation takes one to two minutes, which would otherwise land silently inside the first Refine
after an install. This command runs each compiled path once on a tiny mesh (an icosphere refined
toward an ellipsoid for a few steps at 64², which is every kernel stage 3 and the render stage use,
forward and backward), step by step with progress, and reports how many kernels were compiled now
and how many were already cached. A second run only loads them (seconds).

The add-on runs it after *Install dependencies* and in *Check setup* (addon/deps.py), with
``--json``: one JSON object per line, ``{"type": "progress", "step", "total", "message"}`` and a
last ``{"type": "done", ...}`` (or ``{"type": "error", "message"}``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable

import numpy as np
import trimesh

from ..job.cameras import CameraRig
from ..mesh import backend
from ..refine import RefineParams, RefineTargets, refine_mesh, render_targets

RESOLUTION = 64


def _meshes() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A coarse icosphere and a finer ellipsoid (the target), diagonal about 1."""
    coarse = trimesh.creation.icosphere(subdivisions=1, radius=0.29)
    target = trimesh.creation.icosphere(subdivisions=3, radius=0.29)
    tv = np.asarray(target.vertices) * np.array([1.0, 0.8, 1.15])
    return np.asarray(coarse.vertices), np.asarray(coarse.faces), tv, np.asarray(target.faces)


def steps() -> list[tuple[str, Callable[[], None]]]:
    """(what, action) in order; each action runs one group of kernels once."""
    cv, cf, tv, tf = _meshes()
    rig = CameraRig.fit(cv)
    made: dict = {}

    def probe():
        if not backend.enabled():
            raise RuntimeError("numba cannot compile here; the slower torch code runs instead")

    def render():
        made["targets"] = render_targets(tv, tf, rig, RESOLUTION)

    def refine():
        normals, masks = made["targets"]
        params = RefineParams(iters=3, resolution=RESOLUTION, coarse_resolution=RESOLUTION, remesh_interval=1)
        refine_mesh(cv, cf, RefineTargets.from_arrays(normals, masks), rig, params)

    return [
        ("numba (a first parallel loop)", probe),
        ("the rasteriser and the normals (render)", render),
        ("stage 3: losses, gradients, remeshing (refine)", refine),
    ]


def warm_up(emit: Callable[[dict], None]) -> dict:
    """Run :func:`steps`, calling ``emit`` with a progress event before each; returns the summary."""
    t0 = time.perf_counter()
    todo = steps()
    seconds = {}
    for i, (what, action) in enumerate(todo):
        emit({"type": "progress", "step": i, "total": len(todo), "message": f"compiling {what}"})
        ts = time.perf_counter()
        action()
        seconds[what] = round(time.perf_counter() - ts, 2)
    state = backend.kernel_cache_state()
    return {"type": "done", "seconds": round(time.perf_counter() - t0, 2), "steps": seconds, **state}


def cli_warmup(args: argparse.Namespace) -> int:
    def emit(event: dict) -> None:
        if args.json:
            print(json.dumps(event), flush=True)
        else:
            print(f"[{event['step'] + 1}/{event['total']}] {event['message']} …", file=sys.stderr, flush=True)

    try:
        summary = warm_up(emit)
    except RuntimeError as e:
        if args.json:
            print(json.dumps({"type": "error", "message": str(e)}), flush=True)
        else:
            print(f"error: {e}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(summary), flush=True)
    else:
        cached = "?" if summary["cached"] is None else summary["cached"]
        print(
            f"CPU kernels ready in {summary['seconds']:.1f} s: {summary['compiled_now']} compiled now, "
            f"{cached} of {summary['kernels']} in numba's disk cache"
        )
    return 0
