"""Rendering the mesh as stage 3 compares it: antialiased start-frame normals + coverage.

Built from the render package's nvdiffrast-style primitives (rasterize, interpolate,
antialias), so silhouettes get gradients. The image is (B, H, W, 4): rgb = the unit vertex
normals interpolated and expressed in the **start-view camera frame** (docs/conventions.md,
as the job's normal images), times coverage; alpha = coverage. Background is 0.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from ..job.cameras import CameraRig
from ..mesh.normals import mesh_normals
from ..render import (
    MeshTopology,
    antialias_compact,
    interpolate_compact,
    mesh_topology,
    rasterize_compact,
    render_views,
    to_image,
    transform_pos,
)
from .losses import union_box


def window_matrix(box: tuple[int, int, int, int], resolution: int | Sequence[int]) -> np.ndarray:
    """(4, 4) clip-space map that turns a render of the full ``resolution`` into one of the pixel
    window ``box`` = (r0, r1, c0, c1) alone: pixel (i, j) of the window is pixel (r0 + i, c0 + j)
    of the full image. Linear in clip coordinates, so exact for orthographic and perspective views."""
    h, w = (resolution, resolution) if isinstance(resolution, int) else tuple(resolution)
    r0, r1, c0, c1 = box
    hh, ww = r1 - r0, c1 - c0
    m = np.eye(4)
    m[0, 0], m[0, 3] = w / ww, (w - 2.0 * c0) / ww - 1.0  # x' = x·W/W' + w·((W − 2c0)/W' − 1)
    m[1, 1], m[1, 3] = h / hh, 1.0 - (h - 2.0 * r0) / hh  # y' = y·H/H' + w·(1 − (H − 2r0)/H')
    return m


def _pixel_box(mvp: torch.Tensor, verts: torch.Tensor, resolution, margin: int = 3) -> tuple[int, int, int, int]:
    """(r0, r1, c0, c1) pixel box holding every vertex projected by every (B, 4, 4) ``mvp``, plus ``margin``."""
    h, w = (resolution, resolution) if isinstance(resolution, int) else tuple(resolution)
    with torch.no_grad():  # the x, y, w rows only, channel-first: (B, 3, V)
        rows = mvp[:, [0, 1, 3]]
        xyw = torch.baddbmm(rows[:, :, 3:], rows[:, :, :3], verts.detach().t().expand(len(mvp), -1, -1))
        ndc = xyw[:, :2] / xyw[:, 2:]
        lo = ndc.amin(dim=(0, 2)).tolist()
        hi = ndc.amax(dim=(0, 2)).tolist()
    c0, c1 = (lo[0] + 1) * 0.5 * w, (hi[0] + 1) * 0.5 * w
    r0, r1 = (1 - hi[1]) * 0.5 * h, (1 - lo[1]) * 0.5 * h
    clamp = lambda x, n: int(min(max(x, 0), n))  # noqa: E731
    return (clamp(r0 - margin, h), clamp(r1 + margin + 1, h), clamp(c0 - margin, w), clamp(c1 + margin + 1, w))


class ViewRenderer:
    """The rig's six views as tensors on one device; renders normal + mask images."""

    def __init__(self, rig: CameraRig, device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32):
        self.rig = rig
        self.mvp = torch.as_tensor(rig.mvp(), dtype=dtype, device=device)  # (6, 4, 4)
        self.to_start = torch.as_tensor(rig.start.rotation, dtype=dtype, device=device)  # world -> start frame
        dirs = np.stack([v.direction for v in rig.views])
        self.view_dirs = torch.as_tensor(dirs, dtype=dtype, device=device)  # (6, 3) world, camera looks along
        self.pixel_size = float(rig.ortho_scale)  # frame width in world units; / resolution per pixel

    def topology(self, faces: torch.Tensor, num_vertices: int, edge_topology=None) -> MeshTopology:
        return mesh_topology(faces, num_vertices, edge_topology)

    def render(
        self,
        verts: torch.Tensor,
        faces: torch.Tensor,
        resolution: int | Sequence[int],
        views: torch.Tensor | None = None,
        topology: MeshTopology | None = None,
        cull_backfaces: bool = False,
        face_weight: float = 0.0,
        crop_to: tuple[int, int, int, int] | None = None,
        attribute: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(B, H, W, 4) [normal·mask (start frame), mask] of ``views`` (indices; default all six).

        ``cull_backfaces`` is exact (and faster) for closed, outward-oriented meshes only.
        ``face_weight`` in [0, 1] blends the flat face normal into the interpolated one.
        With ``crop_to`` (a pixel box (r0, r1, c0, c1), e.g. the targets' foreground) only the
        window holding that box and the whole mesh (3 px margin) is rendered: outside it the
        image is background anyway, and every per-pixel pass, forward and backward, shrinks.
        ``last_box`` is the window rendered (the full image without ``crop_to``).
        With ``attribute`` (V,) (e.g. a region weight, refine/region.py) or (V, C) its interpolation,
        without gradients or antialiasing, is ``last_attribute`` (B, H, W) or (B, H, W, C) and the
        covered pixels ``last_covered``.
        """
        mvp = self.mvp if views is None else self.mvp.index_select(0, views)
        h, w = (resolution, resolution) if isinstance(resolution, int) else tuple(resolution)
        box = (0, h, 0, w)
        if crop_to is not None:
            b = union_box(_pixel_box(mvp, verts, resolution), crop_to)  # where the mesh lands, and the box
            if b[1] > b[0] and b[3] > b[2] and (b[1] - b[0], b[3] - b[2]) != (h, w):
                box = b
                mvp = torch.as_tensor(window_matrix(box, (h, w)), dtype=mvp.dtype, device=mvp.device) @ mvp
                resolution = (box[1] - box[0], box[3] - box[2])
        self.last_box = box
        pos = transform_pos(mvp, verts)
        cache = rasterize_compact(pos, faces, resolution, cull_backfaces)
        vn, fn = mesh_normals(verts, faces)  # world frame; rotated per pixel below (channel-first is fast)
        self.last_vertex_normals = vn.detach()
        # Interpolated unit vertex normals are not renormalised per pixel: across a face of a
        # mesh fine enough to refine, their length differs from 1 by ~1e-3, and skipping the
        # per-pixel pass saves time.
        nc = interpolate_compact(vn, cache)  # (3, P)
        if face_weight > 0:
            # A saw-tooth of vertices has smooth vertex normals but tilted faces: blending in the
            # flat face normal makes it visible to the loss (it never is to the targets).
            nc = torch.lerp(nc, fn.t().index_select(1, cache.face), face_weight)
        nc = self.to_start @ nc  # world -> start-view camera frame
        normals = to_image(nc, cache)
        mask = (cache.ids > 0).to(normals.dtype).view(*cache.shape, 1)
        if attribute is not None:
            with torch.no_grad():
                a = attribute.detach()
                image = to_image(interpolate_compact(a.reshape(a.shape[0], -1).to(normals.dtype), cache), cache)
                self.last_attribute = image[..., 0] if a.ndim == 1 else image
            self.last_covered = (cache.ids > 0).view(*cache.shape)
        if topology is None:
            topology = mesh_topology(faces, verts.shape[0])
        normals, mask = antialias_compact([normals, mask], cache, pos, faces, topology)
        return torch.cat([normals, mask], -1)


@torch.no_grad()
def render_targets(
    verts, faces, rig: CameraRig, resolution: int = 256, device="cpu"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Six views of a mesh as refinement targets, with the render package's ``render_views`` (what
    ``meshrefine render`` writes): ((6, H, W, 3) unit start-frame normals, (6, H, W) masks)."""
    v = torch.as_tensor(np.asarray(verts), dtype=torch.float32, device=device)
    f = torch.as_tensor(np.asarray(faces), dtype=torch.int64, device=device)
    out = render_views(v, f, rig, resolution, depth=False)
    n = torch.nn.functional.normalize(out["normals"], dim=-1, eps=1e-12)
    return n, out["mask"].clamp(0, 1)
