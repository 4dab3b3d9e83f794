"""Resident worker benchmark: how soon a request starts denoising, cold (the first) and warm (later).

``meshrefine bench resident [--requests 3] [--steps 2] [--resolution 512] [--tiny] [--json PATH]``
starts ``python -m meshrefine_core.worker --serve`` (job/resident.py) as the add-on does, speaking
its protocol directly (JSON lines; the add-on's side is addon/worker_client.py), and sends
``--requests`` ``single`` requests (forced) to one job whose start-view depth is a sphere, each with
a new seed, as a retry with another seed is. For each request it reports the seconds from sending
it to:

- ``started``: the worker's ``started`` line;
- ``denoise``: the request's first UNet or ControlNet call, stamped in the worker's log by the
  plug-in testing/denoiser_probe.py: everything a request does before its first step (job files,
  parameters, models found loaded or loaded, prompt encoding, control image, scheduler);
- ``first step``: the first ``denoising`` progress line (it comes after one step), and ``step``: the
  time between the first two;
- ``done``: the ``done`` line (with the object mask: ``--mask`` chooses it; the default
  ``silhouette`` leaves SAM out, which comes after the denoising anyway),

with the models the request loaded and found loaded. The models are the full-size random-weight
stand-ins of testing/full_size.py (built once into their cache folder; SD 1.5 and the depth
ControlNet are needed here), or with ``--tiny`` the tiny ones of testing/tiny_sd.py (a check that
the benchmark runs; figures mean nothing). Blender's own part of a button press (its depth render)
is not included. Goal (issue 15): warm requests start denoising within 0.5 s.
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ...job.cache import DEFAULT_KEEP_GB
from ...job.folder import JobDir
from ...job.images import depth_to_control, write_depth_png
from ...testing.denoiser_probe import stamps

GOAL_S = 0.5  # issue 15: a warm request starts denoising within 0.5 s
PROBE = "meshrefine_core.testing.denoiser_probe"
NEEDED = ("sd15", "controlnet-depth")
MASKS = ("silhouette", "auto", "sam")


@dataclass
class ResidentSettings:
    """What ``bench resident`` runs."""

    requests: int = 3  # the first is cold, the others warm
    steps: int = 2  # denoising steps per request (at least 2: a step's time is between two events)
    resolution: int = 512
    device: str = "cpu"
    keep_gb: float = DEFAULT_KEEP_GB
    mask: str = "silhouette"  # the single stage's object mask (auto/sam also load SAM)
    tiny: bool = False  # the tiny models (a check that it runs)
    models_dir: str | None = None  # a models folder (registry layout) instead of the built ones
    timeout_s: float = 1800.0  # per request

    def validate(self) -> None:
        if self.requests < 2:
            raise ValueError("--requests must be at least 2 (one cold, then warm ones)")
        if self.steps < 2:
            raise ValueError("--steps must be at least 2 (a step's time comes from two progress events)")
        if self.resolution % 64 or self.resolution < 64:
            raise ValueError("--resolution must be a multiple of 64")
        if self.mask not in MASKS:
            raise ValueError(f"--mask must be one of {', '.join(MASKS)}")


def sphere_depth(res: int, radius: float = 0.3) -> np.ndarray:
    """The control depth of a sphere in front of the start camera (near = white, background 0)."""
    yy, xx = (np.mgrid[:res, :res] + 0.5) / res - 0.5
    r2 = (xx**2 + yy**2) / radius**2
    return depth_to_control(2.0 - radius * np.sqrt(np.clip(1.0 - r2, 0.0, 1.0)), r2 < 1.0)


def models_folder(s: ResidentSettings, log=print) -> Path:
    """The folder holding ``sd15`` and ``controlnet-depth`` (+ ``sam``) in the registry's layout."""
    names = NEEDED + (("sam",) if s.mask != "silhouette" else ())
    if s.models_dir:
        return Path(s.models_dir)
    if s.tiny:
        from ...testing.tiny_sd import shared_tiny_models

        return shared_tiny_models(names)
    from ...testing.full_size import full_size_models

    return full_size_models(names=names, log=log)["sd15"].parent


def bench_job(root: Path, models: Path, s: ResidentSettings) -> JobDir:
    """A job whose ``single`` stage can run: the prompt, the models folder, a sphere's depth."""
    job = JobDir.create(
        root,
        {
            "prompt": "a cute mouse",
            "seed": 1,
            "models": {"dir": str(models)},
            "single": {"steps": s.steps, "resolution": s.resolution, "mask": s.mask},
        },
    )
    write_depth_png(job.path("render/depth_start.png"), sphere_depth(s.resolution))
    return job


class ServedWorker:
    """``python -m meshrefine_core.worker --serve`` with the probe: send lines, read answers as they
    arrive (each with its arrival time, ``time.perf_counter()``); stderr goes to ``log_path``."""

    def __init__(self, s: ResidentSettings, log_path: Path):
        core_parent = Path(__file__).resolve().parents[3]
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(core_parent), env.get("PYTHONPATH", "")) if p)
        cmd = [sys.executable, "-m", "meshrefine_core.worker", "--serve", "--device", s.device,
               "--keep-gb", f"{s.keep_gb:g}", "--plugin", PROBE]  # fmt: skip
        self.log_path = log_path
        self._log = open(log_path, "w")
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log, text=True, env=env
        )
        self.lines: "queue.Queue[tuple[float, dict]]" = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                self.lines.put((time.perf_counter(), json.loads(line)))
            except ValueError:
                continue

    def send(self, **msg) -> None:
        self.proc.stdin.write(json.dumps(msg) + "\n")
        self.proc.stdin.flush()

    def next(self, deadline: float) -> tuple[float, dict]:
        """The next line and its arrival time; TimeoutError after ``deadline`` (perf_counter), RuntimeError
        if the worker ended."""
        while True:
            try:
                return self.lines.get(timeout=0.2)
            except queue.Empty:
                if self.proc.poll() is not None and self.lines.empty():
                    raise RuntimeError(f"the worker ended (exit {self.proc.returncode}); its log: {self.log_path}")
                if time.perf_counter() > deadline:
                    raise TimeoutError("no answer from the worker in time") from None

    def stop(self) -> None:
        """Close stdin (the worker exits 0 on end of file) and wait for it."""
        try:
            self.proc.stdin.close()
            self.proc.wait(timeout=60)
        except (OSError, subprocess.TimeoutExpired):
            self.proc.kill()
            self.proc.wait()
        self._log.close()


def wait_ready(worker: ServedWorker, timeout_s: float) -> dict:
    deadline = time.perf_counter() + timeout_s
    while True:
        _, m = worker.next(deadline)
        if m.get("type") == "ready":
            return m


def request_timeline(worker: ServedWorker, rid: str, t_sent: float, timeout_s: float) -> dict:
    """Seconds after ``t_sent`` of request ``rid``'s ``started``, first two ``denoising`` and ``done`` lines,
    and its ``models`` record; a RuntimeError if it ended otherwise than ``done``."""
    marks: dict = {}
    steps: list[float] = []
    deadline = t_sent + timeout_s
    while True:
        at, m = worker.next(deadline)
        if m.get("id") != rid:
            continue
        kind, now = m.get("type"), at - t_sent
        if kind == "started":
            marks["started_s"] = now
        elif kind == "progress" and m.get("message") == "denoising":
            steps.append(now)
        elif kind == "done":
            marks["done_s"], marks["models"] = now, m.get("models", {})
            break
        elif kind in ("error", "cancelled"):
            raise RuntimeError(f"request {rid} ended {kind}: {m.get('message')}")
    marks["first_step_s"] = steps[0] if steps else None
    marks["step_s"] = steps[1] - steps[0] if len(steps) > 1 else None
    return marks


def first_call_after(log_path: Path, wall: float) -> float | None:
    """The first probe stamp in the worker's log after ``wall`` (time.time()), or None."""
    later = [t for t in stamps(log_path.read_text(errors="replace")) if t > wall]
    return min(later) if later else None


def run_requests(worker: ServedWorker, job: JobDir, s: ResidentSettings, log=print) -> list[dict]:
    """Send the requests one after the other (each a new seed), timing each (:func:`request_timeline`)."""
    rows = []
    for i in range(s.requests):
        rid = f"bench-{i + 1}"
        t_sent, wall_sent = time.perf_counter(), time.time()
        worker.send(id=rid, job=str(job.root), stages=["single"], force=True, set={"seed": i + 1})
        row = {"request": i + 1, "kind": "cold" if i == 0 else "warm"}
        row.update(request_timeline(worker, rid, t_sent, s.timeout_s))
        first = first_call_after(worker.log_path, wall_sent)
        row["denoise_s"] = None if first is None else round(first - wall_sent, 4)
        rows.append(row)
        log(format_row(row))
    return rows


def summary(rows: list[dict]) -> dict:
    """Cold and warm (median, min, max) seconds to the first denoising call, and whether the goal is met."""
    warm = sorted(r["denoise_s"] for r in rows[1:] if r.get("denoise_s") is not None)
    med = warm[len(warm) // 2] if warm else None
    return {
        "cold_denoise_s": rows[0].get("denoise_s") if rows else None,
        "warm_denoise_median_s": med,
        "warm_denoise_min_s": warm[0] if warm else None,
        "warm_denoise_max_s": warm[-1] if warm else None,
        "goal_s": GOAL_S,
        "goal_met": med is not None and med <= GOAL_S,
    }


def bench_resident(s: ResidentSettings, json_path: str | None = None, log=print) -> dict:
    """Run the benchmark (module docstring); prints one row per request and the summary; returns them."""
    s.validate()
    models = models_folder(s, log=lambda m: print(m, file=sys.stderr, flush=True))
    root = Path(tempfile.mkdtemp(prefix="meshrefine-bench-resident-"))
    job = bench_job(root / "job", models, s)
    t0 = time.perf_counter()
    worker = ServedWorker(s, root / "worker.log")
    try:
        wait_ready(worker, s.timeout_s)
        ready_s = time.perf_counter() - t0
        log(f"worker pid {worker.proc.pid} ready in {ready_s:.2f} s (its log: {worker.log_path})")
        rows = run_requests(worker, job, s, log=log)
    finally:
        worker.stop()
    result = {
        "settings": asdict(s),
        "models_dir": str(models),
        "load_average": list(os.getloadavg()),
        "cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "worker_ready_s": round(ready_s, 3),
        "rows": rows,
        "summary": summary(rows),
    }
    log(format_summary(result["summary"]))
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(result, indent=2))
    return result


def _sec(v) -> str:
    return f"{v:7.2f}" if isinstance(v, (int, float)) else "      -"


def format_row(r: dict) -> str:
    m = r.get("models", {})
    return (
        f"request {r['request']} ({r['kind']}): started {_sec(r.get('started_s'))}  denoise {_sec(r.get('denoise_s'))}"
        f"  first step {_sec(r.get('first_step_s'))}  step {_sec(r.get('step_s'))}  done {_sec(r.get('done_s'))} s"
        f"  (loads {m.get('loads')}, hits {m.get('hits')})"
    )


def format_summary(s: dict) -> str:
    if s["warm_denoise_median_s"] is None or s["cold_denoise_s"] is None:
        return "a request never reached its first denoising call (no probe stamp in the worker's log)"
    return (
        f"denoising starts {s['cold_denoise_s']:.2f} s after a cold request, {s['warm_denoise_median_s']:.2f} s after "
        f"a warm one (median; min {s['warm_denoise_min_s']:.2f}, max {s['warm_denoise_max_s']:.2f}); "
        f"goal {s['goal_s']} s: {'met' if s['goal_met'] else 'missed'}"
    )
