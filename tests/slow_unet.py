"""A worker plug-in (``--plugin slow_unet``) that makes every UNet call take at least 0.3 s, so a test
can tell one denoising step from the next (tiny models take milliseconds per step)."""

import time

from diffusers import UNet2DConditionModel

STEP_S = 0.3
_forward = UNet2DConditionModel.forward


def _slow_forward(self, *args, **kwargs):
    time.sleep(STEP_S)
    return _forward(self, *args, **kwargs)


UNet2DConditionModel.forward = _slow_forward
