"""A worker plug-in for ``meshrefine bench resident`` (cli/bench/resident.py): every UNet and ControlNet
call writes its wall-clock time to stderr (the worker's log), so the benchmark sees when a request's
denoising starts (its first call after the request was sent).

Loaded with ``--plugin meshrefine_core.testing.denoiser_probe``; importing it patches the classes' ``forward``
once per process.
"""

from __future__ import annotations

import sys
import time

from diffusers import ControlNetModel, UNet2DConditionModel

MARK = "meshrefine-bench denoiser-call"


def _stamp(cls) -> None:
    forward = cls.forward
    if getattr(forward, "_meshrefine_probe", False):
        return

    def stamped(self, *args, **kwargs):
        print(f"{MARK} {time.time():.6f}", file=sys.stderr, flush=True)
        return forward(self, *args, **kwargs)

    stamped._meshrefine_probe = True
    cls.forward = stamped


def stamps(log_text: str) -> list[float]:
    """The wall-clock times this probe wrote into a worker's log."""
    return [float(line.split()[-1]) for line in log_text.splitlines() if line.startswith(MARK)]


_stamp(UNet2DConditionModel)
_stamp(ControlNetModel)
