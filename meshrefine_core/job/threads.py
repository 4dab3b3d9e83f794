"""How the CPU work's thread pools are sized and how their threads wait: the one policy, for the CLI
and the worker (docs/refine.md, "Sharing the CPU").

On a user's machine Blender competes with the worker for the cores. A thread pool that busy-waits
between parallel regions, or that has more threads than the process gets cores, loses time to the
scheduler: a region ends only when its slowest thread, the one that shares a core, has run. So:

- **waiting** (:func:`configure_env`, before torch or numba is imported, because the OpenMP
  runtimes read it when they load): ``OMP_WAIT_POLICY=PASSIVE`` (GNU OpenMP, which torch and
  numba's ``omp`` threading layer use: an idle thread sleeps at once instead of spinning),
  ``KMP_BLOCKTIME=0`` (the same for Intel's OpenMP), and numba's threading layer
  (``NUMBA_THREADING_LAYER``, :data:`NUMBA_LAYER`). A value the user set wins.
- **how many** (:func:`thread_count`, applied by mesh/backend.py's ``set_threads`` at the start of each
  run): the cores this process may use (``os.sched_getaffinity``), less the cores other processes
  keep busy (:func:`busy_elsewhere`: runnable threads from /proc/stat beside this process's own),
  never fewer than one; ``MESHREFINE_THREADS=N`` fixes it.

This module imports neither torch nor numba.
"""

from __future__ import annotations

import os
import time
from typing import MutableMapping

ENV_THREADS = "MESHREFINE_THREADS"  # a fixed thread count instead of the policy's
NUMBA_LAYER = "omp"  # numba's threading layer (the same GNU OpenMP runtime and wait policy as torch's)
WAIT_ENV = {"OMP_WAIT_POLICY": "PASSIVE", "KMP_BLOCKTIME": "0", "NUMBA_THREADING_LAYER": NUMBA_LAYER}


def configure_env(environ: MutableMapping[str, str] = os.environ) -> dict[str, str]:
    """Set the wait policy and numba's layer in ``environ`` where unset; returns the values in force.
    Call it before torch or numba is imported (the CLI's and the worker's entry do)."""
    for key, value in WAIT_ENV.items():
        environ.setdefault(key, value)
    return {key: environ[key] for key in WAIT_ENV}


def cores_available() -> int:
    """The cores this process may run on (its affinity mask), else the machine's."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def procs_running(stat_path: str = "/proc/stat") -> int | None:
    """The machine's runnable threads now (/proc/stat ``procs_running``), or None where unknown."""
    try:
        with open(stat_path) as f:
            for line in f:
                if line.startswith("procs_running"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def busy_elsewhere(samples: int = 5, interval_s: float = 0.01, own: int = 1) -> int:
    """Cores other processes keep busy: the median of ``samples`` readings of the runnable threads,
    less ``own`` (the calling thread); 0 where /proc/stat is not there."""
    seen = []
    for i in range(samples):
        n = procs_running()
        if n is None:
            return 0
        seen.append(n)
        if i + 1 < samples:
            time.sleep(interval_s)
    return max(0, sorted(seen)[len(seen) // 2] - own)


def thread_count(cores: int, busy: int, fixed: str | None = None) -> int:
    """Threads for a run on ``cores`` cores beside ``busy`` busy ones: ``fixed`` (``MESHREFINE_THREADS``)
    if given, else the cores left free, at least one."""
    if fixed:
        return max(1, int(fixed))
    return max(1, cores - max(0, busy))


def threads_now(environ: MutableMapping[str, str] = os.environ) -> int:
    """:func:`thread_count` for this process now."""
    fixed = environ.get(ENV_THREADS, "").strip() or None
    return thread_count(cores_available(), 0 if fixed else busy_elsewhere(), fixed)
