"""A worker plug-in for bench/bench_resident.py: every UNet and ControlNet call writes its wall-clock
time to stderr (the worker's log), so the benchmark sees when denoising starts (a request's first call)."""

import sys
import time

from diffusers import ControlNetModel, UNet2DConditionModel

MARK = "meshrefine-bench denoiser-call"


def _stamp(cls) -> None:
    forward = cls.forward

    def stamped(self, *args, **kwargs):
        print(f"{MARK} {time.time():.6f}", file=sys.stderr, flush=True)
        return forward(self, *args, **kwargs)

    cls.forward = stamped


_stamp(UNet2DConditionModel)
_stamp(ControlNetModel)
