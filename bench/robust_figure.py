"""Before/after figure of one wrong-mask case (docs/refine.md, "Robustness to faulty views").

``python bench/robust_figure.py [MESH] [--kind mask-drop] [--seed S] [--iters N] [--out PNG]``:
the benchmark's protocol (``meshrefine_core/cli/bench/refine.py``: normalised mesh, six 256² targets,
decimated coarse input) with only ``--kind`` perturbed at ``--seed``; refines three times — clean
targets, faulty targets with the robust options off (``before``), faulty with the defaults
(``after``) — and writes one row per faulty view: the faulty target, the clean run, before and
after, each the view's normal render cropped to the object and doubled, the faulty pixels
outlined red; prints each run's Chamfer, NC and 99th-percentile distance.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from meshrefine_core.cli.bench.refine import decimate_coarse, load_ground_truth, surface_metrics  # noqa: E402
from meshrefine_core.cli.bench.robust import VARIANTS  # noqa: E402
from meshrefine_core.job.cameras import CameraRig  # noqa: E402
from meshrefine_core.job.images import encode_normals  # noqa: E402
from meshrefine_core.job.png import write_png  # noqa: E402
from meshrefine_core.refine import RefineParams, RefineTargets, refine_mesh, render_targets  # noqa: E402
from meshrefine_core.refine.losses import foreground_box  # noqa: E402
from meshrefine_core.refine.perturb import dilate  # noqa: E402


def tile(normals: torch.Tensor, mask: torch.Tensor, outline: torch.Tensor) -> np.ndarray:
    """(H, W, 3) uint8: the normals encoded as the job's normal images, white background, ``outline`` red."""
    rgba = encode_normals(normals.numpy(), mask.numpy())
    rgb = np.where(rgba[..., 3:] > 0, rgba[..., :3], 255).astype(np.uint8)
    edge = (dilate(outline[None], 1)[0] & ~outline).numpy()
    rgb[edge] = (230, 20, 20)
    return rgb


def sheet_row(cells: list[np.ndarray], masks: list[torch.Tensor]) -> np.ndarray:
    """The ``cells`` side by side, each cropped to where any of ``masks`` (H, W) covers (6 px margin)
    and doubled."""
    r0, r1, c0, c1 = foreground_box(torch.stack(masks), margin=6)
    return np.concatenate([c[r0:r1, c0:c1].repeat(2, 0).repeat(2, 1) for c in cells], 1)


def write_sheet(path: Path, rows: list[np.ndarray]) -> None:
    """The rows one under another, padded white to the widest, written as a PNG at ``path``."""
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    path.parent.mkdir(parents=True, exist_ok=True)
    write_png(path, np.concatenate(rows, 0))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mesh", nargs="?", default=str(ROOT / "meshrefine_core/data/meshes/cow.obj"))
    ap.add_argument("--kind", default="mask-drop")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--iters", type=int, default=500)
    ap.add_argument("--out", default=str(ROOT / "docs/images/robust_mask_drop.png"))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    v, f = load_ground_truth(args.mesh)
    rig = CameraRig.fit(v)
    normals, masks = render_targets(v, f, rig, 256, "cpu")
    clean = RefineTargets(normals, masks)
    faulty, faults = clean.with_faults(args.kind, args.seed)
    region = torch.stack([x.regions for x in faults]).any(0)
    vc, fc = decimate_coarse(v, f)
    runs = {
        "clean": (clean, {}),
        "before": (faulty, VARIANTS["before"]),
        "after": (faulty, VARIANTS["after"]),
    }
    renders = {}
    for name, (targets, fields) in runs.items():
        p = RefineParams.from_params({**fields, "iters": args.iters, "seed": args.seed})
        vr, fr, _ = refine_mesh(vc, fc, targets, rig, p)
        m = surface_metrics(v, f, vr, fr)
        print(f"{name:>6}: chamfer {m['chamfer']:.3f}  NC {m['nc']:.3f}  p99 {m['p99']:.2f}")
        renders[name] = render_targets(vr, fr, rig, 256, "cpu")
    rows = []
    for view in sorted({i for x in faults for i in x.views}):
        masks_v = [clean.masks[view], faulty.masks[view]] + [m[view] for _, m in renders.values()]
        cells = [tile(faulty.normals[view], faulty.masks[view], region[view])]
        cells += [tile(n[view], m[view], region[view]) for n, m in renders.values()]
        rows.append(sheet_row(cells, masks_v))
    out = Path(args.out)
    write_sheet(out, rows)
    print(f"wrote {out}: per faulty view, the faulty target | clean run | before | after")
    return 0


if __name__ == "__main__":
    sys.exit(main())
