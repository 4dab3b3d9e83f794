"""Cold vs warm request latency through the resident worker (``python -m meshrefine_core.worker --serve``).

    .venv/bin/python bench/bench_resident.py [--models full|tiny] [--models-dir DIR] [--steps 2]
                                             [--resolution 512] [--requests 2] [--device cpu] [--json PATH]

Starts the worker as the add-on does (addon/worker_client.py's ResidentWorker) and sends the same
``single`` request (forced) ``--requests`` times to one job whose start-view depth is a sphere. For
each it prints the seconds from sending the request to: ``started``; the start of denoising (the
request's first UNet or ControlNet call, stamped by the bench/unet_probe.py plug-in in the worker's log); the
first denoising progress event (it comes after a step) and the time of one step (between the first
two events); and ``done``, with the models the request loaded. ``--models full`` uses the full-size random-weight models of meshrefine_core/testing/full_size.py
(built once into its cache folder, ~9 GB with Wonder3D; only SD 1.5, the depth ControlNet and SAM
are needed here); ``tiny`` the tiny ones of meshrefine_core/testing/tiny_sd.py. Blender's own part
of a button press (its depth render) is not included. Goal (issue 15): a warm request starts
denoising within 0.5 s.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path[:0] = [str(ROOT), str(HERE)]

import numpy as np  # noqa: E402

from addon.worker_client import ResidentWorker, WorkerConfig  # noqa: E402
from meshrefine_core.job.folder import JobDir  # noqa: E402
from meshrefine_core.job.images import depth_to_control, write_depth_png  # noqa: E402

NEEDED = ("sd15", "controlnet-depth", "sam")


def sphere_depth(res: int, radius: float = 0.3) -> np.ndarray:
    yy, xx = (np.mgrid[:res, :res] + 0.5) / res - 0.5
    r2 = (xx**2 + yy**2) / radius**2
    return depth_to_control(2.0 - radius * np.sqrt(np.clip(1.0 - r2, 0.0, 1.0)), r2 < 1.0)


def models_dir(kind: str, given: str | None) -> Path:
    if given:
        return Path(given)
    if kind == "tiny":
        from meshrefine_core.testing.tiny_sd import shared_tiny_models

        return shared_tiny_models(NEEDED)
    from meshrefine_core.testing.full_size import full_size_models

    folders = full_size_models(names=NEEDED, log=lambda m: print(m, file=sys.stderr, flush=True))
    return folders["sd15"].parent


def first_unet_call(log_path: Path, after: float) -> float | None:
    """Wall-clock time of the first UNet or ControlNet call stamped in the worker's log after ``after`` (time.time())."""
    from unet_probe import MARK

    stamps = [float(ln.split()[-1]) for ln in log_path.read_text(errors="replace").splitlines() if ln.startswith(MARK)]
    later = [t for t in stamps if t > after]
    return min(later) if later else None


def timeline(run, t_sent: float, timeout: float) -> dict:
    """Seconds after ``t_sent`` of the request's milestones, read from its lines as they arrive."""
    marks: dict = {"denoising": []}
    while not run.finished():
        for m in run.messages():
            now = time.perf_counter() - t_sent
            if m["type"] == "started":
                marks["started_s"] = now
            elif m["type"] == "progress" and m.get("message") == "denoising":
                marks["denoising"].append(now)
            elif m["type"] == "log" and (hit := re.search(r"^single: SD 1\.5 .* in ([\d.]+) s$", m.get("message", ""))):
                marks["load_s"] = float(hit.group(1))
            elif m["type"] == "done":
                marks["done_s"], marks["models"] = now, m.get("models", {})
        if time.perf_counter() - t_sent > timeout:
            raise TimeoutError(f"the request did not finish in {timeout} s")
        time.sleep(0.005)
    status, message, _ = run.outcome()
    if status != "done":
        raise RuntimeError(f"the request ended {status}: {message}")
    steps = marks.pop("denoising")
    marks["first_step_event_s"] = steps[0] if steps else None
    marks["step_s"] = steps[1] - steps[0] if len(steps) > 1 else None
    return marks


def bench(args) -> dict:
    folder = models_dir(args.models, args.models_dir)
    root = Path(tempfile.mkdtemp(prefix="meshrefine-bench-resident-"))
    job = JobDir.create(
        root / "job",
        {
            "prompt": "a cute mouse",
            "seed": 1,
            "models": {"dir": str(folder)},
            "single": {"steps": args.steps, "resolution": args.resolution},
        },
    )
    write_depth_png(job.path("render/depth_start.png"), sphere_depth(args.resolution))
    os.environ["PYTHONPATH"] = os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")])  # the probe
    cfg = WorkerConfig(
        python=sys.executable, core_parent=str(ROOT), device=args.device, keep_gb=args.keep_gb, plugins=["unet_probe"]
    )
    server = ResidentWorker(cfg)
    rows = []
    try:
        for i in range(args.requests):
            run = server.request(job.root, ["single"], force=True)
            t_sent, wall_sent = time.perf_counter(), time.time()
            run.start()
            row = {"request": i + 1, **timeline(run, t_sent, args.timeout), "pid": run.pid}
            run.close()
            first = first_unet_call(Path(run.log_path), wall_sent)
            row["denoise_start_s"] = None if first is None else first - wall_sent
            rows.append(row)
            print(format_row(row), flush=True)
    finally:
        server.stop()
    return {
        "models": args.models,
        "models_dir": str(folder),
        "device": args.device,
        "steps": args.steps,
        "resolution": args.resolution,
        "worker_processes": server.starts,
        "rows": rows,
    }


def format_row(r: dict) -> str:
    def f(key):
        v = r.get(key)
        return f"{v:8.2f}" if isinstance(v, (int, float)) else "       -"

    m = r.get("models", {})
    return (
        f"request {r['request']}: started {f('started_s')}  denoising starts {f('denoise_start_s')}  "
        f"first step event {f('first_step_event_s')}  step {f('step_s')}  done {f('done_s')}  "
        f"(load {f('load_s').strip()} s, loads {m.get('loads')}, hits {m.get('hits')}, pid {r['pid']})"
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", choices=("full", "tiny"), default="full")
    ap.add_argument("--models-dir", default=None, help="a models folder to use instead (registry layout)")
    ap.add_argument("--steps", type=int, default=2, help="denoising steps per request (at least 2)")
    ap.add_argument("--resolution", type=int, default=512)
    ap.add_argument("--requests", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--keep-gb", type=float, default=8.0)
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per request")
    ap.add_argument("--json", default=None, help="also write the results here")
    args = ap.parse_args(argv)
    if args.steps < 2:
        ap.error("--steps must be at least 2 (the step time comes from two progress events)")
    result = bench(args)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    warm = sorted(r["denoise_start_s"] for r in result["rows"][1:] if r.get("denoise_start_s") is not None)
    if warm:
        median = warm[len(warm) // 2]
        print(
            f"warm requests start denoising {median:.2f} s (median; min {warm[0]:.2f}, max {warm[-1]:.2f}) after "
            f"they are sent; goal 0.5 s: {'met' if median <= 0.5 else 'missed'}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
