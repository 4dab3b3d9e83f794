"""The ``meshrefine`` command line.

Subcommands (``meshrefine COMMAND --help`` explains each):

  run          coarse mesh + prompt (or your picture) → refined mesh (all stages) in a job directory
  render       six-view normals, masks and depth of any mesh (the job's conventions)
  reconstruct  stage 3 only: refine a job's coarse mesh against its normal images
  texture      texture a job's refined mesh from its six RGB views
  demo         the offline main job: needs no model weights
  bench        benchmarks: ``bench refine``, ``bench render``, ``bench generate`` and ``bench imagefit``
  models       the model registry: list, download, path
  eval         CLIP similarity of a job's result to its prompt, and stage timings
  train        render training data and train the multi-view ControlNet
  warmup       compile the CPU kernels now (once per install), so the first refinement does not
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
from pathlib import Path
from typing import Callable

from ..job.errors import EXIT_CANCELLED, EXIT_ERROR, EXIT_OK, Cancelled, MeshRefineError, NotAvailableYet
from ..job.progress import TqdmProgress
from ..job.threads import configure_env


def _say(msg: str) -> None:
    print(msg, file=sys.stderr)


# --------------------------------------------------------------------------- commands
def _add_meshes(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "meshes", nargs="*", help="meshes (default: the five packaged meshes, meshrefine_core/data/meshes/*.obj)"
    )


def _add_json(p: argparse.ArgumentParser, default: str | None = None, help: str = "write results as JSON here") -> None:
    p.add_argument("--json", default=default, help=help)


def _add_set(p: argparse.ArgumentParser, help: str) -> None:
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help=help)


def _add_tiny(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--tiny", action="store_true", help="tiny models instead: checks that it runs (figures mean nothing)"
    )


def _lazy(module: str, func: str) -> Callable[[argparse.Namespace], int]:
    """A command handler imported on use, so ``--help`` and light commands stay fast."""

    def handler(args: argparse.Namespace) -> int:
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name and module.startswith(e.name):
                raise NotAvailableYet(
                    f"`meshrefine {args.command}` is not available in this version ({module} is missing)",
                    "update MeshRefine; the README lists what each command does",
                ) from e
            raise
        return getattr(mod, func)(args)

    return handler


def cmd_run(args: argparse.Namespace) -> int:
    from ..job.device import resolve_device
    from ..job.folder import deep_merge
    from ..job.params import parse_overrides
    from ..job.runner import PIPELINE_ORDER, check_params, parse_stage_list, run_stages
    from ..job.worker import use_job_budget
    from ..stages.prepare import prepare_job

    params = {"prompt": args.prompt, "negative_prompt": args.negative_prompt, "seed": args.seed, "device": args.device}
    if args.models_dir:
        params["models"] = {"dir": str(Path(args.models_dir).resolve())}
    if args.image:  # the picture instead of stage 1's generation (stages/guide_image.py)
        params["single"] = {"image": str(Path(args.image).expanduser().resolve())}
    elif not args.prompt.strip() and "single" in (args.stages or "single"):
        from ..job.errors import InputError

        raise InputError("no prompt", "give one, e.g. --prompt 'a cute mouse', or a picture: --image FILE")
    deep_merge(params, parse_overrides(args.set))
    stages = (
        parse_stage_list(args.stages)
        if args.stages is not None
        else [s for s in PIPELINE_ORDER if s != "texture" or args.texture]
    )
    check_params(params)  # before anything is written: a typo never reaches job.json
    device = resolve_device(args.device)
    job, report = prepare_job(
        args.job, args.mesh, params, start_azimuth_deg=args.start_azimuth, decimate_to=args.decimate, region=args.region
    )
    for line in report.lines():
        _say(f"input: {line}")
    _get_models(job, stages, force=args.force)
    use_job_budget(job.params)  # models.keep_gb: what stays loaded between this run's stages
    bar = TqdmProgress(not args.quiet)
    try:
        result = run_stages(job, stages, progress=bar, device=device, force=args.force, log=_say)
    finally:
        bar.close()
    _say(f"job {job.root}: " + ", ".join(f"{k} {v}" for k, v in result.items()))
    if job.path("refine/refined.ply").exists():
        print(job.path("refine/refined.ply"))
    return EXIT_OK


def _get_models(job, stages: list[str], force: bool) -> None:
    """Before the first stage: every model the stages that will run cannot do without is found (or
    downloaded), else one error names all that are missing, with their sizes and how to get them."""
    from ..job.runner import STAGES, is_up_to_date, ordered
    from ..models.registry import resolve_all

    pictured = bool((job.params.get("single") or {}).get("image"))  # stage 1 generates nothing
    needed = [
        m
        for n in ordered(stages)
        if (force or not is_up_to_date(job, STAGES[n])) and not (n == "single" and pictured)
        for m in STAGES[n].models
    ]
    if needed:
        resolve_all(list(dict.fromkeys(needed)), job.params.get("models"), log=_say)


def _run_job_stage(args: argparse.Namespace, stage: str, overrides: dict) -> "Path":
    """Open JOB_DIR, merge ``overrides`` into its parameters, run one stage with a progress bar."""
    from ..job.device import resolve_device
    from ..job.folder import JobDir
    from ..job.runner import apply_overrides, run_stages
    from ..job.worker import use_job_budget

    device = resolve_device(args.device)
    job = JobDir.open(args.job_dir)
    apply_overrides(job, overrides)  # checked first; only what passed is saved
    use_job_budget(job.params)
    bar = TqdmProgress(not args.quiet)
    try:
        run_stages(job, [stage], progress=bar, device=device, force=args.force, log=_say)
    finally:
        bar.close()
    return job.root


def cmd_reconstruct(args: argparse.Namespace) -> int:
    from ..job.params import parse_overrides

    over = parse_overrides(args.set)
    if args.iters is not None:
        over.setdefault("refine", {})["iters"] = args.iters
    over["seed"] = args.seed
    print(_run_job_stage(args, "refine", over) / "refine" / "refined.ply")
    return EXIT_OK


def cmd_texture(args: argparse.Namespace) -> int:
    from ..job.params import parse_overrides

    print(_run_job_stage(args, "texture", parse_overrides(args.set)) / "texture" / "textured.glb")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--device", default="auto", help="auto (default: CUDA, else MPS, else CPU), cpu, cuda, cuda:N, mps"
    )
    common.add_argument("--seed", type=int, default=0, help="random seed (results are deterministic for a seed)")
    common.add_argument("--quiet", action="store_true", help="no progress bar")

    p = argparse.ArgumentParser(
        prog="meshrefine",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n".join(__doc__.split("\n")[2:]),
    )
    p.add_argument("--version", action="version", version=f"meshrefine {__import__('meshrefine_core').__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    r = sub.add_parser(
        "run",
        parents=[common],
        help="coarse mesh + prompt → refined mesh (all stages)",
        description="Create a job from a coarse mesh and run the stages: render, single (SD 1.5 depth "
        "ControlNet), multiview (Wonder3D + structural control), masks (Segment Anything), "
        "refine, and texture with --texture. Needs the model weights (see `meshrefine models`).",
    )
    r.add_argument("mesh", help="coarse mesh file (obj, ply, glb, gltf, stl, off)")
    r.add_argument(
        "--prompt", default="", help="what the refined object is, e.g. 'a cute mouse' (needed without --image)"
    )
    r.add_argument(
        "--image",
        default=None,
        metavar="PICTURE",
        help="your picture of the object instead of stage 1's generation: RGBA uses its alpha, RGB is cut out; "
        "fitted onto the start view's silhouette (single.image; docs/multiview.md)",
    )
    r.add_argument("--negative-prompt", default="", help="what to avoid")
    r.add_argument("--job", default="meshrefine_job", help="job directory (created; reused if it is a job)")
    r.add_argument("--stages", default=None, help="comma-separated stages to run (default: all)")
    r.add_argument(
        "--start-azimuth", type=float, default=0.0, help="start view azimuth in degrees (0 = front, camera on -Y)"
    )
    r.add_argument("--models-dir", default=None, help="folder with local model folders (overrides the hub)")
    r.add_argument("--texture", action="store_true", help="also texture the result from the RGB views")
    r.add_argument("--force", action="store_true", help="rerun stages even if up to date")
    r.add_argument(
        "--decimate",
        type=int,
        default=None,
        metavar="N",
        help="first decimate a coarse mesh of more than N faces to about N (meshes over the face limit are refused)",
    )
    r.add_argument(
        "--region",
        default=None,
        metavar="FILE",
        help="refine only a region: per-vertex weights in [0, 1] of the coarse mesh (.npy, or a PLY with a "
        "'region' vertex property; a PLY mesh's own 'region' property is used without this)",
    )
    r.add_argument("--set", action="append", default=[], metavar="STAGE.KEY=VALUE", help="set a parameter (JSON value)")
    r.set_defaults(func=cmd_run)

    rd = sub.add_parser(
        "render",
        parents=[common],
        help="six-view normals, masks, depth of a mesh",
        description="Render the six views (normals in the start-view frame, masks, depth) of any "
        "mesh into DIR, in the job directory's conventions; the mesh is normalised first.",
    )
    rd.add_argument("mesh")
    rd.add_argument("--out", required=True, help="output folder")
    rd.add_argument("--resolution", type=int, default=256)
    rd.add_argument("--start-azimuth", type=float, default=0.0, help="degrees")
    rd.set_defaults(func=_lazy("meshrefine_core.cli.render", "cli_render"))

    rc = sub.add_parser(
        "reconstruct",
        parents=[common],
        help="stage 3: refine a job's mesh against its normal images",
        description="Optimise the job's coarse mesh against multiview/normal_XX.png and mask_XX.png "
        "(continuous remeshing); writes refine/refined.ply and refine/log.jsonl.",
    )
    rc.add_argument("job_dir")
    rc.add_argument("--iters", type=int, default=None, help="iterations (default 2000)")
    rc.add_argument("--force", action="store_true")
    rc.add_argument("--set", action="append", default=[], metavar="STAGE.KEY=VALUE")
    rc.set_defaults(func=cmd_reconstruct)

    tx = sub.add_parser(
        "texture",
        parents=[common],
        help="texture a job's refined mesh from its RGB views",
        description="UV-unwrap the refined mesh (xatlas) and project the six RGB views onto it; "
        "writes texture/textured.glb and texture/texture.png.",
    )
    tx.add_argument("job_dir")
    tx.add_argument("--force", action="store_true")
    tx.add_argument("--set", action="append", default=[], metavar="STAGE.KEY=VALUE")
    tx.set_defaults(func=cmd_texture)

    d = sub.add_parser(
        "demo",
        parents=[common],
        help="the offline main job (no model weights needed)",
        description="Refine bundled coarse inputs (a primitive assembly made in code, and a degraded "
        "copy of the CC0 'spot' mesh) against bundled six-view normal targets, writing "
        "job directories, refined meshes and before/after images.",
    )
    d.add_argument("--out", default="demo_job", help="folder for the demo jobs")
    d.add_argument("--case", default="all", choices=["all", "spot", "primitives"])
    d.add_argument(
        "--iters",
        type=int,
        default=1000,
        help="refinement iterations (default 1000, a few minutes on a laptop CPU; the refine stage's own default is 2000)",
    )
    d.set_defaults(func=_lazy("meshrefine_core.cli.demo", "cli_demo"))

    b = sub.add_parser(
        "bench",
        parents=[common],
        help="benchmarks (refine, robust, render)",
        description="`bench refine [MESH ...]`: refinement quality and speed on the shared meshes; "
        "`bench render`: rasteriser forward/backward milliseconds.",
    )
    bsub = b.add_subparsers(dest="bench", metavar="WHAT")
    br = bsub.add_parser("refine", parents=[common], help="refinement quality/speed")
    _add_meshes(br)
    br.add_argument("--iters", type=int, default=2000)
    br.add_argument("--coarse", default="decimate", choices=["decimate", "hull"])
    br.add_argument(
        "--perturb",
        nargs="?",
        const="rotate,noise",
        default=None,
        metavar="KIND[,KIND...]",
        help="faulty targets, as generated views have: warp, rotate, noise, mask-drop, mask-blob or all "
        "(comma-separated, applied in that order; docs/refine.md); the bare flag is rotate,noise",
    )
    br.add_argument("--perturb-seed", type=int, default=0, metavar="N", help="seed of the perturbations (default 0)")
    br.add_argument(
        "--region",
        default=None,
        metavar="box:X0,Y0,Z0,X1,Y1,Z1",
        help="also refine only the coarse vertices in this box (normalised frame) and compare it with the "
        "whole-mesh run inside the box (the row's 'region')",
    )
    br.add_argument(
        "--region-targets",
        default="composited",
        choices=["composited", "generated"],
        help="what the region run fits: the targets composited with the coarse mesh's own renders outside the "
        "region, as a job's masks stage writes them (default), or the generated targets as they are",
    )
    br.add_argument(
        "--competitors",
        type=int,
        default=0,
        metavar="N",
        help="also run beside N busy one-thread processes and report the slowdown (wall time vs alone)",
    )
    _add_set(br, "a RefineParams field (repeatable)")
    _add_json(br)
    br.set_defaults(func=_lazy("meshrefine_core.cli.bench", "cli_bench_refine"))
    bb = bsub.add_parser(
        "robust",
        parents=[common],
        help="stage 3 under each fault of generated views, before/after the robust options",
        description="A grid of `bench refine` runs: meshes x targets (clean, each perturbation kind, all) x seeds "
        "x variants (before: robust options off; after: the defaults), in parallel processes; resumable "
        "(cells already in --json are skipped); prints the summary table (docs/refine.md).",
    )
    _add_meshes(bb)
    bb.add_argument("--iters", type=int, default=500)
    bb.add_argument("--targets", default="clean,warp,rotate,noise,mask-drop,mask-blob,all", metavar="T[,T...]")
    bb.add_argument("--seeds", default="0,1,2", metavar="S[,S...]")
    bb.add_argument("--variants", default="before,after", metavar="V[,V...]")
    bb.add_argument("--jobs", type=int, default=2, help="processes at a time, one thread each (default 2)")
    _add_set(bb, "a RefineParams field for every cell")
    _add_json(bb, "robust.json", "the rows (read first: its cells are not rerun)")
    bb.set_defaults(func=_lazy("meshrefine_core.cli.bench", "cli_bench_robust"))
    bt = bsub.add_parser("render", parents=[common], help="rasteriser speed")
    bt.add_argument("--faces", type=int, default=20000)
    bt.add_argument("--resolution", type=int, default=256)
    _add_json(bt)
    bt.set_defaults(func=_lazy("meshrefine_core.cli.bench", "cli_bench_render"))
    bg = bsub.add_parser(
        "generate",
        parents=[common],
        help="stages 1-2 and SAM with full-size random-weight models: load, step, decode, memory",
        description="Build full-size random-weight SD 1.5, depth ControlNet, LCM-LoRA, Wonder3D and SAM once "
        "(into --cache, about 9 GB), then time each stage's cold and warm load, seconds per denoising step, VAE "
        "decode, the run at the defaults, and peak memory; fast vs standard single view.",
    )
    bg.add_argument("--steps", type=int, default=None, help="denoising steps (default: each stage's own)")
    bg.add_argument("--dtype", default="auto", choices=["auto", "float16", "bfloat16", "float32"])
    bg.add_argument("--resolution", type=int, default=None, help="single view (default 512 on a GPU, 256 on a CPU)")
    bg.add_argument("--mv-resolution", type=int, default=None, help="multi-view (default 256 on a GPU, 128 on a CPU)")
    bg.add_argument(
        "--stages", default="single,single-fast,multiview,masks", help="comma-separated (default: all four)"
    )
    bg.add_argument("--cache", default=None, help="the full-size models folder (default ~/.cache/meshrefine/bench)")
    _add_json(bg)
    _add_tiny(bg)
    bg.set_defaults(func=_lazy("meshrefine_core.cli.bench", "cli_bench_generate"))
    bs = bsub.add_parser(
        "resident",
        parents=[common],
        help="the resident worker: seconds from a request to its first denoising step, cold vs warm",
        description="Start `python -m meshrefine_core.worker --serve` and send the same single-view request "
        "(a new seed each) --requests times; per request the seconds to started, the first UNet/ControlNet call, "
        "the first step and done (cli/bench/resident.py). Goal: warm requests start denoising within 0.5 s.",
    )
    bs.add_argument("--requests", type=int, default=3, help="requests (the first is cold; default 3)")
    bs.add_argument("--steps", type=int, default=2, help="denoising steps per request (at least 2)")
    bs.add_argument("--resolution", type=int, default=512)
    bs.add_argument("--keep-gb", type=float, default=None, help="the worker's --keep-gb (default 8)")
    bs.add_argument("--mask", default="silhouette", choices=["silhouette", "auto", "sam"], help="single.mask")
    bs.add_argument("--models-dir", default=None, help="a models folder instead of the full-size random ones")
    bs.add_argument("--timeout", type=float, default=1800.0, help="seconds per request")
    _add_json(bs)
    _add_tiny(bs)
    bs.set_defaults(func=_lazy("meshrefine_core.cli.bench", "cli_bench_resident"))
    bi = bsub.add_parser(
        "imagefit",
        parents=[common],
        help="image-guided stage 1: a rendered picture, shifted, scaled and padded, fitted back onto the silhouette",
        description="Pixel error of the picture-to-silhouette fit (pipelines/image_fit.py) per method and cut-out "
        "on the packaged meshes, and the IoU of pictures of other objects (cli/bench/imagefit.py).",
    )
    _add_meshes(bi)
    bi.add_argument("--cases", type=int, default=20)
    bi.add_argument("--rotation", type=float, default=0.0, metavar="DEG", help="random rotation within ±DEG too")
    bi.add_argument("--methods", default="search,gradient,moments", metavar="M[,M...]")
    bi.add_argument("--cutouts", default="alpha,threshold", metavar="C[,C...]")
    _add_json(bi, help="write the rows as JSON here")
    bi.set_defaults(func=_lazy("meshrefine_core.cli.bench", "cli_bench_imagefit"))

    w = sub.add_parser(
        "warmup",
        help="compile the CPU kernels now (once per install), so the first refinement does not",
        description="Run every compiled CPU kernel once on a tiny mesh, so numba compiles it into its disk "
        "cache now (one to two minutes on 2 cores the first time, seconds afterwards).",
    )
    w.add_argument("--json", action="store_true", help="one JSON object per line (progress, then a summary)")
    w.set_defaults(func=_lazy("meshrefine_core.cli.warmup", "cli_warmup"))

    m = sub.add_parser(
        "models",
        parents=[common],
        help="model registry: list, download, path",
        description="List the models the pipeline uses (hub id, licence, size), download them "
        "where there is network, or show where they are found.",
    )
    m.add_argument("action", choices=["list", "download", "path"])
    m.add_argument("names", nargs="*", help="model names (default: all)")
    m.add_argument("--models-dir", default=None)
    m.set_defaults(func=_lazy("meshrefine_core.cli.models", "cli_models"))

    e = sub.add_parser(
        "eval",
        parents=[common],
        help="CLIP similarity of a job's result to its prompt",
        description="Shaded renders of the refined mesh from the six views, CLIP ViT-B/32 "
        "similarity to the prompt (CLIPScore), and the per-stage run times.",
    )
    e.add_argument("job_dir")
    e.add_argument("--models-dir", default=None)
    e.set_defaults(func=_lazy("meshrefine_core.cli.evaluate", "cli_eval"))

    t = sub.add_parser(
        "train",
        parents=[common],
        help="training data and multi-view ControlNet training",
        description="`train render-data MESHES --out DIR` renders training data with Blender; "
        "`train mv-controlnet --data DIR` trains the multi-view ControlNet.",
    )
    t.add_argument("what", choices=["render-data", "mv-controlnet"])
    t.add_argument("rest", nargs=argparse.REMAINDER)
    t.set_defaults(func=_lazy("meshrefine_core.cli.train", "cli_train"))
    return p


def main(argv: list[str] | None = None) -> int:
    """Run a command; returns the exit code: 0 done, 1 error (bad input or usage), 3 cancelled.

    Ctrl-C and SIGTERM stop the command the same way: the stage that was running is recorded as
    cancelled in job.json, and the finished ones are kept."""
    configure_env()  # the thread pools' wait policy, before a command imports torch (job/threads.py)
    parser = build_parser()
    previous = _stop_on_sigterm()
    try:
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help()
            return EXIT_ERROR
        return int(args.func(args) or EXIT_OK)
    except SystemExit as e:  # argparse (also a subcommand's own parser): --help is 0, a usage error is 1
        if e.code in (0, None):
            raise
        if not isinstance(e.code, int):
            _say(f"error: {e.code}")
        return EXIT_ERROR
    except MeshRefineError as e:
        _say(f"error: {e.message}")
        if e.hint:
            _say(f"  hint: {e.hint}")
        return EXIT_ERROR
    except (KeyboardInterrupt, Cancelled):
        _say("cancelled: the stage that was running is recorded as cancelled; finished stages are kept")
        return EXIT_CANCELLED
    finally:
        _restore_sigterm(previous)


def _stop_on_sigterm():
    """SIGTERM (a kill, a closing terminal, a scheduler) stops like Ctrl-C instead of leaving a stage "running"."""

    def handler(signum, frame):  # noqa: ARG001
        raise KeyboardInterrupt

    try:
        return signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread (an embedding program): leave signals alone
        return None


def _restore_sigterm(previous) -> None:
    if previous is not None:
        signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
