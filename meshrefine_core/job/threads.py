"""How the CPU work's thread pools are sized and how their threads wait: the one policy, for the CLI
and the worker (docs/refine.md, "Sharing the CPU").

On a user's machine Blender competes with the worker for the cores. A thread pool that busy-waits
between parallel regions, or that has more threads than the process gets cores, loses time to the
scheduler: a region ends only when its slowest thread, the one that shares a core, has run. So:

- **waiting** (:func:`configure_env`, before torch or numba is imported, because the OpenMP
  runtimes read it when they load): ``OMP_WAIT_POLICY=PASSIVE`` (GNU OpenMP, which torch and
  numba's ``omp`` threading layer use: an idle thread sleeps at once instead of spinning),
  ``KMP_BLOCKTIME=0`` (the same for Intel's OpenMP), numba's threading layer (OpenMP where it
  loads: ``NUMBA_THREADING_LAYER_PRIORITY``, :data:`NUMBA_LAYERS`) and the pools' sizes
  (``OMP_NUM_THREADS``, ``NUMBA_NUM_THREADS``: :func:`threads_now`). A value the user set wins.
- **how many** (:func:`thread_count`; in the environment above, and applied again by mesh/backend.py's
  ``use_policy_threads`` where a benchmark changes it): every core this process may use (``os.sched_getaffinity``), also beside busy
  processes; ``MESHREFINE_THREADS=N`` fixes it. Fewer threads beside competitors was measured and
  is slower: the scheduler shares the cores per thread, and passive threads leave a core to
  whoever needs it while they wait (docs/architecture.md, "Sharing the CPU"). A count that does not
  follow the load also keeps a run's results the same from run to run (the kernels' per-thread
  partial sums depend on the count).

This module imports neither torch nor numba.
"""

from __future__ import annotations

import os
from typing import MutableMapping

ENV_THREADS = "MESHREFINE_THREADS"  # a fixed thread count instead of the policy's
#: numba's threading layers, first found first: OpenMP (the runtime and wait policy torch uses), else the others
NUMBA_LAYERS = "omp tbb workqueue"
WAIT_ENV = {"OMP_WAIT_POLICY": "PASSIVE", "KMP_BLOCKTIME": "0", "NUMBA_THREADING_LAYER_PRIORITY": NUMBA_LAYERS}
COUNT_ENV = ("OMP_NUM_THREADS", "NUMBA_NUM_THREADS")  # the pools' sizes as torch and numba read them when they load


def configure_env(environ: MutableMapping[str, str] = os.environ) -> dict[str, str]:
    """Set the wait policy and numba's layer in ``environ`` where unset; returns the values in force.
    Call it before torch or numba is imported (the CLI's and the worker's entry do)."""
    for key, value in WAIT_ENV.items():
        environ.setdefault(key, value)
    n = str(threads_now(environ))
    for key in COUNT_ENV:
        environ.setdefault(key, n)
    return {key: environ[key] for key in (*WAIT_ENV, *COUNT_ENV)}


def cores_available() -> int:
    """The cores this process may run on (its affinity mask), else the machine's."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def thread_count(cores: int, fixed: str | None = None) -> int:
    """Threads for a run on ``cores`` cores: ``fixed`` (``MESHREFINE_THREADS``) if given, else every core."""
    return max(1, int(fixed)) if fixed else max(1, cores)


def threads_now(environ: MutableMapping[str, str] = os.environ) -> int:
    """:func:`thread_count` for this process now."""
    return thread_count(cores_available(), environ.get(ENV_THREADS, "").strip() or None)
