"""The panel's picture for image-guided stage 1: a Blender image or a file, as the job's ``single.image``.

A Blender image whose pixels are its file on disk (not packed, not generated, not edited since) is
passed by that file's path; any other (packed, generated, painted) is written into the job folder as
``guide_image.png`` (RGBA, 8-bit, with job/png.py: Blender has no Pillow) and passed by that path.
The worker's single stage does the rest (meshrefine_core/stages/guide_image.py); the file's bytes
are part of the stage's hash, so a changed picture reruns stage 1 and what follows.
"""

from __future__ import annotations

import os

import bpy
import numpy as np

from ._core import InputError, png

FILE_NAME = "guide_image.png"


def is_set(settings) -> bool:
    return settings.guide_image is not None or bool(settings.guide_image_file.strip())


def _file_path(settings) -> str:
    """The Picture file's absolute path ("" when none is set)."""
    name = settings.guide_image_file.strip()
    return os.path.abspath(bpy.path.abspath(settings.guide_image_file)) if name else ""


def identity(settings) -> str:
    """Which picture the panel names, cheaply (no pixels read): "image:NAME", "file:PATH" or ""."""
    if settings.guide_image is not None:
        return f"image:{settings.guide_image.name}"
    path = _file_path(settings)
    return f"file:{path}" if path else ""


def on_disk(image) -> str:
    """The file holding exactly ``image``'s pixels, or "" (packed, generated, edited or missing)."""
    if image.source != "FILE" or image.packed_file is not None or image.is_dirty:
        return ""
    path = bpy.path.abspath(image.filepath, library=image.library)
    return os.path.abspath(path) if path and os.path.isfile(path) else ""


def image_pixels(image) -> np.ndarray:
    """(H, W, 4) uint8 RGBA, row 0 at the top, sRGB (float images are linear in Blender: converted)."""
    w, h = image.size
    if w == 0 or h == 0:
        raise InputError(f"the picture {image.name!r} has no pixels", "load or paint an image, or clear the Picture")
    a = np.empty(w * h * 4, np.float32)
    image.pixels.foreach_get(a)
    a = a.reshape(h, w, 4)[::-1]
    if image.is_float:
        rgb = np.clip(a[..., :3], 0, 1)
        a[..., :3] = np.where(rgb <= 0.0031308, 12.92 * rgb, 1.055 * np.power(rgb, 1 / 2.4) - 0.055)
    return (np.clip(a, 0, 1) * 255 + 0.5).astype(np.uint8)


def single_image(settings, job_root: str) -> str:
    """``single.image`` for the panel's settings: "" (generate), a file's path, or the Blender image
    saved as ``JOB/guide_image.png`` (``job_root`` must be given for that)."""
    image = settings.guide_image
    if image is not None:
        path = on_disk(image)
        if path:
            return path
        if not job_root:
            raise InputError(f"nowhere to save the picture {image.name!r}", "set a job folder")
        os.makedirs(job_root, exist_ok=True)
        dst = os.path.join(job_root, FILE_NAME)
        png.write_png(dst, image_pixels(image))
        return dst
    path = _file_path(settings)
    if path:
        if not os.path.isfile(path):
            raise InputError(f"the picture {path} does not exist", "choose an image file, or clear Picture file")
        return path
    return ""
