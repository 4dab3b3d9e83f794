"""Busy processes that compete for the CPU during a benchmark, as Blender does beside the worker.

:func:`competing` starts ``n`` processes, each a one-thread numpy loop (matrix products of a 256²
matrix, renormalised), waits until each has started computing, and stops them (by their process
ids) when the block ends. ``meshrefine bench refine --competitors N`` (cli/bench/refine.py) times
stage 3 alone and beside them.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time
from typing import Iterator

ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
LOOP = """
import sys
import numpy as np
a = np.random.default_rng(0).random((256, 256))
print("busy", flush=True)
while True:
    a = a @ a
    a /= np.abs(a).max()
"""


def start_competitor() -> subprocess.Popen:
    """One busy process (one thread); returns once it computes."""
    env = {**os.environ, **ONE_THREAD}
    proc = subprocess.Popen([sys.executable, "-c", LOOP], stdout=subprocess.PIPE, text=True, env=env)
    if proc.stdout.readline().strip() != "busy":
        proc.kill()
        raise RuntimeError("a competitor process did not start")
    return proc


def stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
    for p in procs:
        p.wait()
        p.stdout.close()


@contextlib.contextmanager
def competing(n: int, settle_s: float = 0.5) -> Iterator[list[subprocess.Popen]]:
    """``n`` busy processes for the duration of the block (none for 0)."""
    procs: list[subprocess.Popen] = []
    try:
        for _ in range(int(n)):
            procs.append(start_competitor())
        if procs:
            time.sleep(settle_s)  # let the scheduler see them as busy
        yield procs
    finally:
        stop(procs)
