"""Which edges a remeshing pass confined to a region may touch (remesh/remesh.py ``movable``).

A vertex that is not movable is *fixed*: it never moves, and a face whose three corners are
fixed is never removed, split or created. Within that rule the border between the region and the
fixed part is remeshed like the inside (docs/refine.md "Localized refinement"), so no fan of thin
faces builds up at the border's fixed vertices:

- a collapse of an edge with two movable ends, or of an edge with one fixed end onto that end
  (it keeps its position and row; ops.py ``collapse_edges`` ``pinned``) when no face of the
  movable end turns into a face of three fixed corners;
- a split of an edge with a movable end (its new vertex is movable);
- a flip when neither face before nor after it has three fixed corners.
"""

from __future__ import annotations

import torch

from ..mesh.topology import Topology


def collapse_allowed(faces: torch.Tensor, topo: Topology, movable: torch.Tensor) -> torch.Tensor:
    """(E,) bool: the edge may collapse (both ends movable, or one fixed and the collapse onto it
    creates no face of three fixed corners)."""
    fixed = ~movable
    e0, e1 = topo.edges[:, 0], topo.edges[:, 1]
    both = movable[e0] & movable[e1]
    one = movable[e0] ^ movable[e1]
    # per vertex: its faces whose other two corners are fixed (they would become all-fixed)
    fc = fixed[faces]
    at_risk = torch.stack([fc[:, 1] & fc[:, 2], fc[:, 2] & fc[:, 0], fc[:, 0] & fc[:, 1]], 1)
    risky = torch.zeros(topo.num_vertices, dtype=torch.long, device=faces.device)
    risky.index_add_(0, faces.reshape(-1), at_risk.reshape(-1).long())
    free_end = torch.where(movable[e0], e0, e1)
    # the faces on the edge itself vanish: discount those whose opposite corner is fixed
    opp = topo.edge_opposite
    vanish = ((opp >= 0) & fixed[opp.clamp_min(0)]).sum(1)
    return both | (one & (risky[free_end] == vanish))


def split_allowed(topo: Topology, movable: torch.Tensor) -> torch.Tensor:
    """(E,) bool: the edge may split (an end is movable)."""
    return movable[topo.edges[:, 0]] | movable[topo.edges[:, 1]]


def flip_allowed(topo: Topology, movable: torch.Tensor) -> torch.Tensor:
    """(E,) bool: the interior edge may flip (each of the two faces before and after the flip
    has a movable corner)."""
    s, t = movable[topo.edges[:, 0]], movable[topo.edges[:, 1]]
    opp = topo.edge_opposite
    c, d = movable[opp[:, 0].clamp_min(0)], movable[opp[:, 1].clamp_min(0)]
    return (s | t | c) & (s | t | d) & (c | d | s) & (c | d | t)
