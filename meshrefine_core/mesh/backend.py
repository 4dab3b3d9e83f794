"""The one choice between compiled CPU kernels (numba) and torch code, for every op that has both.

Each feature owns its kernels (``render/kernels.py``: rasteriser passes; ``mesh/kernels.py``:
edge topology and normals; ``refine/kernels.py``: stage 3's loss). Each differentiable primitive
is one ``torch.autograd.Function`` whose forward and backward call the backend that
:func:`use_compiled` chose for its inputs (as nvdiffrast's ``ops.py`` picks its GL or CUDA plugin
inside each Function); each gradient-free pass is one function that does the same.

The torch code is the reference and what CUDA/MPS tensors run; tests/test_cpu_kernels.py holds
the two backends to each other. ``MESHREFINE_KERNELS=torch`` turns the kernels off. numba
compiles each kernel once per machine (cached on disk next to its module, or where
``NUMBA_CACHE_DIR`` says); where numba is missing or cannot compile, :func:`enabled` is False
(with a warning) and the torch code runs. Every kernel is made with this module's :func:`njit`,
which records it, so :func:`kernel_cache_state` can say how many are compiled and cached
(``meshrefine warmup``, cli/warmup.py, compiles them ahead of the first refinement).
"""

from __future__ import annotations

import os
import warnings

import numpy as np
import torch

try:  # numba is a dependency, but a broken install must only cost speed
    import numba
    from numba import prange
except Exception:  # noqa: BLE001  # pragma: no cover - exercised only without numba
    numba = None
    prange = None

_STATE = {"ok": None}
#: Every compiled kernel of the core, in definition order (see :func:`njit`).
KERNELS: list = []


def njit(**options):
    """``numba.njit(**options)`` that also records the kernel in :data:`KERNELS`."""

    def compile_later(func):
        dispatcher = numba.njit(**options)(func)
        KERNELS.append(dispatcher)
        return dispatcher

    return compile_later


def kernel_cache_state() -> dict:
    """How many of the recorded kernels have compiled code in numba's disk cache for their current
    source: ``{"kernels": N, "cached": M, "compiled_now": K}`` (K: compiled in this process, not
    loaded from the cache). ``cached`` is None where numba's cache cannot be read (its index is
    numba's internal format; only an unknown, never a wrong, answer comes out of a change there)."""
    disk = [k for k in KERNELS if k.stats.cache_path]  # helpers inlined into their callers have no cache
    compiled_now = sum(sum(k.stats.cache_misses.values()) for k in disk)
    try:
        cached = sum(1 for k in disk if k._cache._cache_file._load_index())
    except Exception:  # noqa: BLE001  # numba's private cache API changed: say "unknown"
        cached = None
    return {"kernels": len(disk), "cached": cached, "compiled_now": compiled_now}


def enabled() -> bool:
    """Whether the compiled kernels are used at all (numba importable, compiles, not turned off)."""
    if os.environ.get("MESHREFINE_KERNELS", "").strip().lower() == "torch" or numba is None:
        return False
    if _STATE["ok"] is None:
        try:  # compile (or load from the cache) once, a parallel loop like the real kernels'
            _probe_kernel(np.zeros(4))
            _STATE["ok"] = True
        except Exception as e:  # noqa: BLE001  # pragma: no cover - a numba/llvmlite that cannot compile here
            warnings.warn(f"meshrefine: compiled CPU kernels unavailable ({e}); using the torch code")
            _STATE["ok"] = False
    return bool(_STATE["ok"])


def set_threads(n: int) -> dict:
    """Run the compiled kernels and torch's CPU ops on ``n`` threads (at most numba's launched pool);
    returns :func:`thread_counts`. How many, and how they wait, is job/threads.py's policy."""
    n = max(1, int(n))
    if numba is not None:  # first: launching numba's OpenMP pool sets the OpenMP thread count torch reads too
        numba.set_num_threads(min(n, int(numba.config.NUMBA_NUM_THREADS)))
    torch.set_num_threads(n)
    return thread_counts()


def use_policy_threads() -> dict:
    """:func:`set_threads` with job/threads.py's count for now (the cores left free by other processes)."""
    from ..job.threads import threads_now

    return set_threads(threads_now())


def thread_counts() -> dict:
    """The threads in use now: torch's, numba's and numba's threading layer (None before its first parallel kernel)."""
    out = {"torch": torch.get_num_threads(), "numba": None, "numba_layer": None}
    if numba is not None:
        out["numba"] = int(numba.get_num_threads())
        try:
            out["numba_layer"] = numba.threading_layer()
        except ValueError:  # no parallel kernel has run yet
            out["numba_layer"] = None
    return out


def use_compiled(*tensors: torch.Tensor) -> bool:
    """The backend of an op on ``tensors``: compiled where all are CPU tensors and :func:`enabled`, else torch."""
    return all(t.device.type == "cpu" for t in tensors) and enabled()


def as_numpy(t: torch.Tensor) -> np.ndarray:
    """A contiguous numpy view (or copy) of a CPU tensor, detached: what the kernels take."""
    return t.detach().contiguous().numpy()


def graph_forward(ctx, formula, *args):
    """The torch backend of a primitive whose reference is plain torch code: run ``formula(*args)``
    on detached inputs with autograd on, keep its graph for :func:`graph_backward`, return the
    outputs detached. The torch path then computes exactly what autograd through the formula does."""
    ctx.formula = formula
    ctx.leaves = tuple(
        a.detach().requires_grad_(bool(need and a.dtype.is_floating_point)) if torch.is_tensor(a) else a
        for a, need in zip(args, ctx.needs_input_grad)
    )
    out = _trace(formula, ctx.leaves)
    ctx.outs = out if isinstance(out, tuple) else (out,)
    detached = tuple(o.detach() if torch.is_tensor(o) else o for o in ctx.outs)
    return detached if isinstance(out, tuple) else detached[0]


def graph_backward(ctx, *grads) -> tuple:
    """Gradients of the inputs kept by :func:`graph_forward` (None for those that need none). The
    graph's buffers go with the first backward, as autograd's do; a second one (``retain_graph``)
    traces the formula again."""
    outs = ctx.outs if ctx.outs is not None else _trace(ctx.formula, ctx.leaves)
    ctx.outs = None
    outs = outs if isinstance(outs, tuple) else (outs,)
    leaves = ctx.leaves
    want = [i for i, a in enumerate(leaves) if torch.is_tensor(a) and a.requires_grad]
    pairs = [(o, g) for o, g in zip(outs, grads) if torch.is_tensor(o) and o.grad_fn is not None and g is not None]
    result = [None] * len(leaves)
    if want and pairs:
        got = torch.autograd.grad(
            [o for o, _ in pairs], [leaves[i] for i in want], [g for _, g in pairs], allow_unused=True
        )
        for i, g in zip(want, got):
            result[i] = g
    return tuple(result)


def _trace(formula, leaves: tuple):
    with torch.enable_grad():
        return formula(*leaves)


if numba is not None:

    @njit(cache=True, parallel=True, nogil=True)
    def _probe_kernel(x):  # pragma: no cover - compiled
        for i in prange(x.shape[0]):
            x[i] += 1.0
