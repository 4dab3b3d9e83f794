"""``meshrefine bench imagefit``: how well a picture is put back on the coarse start-view silhouette.

Protocol. For each packaged mesh (cli/bench/refine.py ``default_meshes``), normalised, the rig fitted
as a job's (job/cameras.py): the *target* is the start view's silhouette at 512² as the single stage
reads it (control depth > 0, stages/render.py). Each *case* draws a similarity ``truth`` (picture →
target: scale 1/k with k in [0.7, 1.3], a shift, a rotation within ±``rotation_deg``) and a canvas
(each side 1.1–1.8 × the object's frame k·512: the padding), and renders the mesh straight into that
canvas through the camera moved by ``truth``'s inverse, antialiased and Lambert-shaded (so the
picture is the object rendered, shifted, scaled and padded, with no resampling to blur the truth).
The picture's mask is its alpha (``cutout="alpha"``) or, with the picture composited on white, the
masks stage's offline threshold cut-out (``cutout="threshold"``, pipelines/masks.py). The fit
(pipelines/image_fit.py, each method) is scored by :func:`~meshrefine_core.pipelines.image_fit.corner_error`:
the largest distance, in target pixels, between where the fit and the truth put the corners of the
object's box in the picture (a bound on every object pixel's error). *Different object* cases fit
each mesh's picture onto every other mesh's silhouette and report the IoU (the single stage warns
below ``single.image_min_iou``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ...job.cameras import CameraRig
from ...job.images import depth_to_control
from ...pipelines.image_fit import FIT_METHODS, FitOptions, Similarity, corner_error, fit_similarity
from ...pipelines.masks import threshold_mask
from .refine import default_meshes, load_ground_truth

RES = 512


def ndc_affine(sim: Similarity, target_res: int, shape: tuple[int, int]) -> np.ndarray:
    """4×4 clip-space matrix taking the target's NDC to the picture's, for ``sim`` (picture → target)."""
    h, w = shape
    to_px = np.array([[target_res / 2, 0, target_res / 2], [0, -target_res / 2, target_res / 2], [0, 0, 1]])
    inv = np.linalg.inv(np.vstack([sim.matrix(), [0, 0, 1]]))
    to_ndc = np.array([[2 / w, 0, -1], [0, -2 / h, 1], [0, 0, 1]])
    a = to_ndc @ inv @ to_px
    q = np.eye(4)
    q[:2, :2], q[:2, 3] = a[:2, :2], a[:2, 2]
    return q


def render_start(verts, faces, rig: CameraRig, shape: tuple[int, int], ndc: np.ndarray | None = None) -> dict:
    """The start view of the mesh at ``shape`` (through the extra clip-space matrix ``ndc``):
    ``mask`` (antialiased coverage), ``shade`` (grey Lambert), ``silhouette`` (control depth > 0)."""
    import torch

    from ...render import render_camera, shade

    view = rig.start
    proj = (ndc if ndc is not None else np.eye(4)) @ view.projection
    with torch.no_grad():
        out = render_camera(
            torch.as_tensor(verts, dtype=torch.float32),
            torch.as_tensor(faces, dtype=torch.int64),
            view.world_to_camera,
            proj,
            shape,
        )
        mask = out["mask"][0]
        lit = 0.1 + 0.7 * shade(out["normals"][0], mask)[..., 0].numpy()  # never white: the cut-out sees it
    mask, depth = mask.numpy(), out["depth"][0].numpy()
    return {"mask": mask, "shade": lit, "silhouette": depth_to_control(depth, mask) > 0}


def draw_case(rng: np.random.Generator, rotation_deg: float) -> tuple[Similarity, tuple[int, int]]:
    """A random truth (picture → target) and canvas (the module docstring's protocol)."""
    k = rng.uniform(0.7, 1.3)
    side = k * RES
    h, w = (int(round(side * rng.uniform(1.1, 1.8))) for _ in range(2))
    theta = rng.uniform(-rotation_deg, rotation_deg) if rotation_deg > 0 else 0.0
    # the object frame's centre lands anywhere that keeps the object inside the canvas
    cx = rng.uniform(0.5 * side, w - 0.5 * side) if w > side else w / 2
    cy = rng.uniform(0.5 * side, h - 0.5 * side) if h > side else h / 2
    rot = Similarity(1 / k, theta).matrix()[:, :2]
    t = np.array([RES / 2, RES / 2]) - rot @ np.array([cx, cy])  # the canvas point (cx, cy) → the frame centre
    return Similarity(1 / k, theta, float(t[0]), float(t[1])), (h, w)


def picture_mask(picture: dict, cutout: str) -> np.ndarray:
    """The picture's object mask: its alpha, or the white-background threshold of the masks stage."""
    if cutout == "alpha":
        return picture["mask"]
    rgb = picture["shade"][..., None] * picture["mask"][..., None] + (1 - picture["mask"][..., None])
    rgb = np.repeat(rgb, 3, axis=-1)
    return threshold_mask(rgb, np.ones(rgb.shape[:2], bool)).astype(np.float32)


def bench_imagefit(
    meshes=None,
    cases: int = 20,
    seed: int = 0,
    rotation_deg: float = 0.0,
    methods=FIT_METHODS,
    cutouts=("alpha", "threshold"),
    json_path: str | None = None,
    log=print,
) -> dict:
    """Rows (mesh, case, method, cutout, errors, IoU, seconds) and a summary per (method, cutout);
    the different-object IoUs. ``cases`` cases spread over the meshes in turn."""
    import torch

    torch.set_num_threads(1)  # one fit at a time: a second thread costs more than it brings on a loaded CPU
    paths = [Path(m) for m in (meshes or default_meshes())]
    scenes = []
    for p in paths:
        v, f = load_ground_truth(p)
        rig = CameraRig.fit(v)
        scenes.append((p.stem, v, f, rig, render_start(v, f, rig, (RES, RES))["silhouette"]))
    rng = np.random.default_rng(seed)
    rows, pictures = [], {}
    for i in range(cases):
        name, v, f, rig, target = scenes[i % len(scenes)]
        truth, shape = draw_case(rng, rotation_deg)
        pic = render_start(v, f, rig, shape, ndc_affine(truth, RES, shape))
        pictures.setdefault(name, (pic, truth))
        for cutout in cutouts:
            src = picture_mask(pic, cutout)
            for method in methods:
                t0 = time.perf_counter()
                fit = fit_similarity(src, target, FitOptions(method=method, max_rotation_deg=max(rotation_deg, 0.0)))
                err = corner_error(fit.transform, truth, pic["mask"])
                rows.append(
                    {
                        "mesh": name,
                        "case": i,
                        "canvas": list(shape),
                        "truth": truth.as_dict(),
                        "cutout": cutout,
                        "method": method,
                        "fit": fit.transform.as_dict(),
                        "max_error_px": round(err, 4),
                        "iou": round(fit.iou, 5),
                        "evaluations": fit.evaluations,
                        "seconds": round(time.perf_counter() - t0, 3),
                    }
                )
                log(f"{name:16s} case {i:2d} {cutout:9s} {method:8s} error {err:7.3f} px  IoU {fit.iou:.4f}")
    others = different_objects(scenes, pictures)
    summary = summarise(rows)
    result = {"rotation_deg": rotation_deg, "cases": cases, "seed": seed, "summary": summary, "different": others}
    for line in format_summary(summary, others):
        log(line)
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps({**result, "rows": rows}, indent=1))
    return result


def different_objects(scenes, pictures) -> list[dict]:
    """Each mesh's first picture fitted (search, alpha) onto every other mesh's silhouette: the IoU."""
    out = []
    for name, (pic, _) in pictures.items():
        for other, *_, target in scenes:
            if other != name:
                fit = fit_similarity(pic["mask"], target)
                out.append({"picture": name, "silhouette": other, "iou": round(fit.iou, 4)})
    return out


def summarise(rows: list[dict]) -> list[dict]:
    out = []
    for key in dict.fromkeys((r["cutout"], r["method"]) for r in rows):
        errs = np.array([r["max_error_px"] for r in rows if (r["cutout"], r["method"]) == key])
        secs = np.array([r["seconds"] for r in rows if (r["cutout"], r["method"]) == key])
        ious = np.array([r["iou"] for r in rows if (r["cutout"], r["method"]) == key])
        out.append(
            {
                "cutout": key[0],
                "method": key[1],
                "n": len(errs),
                "max_error_px": round(float(errs.max()), 3),
                "mean_error_px": round(float(errs.mean()), 3),
                "within_1px": int((errs <= 1).sum()),
                "min_iou": round(float(ious.min()), 4),
                "mean_seconds": round(float(secs.mean()), 3),
            }
        )
    return out


def format_summary(summary: list[dict], others: list[dict]) -> list[str]:
    lines = ["", "cutout     method    n  max err px  mean err px  <=1px  min IoU  s/fit"]
    for s in summary:
        lines.append(
            f"{s['cutout']:10s} {s['method']:8s} {s['n']:2d}  {s['max_error_px']:10.3f}  {s['mean_error_px']:11.3f}"
            f"  {s['within_1px']:5d}  {s['min_iou']:7.4f}  {s['mean_seconds']:5.2f}"
        )
    if others:
        ious = [o["iou"] for o in others]
        worst = max(others, key=lambda o: o["iou"])
        lines.append(
            f"different objects: IoU {min(ious):.3f}-{max(ious):.3f} (highest: {worst['picture']} on "
            f"{worst['silhouette']}), {sum(i < 0.7 for i in ious)} of {len(ious)} below 0.7"
        )
    return lines
