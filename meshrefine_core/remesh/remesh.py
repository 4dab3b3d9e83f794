"""One continuous-remeshing pass (Palfinger 2022): collapse, split, flip.

Edges shorter than ``(1 - tol)`` times the local target length collapse, as do the
shortest edges of degenerate or flipped faces; edges longer than ``(1 + tol)`` times it
split; then edges flip toward valence 6. Vertex attributes (optimizer state) follow their
vertices through every operation.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..mesh.normals import face_normals, mesh_normals
from ..mesh.topology import build_topology, face_quality, remove_unused_vertices
from . import confine
from .ops import MIN_QUALITY, collapse_edges, flip_edges, split_edges


@dataclass
class RemeshStats:
    collapsed: int = 0
    split: int = 0
    flipped: int = 0


def _edge_lengths(pos: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    return (pos[edges[:, 0]] - pos[edges[:, 1]]).norm(dim=-1)


def folded_faces(pos: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(F,) bool: the face's normal opposes the sum of its corners' vertex normals."""
    vn, fn = mesh_normals(pos, faces, normalize=False)  # area-weighted sums, twice-the-area cross products
    return (fn * vn[faces].sum(1)).sum(-1) < 0


def face_collapse_priority(
    pos: torch.Tensor, faces: torch.Tensor, topo, min_len: torch.Tensor, area_ratio: float = 0.5
) -> torch.Tensor:
    """(E,) 1 for the shortest edge of each flipped, tiny or sliver face, else 0.

    A face is flipped when its normal opposes the sum of its corners' vertex normals, tiny
    when its area is below ``area_ratio`` × (its corners' mean minimum length)².
    """
    fn = face_normals(pos, faces, normalize=False)
    flipped = folded_faces(pos, faces)
    small = 0.5 * fn.norm(dim=-1) < area_ratio * min_len[faces].mean(1) ** 2
    bad = flipped | small | (face_quality(pos, faces) < MIN_QUALITY)
    elen = _edge_lengths(pos, topo.edges)
    shortest = topo.face_edges.gather(1, elen[topo.face_edges].argmin(1, keepdim=True)).squeeze(1)
    out = torch.zeros(topo.edges.shape[0], dtype=pos.dtype, device=pos.device)
    out[shortest[bad]] = 1.0
    return out


@torch.no_grad()
def remesh(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    edge_length: torch.Tensor | float,
    attributes: torch.Tensor | None = None,
    tol: float = 0.5,
    flip: bool = True,
    max_vertices: int = 1_000_000,
    split_rounds: int = 1,
    movable: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None, RemeshStats]:
    """Remesh toward the per-vertex target ``edge_length`` (V,) (or one float).

    Returns (vertices, faces, edge_length, attributes, stats); ``attributes`` (V, D) rows
    are carried along (mean of the two source rows for new or merged vertices). The inputs
    are not modified.

    ``movable`` (V,) bool confines the pass to a region (the rules: remesh/confine.py): a vertex
    that is not movable never moves and a face with no movable corner is never changed or created.
    The result's movable vertices are those whose carried rows came from movable ones: give the
    region as an attribute column to follow it (refine/region.py).
    """
    V = vertices.shape[0]
    if not torch.is_tensor(edge_length):
        edge_length = torch.full((V,), float(edge_length), dtype=vertices.dtype, device=vertices.device)
    cols = [vertices.detach(), edge_length.detach().to(vertices.dtype)[:, None]]
    if attributes is not None:
        cols.append(attributes.detach().to(vertices.dtype))
    data = torch.cat(cols, 1)
    stats = RemeshStats()

    topo = build_topology(faces, data.shape[0])
    pos, ref = data[:, :3], data[:, 3]
    min_len = ref * (1.0 - tol)
    elen = _edge_lengths(pos, topo.edges)
    shortness = (1.0 - elen / min_len[topo.edges].mean(1)).clamp_min(0.0)
    prio = shortness + face_collapse_priority(pos, faces, topo, min_len)
    pinned = None
    if movable is not None:
        movable = movable.to(torch.bool)
        prio = prio * confine.collapse_allowed(faces, topo, movable).to(prio.dtype)
        pinned = ~movable
    data, faces, stats.collapsed = collapse_edges(data, faces, topo, prio, pinned=pinned)

    for i in range(split_rounds):
        if data.shape[0] >= max_vertices:
            break
        if i or stats.collapsed:  # else the collapse pass's topology still holds
            topo = build_topology(faces, data.shape[0])
        pos, ref = data[:, :3], data[:, 3]
        elen = _edge_lengths(pos, topo.edges)
        max_len = (ref * (1.0 + tol))[topo.edges].mean(1)
        prio = (elen / max_len - 1.0).clamp_min(0.0)
        # Splitting a folded face would only multiply the fold: leave it to the collapses.
        fold = folded_faces(pos, faces)
        prio[topo.face_edges[fold].reshape(-1)] = 0.0
        if movable is not None:
            prio = prio * confine.split_allowed(topo, movable).to(prio.dtype)
        data, faces, n = split_edges(data, faces, topo, prio)
        stats.split += n
        if movable is not None and n:  # the new vertices, appended, lie on edges with a movable end
            movable = torch.cat([movable, movable.new_ones(n)])
        if n == 0:
            break

    if flip:
        topo = build_topology(faces, data.shape[0])
        allowed = None if movable is None else confine.flip_allowed(topo, movable)
        faces, stats.flipped = flip_edges(data[:, :3], faces, topo, allowed=allowed)

    data, faces, _ = remove_unused_vertices(data, faces)
    attrs = data[:, 4:] if attributes is not None else None
    return data[:, :3].contiguous(), faces, data[:, 3].contiguous(), attrs, stats
