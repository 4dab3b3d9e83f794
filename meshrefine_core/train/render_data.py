"""``meshrefine train render-data``: render mesh files into the training format with Blender.

The core never imports bpy: each worker is a subprocess running the add-on's ``datagen`` module
(``--serve``, one JSON request per object on stdin, one reply line on stdout) in a Python that has
the bpy wheel, or in a Blender binary (``blender -b``). A worker that crashes or hangs costs one
object (reported) and is restarted. After Blender's files the core writes the blurred control
images (:func:`~meshrefine_core.models.mv_controlnet.control_images_from_normals`, the function the
inference pipeline uses) and, last, the object's done marker, so an interrupted run resumes where it
stopped. Per object, the start azimuth (uniform in [0, 360°)) and the elevation jitter (uniform in
[−J, J]) come from a hash of (seed, object id): the same object gets the same views whatever the
order, the number of workers or the resumption.

Layout (docs/training.md)::

    OUT/settings.json          the settings the data was rendered with (a resumed run must match)
    OUT/report.json            rendered / already done / failed (with reasons) of the last run
    OUT/logs/worker_N.log      Blender's output
    OUT/objects/<id>/          rgb_XX.png, normal_XX.png, mask_XX.png, control_XX.png,
                               cameras.json, meta.json, done.json (XX = 00..05, view order)
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import queue
import re
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Optional

import numpy as np

from ..job.errors import InputError, MeshRefineError
from ..job.folder import atomic_write_json, view_file
from ..job.images import read_normal_png, write_rgb_png
from ..job.progress import ProgressEvent
from .data import DONE_FILE, N_VIEWS, OBJECTS_DIR, REPORT_FILE, SETTINGS_FILE, expected_files, is_complete

MESH_EXTENSIONS = (".glb", ".gltf", ".obj", ".ply", ".stl", ".fbx")
LIST_EXTENSIONS = (".txt", ".lst", ".list")
REPLY_PREFIX = "@@meshrefine-datagen@@ "  # addon/datagen.py REPLY_PREFIX
ENV_BPY_PYTHON = "MESHREFINE_BPY_PYTHON"
ENV_BLENDER = "MESHREFINE_BLENDER"


@dataclass
class RenderDataOptions:
    """What ``render-data`` renders; the fields that change the data are kept in settings.json."""

    resolution: int = 256
    seed: int = 0
    elevation_jitter_deg: float = 0.0  # J: elevation uniform in [-J, J] per object
    samples: int = 16  # Cycles samples of the colour images
    device: str = "CPU"  # Cycles device of the colour images (CPU, CUDA, OPTIX, HIP, METAL, ONEAPI)
    normals: str = "vertex"  # "vertex" (interpolated, as the core renders coarse meshes) or "face"
    workers: int = 1
    threads_per_worker: int = 0  # 0 = cores // workers
    timeout_s: float = 600.0  # per object
    python: Optional[str] = None  # a Python with bpy (default: this one, or $MESHREFINE_BPY_PYTHON)
    blender: Optional[str] = None  # or a Blender binary (or $MESHREFINE_BLENDER)
    force: bool = False  # re-render objects that are done
    limit: Optional[int] = None  # only the first N sources

    def data_settings(self) -> dict:
        from ..models.mv_controlnet import BLUR_KERNEL_SIZE, BLUR_SIGMA

        return {
            "format": 1,
            "resolution": self.resolution,
            "seed": self.seed,
            "elevation_jitter_deg": self.elevation_jitter_deg,
            "samples": self.samples,
            "normals": self.normals,
            "blur_kernel_size": BLUR_KERNEL_SIZE,
            "blur_sigma": BLUR_SIGMA,
            "views": N_VIEWS,
        }


@dataclass
class Source:
    id: str
    path: Path


@dataclass
class RenderReport:
    total: int = 0
    rendered: list[str] = field(default_factory=list)
    already_done: list[str] = field(default_factory=list)
    failed: list[dict] = field(default_factory=list)
    seconds: float = 0.0

    def to_dict(self) -> dict:
        return {
            "total": self.total,
            "rendered": len(self.rendered),
            "already_done": len(self.already_done),
            "failed": len(self.failed),
            "failures": self.failed,
            "rendered_ids": self.rendered,
            "seconds": round(self.seconds, 2),
        }


# --------------------------------------------------------------------------- sources
def read_sources(items: Iterable[str | Path]) -> list[Path]:
    """Mesh files from paths: a mesh file, a folder (searched recursively) or a text list of paths
    (one per line, ``#`` comments; relative paths are relative to the list's folder)."""
    out: list[Path] = []
    for item in items:
        p = Path(item).expanduser()
        if p.is_dir():
            out += sorted(q for q in p.rglob("*") if q.suffix.lower() in MESH_EXTENSIONS and q.is_file())
        elif p.suffix.lower() in LIST_EXTENSIONS:
            if not p.is_file():
                raise InputError(f"list file not found: {p}", "give a text file with one mesh path per line")
            for line in p.read_text(encoding="utf-8", errors="replace").splitlines():
                line = line.strip()
                if line and not line.startswith("#"):
                    q = Path(line).expanduser()
                    out.append(q if q.is_absolute() else p.parent / q)
        else:
            out.append(p)  # a missing or broken file is reported per object, not here
    return out


def _safe(stem: str) -> str:
    return (re.sub(r"[^A-Za-z0-9._-]+", "_", stem).strip("._") or "object")[:80]


def assign_ids(paths: list[Path]) -> list[Source]:
    """Stable object ids: the file stem, plus a hash of the path where stems repeat."""
    stems = [_safe(p.stem) for p in paths]
    counts: dict[str, int] = {}
    for s in stems:
        counts[s] = counts.get(s, 0) + 1
    out, seen = [], set()
    for p, s in zip(paths, stems):
        oid = s if counts[s] == 1 else f"{s}-{hashlib.sha1(str(p.resolve()).encode()).hexdigest()[:8]}"
        if oid in seen:  # the same file listed twice
            continue
        seen.add(oid)
        out.append(Source(oid, p))
    return out


def object_views(seed: int, object_id: str, elevation_jitter_deg: float) -> tuple[float, float]:
    """(start azimuth, elevation) in degrees for one object: a pure function of (seed, id)."""
    h = hashlib.sha256(f"{seed}:{object_id}".encode()).digest()
    rng = np.random.default_rng(int.from_bytes(h[:8], "little"))
    azimuth = float(rng.uniform(0.0, 360.0))
    elevation = float(rng.uniform(-elevation_jitter_deg, elevation_jitter_deg)) if elevation_jitter_deg > 0 else 0.0
    return azimuth, elevation


# --------------------------------------------------------------------------- the Blender side
def addon_location() -> tuple[Path, str]:
    """(folder to put on sys.path, package name) of the add-on that holds ``datagen``: a checkout
    (``addon/`` beside ``meshrefine_core``) or the built extension (the core bundled inside it)."""
    core = Path(__file__).resolve().parents[1]
    for addon_dir in (core.parent / "addon", core.parent):
        if (addon_dir / "datagen.py").is_file() and (addon_dir / "__init__.py").is_file():
            return addon_dir.parent, addon_dir.name
    raise MeshRefineError(
        "the add-on's datagen.py was not found next to meshrefine_core",
        "run from a MeshRefine checkout (addon/ beside meshrefine_core/) or the built extension",
    )


def blender_command(opts: RenderDataOptions) -> list[str]:
    """The command that starts one ``datagen --serve`` worker."""
    parent, package = addon_location()
    code = (
        f"import sys; sys.path.insert(0, {str(parent)!r}); from {package} import datagen; "
        "a = sys.argv; sys.exit(datagen.main((a[a.index('--') + 1:] if '--' in a else a[1:])))"
    )
    blender = opts.blender or os.environ.get(ENV_BLENDER)
    if blender:
        return [blender, "-b", "--factory-startup", "--python-exit-code", "1", "--python-expr", code, "--", "--serve"]
    python = opts.python or os.environ.get(ENV_BPY_PYTHON)
    if not python:
        if importlib.util.find_spec("bpy") is None:
            raise MeshRefineError(
                "no Blender to render with: this Python has no bpy module",
                "pip install bpy==5.0.1 (Python 3.11) or bpy==5.2.3 (Python 3.13), or pass --blender PATH / --python PATH "
                f"(or set {ENV_BLENDER} / {ENV_BPY_PYTHON})",
            )
        python = sys.executable
    return [python, "-c", code, "--serve"]


class BlenderWorker:
    """One ``datagen --serve`` subprocess; restarted after a crash or a timeout."""

    def __init__(self, command: list[str], log_path: Path, threads: int):
        self.command, self.log_path, self.threads = command, log_path, threads
        self.proc: Optional[subprocess.Popen] = None
        self._log = None
        self.replies: "queue.Queue[Optional[dict]]" = queue.Queue()
        self.tail: deque[str] = deque(maxlen=30)

    def _start(self) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "a", encoding="utf-8", errors="replace")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        if self.threads:
            env["OMP_NUM_THREADS"] = str(self.threads)
        self.proc = subprocess.Popen(
            self.command,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
            env=env,
        )
        self.replies = queue.Queue()
        threading.Thread(target=self._read, args=(self.proc, self.replies), daemon=True).start()
        first = self._wait(120.0)
        if first is None or not first.get("ready"):
            raise MeshRefineError(
                f"the Blender worker did not start ({' '.join(self.command[:2])} ...)",
                f"see {self.log_path}; last output: {' | '.join(self.tail)[-500:]}",
            )

    def _read(self, proc: subprocess.Popen, replies: "queue.Queue") -> None:
        for line in proc.stdout:
            if line.startswith(REPLY_PREFIX):
                try:
                    replies.put(json.loads(line[len(REPLY_PREFIX) :]))
                except json.JSONDecodeError:
                    pass
            else:
                self.tail.append(line.rstrip()[:300])
                self._log.write(line)
        replies.put(None)  # end of output: the process ended

    def _wait(self, timeout: float) -> Optional[dict]:
        try:
            return self.replies.get(timeout=timeout)
        except queue.Empty:
            return {"ok": False, "kind": "timeout", "error": f"no answer from Blender within {timeout:.0f} s"}

    def render(self, src: Path, out: Path, options: dict, timeout: float) -> dict:
        if self.proc is None or self.proc.poll() is not None:
            self._start()
        req = {"src": str(src), "out": str(out), "options": options}
        try:
            self.proc.stdin.write(json.dumps(req) + "\n")
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError):
            self.stop()
            return {"ok": False, "kind": "crash", "error": "the Blender worker died before the request"}
        reply = self._wait(timeout)
        if reply is None:
            code = self.proc.wait()
            self.stop()
            return {
                "ok": False,
                "kind": "crash",
                "error": f"Blender exited with code {code} while rendering; last output: {' | '.join(self.tail)[-400:]}",
            }
        if reply.get("kind") == "timeout":
            self.stop(kill=True)
        return reply

    def stop(self, kill: bool = False) -> None:
        """Ask the worker to quit (or kill it: a hung render does not read its stdin)."""
        if self.proc is not None:
            if self.proc.poll() is None and kill:
                self.proc.kill()
                self.proc.wait()
            elif self.proc.poll() is None:
                try:
                    self.proc.stdin.write(json.dumps({"quit": True}) + "\n")
                    self.proc.stdin.flush()
                    self.proc.wait(timeout=10)
                except (OSError, subprocess.TimeoutExpired, ValueError):
                    self.proc.kill()
                    self.proc.wait()
            self.proc = None
        if self._log is not None:
            self._log.close()
            self._log = None


# --------------------------------------------------------------------------- the core side
def write_control_images(obj_dir: Path) -> list[Path]:
    """``control_XX.png``: the blurred normal images of the object's own normal renders (RGB in [0, 1])."""
    from ..models.mv_controlnet import control_images_from_normals

    normals, masks = zip(*[read_normal_png(obj_dir / view_file("normal", i)) for i in range(N_VIEWS)])
    control = control_images_from_normals(np.stack(normals), np.stack(masks)).permute(0, 2, 3, 1).numpy()
    paths = []
    for i in range(N_VIEWS):
        paths.append(obj_dir / view_file("control", i))
        write_rgb_png(paths[-1], control[i])
    return paths


def finish_object(obj_dir: Path, meta: dict) -> None:
    """Controls, a check that every file is there, then the done marker (written last)."""
    write_control_images(obj_dir)
    missing = [f for f in expected_files() if not (obj_dir / f).is_file()]
    if missing:
        raise MeshRefineError(f"{obj_dir.name}: Blender did not write {', '.join(missing)}", "see the worker log")
    atomic_write_json(
        obj_dir / DONE_FILE,
        {"source": meta.get("source"), "seconds": meta.get("seconds"), "finished": time.strftime("%Y-%m-%dT%H:%M:%S")},
    )


def check_settings(out: Path, opts: RenderDataOptions) -> None:
    """Refuse to add objects rendered with other settings to an existing data folder."""
    want = opts.data_settings()
    path = out / SETTINGS_FILE
    if path.is_file() and not opts.force:
        have = json.loads(path.read_text())
        diff = {k: (have.get(k), v) for k, v in want.items() if have.get(k) != v}
        if diff:
            raise InputError(
                f"{out} holds data rendered with other settings: "
                + ", ".join(f"{k} {a} (now {b})" for k, (a, b) in diff.items()),
                "use another --out folder, the same settings, or --force to re-render everything",
            )
    atomic_write_json(path, want)


def render_dataset(
    items: Iterable[str | Path],
    out: str | Path,
    opts: RenderDataOptions | None = None,
    progress: Callable[[ProgressEvent], None] = lambda ev: None,
) -> RenderReport:
    """Render every source into ``out`` (see the module docstring); writes and returns the report."""
    opts = opts or RenderDataOptions()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    check_settings(out, opts)
    sources = assign_ids(read_sources(items))
    if opts.limit is not None:
        sources = sources[: opts.limit]
    if not sources:
        raise InputError(
            "no mesh files given", f"give mesh files ({', '.join(MESH_EXTENSIONS)}), folders or a text list"
        )
    report = RenderReport(total=len(sources))
    t0 = time.perf_counter()
    todo: "queue.Queue[Source]" = queue.Queue()
    for s in sources:
        if not opts.force and is_complete(out / OBJECTS_DIR / s.id):
            report.already_done.append(s.id)
        else:
            todo.put(s)
    n_workers = max(1, min(opts.workers, todo.qsize() or 1))
    threads = opts.threads_per_worker or max(1, (os.cpu_count() or 1) // n_workers)
    command = blender_command(opts) if todo.qsize() else []
    lock = threading.Lock()
    done_count = [len(report.already_done)]

    def work(k: int) -> None:
        worker = BlenderWorker(command, out / "logs" / f"worker_{k}.log", threads)
        try:
            while True:
                try:
                    s = todo.get_nowait()
                except queue.Empty:
                    return
                obj_dir = out / OBJECTS_DIR / s.id
                (obj_dir / DONE_FILE).unlink(missing_ok=True)
                az, el = object_views(opts.seed, s.id, opts.elevation_jitter_deg)
                options = {
                    "resolution": opts.resolution,
                    "start_azimuth_deg": az,
                    "elevation_deg": el,
                    "samples": opts.samples,
                    "device": opts.device,
                    "threads": threads,
                    "normals": opts.normals,
                }
                try:
                    reply = worker.render(s.path, obj_dir, options, opts.timeout_s)
                    if reply.get("ok"):
                        finish_object(obj_dir, reply["meta"])
                except MeshRefineError as e:
                    reply = {"ok": False, "kind": "internal", "error": e.message}
                with lock:
                    if reply.get("ok"):
                        report.rendered.append(s.id)
                    else:
                        report.failed.append(
                            {
                                "id": s.id,
                                "source": str(s.path),
                                "kind": reply.get("kind", "internal"),
                                "reason": reply.get("error", "unknown"),
                            }
                        )
                    done_count[0] += 1
                    progress(
                        ProgressEvent(
                            "render-data", done_count[0], report.total, s.id, data={"failed": len(report.failed)}
                        )
                    )
        finally:
            worker.stop()

    pool = [threading.Thread(target=work, args=(k,), daemon=True) for k in range(n_workers)]
    for t in pool:
        t.start()
    for t in pool:
        t.join()
    report.seconds = time.perf_counter() - t0
    atomic_write_json(out / REPORT_FILE, report.to_dict())
    return report
