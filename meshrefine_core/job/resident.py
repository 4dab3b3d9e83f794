"""The resident worker: ``python -m meshrefine_core.worker --serve``, one process for many requests.

It reads one JSON object per line on stdin and runs requests one at a time, in arrival order,
through the one-shot worker's code path (job/worker.py: :func:`~.worker.run_request`), so it
answers with the same lines, each tagged with the request's ``"id"``. Loaded models stay in the
resident cache (job/cache.py) between requests.

In (stdin)::

    {"id": 1, "job": DIR, "stages": ["single"] | "single,masks", "set": {"single.steps": 4} | {"single": {...}},
     "force": false, "device": "cpu", "plugins": ["module"]}       only id, job and stages are required
    {"type": "cancel", "id": 1}     running: stops at the next step check; queued: dropped
    {"type": "cancel"}              (or a plain ``cancel``) the running request

Out (stdout), beside each request's ``started`` … ``done`` | ``error`` | ``cancelled`` lines (with ``id``):

- ``{"type": "ready", "pid", "queued", "models": {slot: GB}}`` at start and after each request;
- ``{"type": "cancelled", "id", "stage": null, "message"}`` for a queued request dropped by cancel or exit;
- ``{"type": "error", "id", ...}`` for a request line that is not a valid request (the worker stays ready);
- ``{"type": "log", "message"}`` when the idle timeout unloads the models;
- ``{"type": "exit", "reason"}`` last: ``stdin closed``, ``idle``, ``signal`` or ``stdout closed``.

Lifecycle: stdin's end of file (the parent quit or died), SIGTERM/SIGINT and a closed stdout
cancel the running request, drop the queued ones and exit 0. ``--idle-timeout S`` releases every
loaded model after S seconds without a request (0: never); ``--idle-exit S`` ends the process after S
seconds without one (0: never), since an idle process still holds torch and, on a GPU, its CUDA
context (about 0.3-0.5 GB of device memory) after its models are gone. A client restarts it on demand.
``--keep-gb`` is the cache's budget where a job does not set ``models.keep_gb``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

from .cache import DEFAULT_KEEP_GB, RESIDENT
from .errors import EXIT_OK, InputError
from .params import parse_overrides
from .progress import CancelToken
from .worker import Emitter, Request, Tagged, command_of, run_request


@dataclass
class ServeOptions:
    """The resident worker's command-line options."""

    idle_timeout_s: float = 0.0  # release the models after this long without a request (0: never)
    idle_exit_s: float = 0.0  # exit after this long without a request (0: never)
    keep_gb: float = DEFAULT_KEEP_GB  # the cache's budget where the job sets no models.keep_gb
    device: str | None = None  # a request's device where it names none (else the job's)
    plugins: list[str] = field(default_factory=list)  # imported for every request


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m meshrefine_core.worker --serve",
        description="Serve MeshRefine requests (JSON lines on stdin), keeping models loaded between them.",
    )
    p.add_argument("--serve", action="store_true", required=True)
    p.add_argument(
        "--idle-timeout", type=float, default=0.0, metavar="S", help="unload models after S s idle (0: never)"
    )
    p.add_argument("--idle-exit", type=float, default=0.0, metavar="S", help="exit after S s idle (0: never)")
    p.add_argument(
        "--keep-gb", type=float, default=DEFAULT_KEEP_GB, help="GB of models kept (a job's models.keep_gb wins)"
    )
    p.add_argument("--device", default=None, help="default device of requests that name none (else the job's)")
    p.add_argument("--plugin", action="append", default=[], help="import MODULE to register extra stages")
    return p


def options_from_args(args: argparse.Namespace) -> ServeOptions:
    for name in ("idle_timeout", "idle_exit", "keep_gb"):
        if not getattr(args, name) >= 0:
            raise InputError(f"--{name.replace('_', '-')} {getattr(args, name)} is negative", "give 0 or more")
    return ServeOptions(args.idle_timeout, args.idle_exit, args.keep_gb, args.device, list(args.plugin))


# --------------------------------------------------------------------------- request lines
def parse_request(msg: Any, opts: ServeOptions) -> Request:
    """A request line's object as a :class:`~.worker.Request`; a bad one is an :class:`InputError`."""
    if not isinstance(msg, dict):
        raise InputError(f"a request must be a JSON object, not {msg!r:.80}", 'send {"id": …, "job": …, "stages": […]}')
    unknown = sorted(set(msg) - {"id", "type", "job", "stages", "set", "force", "device", "plugins"})
    if unknown:
        raise InputError(
            f"unknown request field(s): {', '.join(unknown)}", "known: id, job, stages, set, force, device, plugins"
        )
    for key in ("id", "job", "stages"):
        if msg.get(key) in (None, "", []):
            raise InputError(f"the request has no {key!r}", 'send {"id": …, "job": DIR, "stages": ["single"]}')
    stages = msg["stages"]
    if not (isinstance(stages, str) or (isinstance(stages, list) and all(isinstance(s, str) for s in stages))):
        raise InputError(f"stages = {stages!r} is not a list of names", 'write "stages": ["single", "masks"]')
    if not isinstance(msg["job"], str):
        raise InputError(f"job = {msg['job']!r} is not a folder path", 'write "job": "/path/to/job"')
    overrides = msg.get("set") or {}
    if not isinstance(overrides, dict):
        raise InputError(f"set = {overrides!r} is not an object", 'write "set": {"single.steps": 4}')
    plugins = msg.get("plugins") or []
    if not (isinstance(plugins, list) and all(isinstance(p, str) for p in plugins)):
        raise InputError(f"plugins = {plugins!r} is not a list of module names", 'write "plugins": ["module"]')
    return Request(
        job=msg["job"],
        stages=stages,
        overrides=nested_overrides(overrides),
        force=msg.get("force") is True,
        device=msg.get("device") or opts.device,
        plugins=[*opts.plugins, *plugins],
    )


def nested_overrides(overrides: dict) -> dict:
    """``{"single.steps": 4, "models": {"keep_gb": 2}}`` → nested, through job/params.py's ``--set`` parsing."""
    flat = [f"{k}={json.dumps(v)}" for k, v in overrides.items() if not isinstance(v, dict)]
    nested = parse_overrides(flat)
    for key, value in overrides.items():
        if isinstance(value, dict):
            nested.setdefault(key, {}).update(value)
    return nested


# --------------------------------------------------------------------------- the server
class Server:
    """The request queue and the one running request; lines arrive from the stdin thread, requests
    run on the thread that calls :meth:`serve`."""

    def __init__(self, emit: Emitter, opts: ServeOptions, clock: Callable[[], float] = time.monotonic):
        self.emit, self.opts, self.clock = emit, opts, clock
        self._cond = threading.Condition(threading.RLock())  # re-entrant: signal handlers take it too
        self._queue: deque[tuple[Any, Request]] = deque()
        self._running: tuple[Any, CancelToken] | None = None
        self.exit_reason: str | None = None

    # -- from the stdin thread (and signal handlers) ---------------------------------
    # No line is written while holding the queue's lock: a signal handler (stop) takes that lock on
    # the serving thread, which may be inside the emitter's own lock at that moment.
    def submit(self, raw: bytes) -> None:
        """Handle one stdin line: a request is queued, a cancel applied; anything else is ignored."""
        msg = _decode(raw)
        if msg is None:
            return
        if command_of(raw) == "cancel":
            self.cancel(msg.get("id") if isinstance(msg, dict) else None)
            return
        rid = msg.get("id") if isinstance(msg, dict) else None
        try:
            if isinstance(msg, dict) and msg.get("type") not in (None, "request"):
                raise InputError(f"unknown line type {msg['type']!r}", "send a request, or a cancel")
            req = parse_request(msg, self.opts)
        except InputError as e:
            self.emit("error", id=rid, message=e.message, hint=e.hint, kind=type(e).__name__, traceback="")
            return
        with self._cond:
            queued = self.exit_reason is None
            if queued:
                self._queue.append((rid, req))
                self._cond.notify_all()
        if not queued:
            self.emit("cancelled", id=rid, stage=None, message="the worker is exiting; the request did not start")

    def cancel(self, rid: Any = None) -> None:
        """Cancel request ``rid`` (None: the running one): the running one stops at its next step
        check, a queued one is dropped (a ``cancelled`` line for it now)."""
        with self._cond:
            running = self._running is not None and (rid is None or self._running[0] == rid)
            if running:
                self._running[1].cancel()
                rid = self._running[0]
            dropped = [] if running else [item for item in self._queue if item[0] == rid]
            for item in dropped:
                self._queue.remove(item)
        if running:
            self.emit("log", id=rid, level="info", message="cancel requested")
        for item in dropped:
            self.emit("cancelled", id=item[0], stage=None, message="cancelled before it started")
        if not running and not dropped:
            self.emit("log", id=rid, level="info", message="cancel: no such request running or queued")

    def stop(self, reason: str) -> None:
        """Exit after the running request, which is cancelled; the queued ones are dropped (by :meth:`serve`)."""
        with self._cond:
            if self.exit_reason is None:
                self.exit_reason = reason
            if self._running is not None:
                self._running[1].cancel()
            self._cond.notify_all()

    # -- the serving thread ------------------------------------------------------------
    def serve(self) -> int:
        """Run requests until :meth:`stop` or the idle exit; returns the exit code."""
        self.ready()
        while True:
            item = self._next()
            if item is None:
                break
            rid, req = item
            token = CancelToken()
            with self._cond:
                if self.exit_reason is not None:
                    token.cancel()
                self._running = (rid, token)
            try:
                run_request(req, Tagged(self.emit, id=rid), token, keep_gb=self.opts.keep_gb)
            finally:
                with self._cond:
                    self._running = None
                RESIDENT.fit()  # a failed or cancelled run may leave more than the budget
            self.ready()
        with self._cond:
            dropped, self._queue = list(self._queue), deque()
        for rid, _ in dropped:
            self.emit(
                "cancelled", id=rid, stage=None, message=f"the worker is exiting ({self.exit_reason}); not started"
            )
        self.emit("exit", reason=self.exit_reason)
        return EXIT_OK

    def ready(self) -> None:
        with self._cond:
            queued = len(self._queue)
        self.emit("ready", pid=os.getpid(), queued=queued, models=RESIDENT.resident())

    def _next(self) -> tuple[Any, Request] | None:
        """The next request, waiting for one (None: exit); releases the models and exits on the idle timeouts."""
        idle_since, unloaded = self.clock(), False
        while True:
            with self._cond:
                if self.exit_reason is not None:
                    return None
                if self._queue:
                    return self._queue.popleft()
                idle = self.clock() - idle_since
                if self.opts.idle_exit_s and idle >= self.opts.idle_exit_s:
                    self.exit_reason = "idle"
                    return None
                if not (self.opts.idle_timeout_s and not unloaded and idle >= self.opts.idle_timeout_s):
                    self._cond.wait(self._wait_s(idle, unloaded))
                    continue
            unloaded = True
            gone = RESIDENT.clear()
            if gone:
                self.emit("log", level="info", message=f"idle for {idle:.0f} s: released {', '.join(gone)}")

    def _wait_s(self, idle: float, unloaded: bool) -> float | None:
        """Seconds until the next idle deadline (None: none is due)."""
        due = [self.opts.idle_exit_s] if self.opts.idle_exit_s else []
        if self.opts.idle_timeout_s and not unloaded:
            due.append(self.opts.idle_timeout_s)
        return max(0.01, min(due) - idle) if due else None


def _decode(raw: bytes) -> Any:
    """A stdin line as JSON (a plain word as itself), or None for an empty or undecodable one."""
    try:
        text = raw.decode("utf-8").strip()
    except UnicodeDecodeError:
        return None
    if not text:
        return None
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _read_stdin(server: Server, stream=None) -> None:
    """Feed stdin's lines to ``server``; its end of file stops it."""
    try:
        # unbuffered bytes on a copy of fd 0, as job/worker.py's _watch_stdin (interpreter shutdown)
        stream = stream if stream is not None else open(os.dup(sys.stdin.fileno()), "rb", buffering=0)
        for raw in stream:
            server.submit(raw)
    except (OSError, ValueError, AttributeError):
        pass
    server.stop("stdin closed")


def main(argv: list[str] | None = None) -> int:
    real_stdout = sys.stdout
    sys.stdout = sys.stderr  # keep stray prints out of the protocol stream
    server: Server | None = None
    emit = Emitter(real_stdout, on_broken=lambda: server and server.stop("stdout closed"))
    try:
        try:
            opts = options_from_args(build_parser().parse_args(argv))
        except SystemExit as e:
            from .worker import usage_error

            return EXIT_OK if e.code in (0, None) else usage_error(emit)
        except InputError as e:
            emit("error", message=e.message, hint=e.hint, kind=type(e).__name__, traceback="")
            return 1
        server = Server(emit, opts)
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda signum, frame: server.stop("signal"))
        threading.Thread(target=_read_stdin, args=(server,), daemon=True).start()
        return server.serve()
    finally:
        sys.stdout = real_stdout
