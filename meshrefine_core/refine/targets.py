"""The six target views of stage 3: start-frame normal images and foreground masks."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as tf

from ..job.cameras import N_VIEWS
from ..job.errors import InputError, JobDirError
from .perturb import Fault, NoiseParams, PerturbParams, RotateParams, perturb


@dataclass
class RefineTargets:
    """``normals`` (6, H, W, 3) unit vectors in the start-view camera frame; ``masks`` (6, H, W) in [0, 1]."""

    normals: torch.Tensor
    masks: torch.Tensor

    def __post_init__(self) -> None:
        n, m = self.normals, self.masks
        if n.ndim != 4 or n.shape[0] != N_VIEWS or n.shape[-1] != 3:
            raise InputError(
                f"target normals must be (6, H, W, 3), got {tuple(n.shape)}",
                "give one normal image per view of the rig, in view order",
            )
        if tuple(m.shape) != tuple(n.shape[:3]):
            raise InputError(
                f"target masks {tuple(m.shape)} do not match the normals {tuple(n.shape[:3])}",
                "masks must have the normal images' size",
            )
        if n.shape[1] != n.shape[2]:
            raise InputError(
                f"target images must be square, got {n.shape[1]}x{n.shape[2]}",
                "the rig's views are square (256² by default)",
            )
        if float(m.amax()) <= 0.0:
            raise InputError("every target mask is empty", "the masks must mark the object (255 = foreground)")

    @property
    def resolution(self) -> int:
        return int(self.normals.shape[1])

    def to(self, device) -> "RefineTargets":
        return RefineTargets(self.normals.to(device), self.masks.to(device))

    def image(self, resolution: int | None = None) -> torch.Tensor:
        """(6, R, R, 4) [normal·mask, mask], as the renderer draws; area-downsampled to ``resolution``."""
        img = torch.cat([self.normals * self.masks[..., None], self.masks[..., None]], -1)
        r = resolution or self.resolution
        if r == self.resolution:
            return img
        x = img.permute(0, 3, 1, 2)
        x = tf.interpolate(x, size=(r, r), mode="area" if r < self.resolution else "bilinear", align_corners=None)
        return x.permute(0, 2, 3, 1).contiguous()

    @classmethod
    def from_arrays(cls, normals, masks, device="cpu") -> "RefineTargets":
        n = torch.as_tensor(np.asarray(normals), dtype=torch.float32, device=device)
        m = torch.as_tensor(np.asarray(masks), dtype=torch.float32, device=device)
        n = tf.normalize(n, dim=-1, eps=1e-12)
        return cls(n, m.clamp(0.0, 1.0))

    @classmethod
    def from_folder(cls, folder: str | Path, device="cpu", prefix: str = "") -> "RefineTargets":
        """Read ``normal_XX.png`` (+ ``mask_XX.png`` where present, else the normal's alpha); with
        ``prefix``, ``{prefix}normal_XX.png`` and ``{prefix}mask_XX.png`` (a region's composited targets)."""
        from ..job.images import read_mask_png, read_normal_png

        folder = Path(folder)
        normals, masks = [], []
        for i in range(N_VIEWS):
            npath = folder / f"{prefix}normal_{i:02d}.png"
            if not npath.exists():
                raise JobDirError(
                    f"missing target normal image {npath}",
                    "run the masks stage (a region's targets)"
                    if prefix
                    else "run the multiview stage first, or put six normal_XX.png files there",
                )
            n, alpha = read_normal_png(npath)
            mpath = folder / f"{prefix}mask_{i:02d}.png"
            m = read_mask_png(mpath) if mpath.exists() else alpha
            if m.shape != n.shape[:2]:
                raise InputError(
                    f"{mpath.name} is {m.shape[1]}x{m.shape[0]} but {npath.name} is {n.shape[1]}x{n.shape[0]}",
                    "masks must have the normal images' size",
                )
            normals.append(n)
            masks.append(m)
        if len({a.shape for a in normals}) != 1:
            raise InputError(f"the normal images in {folder} differ in size", "all six views must have one size")
        return cls.from_arrays(np.stack(normals), np.stack(masks), device)

    def perturbed(
        self, seed: int = 0, rotation_deg: tuple[float, float] = (5.0, 10.0), noise_fraction: float = 0.1
    ) -> "RefineTargets":
        """Inconsistent targets for robustness checks: each view's normals rotated by a random angle in
        ``rotation_deg`` about a random axis, and ``noise_fraction`` of its pixels replaced by random unit
        normals facing its camera (``perturb.rotate`` then ``perturb.noise``; :meth:`with_faults` for the others)."""
        params = PerturbParams(rotate=RotateParams(degrees=rotation_deg), noise=NoiseParams(fraction=noise_fraction))
        return self.with_faults(("rotate", "noise"), seed, params)[0]

    def with_faults(
        self, kinds: str | Sequence[str] = ("rotate", "noise"), seed: int = 0, params: PerturbParams | None = None
    ) -> tuple["RefineTargets", tuple[Fault, ...]]:
        """These targets with the faults of generated views (``perturb.KINDS``, or ``"all"``) and what was done."""
        out = perturb(self.normals, self.masks, kinds, seed, params)
        return RefineTargets(out.normals, out.masks), out.faults
