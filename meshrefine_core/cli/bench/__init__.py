"""``meshrefine bench refine|robust|render|generate|imagefit``: thin CLI wrappers over the benchmark functions."""

from __future__ import annotations

import argparse
import sys


def refine_overrides(seed: int, overrides: dict) -> dict:
    """The RefineParams fields of a ``bench refine`` run: ``--seed`` is stage 3's ``seed`` (its view
    sampling), unless ``--set seed=N`` names it."""
    return {"seed": int(seed), **overrides}


def cli_bench_refine(args: argparse.Namespace) -> int:
    from ...job.device import resolve_device
    from ...job.errors import EXIT_ERROR, EXIT_OK
    from ...job.params import parse_overrides
    from ...mesh.region import parse_box
    from ...refine import RefineParams
    from .refine import bench_refine

    rows = bench_refine(
        args.meshes or None,
        iters=args.iters,
        coarse=args.coarse,
        json_path=args.json,
        device=resolve_device(args.device),
        perturb=args.perturb,
        perturb_seed=args.perturb_seed,
        params=RefineParams.from_params(refine_overrides(args.seed, parse_overrides(args.set))),
        region=parse_box(args.region) if args.region else None,
        competitors=args.competitors,
        region_targets=args.region_targets,
    )
    failed = [r["mesh"] for r in rows if r.get("error")]
    if failed:
        print(f"{len(failed)} of {len(rows)} meshes failed: {', '.join(failed)}", file=sys.stderr)
    return EXIT_ERROR if failed else EXIT_OK


def cli_bench_robust(args: argparse.Namespace) -> int:
    from ...job.errors import EXIT_ERROR, EXIT_OK, InputError
    from ...job.params import parse_overrides
    from .robust import bench_robust

    if args.seed:
        raise InputError(
            f"bench robust --seed {args.seed}: each cell's seed comes from --seeds", "use --seeds S[,S...]"
        )
    rows = bench_robust(
        args.meshes or None,
        targets=[t for t in args.targets.split(",") if t],
        seeds=[int(s) for s in args.seeds.split(",") if s],
        variants=[v for v in args.variants.split(",") if v],
        iters=args.iters,
        json_path=args.json,
        jobs=args.jobs,
        extra=parse_overrides(args.set),
    )
    return EXIT_ERROR if any(r.get("error") for r in rows) else EXIT_OK


def cli_bench_render(args: argparse.Namespace) -> int:
    from ...job.device import resolve_device
    from .render import bench_render

    res = bench_render(faces=args.faces, resolution=args.resolution, device=resolve_device(args.device))
    if args.json:
        import json
        from pathlib import Path

        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


def cli_bench_imagefit(args: argparse.Namespace) -> int:
    from ...job.errors import EXIT_OK
    from .imagefit import bench_imagefit

    bench_imagefit(
        args.meshes or None,
        cases=args.cases,
        seed=args.seed,
        rotation_deg=args.rotation,
        methods=[m for m in args.methods.split(",") if m],
        cutouts=[c for c in args.cutouts.split(",") if c],
        json_path=args.json,
    )
    return EXIT_OK


def cli_bench_resident(args: argparse.Namespace) -> int:
    from ...job.cache import DEFAULT_KEEP_GB
    from ...job.device import resolve_device
    from ...job.errors import EXIT_OK, InputError
    from .resident import ResidentSettings, bench_resident

    s = ResidentSettings(
        requests=args.requests,
        steps=args.steps,
        resolution=args.resolution,
        device=resolve_device(args.device),
        keep_gb=DEFAULT_KEEP_GB if args.keep_gb is None else args.keep_gb,
        mask=args.mask,
        tiny=args.tiny,
        models_dir=args.models_dir,
        timeout_s=args.timeout,
    )
    try:
        s.validate()
    except ValueError as e:
        raise InputError(str(e), "see `meshrefine bench resident --help`") from e
    bench_resident(s, json_path=args.json)
    return EXIT_OK


def cli_bench_generate(args: argparse.Namespace) -> int:
    from ...job.device import resolve_device
    from ...job.errors import EXIT_OK, InputError
    from .generate import BenchSettings, bench_generate

    stages = tuple(x.strip() for x in args.stages.split(",") if x.strip())
    s = BenchSettings(
        device=resolve_device(args.device),
        dtype=args.dtype,
        steps=args.steps,
        resolution=args.resolution,
        mv_resolution=args.mv_resolution,
        stages=stages,
        cache=args.cache,
        tiny=args.tiny,
    )
    try:
        s.validate()
    except ValueError as e:
        raise InputError(str(e), "see `meshrefine bench generate --help`") from e
    bench_generate(s, json_path=args.json)
    return EXIT_OK
