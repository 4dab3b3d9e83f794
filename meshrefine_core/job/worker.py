"""The worker process: ``python -m meshrefine_core.worker JOB_DIR --stages a,b,...`` (one run, then exit;
``--serve`` is the resident worker of job/resident.py, which answers with these same lines).

It runs stages of an existing job and prints one JSON object per line on stdout:

- ``{"type": "started", "job", "stages", "pid"}``
- ``{"type": "progress", "stage", "step", "total", "message", "data"}``
- ``{"type": "preview", "stage", "path"}`` (a file a UI may show now; absolute path)
- ``{"type": "log", "level", "message"}``
- ``{"type": "done", "stages": {name: "ran"|"skipped"}, "seconds", "models"}``  exit code 0
  (``models``: what the run loaded, found loaded and released; see :func:`models_report`)
- ``{"type": "error", "message", "hint", "kind", "traceback"}``                 exit code 1
- ``{"type": "cancelled", "stage"}``                                            exit code 3

It stops cleanly on SIGTERM/SIGINT, a ``cancel`` line on stdin (plain ``cancel`` or
``{"type": "cancel"}``), a closed stdout (the reader died), or with ``--cancel-on-eof`` a closed
stdin: stages check the cancel token at least once per step, and the runner records the
interrupted stage as cancelled, so the job directory stays consistent. Stdin is read as bytes and
decoded line by line: a line that is not a command (garbage, another encoding) is ignored.
Anything else on stdout (a library's print) is redirected to stderr, so stdout carries
only protocol lines.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field, replace
from typing import Any, TextIO

from .cache import DEFAULT_KEEP_GB, RESIDENT, CacheStats
from .device import resolve_device
from .errors import EXIT_CANCELLED, EXIT_ERROR, EXIT_OK, Cancelled, MeshRefineError
from .params import ModelCacheParams, parse_overrides
from .progress import CancelToken, ProgressEvent
from .threads import configure_env


class Emitter:
    """Writes protocol lines to the real stdout, one JSON object per line, thread-safe."""

    def __init__(self, stream: TextIO, on_broken=None):
        self._stream = stream
        self._lock = threading.Lock()
        self._on_broken = on_broken
        self.broken = False

    def __call__(self, type_: str, **fields: Any) -> None:
        if self.broken:
            return
        line = json.dumps({"type": type_, **fields}, default=str)
        with self._lock:
            try:
                self._stream.write(line + "\n")
                self._stream.flush()
            except (BrokenPipeError, OSError, ValueError):
                # the reader (Blender) is gone: stop the job cleanly instead of failing it
                self.broken = True
                if self._on_broken:
                    self._on_broken()

    def progress(self, ev: ProgressEvent) -> None:
        progress_lines(self, ev)


class Tagged:
    """An :class:`Emitter` whose every line also carries ``fields`` (the resident worker's request ``id``)."""

    def __init__(self, emit: Emitter, **fields: Any):
        self._emit, self._fields = emit, fields

    def __call__(self, type_: str, **fields: Any) -> None:
        self._emit(type_, **self._fields, **fields)

    def progress(self, ev: ProgressEvent) -> None:
        progress_lines(self, ev)


def progress_lines(emit, ev: ProgressEvent) -> None:
    """A progress event as its ``progress`` line, and a ``preview`` line when it names a file."""
    emit("progress", stage=ev.stage, step=ev.step, total=ev.total, message=ev.message, data=ev.data)
    if ev.preview:
        emit("preview", stage=ev.stage, path=os.path.abspath(ev.preview))


def command_of(raw: bytes) -> str | None:
    """The command a stdin line carries (``cancel`` or ``{"type": "cancel"}``), or None for anything else."""
    try:
        text = raw.decode("utf-8").strip()
    except UnicodeDecodeError:
        return None
    if not text:
        return None
    try:
        msg = json.loads(text)
    except json.JSONDecodeError:
        return text
    return msg.get("type") if isinstance(msg, dict) else str(msg)


def _watch_stdin(cancel: CancelToken, emit: Emitter, cancel_on_eof: bool = False, stream=None) -> None:
    """Cancel on a ``cancel`` line; ignore every other line; with ``cancel_on_eof``, also when stdin closes."""
    try:
        # unbuffered bytes on a copy of fd 0: a daemon thread blocked in a *buffered* read holds the
        # buffer's lock, and interpreter shutdown then aborts trying to flush sys.stdin
        stream = stream if stream is not None else open(os.dup(sys.stdin.fileno()), "rb", buffering=0)
        for raw in stream:
            if command_of(raw) == "cancel":
                emit("log", level="info", message="cancel requested")
                cancel.cancel()
                return
    except (OSError, ValueError, AttributeError):  # stdin unreadable: not an end of file, so not a reason to cancel
        return
    if cancel_on_eof:  # the parent closed our stdin: it is gone or wants us gone
        cancel.cancel()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m meshrefine_core.worker",
        description="Run stages of a MeshRefine job, reporting JSON lines on stdout.",
    )
    p.add_argument("job_dir")
    p.add_argument("--stages", required=True, help="comma-separated stage names, e.g. render,refine")
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:1, mps or auto (default: the job's, else auto)")
    p.add_argument("--force", action="store_true", help="rerun stages even when up to date")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="STAGE.KEY=VALUE",
        help="override a parameter (JSON value), e.g. --set refine.iters=200",
    )
    p.add_argument("--plugin", action="append", default=[], help="import MODULE to register extra stages")
    p.add_argument(
        "--cancel-on-eof",
        action="store_true",
        help="cancel when stdin closes (for a parent process, e.g. Blender, that may die)",
    )
    return p


@dataclass
class Request:
    """One run of stages: what the command line (one-shot) or a request line (``--serve``) asks for."""

    job: str
    stages: str | list[str]  # "a,b" or ["a", "b"]
    overrides: dict = field(default_factory=dict)  # nested, as job/params.py's parse_overrides gives
    force: bool = False
    device: str | None = None
    plugins: list[str] = field(default_factory=list)


def request_from_args(args: argparse.Namespace) -> Request:
    return Request(args.job_dir, args.stages, parse_overrides(args.set), args.force, args.device, list(args.plugin))


def run_request(req: Request, emit, cancel: CancelToken, keep_gb: float = DEFAULT_KEEP_GB) -> int:
    """Run ``req``'s stages, reporting through ``emit`` (an :class:`Emitter` or a :class:`Tagged` one);
    returns the exit code. Every failure is reported as an ``error`` line, never raised.

    The resident cache's budget for the run is the job's ``models.keep_gb``, else ``keep_gb``; the
    ``done`` line's ``models`` says what this run loaded, found loaded and released (:func:`models_report`).
    """
    t0 = time.perf_counter()
    current = {"stage": None}
    before = replace(RESIDENT.stats)
    try:
        from .folder import JobDir
        from .runner import apply_overrides, load_plugins, ordered, parse_stage_list, run_stages

        load_plugins(req.plugins)
        stages = req.stages if isinstance(req.stages, str) else ",".join(req.stages)
        names = ordered(parse_stage_list(stages))
        job = JobDir.open(req.job)
        apply_overrides(job, req.overrides)
        device = resolve_device(req.device or job.params.get("device"))
        use_job_budget(job.params, keep_gb)
        emit("started", job=os.path.abspath(req.job), stages=names, pid=os.getpid(), device=device)

        def progress(ev: ProgressEvent) -> None:
            current["stage"] = ev.stage
            emit.progress(ev)

        result = run_stages(
            job,
            names,
            progress=progress,
            cancel=cancel,
            device=device,
            force=req.force,
            log=lambda m: emit("log", level="info", message=m),
        )
        RESIDENT.fit()
        emit(
            "done",
            stages=result,
            seconds=round(time.perf_counter() - t0, 3),
            job=os.path.abspath(req.job),
            models=models_report(before),
        )
        return EXIT_OK
    except Cancelled:
        emit("cancelled", stage=current["stage"], message="cancelled; the job directory is consistent")
        return EXIT_CANCELLED
    except MeshRefineError as e:
        emit("error", message=e.message, hint=e.hint, kind=type(e).__name__, traceback=traceback.format_exc())
        return EXIT_ERROR
    except BaseException as e:  # a crash in a stage: report, never hang
        emit(
            "error",
            message=f"{type(e).__name__}: {e}",
            hint="an unexpected error; the traceback is in this message and job.json",
            kind=type(e).__name__,
            traceback=traceback.format_exc(),
        )
        return EXIT_ERROR


def use_job_budget(params: dict, default: float = DEFAULT_KEEP_GB) -> float:
    """The resident cache's budget for a run: the job's ``models.keep_gb``, else ``default``; returns it."""
    budget = ModelCacheParams.of(params.get("models")).keep_gb
    RESIDENT.keep_gb = default if budget is None else budget
    return RESIDENT.keep_gb


def models_report(before: CacheStats) -> dict:
    """The resident cache since ``before``: loads, hits, evictions, what stays (slot → GB) and the budget."""
    d = RESIDENT.stats.since(before)
    return dict(
        loads=d.loads, hits=d.hits, evictions=d.evictions, resident=RESIDENT.resident(), keep_gb=RESIDENT.keep_gb
    )


def usage_error(emit) -> int:
    emit(
        "error",
        message="bad worker arguments",
        hint="see python -m meshrefine_core.worker --help",
        kind="UsageError",
        traceback="",
    )
    return EXIT_ERROR


def main(argv: list[str] | None = None) -> int:
    """The one-shot worker (``--serve``: the resident one, job/resident.py)."""
    configure_env()  # the thread pools' wait policy, before a stage imports torch (job/threads.py)
    argv = sys.argv[1:] if argv is None else list(argv)
    if "--serve" in argv:
        from .resident import main as serve

        return serve(argv)
    real_stdout = sys.stdout
    sys.stdout = sys.stderr  # keep stray prints out of the protocol stream
    cancel = CancelToken()
    emit = Emitter(real_stdout, on_broken=cancel.cancel)

    def on_signal(signum, frame):  # noqa: ARG001
        cancel.cancel()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        try:
            args = build_parser().parse_args(argv)
            req = request_from_args(args)
        except SystemExit as e:  # argparse: --help is 0, a usage error is an error like any other
            return EXIT_OK if e.code in (0, None) else usage_error(emit)
        except MeshRefineError as e:  # a bad --set
            emit("error", message=e.message, hint=e.hint, kind=type(e).__name__, traceback=traceback.format_exc())
            return EXIT_ERROR
        threading.Thread(target=_watch_stdin, args=(cancel, emit, args.cancel_on_eof), daemon=True).start()
        return run_request(req, emit, cancel)
    finally:
        sys.stdout = real_stdout


if __name__ == "__main__":
    sys.exit(main())
