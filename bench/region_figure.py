"""Before/after figure of one localized refinement (docs/refine.md, "Localized refinement").

``python bench/region_figure.py [MESH] [--box X0,Y0,Z0,X1,Y1,Z1] [--iters N] [--views 0,2] [--generated]
[--closeup] [--out PNG]``:
the benchmark's protocol (``meshrefine_core/cli/bench/refine.py``, clean targets) with the region
of ``bench refine --region box:...`` (the coarse vertices inside the box); refines the whole mesh
and the region alone (on the composited targets a job's stage 3 fits: ``composited_targets``), and
writes one row per view: the coarse input, the region run, the whole run, the ground truth, each the
view's normal render cropped to the object, the region's outline (the coarse faces with every corner
inside) red. Default: the bunny's ears, the box of docs/refine.md. ``--generated`` adds, after the
region run, one on the generated targets as they are (what the benchmark ran before the seventh
session); ``--closeup`` renders at 512² and crops each view to the region's outline (a 20 % margin),
to see the border.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from robust_figure import sheet_row, tile, write_sheet  # noqa: E402

from meshrefine_core.cli.bench.refine import (  # noqa: E402
    composited_targets,
    decimate_coarse,
    load_ground_truth,
    surface_metrics,
)
from meshrefine_core.job.cameras import CameraRig  # noqa: E402
from meshrefine_core.mesh.region import box_weights  # noqa: E402
from meshrefine_core.refine import RefineParams, RefineTargets, refine_mesh, render_targets  # noqa: E402
from meshrefine_core.refine.losses import foreground_box  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mesh", nargs="?", default=str(ROOT / "meshrefine_core/data/meshes/stanford-bunny.obj"))
    ap.add_argument("--box", default="-0.35,-0.3,0.17,0.1,0.3,0.35")
    ap.add_argument("--iters", type=int, default=500)
    ap.add_argument("--views", default="0,2")
    ap.add_argument("--generated", action="store_true", help="also a region run on the generated targets")
    ap.add_argument("--closeup", action="store_true", help="512², cropped to the region's outline")
    ap.add_argument("--out", default=str(ROOT / "docs/images/region_bunny_ears.png"))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    box = [float(x) for x in args.box.split(",")]
    v, f = load_ground_truth(args.mesh)
    rig = CameraRig.fit(v)
    targets = RefineTargets(*render_targets(v, f, rig, 256, "cpu"))
    vc, fc = decimate_coarse(v, f)
    w = box_weights(vc, box)
    p = RefineParams.from_params({"iters": args.iters})
    meshes = {"coarse": (vc, fc)}
    region_targets, _ = composited_targets(targets, vc, fc, w, rig)  # what a job's stage 3 fits
    meshes["region"] = refine_mesh(vc, fc, region_targets, rig, p, region=w)[:2]
    if args.generated:
        meshes["generated"] = refine_mesh(vc, fc, targets, rig, p, region=w)[:2]
    meshes["whole"] = refine_mesh(vc, fc, targets, rig, p)[:2]
    meshes["truth"] = (v, f)
    lo, hi = np.asarray(box[:3]), np.asarray(box[3:])
    for name, (mv, mf) in meshes.items():
        m = surface_metrics(v, f, mv, mf, within=lambda x: ((x >= lo) & (x <= hi)).all(1))
        print(f"{name:>6}: chamfer in the box {m['chamfer']:.3f}  NC {m['nc']:.3f}")
    res = 512 if args.closeup else 256
    inside = fc[(w[fc] > 0).all(1)]
    _, region_mask = render_targets(vc, inside, rig, res, "cpu")
    renders = {k: render_targets(mv, mf, rig, res, "cpu") for k, (mv, mf) in meshes.items()}
    rows = []
    for view in [int(x) for x in args.views.split(",")]:
        cells = [tile(n[view], m[view], region_mask[view] > 0.5) for n, m in renders.values()]
        if args.closeup:
            r0, r1, c0, c1 = foreground_box(region_mask[view][None] > 0.5, margin=res // 5)
            rows.append(np.concatenate([c[r0:r1, c0:c1] for c in cells], 1))
        else:
            rows.append(sheet_row(cells, [m[view] for _, m in renders.values()]))
    out = Path(args.out)
    write_sheet(out, rows)
    print(f"wrote {out}: per view, {' | '.join(meshes)}, the region outlined")
    return 0


if __name__ == "__main__":
    sys.exit(main())
