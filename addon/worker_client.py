"""The worker process from Blender's side (no bpy here, so it is testable anywhere).

Two ways to run it, with one interface to the session (addon/session.py): :class:`WorkerProcess`,
``python -m meshrefine_core.worker JOB --stages a,b``, one process per run; and
:class:`ResidentWorker`, one ``--serve`` process (meshrefine_core/job/resident.py) that keeps the
models loaded, each run a :class:`ResidentRequest` on it. Either runs in a separate process (a CUDA OOM or a
segfault there never takes Blender down). A reader thread turns its stdout lines into dicts on a
queue; the main thread drains the queue (``messages()``) from a timer and is the only one that
touches bpy data. stderr goes to ``worker.log`` in the job folder and its tail is kept for error
messages. Cancelling writes ``cancel`` on stdin (the worker stops at the next step and leaves the
job consistent), then SIGTERM after a grace period, then SIGKILL.
"""

from __future__ import annotations

import collections
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

from ._core import errors

EXIT_OK, EXIT_ERROR, EXIT_CANCELLED = errors.EXIT_OK, errors.EXIT_ERROR, errors.EXIT_CANCELLED


@dataclass
class WorkerConfig:
    """How to start the worker."""

    python: str = sys.executable  # Blender's own Python by default
    core_parent: str = ""  # folder holding the meshrefine_core package
    deps_dir: str = ""  # pip --target folder with torch & co ('' = none)
    device: str | None = None  # auto, cpu, cuda, cuda:N, mps
    plugins: list[str] = field(default_factory=list)  # extra stage modules (--plugin)
    env: dict[str, str] = field(default_factory=dict)  # e.g. HF_HOME, MESHREFINE_MODELS_DIR
    cancel_grace_s: float = 5.0
    resident: bool = True  # one --serve process for every run (ResidentWorker); False: a process per run
    keep_gb: float = 8.0  # --keep-gb: GB of models the resident worker keeps loaded
    idle_unload_s: float = 600.0  # --idle-timeout: the resident worker releases its models after this idle
    idle_exit_s: float = 1800.0  # --idle-exit: and exits after this idle (restarted on the next run)


def build_command(
    cfg: WorkerConfig, job_dir: str, stages: list[str], force: bool = False, overrides: list[str] = ()
) -> list[str]:
    cmd = [
        cfg.python,
        "-u",
        "-m",
        "meshrefine_core.worker",
        os.fspath(job_dir),
        "--stages",
        ",".join(stages),
        "--cancel-on-eof",
    ]  # if Blender dies, its end of stdin closes and the job stops cleanly
    if cfg.device:
        cmd += ["--device", cfg.device]
    if force:
        cmd.append("--force")
    for p in cfg.plugins:
        cmd += ["--plugin", p]
    for o in overrides:
        cmd += ["--set", o]
    return cmd


def build_env(cfg: WorkerConfig, base: dict[str, str] | None = None) -> dict[str, str]:
    """The worker's environment: meshrefine_core and the deps folder first on PYTHONPATH."""
    env = dict(os.environ if base is None else base)
    paths = [p for p in (cfg.core_parent, cfg.deps_dir) if p]
    if env.get("PYTHONPATH"):
        paths.append(env["PYTHONPATH"])
    env["PYTHONPATH"] = os.pathsep.join(paths)
    env["PYTHONUNBUFFERED"] = "1"
    env["PYTHONIOENCODING"] = "utf-8"
    if cfg.deps_dir:
        env["PYTHONNOUSERSITE"] = "1"  # the deps folder, not ~/.local, decides versions
    env.update({k: v for k, v in cfg.env.items() if v})
    return env


class WorkerProcess:
    """One running worker. All methods are called from the main thread except the readers."""

    def __init__(
        self,
        cfg: WorkerConfig,
        job_dir: str,
        stages: list[str],
        force: bool = False,
        overrides: list[str] = (),
        log_path: str | None = None,
    ):
        self.cfg = cfg
        self.job_dir = os.fspath(job_dir)
        self.command = build_command(cfg, job_dir, stages, force, overrides)
        self.log_path = log_path or os.path.join(self.job_dir, "worker.log")
        self.proc: subprocess.Popen | None = None
        self._queue: "queue.Queue[dict]" = queue.Queue()
        self._stderr_tail: collections.deque[str] = collections.deque(maxlen=40)
        self._threads: list[threading.Thread] = []
        self.cancel_requested_at: float | None = None
        self._terminated = self._killed = False
        self.final: dict | None = None  # the done / error / cancelled message

    # -- life cycle ------------------------------------------------------------
    def start(self) -> None:
        """Start the process; raises OSError (e.g. the interpreter does not exist)."""
        os.makedirs(os.path.dirname(self.log_path) or ".", exist_ok=True)
        self._log = open(self.log_path, "a", encoding="utf-8", errors="replace")
        self._log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(self.command)}\n")
        self._log.flush()
        kw = {}
        if os.name == "nt":
            kw["creationflags"] = getattr(subprocess, "CREATE_NO_WINDOW", 0)
        elif sys.platform.startswith("linux"):
            kw["preexec_fn"] = _die_with_parent
        self.proc = subprocess.Popen(
            self.command,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            env=build_env(self.cfg),
            cwd=self.job_dir,
            text=True,
            encoding="utf-8",
            errors="replace",
            bufsize=1,
            **kw,
        )
        for target, stream in ((self._read_stdout, self.proc.stdout), (self._read_stderr, self.proc.stderr)):
            t = threading.Thread(target=target, args=(stream,), daemon=True)
            t.start()
            self._threads.append(t)

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def finished(self) -> bool:
        """The process ended and both of its streams are read to the end."""
        return self.proc is not None and self.proc.poll() is not None and not any(t.is_alive() for t in self._threads)

    # -- reading -----------------------------------------------------------------
    def _read_stdout(self, stream) -> None:
        try:
            for line in stream:
                text = line.strip()
                if not text:
                    continue
                try:
                    msg = json.loads(text)
                    if not isinstance(msg, dict) or "type" not in msg:
                        raise ValueError
                except ValueError:
                    msg = {"type": "log", "level": "stdout", "message": text}
                self._queue.put(msg)
        except (OSError, ValueError):
            pass

    def _read_stderr(self, stream) -> None:
        try:
            for line in stream:
                self._stderr_tail.append(line.rstrip("\n"))
                try:
                    self._log.write(line)
                    self._log.flush()
                except (OSError, ValueError):
                    pass
        except (OSError, ValueError):
            pass

    def messages(self, max_items: int = 10000) -> list[dict]:
        """Messages that arrived since the last call (done/error/cancelled are kept in ``final``)."""
        out, self.final = _drain(self._queue, max_items, self.final)
        self._escalate()
        return out

    def stderr_tail(self, n: int = 12) -> str:
        return "\n".join(list(self._stderr_tail)[-n:])

    # -- stopping ------------------------------------------------------------------
    def cancel(self) -> None:
        """Ask the worker to stop: ``cancel`` on stdin now; SIGTERM, then SIGKILL if it does not."""
        if not self.running():
            return
        if self.cancel_requested_at is None:
            self.cancel_requested_at = time.monotonic()
            try:
                self.proc.stdin.write("cancel\n")
                self.proc.stdin.flush()
            except (OSError, ValueError):
                pass
        self._escalate()

    def _escalate(self) -> None:
        if self.cancel_requested_at is None or not self.running():
            return
        waited = time.monotonic() - self.cancel_requested_at
        if waited > 2 * self.cfg.cancel_grace_s and not self._killed:
            self._killed = True
            self.proc.kill()
        elif waited > self.cfg.cancel_grace_s and not self._terminated:
            self._terminated = True
            self.proc.send_signal(signal.SIGTERM) if os.name != "nt" else self.proc.terminate()

    def kill(self) -> None:
        if self.running():
            self.proc.kill()

    def wait(self, timeout: float | None = None) -> int | None:
        """Wait for the process and its readers; returns the exit code (None on timeout)."""
        if self.proc is None:
            return None
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self.finished():
            if deadline is not None and time.monotonic() > deadline:
                return None
            self._escalate()
            time.sleep(0.02)
        return self.proc.returncode

    def close(self) -> None:
        for s in (self.proc.stdin if self.proc else None,):
            try:
                if s:
                    s.close()
            except OSError:
                pass
        try:
            self._log.close()
        except (AttributeError, OSError):
            pass

    # -- outcome -------------------------------------------------------------------
    def outcome(self) -> tuple[str, str, str]:
        """``(status, message, hint)`` once finished: status is done / error / cancelled."""
        rc = self.returncode()
        final = None if (self.final or {}).get("type") == "done" and rc != EXIT_OK else self.final
        return outcome_of(final, rc, self.cancel_requested_at is not None, self.cfg, self.stderr_tail(), self.log_path)


def outcome_of(
    final: dict | None, rc: int | None, cancel_requested: bool, cfg: WorkerConfig, stderr_tail: str, log_path: str
) -> tuple[str, str, str]:
    """``(status, message, hint)`` of a run from its last protocol line (``final``: done / error /
    cancelled, or None) and, without one, its process's exit code."""
    final = final or {}
    kind = final.get("type")
    if kind == "done":
        return "done", "", ""
    if kind == "cancelled" or (rc == EXIT_CANCELLED):
        return "cancelled", "cancelled; the job folder is consistent", ""
    if kind == "error":
        message, hint = final.get("message", "the worker failed"), final.get("hint", "")
        if final.get("kind") in ("ModuleNotFoundError", "ImportError"):
            hint = (
                f"the worker's Python ({cfg.python}) lacks a dependency: install them in the add-on "
                "preferences (Install dependencies), or choose an interpreter that has them; then Check setup"
            )
        return "error", message, hint
    if cancel_requested:
        return "cancelled", "cancelled (the worker was stopped)", ""
    return (
        "error",
        describe_exit(rc, stderr_tail),
        (
            f"the worker's output is in {log_path}; check the interpreter and dependencies "
            "in the add-on preferences (Check setup)"
        ),
    )


# --------------------------------------------------------------------------- the resident worker
def build_serve_command(cfg: WorkerConfig) -> list[str]:
    """``python -m meshrefine_core.worker --serve`` with the configuration's device, plug-ins, budget and timeouts."""
    cmd = [cfg.python, "-u", "-m", "meshrefine_core.worker", "--serve"]
    cmd += [
        "--keep-gb",
        f"{cfg.keep_gb:g}",
        "--idle-timeout",
        f"{cfg.idle_unload_s:g}",
        "--idle-exit",
        f"{cfg.idle_exit_s:g}",
    ]
    if cfg.device:
        cmd += ["--device", cfg.device]
    for p in cfg.plugins:
        cmd += ["--plugin", p]
    return cmd


def request_line(rid: str, job_dir: str, stages: list[str], force: bool, overrides: list[str]) -> str:
    """One request for ``--serve`` (job/resident.py), ``overrides`` as ``--set`` items (``KEY=JSON``)."""
    sets = {}
    for item in overrides:
        key, _, raw = item.partition("=")
        try:
            sets[key] = json.loads(raw)
        except ValueError:
            sets[key] = raw
    return json.dumps({"id": rid, "job": os.fspath(job_dir), "stages": list(stages), "force": bool(force), "set": sets})


class ResidentWorker:
    """One ``--serve`` process that every run of a Blender session reuses (models stay loaded).

    :meth:`request` gives a :class:`ResidentRequest`, which a session drives like a
    :class:`WorkerProcess`. A reader thread routes each stdout line to its request by ``id``; stderr
    goes to the running request's ``worker.log``. If the process died (a crash, an out-of-memory
    kill, its idle exit), the request in flight finishes as an error and the next one starts a new
    process. :meth:`stop` closes its stdin: the worker cancels what runs and exits.
    """

    def __init__(self, cfg: WorkerConfig):
        self.cfg = cfg
        self.command = build_serve_command(cfg)
        self.proc: subprocess.Popen | None = None
        self.starts = 0  # processes started (1 while the first one lives)
        self.exiting = False  # its `exit` line came (it ends by itself: idle, a signal)
        self._lock = threading.Lock()
        self._requests: dict[str, ResidentRequest] = {}
        self._current: ResidentRequest | None = None  # the newest request (stderr goes to its log)
        self._stderr_tail: collections.deque[str] = collections.deque(maxlen=40)
        self._count = 0
        self._readers: list[threading.Thread] = []

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    def request(
        self, job_dir: str, stages: list[str], force: bool = False, overrides: list[str] = ()
    ) -> "ResidentRequest":
        return ResidentRequest(self, job_dir, stages, force, overrides)

    # -- used by ResidentRequest --------------------------------------------------------
    def _submit(self, req: "ResidentRequest") -> None:
        """Send ``req`` (starting the process first if none is alive); raises OSError if it cannot start."""
        if self.exiting and self.alive():  # it said goodbye (idle exit): let it go, start a new one
            self.stop()
        if not self.alive():
            self._start()
        with self._lock:
            self._count += 1
            req.rid = f"{self.proc.pid}-{self._count}"
            req.proc = self.proc
            self._requests[req.rid] = req
            self._current = req
            self._stderr_tail.clear()
        self._write(request_line(req.rid, req.job_dir, req.stages, req.force, req.overrides))

    def _start(self) -> None:
        kw = {}
        if os.name == "nt":
            kw["creationflags"] = getattr(subprocess, "CREATE_NO_WINDOW", 0)
        elif sys.platform.startswith("linux"):
            kw["preexec_fn"] = _die_with_parent
        self._join_readers()
        self.proc = subprocess.Popen(
            self.command,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            env=build_env(self.cfg),
            text=True,
            encoding="utf-8",
            errors="replace",
            bufsize=1,
            **kw,
        )
        self.starts += 1
        self.exiting = False
        proc = self.proc
        self._readers = [
            threading.Thread(target=self._read_stdout, args=(proc,), daemon=True),
            threading.Thread(target=self._read_stderr, args=(proc,), daemon=True),
        ]
        for t in self._readers:
            t.start()

    def _join_readers(self) -> None:
        for t in self._readers:
            t.join(timeout=1.0)

    def _write(self, line: str) -> None:
        try:
            self.proc.stdin.write(line + "\n")
            self.proc.stdin.flush()
        except (OSError, ValueError):
            pass  # the process is gone: the request finishes as an error (ResidentRequest.finished)

    def _read_stdout(self, proc: subprocess.Popen) -> None:
        try:
            for line in proc.stdout:
                text = line.strip()
                if not text:
                    continue
                try:
                    msg = json.loads(text)
                    if not isinstance(msg, dict) or "type" not in msg:
                        raise ValueError
                except ValueError:
                    msg = {"type": "log", "level": "stdout", "message": text}
                if msg["type"] == "exit":
                    self.exiting = True
                with self._lock:
                    req = self._requests.get(str(msg.get("id"))) if msg.get("id") is not None else None
                    if req is None and msg["type"] == "log" and self._current is not None:
                        req = self._requests.get(self._current.rid)  # untagged (the idle release): the live one
                if req is not None:
                    req._queue.put(msg)
        except (OSError, ValueError):
            pass

    def _read_stderr(self, proc: subprocess.Popen) -> None:
        try:
            for line in proc.stderr:
                self._stderr_tail.append(line.rstrip("\n"))
                req = self._current
                if req is not None:
                    req._log_line(line)
        except (OSError, ValueError):
            pass

    def _forget(self, req: "ResidentRequest") -> None:
        with self._lock:
            self._requests.pop(req.rid, None)

    def stderr_tail(self, n: int = 12) -> str:
        return "\n".join(list(self._stderr_tail)[-n:])

    def readers_done(self) -> bool:
        return not any(t.is_alive() for t in self._readers)

    # -- stopping --------------------------------------------------------------------------
    def stop(self, timeout: float = 3.0) -> None:
        """Close stdin (the worker cancels what runs and exits 0), then SIGTERM, then SIGKILL."""
        if self.proc is None:
            return
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        for signal_it in (lambda: None, self.proc.terminate, self.proc.kill):
            if self.proc.poll() is not None:
                break
            signal_it()
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                pass

    def kill(self) -> None:
        if self.alive():
            self.proc.kill()


class ResidentRequest:
    """One run on a :class:`ResidentWorker`, with :class:`WorkerProcess`'s interface (what addon/session.py uses)."""

    def __init__(self, server: ResidentWorker, job_dir: str, stages: list[str], force: bool, overrides: list[str]):
        self.server, self.cfg = server, server.cfg
        self.job_dir, self.stages, self.force, self.overrides = os.fspath(job_dir), list(stages), force, list(overrides)
        self.log_path = os.path.join(self.job_dir, "worker.log")
        self.rid = ""
        self.proc: subprocess.Popen | None = None  # the process it was sent to
        self.final: dict | None = None
        self.cancel_requested_at: float | None = None
        self._queue: "queue.Queue[dict]" = queue.Queue()
        self._terminated = self._killed = False
        self._log = None

    def start(self) -> None:
        """Send the request (starting the worker if none runs); raises OSError if it cannot start."""
        os.makedirs(os.path.dirname(self.log_path) or ".", exist_ok=True)
        self._log = open(self.log_path, "a", encoding="utf-8", errors="replace")
        self.server._submit(self)
        self._log_line(
            f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} request {self.rid}: {' '.join(self.server.command)}\n"
        )

    def _log_line(self, line: str) -> None:
        try:
            self._log.write(line)
            self._log.flush()
        except (AttributeError, OSError, ValueError):
            pass

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    def running(self) -> bool:
        return self.proc is not None and self.final is None and self.proc.poll() is None

    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def finished(self) -> bool:
        """Its last line arrived, or its process ended and its output is read to the end."""
        if self.final is not None:
            return True
        died = self.proc is not None and self.proc.poll() is not None
        return died and (self.proc is not self.server.proc or self.server.readers_done()) and self._queue.empty()

    def messages(self, max_items: int = 10000) -> list[dict]:
        out, self.final = _drain(self._queue, max_items, self.final)
        self._escalate()
        return out

    def stderr_tail(self, n: int = 12) -> str:
        return self.server.stderr_tail(n)

    def cancel(self) -> None:
        """``cancel`` for this request now; SIGTERM, then SIGKILL the worker if it does not answer."""
        if not self.running():
            return
        if self.cancel_requested_at is None:
            self.cancel_requested_at = time.monotonic()
            self.server._write(json.dumps({"type": "cancel", "id": self.rid}))
        self._escalate()

    def _escalate(self) -> None:
        if self.cancel_requested_at is None or not self.running():
            return
        waited = time.monotonic() - self.cancel_requested_at
        if waited > 2 * self.cfg.cancel_grace_s and not self._killed:
            self._killed = True
            self.proc.kill()
        elif waited > self.cfg.cancel_grace_s and not self._terminated:
            self._terminated = True
            self.proc.send_signal(signal.SIGTERM) if os.name != "nt" else self.proc.terminate()

    def kill(self) -> None:
        """Kill the worker process (the next request starts a new one)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()

    def wait(self, timeout: float | None = None) -> int | None:
        """Wait until finished (messages are kept for :meth:`messages`); 0 when it finished, None on timeout."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self.finished():
            if deadline is not None and time.monotonic() > deadline:
                return None
            self._escalate()
            time.sleep(0.02)
            self._peek_final()
        return 0

    def _peek_final(self) -> None:
        with self._queue.mutex:
            for msg in self._queue.queue:
                if msg.get("type") in ("done", "error", "cancelled"):
                    self.final = msg

    def close(self) -> None:
        self.server._forget(self)
        try:
            self._log.close()
        except (AttributeError, OSError):
            pass

    def outcome(self) -> tuple[str, str, str]:
        """``(status, message, hint)`` once finished: status is done / error / cancelled."""
        rc = None if self.final is not None else self.returncode()
        return outcome_of(
            self.final, rc, self.cancel_requested_at is not None, self.cfg, self.stderr_tail(), self.log_path
        )


def _drain(q: "queue.Queue", max_items: int, final: dict | None) -> tuple[list[dict], dict | None]:
    """Up to ``max_items`` messages waiting in ``q``, and the last done/error/cancelled among them
    (else ``final`` as it was): what both clients' ``messages`` return and keep."""
    out = []
    while len(out) < max_items:
        try:
            msg = q.get_nowait()
        except queue.Empty:
            break
        if msg.get("type") in ("done", "error", "cancelled"):
            final = msg
        out.append(msg)
    return out, final


def _die_with_parent() -> None:
    """Linux: SIGTERM the worker (a clean cancel) if Blender dies, so no orphan keeps a GPU busy."""
    try:
        import ctypes

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


def describe_exit(rc: int | None, stderr_tail: str) -> str:
    """A sentence for an exit without a protocol error line (a crash, a kill, a broken interpreter)."""
    if rc is None:
        what = "the worker did not start"
    elif rc < 0:
        try:
            name = signal.Signals(-rc).name
        except ValueError:
            name = f"signal {-rc}"
        what = f"the worker process stopped unexpectedly (killed by {name})"
    else:
        what = f"the worker process exited with code {rc} without reporting a result"
    last = [ln for ln in stderr_tail.splitlines() if ln.strip()]
    return what + (f": {last[-1].strip()}" if last else "")
