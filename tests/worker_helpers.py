"""Starting the worker as a real subprocess with the toy stages (tests/stage_plugins.py) importable."""

import os
import subprocess
import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parent


def worker_env() -> dict:
    """The environment a worker subprocess needs to import the core and the tests' plug-in stages."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(TESTS), str(TESTS.parent), env.get("PYTHONPATH", "")])
    return env


def start_worker(job_root, stages: str, *extra: str, stdin=subprocess.PIPE, text: bool = True) -> subprocess.Popen:
    """``python -m meshrefine_core.worker JOB --stages STAGES --plugin stage_plugins --device cpu EXTRA...``."""
    cmd = [sys.executable, "-m", "meshrefine_core.worker", str(job_root), "--stages", stages,
           "--plugin", "stage_plugins", "--device", "cpu", *extra]  # fmt: skip
    return subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=stdin, text=text, env=worker_env()
    )


class Served:
    """``python -m meshrefine_core.worker --serve`` with the toy stages: send request lines, read answers."""

    def __init__(self, *extra: str):
        import json
        import queue
        import threading

        self._json = json
        cmd = [sys.executable, "-m", "meshrefine_core.worker", "--serve", "--plugin", "stage_plugins",
               "--device", "cpu", *extra]  # fmt: skip
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=worker_env()
        )
        self.lines: "queue.Queue[dict]" = queue.Queue()
        self.seen: list[dict] = []
        threading.Thread(target=self._read, daemon=True).start()
        threading.Thread(target=self.proc.stderr.read, daemon=True).start()  # never let stderr fill up

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(self._json.loads(line))  # every stdout line is a JSON object

    def send(self, **msg) -> None:
        self.proc.stdin.write(self._json.dumps(msg) + "\n")
        self.proc.stdin.flush()

    def until(self, pred, timeout: float = 120.0) -> dict:
        """Read lines until one satisfies ``pred``; returns it (every line read is kept in ``seen``)."""
        import queue
        import time

        deadline = time.monotonic() + timeout
        while True:
            try:
                m = self.lines.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"no matching line within {timeout} s; last lines: {self.seen[-5:]}") from None
            self.seen.append(m)
            if pred(m):
                return m

    def final(self, rid, timeout: float = 120.0) -> dict:
        """The ``done`` / ``error`` / ``cancelled`` line of request ``rid``."""
        return self.until(lambda m: m.get("id") == rid and m["type"] in ("done", "error", "cancelled"), timeout)

    def of(self, rid) -> list[dict]:
        return [m for m in self.seen if m.get("id") == rid]

    def close(self, timeout: float = 30.0) -> int:
        if self.proc.stdin and not self.proc.stdin.closed:
            self.proc.stdin.close()
        try:
            return self.proc.wait(timeout=timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
