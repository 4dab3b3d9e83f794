"""Generation benchmark: what stages 1-2 (and SAM) cost with full-size models, per stage.

The models are the full-size random-weight stand-ins of testing/full_size.py (built once into a cache
folder), loaded through the stages' own loaders (pipelines/single_view.py, pipelines/multiview.py,
pipelines/masks.py). Per stage:

- cold load: from the files, after the process cache is emptied (the OS may still cache the files);
- warm load: the same call again, the models already resident (what a resident worker pays);
- seconds per denoising step: between the first and the last step's callback, divided by the steps
  between them (the first step's one-time costs are left out); VAE decode seconds: ``vae.decode``'s calls;
- run: the whole call (prompt/image encoding, every step, decode) at the benchmark's steps; at the
  stage's default steps it is that run, else projected: run + (default − steps) × seconds per step;
- peak memory: the process's RSS sampled every 20 ms on the CPU, ``torch.cuda.max_memory_allocated``
  on a GPU, from the stage's load to its end (each stage starts with the cache emptied).

``single`` is the standard preset, ``single-fast`` the LCM-LoRA preset at its own default steps (always
run in full), at the same resolution; the fast/standard ratio compares their times at the defaults.
SAM's "steps" are images: the masks stage segments six. On a CPU the resolutions are reduced by
default (single view 256², multi-view 128², which the table says); ``--resolution`` /
``--mv-resolution`` set them. ``--tiny`` runs the same code on the tiny models of testing/tiny_sd.py
(a check that the benchmark runs, in seconds; its figures mean nothing).
"""

from __future__ import annotations

import gc
import json
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ...job.images import depth_to_control
from ...models.loading import LoadOptions, clear_cache, resolve_dtype
from ...pipelines import masks as seg
from ...pipelines.multiview import load_multiview_pipeline
from ...pipelines.single_view import generate, load_single_view_pipeline
from ...stages.multiview import MultiViewParams
from ...stages.single import SingleViewParams
from ...testing.full_size import full_size_models

STAGES = ("single", "single-fast", "multiview", "masks")
MODELS_OF = {
    "single": ("sd15", "controlnet-depth"),
    "single-fast": ("sd15", "controlnet-depth", "lcm-lora-sd15"),
    "multiview": ("wonder3d",),
    "masks": ("sam",),
}
SAM_IMAGES = 6  # the masks stage segments the six generated views
FAST_GOAL = 0.25  # issue 15: the fast single view in at most 1/4 of the standard one's time


@dataclass
class BenchSettings:
    """What ``bench generate`` runs (None: the device's default, see the module docstring)."""

    device: str = "cpu"
    dtype: str = "auto"
    steps: int | None = None  # None: each stage's default steps
    resolution: int | None = None  # single view; None: 512 on a GPU, 256 on a CPU
    mv_resolution: int | None = None  # multi-view; None: 256 (Wonder3D's) on a GPU, 128 on a CPU
    stages: tuple[str, ...] = STAGES
    cache: str | None = None  # the full-size models folder (testing/full_size.default_cache)
    tiny: bool = False  # the tiny models of testing/tiny_sd.py instead (plumbing checks: seconds, not figures)

    def validate(self) -> None:
        bad = [s for s in self.stages if s not in STAGES]
        if bad:
            raise ValueError(f"unknown stage(s) {bad}; stages are {', '.join(STAGES)}")
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"--steps must be >= 1, got {self.steps}")
        for name, res, step in (("--resolution", self.resolution, 64), ("--mv-resolution", self.mv_resolution, 64)):
            if res is not None and (res < step or res % step):
                raise ValueError(f"{name} must be a positive multiple of {step}, got {res}")

    @property
    def on_gpu(self) -> bool:
        return torch.device(self.device).type != "cpu"

    def single_resolution(self) -> int:
        return self.resolution or (128 if self.tiny else 512 if self.on_gpu else 256)

    def multiview_resolution(self, native: int) -> int:
        """``native``: the Wonder3D UNet's own input size (256 for the real one)."""
        return self.mv_resolution or (native if self.tiny or self.on_gpu else native // 2)


@dataclass
class StageRow:
    """One stage's figures (seconds; memory in MiB)."""

    stage: str
    resolution: int
    cold_load_s: float
    warm_load_s: float
    steps: int
    step_s: float | None
    decode_s: float | None
    run_s: float
    default_steps: int
    default_run_s: float
    projected: bool
    peak_mib: float
    peak_kind: str
    note: str = ""
    info: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- measuring
def _sync(device: str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


class PeakMemory:
    """Peak memory of a block: ``torch.cuda.max_memory_allocated`` on CUDA, else the process RSS sampled every 20 ms."""

    def __init__(self, device: str):
        self.cuda = torch.device(device).type == "cuda"
        self.peak = 0
        self._stop = threading.Event()
        self._thread = None

    @property
    def kind(self) -> str:
        return "cuda max_memory_allocated" if self.cuda else "process RSS"

    def _sample(self) -> None:
        import psutil

        proc = psutil.Process()
        while not self._stop.is_set():
            self.peak = max(self.peak, proc.memory_info().rss)
            self._stop.wait(0.02)

    def __enter__(self) -> "PeakMemory":
        if self.cuda:
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats()
        else:
            self._thread = threading.Thread(target=self._sample, daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        if self.cuda:
            self.peak = torch.cuda.max_memory_allocated()
        else:
            self._stop.set()
            self._thread.join()

    @property
    def mib(self) -> float:
        return round(self.peak / 2**20, 1)


class CallTimer:
    """Wall seconds of every call of ``obj.name`` (wrapped on the instance until :meth:`restore`)."""

    def __init__(self, obj, name: str, device: str):
        self.obj, self.name, self.device, self.seconds = obj, name, device, []
        original = getattr(obj, name)

        def timed(*a, **k):
            _sync(device)
            t0 = time.perf_counter()
            out = original(*a, **k)
            _sync(device)
            self.seconds.append(time.perf_counter() - t0)
            return out

        setattr(obj, name, timed)

    def restore(self) -> None:
        if self.name in vars(self.obj):
            delattr(self.obj, self.name)

    @property
    def total(self) -> float | None:
        return round(sum(self.seconds), 3) if self.seconds else None


def per_step(stamps: list[float]) -> float | None:
    """Seconds per step from the end-of-step times (None with fewer than two steps)."""
    return (stamps[-1] - stamps[0]) / (len(stamps) - 1) if len(stamps) >= 2 else None


def at_defaults(run_s: float, steps: int, default_steps: int, step_s: float | None) -> tuple[float, bool]:
    """(seconds at the default steps, projected?): the run itself, or run + (default − steps) × step."""
    if steps == default_steps or step_s is None:
        return run_s, False
    return run_s + (default_steps - steps) * step_s, True


def _timed(fn: Callable, device: str):
    _sync(device)
    t0 = time.perf_counter()
    out = fn()
    _sync(device)
    return out, time.perf_counter() - t0


def _fresh(device: str) -> None:
    clear_cache()
    gc.collect()
    if torch.device(device).type == "cuda":
        torch.cuda.empty_cache()


# --------------------------------------------------------------------------- inputs
def sphere_depth(res: int, radius: float = 0.3) -> np.ndarray:
    """Control depth of a sphere (near = white, background 0)."""
    yy, xx = (np.mgrid[:res, :res] + 0.5) / res - 0.5
    r2 = (xx**2 + yy**2) / radius**2
    return depth_to_control(2.0 - radius * np.sqrt(np.clip(1.0 - r2, 0.0, 1.0)), r2 < 1.0)


def sphere_normals(res: int, radius: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """(6, R, R, 3) normals and (6, R, R) masks of a sphere, the same in every view."""
    yy, xx = (np.mgrid[:res, :res] + 0.5) / res - 0.5
    x, y = xx / radius, -yy / radius
    mask = x**2 + y**2 < 1.0
    n = np.stack([x, y, np.sqrt(np.clip(1.0 - x**2 - y**2, 0.0, 1.0))], axis=-1) * mask[..., None]
    return np.repeat(n[None], 6, 0).astype(np.float32), np.repeat(mask[None], 6, 0).astype(np.float32)


def noise_image(res: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).random((res, res, 3)).astype(np.float32)


# --------------------------------------------------------------------------- the stages
def _single(models: dict, s: BenchSettings, fast: bool) -> StageRow:
    res, device = s.single_resolution(), s.device
    base = SingleViewParams(prompt="a cute mouse", seed=0, resolution=res)
    preset = "fast" if fast else "standard"
    default_steps = base.fast_steps if fast else base.steps
    steps = default_steps if fast else (s.steps or default_steps)
    p = SingleViewParams(prompt="a cute mouse", seed=0, resolution=res, preset=preset, steps=steps)
    depth = sphere_depth(res)
    _fresh(device)
    with PeakMemory(device) as mem:
        pipe, cold = _timed(lambda: load_single_view_pipeline(models, device, preset=preset), device)
        _, warm = _timed(lambda: load_single_view_pipeline(models, device, preset=preset), device)
        decode = CallTimer(pipe.vae, "decode", device)
        stamps: list[float] = []

        def on_step(i: int, n: int) -> None:
            _sync(device)
            stamps.append(time.perf_counter())

        try:
            _, run = _timed(lambda: generate(pipe, depth, p, on_step), device)
        finally:
            decode.restore()
    step_s = per_step(stamps)
    total, projected = at_defaults(run, len(stamps), default_steps, step_s)
    guidance = p.fast_guidance_scale if fast else p.guidance_scale
    return StageRow(
        "single-fast" if fast else "single",
        res,
        round(cold, 3),
        round(warm, 4),
        len(stamps),
        _round(step_s),
        decode.total,
        round(run, 3),
        default_steps,
        round(total, 3),
        projected,
        mem.mib,
        mem.kind,
        note=f"{type(pipe.scheduler).__name__}, CFG {guidance:g}" + (", LCM-LoRA" if fast else ""),
    )


def _multiview(models: dict, s: BenchSettings) -> StageRow:
    device = s.device
    p = MultiViewParams()
    steps = s.steps or p.steps
    _fresh(device)
    with PeakMemory(device) as mem:
        pipe, cold = _timed(lambda: load_multiview_pipeline(models, device), device)
        _, warm = _timed(lambda: load_multiview_pipeline(models, device), device)
        size = pipe.unet.config.sample_size
        res = s.multiview_resolution(size * pipe.vae_scale_factor)
        normals, masks = sphere_normals(res)
        pipe.unet.register_to_config(sample_size=res // pipe.vae_scale_factor)
        decode = CallTimer(pipe.vae, "decode", device)
        stamps: list[float] = []

        def progress(ev) -> None:
            if ev.message == "denoising":
                _sync(device)
                stamps.append(time.perf_counter())

        try:
            out, run = _timed(
                lambda: pipe(
                    noise_image(res),
                    coarse_normals=normals,
                    coarse_masks=masks,
                    num_inference_steps=steps,
                    guidance_scale=p.guidance_scale,
                    control_fraction=p.control_fraction,
                    seed=0,
                    progress=progress,
                ),
                device,
            )
        finally:
            decode.restore()
            pipe.unet.register_to_config(sample_size=size)
    step_s = per_step(stamps)
    total, projected = at_defaults(run, len(stamps), p.steps, step_s)
    note = f"6 views × normal + colour, CFG {p.guidance_scale:g}, {out.control_mode}"
    if res != size * pipe.vae_scale_factor:
        note += f" (Wonder3D's own size is {size * pipe.vae_scale_factor}²)"
    return StageRow(
        "multiview",
        res,
        round(cold, 3),
        round(warm, 4),
        len(stamps),
        _round(step_s),
        decode.total,
        round(run, 3),
        p.steps,
        round(total, 3),
        projected,
        mem.mib,
        mem.kind,
        note=note,
    )


def _masks(models: dict, s: BenchSettings) -> StageRow:
    device, res = s.device, 256
    n = min(SAM_IMAGES, s.steps or SAM_IMAGES)
    image = noise_image(res, 1)
    box = (64.0, 48.0, 192.0, 224.0)
    _fresh(device)
    with PeakMemory(device) as mem:
        sam, cold = _timed(lambda: seg.load_sam("sam", models, device), device)
        _, warm = _timed(lambda: seg.load_sam("sam", models, device), device)
        stamps = []
        _sync(device)
        t0 = time.perf_counter()
        for _ in range(n):
            sam.segment(image, box)
            _sync(device)
            stamps.append(time.perf_counter())
        run = time.perf_counter() - t0
    step_s = per_step([t0, *stamps])  # every image counts: no denoiser warm-up to leave out
    total, projected = at_defaults(run, n, SAM_IMAGES, step_s)
    return StageRow(
        "masks",
        res,
        round(cold, 3),
        round(warm, 4),
        n,
        _round(step_s),
        None,
        round(run, 3),
        SAM_IMAGES,
        round(total, 3),
        projected,
        mem.mib,
        mem.kind,
        note=f"SAM at {sam.processor.image_processor.size['longest_edge']}² per view; steps = images",
    )


def _round(x: float | None, nd: int = 3) -> float | None:
    return None if x is None else round(x, nd)


# --------------------------------------------------------------------------- the benchmark
def fast_vs_standard(rows: list[StageRow]) -> dict | None:
    """The fast preset's time over the standard one's, both at their default steps and the same resolution."""
    by = {r.stage: r for r in rows}
    if "single" not in by or "single-fast" not in by:
        return None
    std, fast = by["single"], by["single-fast"]
    ratio = fast.default_run_s / std.default_run_s
    return {
        "resolution": std.resolution,
        "standard_s": std.default_run_s,
        "standard_projected": std.projected,
        "fast_s": fast.default_run_s,
        "ratio": round(ratio, 3),
        "goal": FAST_GOAL,
        "met": ratio <= FAST_GOAL,
    }


def bench_generate(s: BenchSettings, json_path: str | None = None, verbose: bool = True) -> dict:
    """Build (once) and load the full-size models, run each stage of ``s.stages``; returns the results dict."""
    s.validate()
    log = print if verbose else (lambda m: None)
    dtype = resolve_dtype(LoadOptions(dtype=s.dtype), s.device)
    names = sorted({m for st in s.stages for m in MODELS_OF[st]})
    t0 = time.perf_counter()
    if s.tiny:
        import tempfile

        from ...testing.tiny_sd import build_tiny_models

        root = Path(s.cache or tempfile.mkdtemp(prefix="meshrefine-bench-tiny-"))
        build_tiny_models(root, [n for n in names if not (root / n).is_dir()])
    else:
        root = full_size_models(s.cache, names, log=log)[names[0]].parent
    build_s = time.perf_counter() - t0
    models = {"dir": str(root), "dtype": s.dtype, "download": False}
    runners = {
        "single": lambda: _single(models, s, fast=False),
        "single-fast": lambda: _single(models, s, fast=True),
        "multiview": lambda: _multiview(models, s),
        "masks": lambda: _masks(models, s),
    }
    rows = []
    for stage in s.stages:
        log(f"bench generate: {stage} ...")
        rows.append(runners[stage]())
    _fresh(s.device)
    result = {
        "device": s.device,
        "device_name": torch.cuda.get_device_name() if torch.device(s.device).type == "cuda" else "cpu",
        "dtype": str(dtype).replace("torch.", ""),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "steps": s.steps,
        "models": "tiny (testing/tiny_sd.py: plumbing, not figures)" if s.tiny else "full-size random weights",
        "reduced_on_cpu": not s.on_gpu and not s.tiny and (s.resolution is None or s.mv_resolution is None),
        "models_dir": str(root),
        "models_ready_s": round(build_s, 1),
        "rows": [asdict(r) for r in rows],
        "fast_vs_standard": fast_vs_standard(rows),
    }
    if verbose:
        print(format_table(result))
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(result, indent=2))
    return result


def format_table(result: dict) -> str:
    """The results as a text table (seconds; peak memory in GiB)."""
    head = (
        f"bench generate: {result['device_name']} ({result['device']}), {result['dtype']}, {result['threads']} "
        f"threads, torch {result['torch']}; {result['models']} models in {result['models_dir']}"
    )
    lines = [head]
    if result["reduced_on_cpu"]:
        lines.append("  CPU: reduced default resolutions (single view 256², multi-view 128²; a GPU runs 512² / 256²)")
    cols = "stage         res   cold load  warm load  steps  s/step  decode    run   at defaults         peak GiB"
    lines.append(cols)
    for r in result["rows"]:
        d = f"{r['default_run_s']:8.1f} ({r['default_steps']}{', proj.' if r['projected'] else ''})"
        lines.append(
            f"{r['stage']:<12} {r['resolution']:>4}  {r['cold_load_s']:8.2f}  {r['warm_load_s']:9.4f}  "
            f"{r['steps']:>5}  {_f(r['step_s'], 6)}  {_f(r['decode_s'], 6)}  {r['run_s']:6.1f}  {d:<18}  "
            f"{r['peak_mib'] / 1024:6.2f}   {r['note']}"
        )
    lines.append(f"  peak memory: {result['rows'][0]['peak_kind'] if result['rows'] else ''}; seconds unless marked")
    fv = result.get("fast_vs_standard")
    if fv:
        lines.append(
            f"  fast vs standard single view at {fv['resolution']}²: {fv['fast_s']:.1f} s vs {fv['standard_s']:.1f} s"
            f"{' (projected)' if fv['standard_projected'] else ''} = {fv['ratio']:.3f} "
            f"(goal <= {fv['goal']}: {'met' if fv['met'] else 'NOT met'})"
        )
    return "\n".join(lines)


def _f(x: float | None, w: int) -> str:
    return f"{x:{w}.2f}" if x is not None else " " * (w - 1) + "-"
