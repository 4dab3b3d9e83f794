"""``meshrefine bench robust``: stage 3 under each fault of generated views, before and after the
robust options (docs/refine.md, "Robustness to faulty views").

A grid of :func:`~meshrefine_core.cli.bench.refine.bench_one` runs: every mesh × targets (clean, each
perturbation kind of ``refine/perturb.py`` alone, ``all``) × seed × variant. Seed ``s`` is both the
perturbation seed and the refinement's own (``RefineParams.seed``), so the clean runs of the seeds
give the run-to-run spread and each faulty run compares with the clean run of its seed. Variants:
``before`` turns the robust options off (``consistency``, ``sil_band_px``, ``align_normals``,
``register_at``, ``despeckle_deg``) and sets the silhouette weight ``w_sil`` back to 2: stage 3 as it
was; ``after`` is the defaults. Cells run in ``jobs`` processes of one thread each; every
finished cell is appended to the JSON at once and a rerun with the same file skips the cells it
holds, so an interrupted grid resumes. The summary table gives, per mesh, targets and variant, the
mean Chamfer over the seeds, the largest ratio to that seed's clean run of the same variant, the
lowest NC difference to it, the largest flipped share and self-intersections, the mean near-fault
99th percentile, whether all stayed watertight, and the mean CPU seconds.
"""

from __future__ import annotations

import json
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Callable, Sequence

#: the targets of the grid: clean, each kind alone, all
TARGETS = ("clean", "warp", "rotate", "noise", "mask-drop", "mask-blob", "all")

#: the variants: RefineParams fields set on top of the defaults
VARIANTS: dict[str, dict] = {
    "before": {
        "consistency": False,
        "sil_band_px": 0.0,
        "align_normals": False,
        "register_at": [],
        "despeckle_deg": 0.0,
        "w_sil": 2.0,
    },
    "after": {},
}


def cell_key(row: dict) -> tuple:
    """What identifies a grid cell in the JSON rows."""
    return (row["mesh"], row["targets"], int(row["seed"]), row["variant"], int(row["iters"]))


def run_cell(path: str, targets: str, seed: int, variant: str, iters: int, extra: dict, samples: int) -> dict:
    """One grid cell (runs in a worker process): the benchmark row, tagged with its cell."""
    import torch

    from ...refine import RefineParams
    from .refine import bench_one, failed_row

    torch.set_num_threads(1)
    fields = {**VARIANTS[variant], **extra, "seed": int(seed)}
    perturb = None if targets == "clean" else targets
    try:
        row = bench_one(
            path,
            iters,
            "decimate",
            RefineParams.from_params(fields),
            perturb=perturb,
            perturb_seed=seed,
            samples=samples,
        )
    except Exception as e:  # noqa: BLE001 - a failed cell is a row with its error, the grid goes on
        row = failed_row(path, e, iters, "decimate", perturb, "cpu", seed)
    return {**row, "targets": targets, "seed": int(seed), "variant": variant}


def bench_robust(
    meshes: Sequence[str | Path] | None = None,
    targets: Sequence[str] = TARGETS,
    seeds: Sequence[int] = (0, 1, 2),
    variants: Sequence[str] = tuple(VARIANTS),
    iters: int = 500,
    json_path: str | Path = "robust.json",
    jobs: int = 2,
    extra: dict | None = None,
    log: Callable[[str], None] = print,
    samples: int = 100_000,
) -> list[dict]:
    """Run the grid's missing cells into ``json_path`` and print the summary; returns every row."""
    from ...job.errors import InputError
    from ...job.folder import atomic_write_text
    from ...refine.perturb import parse_kinds
    from .refine import default_meshes

    for t in targets:
        if t != "clean":
            parse_kinds(t)  # an unknown kind is an InputError naming the valid ones
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        raise InputError(f"unknown variant(s) {', '.join(bad)}", f"use {', '.join(VARIANTS)}")
    paths = [Path(m) for m in meshes] if meshes else default_meshes()
    out = Path(json_path)
    rows: list[dict] = json.loads(out.read_text()) if out.exists() else []
    done = {cell_key(r) for r in rows if not r.get("error")}
    rows = [r for r in rows if not r.get("error")]
    todo = [
        (str(p), t, int(s), v, int(iters), dict(extra or {}), int(samples))
        for s in seeds  # seed by seed: an interrupted grid has every mesh and target of its first seeds
        for p in paths
        for t in targets
        for v in variants
        if (p.stem, t, int(s), v, int(iters)) not in done
    ]
    log(f"{len(todo)} cells to run ({len(done)} already in {out}), {jobs} at a time")
    env = {"OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "MESHREFINE_THREADS": "1"}
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)  # the worker processes inherit one thread each
    try:
        # spawned, not forked: each worker imports numba and torch afresh with one thread (a fork
        # inherits the parent's thread pools and numba refuses a different thread count)
        with ProcessPoolExecutor(max_workers=max(1, jobs), mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(run_cell, *cell) for cell in todo]
            for n, fut in enumerate(as_completed(futures), 1):
                row = fut.result()
                rows.append(row)
                atomic_write_text(out, json.dumps(rows, indent=1))
                m = row.get("refined") or {}
                log(
                    f"[{n}/{len(todo)}] {row['mesh']} {row['targets']} seed {row['seed']} {row['variant']}: "
                    + (f"FAILED {row['error']}" if row.get("error") else f"chamfer {m['chamfer']:.3f} nc {m['nc']:.3f}")
                )
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    summary = summarise(rows, iters)
    log(format_summary(summary))
    log("")
    log(format_pivot(summary, "xclean_max", "Chamfer / the clean run's (largest over the seeds)", ">6.2f"))
    log("")
    log(format_pivot(summary, "dnc_min", "NC − the clean run's (lowest over the seeds)", ">+6.3f"))
    return rows


#: the issue's goals for faulty targets (docs/refine.md): Chamfer ≤ 1.25× clean, NC ≥ clean − 0.01,
#: flipped ≤ 0.5 %, no self-intersections, watertight kept
GOALS = {"xclean_max": 1.25, "dnc_min": -0.01, "flip_max": 0.5, "self_x_max": 0}


def meets_goals(s: dict, clean: dict | None) -> bool:
    """Whether a faulty-targets summary ``s`` meets :data:`GOALS` (watertight if its clean run was)."""
    return (
        s["xclean_max"] is not None
        and s["xclean_max"] <= GOALS["xclean_max"]
        and s["dnc_min"] >= GOALS["dnc_min"]
        and s["flip_max"] <= GOALS["flip_max"]
        and s["self_x_max"] <= GOALS["self_x_max"]
        and (s["watertight"] or not (clean or {}).get("watertight", True))
    )


def summarise(rows: Sequence[dict], iters: int) -> list[dict]:
    """Per mesh, targets and variant: the figures of :func:`format_summary` over the seeds."""
    cells = {cell_key(r): r for r in rows if not r.get("error") and int(r["iters"]) == int(iters)}
    groups: dict[tuple, list[dict]] = {}
    for (mesh, targets, seed, variant, _), r in cells.items():
        groups.setdefault((mesh, targets, variant), []).append(r)
    out = []
    for (mesh, targets, variant), rs in groups.items():
        ratios, dnc = [], []
        for r in rs:
            clean = cells.get((mesh, "clean", int(r["seed"]), variant, int(iters)))
            if clean:
                ratios.append(r["refined"]["chamfer"] / clean["refined"]["chamfer"])
                dnc.append(r["refined"]["nc"] - clean["refined"]["nc"])
        near = [r["refined"].get("near_p99") for r in rs if r["refined"].get("near_p99") is not None]
        out.append(
            {
                "mesh": mesh,
                "targets": targets,
                "variant": variant,
                "seeds": sorted(int(r["seed"]) for r in rs),
                "chamfer": sum(r["refined"]["chamfer"] for r in rs) / len(rs),
                "chamfer_max": max(r["refined"]["chamfer"] for r in rs),
                "xclean_max": max(ratios) if ratios else None,
                "dnc_min": min(dnc) if dnc else None,
                "nc": sum(r["refined"]["nc"] for r in rs) / len(rs),
                "near_p99": sum(near) / len(near) if near else None,
                "flip_max": 100.0 * max(r["refined"]["flipped"] for r in rs),
                "self_x_max": max(r["refined"]["self_intersections"] for r in rs),
                "watertight": all(r["refined"]["watertight"] for r in rs),
                "cpu_s": sum(r["cpu_seconds"] for r in rs) / len(rs),
            }
        )
    by_cell = {(s["mesh"], s["targets"], s["variant"]): s for s in out}
    for s in out:
        clean = by_cell.get((s["mesh"], "clean", s["variant"]))
        s["goals"] = None if s["targets"] == "clean" else meets_goals(s, clean)
    order = {t: i for i, t in enumerate(TARGETS)}
    return sorted(out, key=lambda s: (s["mesh"], order.get(s["targets"], 99), s["variant"] != "before"))


def format_summary(summary: Sequence[dict]) -> str:
    """The summary as a fixed-width table (one line per mesh, targets and variant)."""
    head = (
        f"{'mesh':<15} {'targets':<9} {'variant':<7} {'seeds':<6} {'chamfer':>7} {'max':>6} {'xclean':>6} "
        f"{'dNC':>7} {'NC':>6} {'near99':>6} {'flip%':>5} {'sx':>3} {'wt':>2} {'cpu s':>6} goals"
    )
    lines = [head]
    for s in summary:
        lines.append(
            f"{s['mesh']:<15} {s['targets']:<9} {s['variant']:<7} {','.join(map(str, s['seeds'])):<6} "
            f"{s['chamfer']:>7.3f} {s['chamfer_max']:>6.3f} {_num(s['xclean_max'], '>6.2f')} "
            f"{_num(s['dnc_min'], '>+7.3f')} {s['nc']:>6.3f} {_num(s['near_p99'], '>6.2f')} {s['flip_max']:>5.2f} "
            f"{s['self_x_max']:>3} {'y' if s['watertight'] else 'n':>2} {s['cpu_s']:>6.1f} "
            f"{'' if s['goals'] is None else ('met' if s['goals'] else 'NOT met')}"
        )
    return "\n".join(lines)


def format_pivot(summary: Sequence[dict], key: str, title: str, fmt: str) -> str:
    """One figure of the summary as a table: a line per mesh and variant, a column per targets;
    a faulty cell that misses a goal is starred."""
    targets = [t for t in TARGETS if any(s["targets"] == t for s in summary)]
    cells = {(s["mesh"], s["variant"], s["targets"]): s for s in summary}
    keys = sorted({(s["mesh"], s["variant"]) for s in summary}, key=lambda k: (k[0], k[1] != "before"))
    lines = [
        title + ("; * a goal missed" if key != "chamfer" else ""),
        f"{'mesh':<15} {'variant':<7} " + " ".join(f"{t:>9}" for t in targets),
    ]
    for mesh, variant in keys:
        row = []
        for t in targets:
            s = cells.get((mesh, variant, t))
            mark = "*" if s and s["goals"] is False else " "
            row.append(f"{_num(s[key], fmt) if s else '-':>8}{mark}")
        lines.append(f"{mesh:<15} {variant:<7} " + " ".join(row))
    return "\n".join(lines)


def _num(x, fmt: str) -> str:
    return format(x, fmt) if x is not None else "-"
