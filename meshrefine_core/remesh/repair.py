"""Make an arbitrary triangle soup safe to remesh: manifold and consistently oriented.

Decimators and modelling tools produce what remeshing cannot take: duplicate faces (often a
folded pair), edges with three or more faces, bowtie vertices, neighbours wound the opposite
way. This removes degenerate and duplicated faces, cuts every edge that is not a proper
two-face, opposite-winding edge (it becomes two boundary edges), and gives each fan of faces
around a vertex its own copy of the vertex. The result is a manifold mesh with the same
faces (minus the removed ones) and the same geometry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components


@dataclass
class RepairReport:
    degenerate_faces: int = 0
    duplicate_faces: int = 0
    cut_edges: int = 0
    split_vertices: int = 0  # vertex copies added for extra fans
    unreferenced_vertices: int = 0

    @property
    def changed(self) -> bool:
        return any(
            v
            for v in (
                self.degenerate_faces,
                self.duplicate_faces,
                self.cut_edges,
                self.split_vertices,
                self.unreferenced_vertices,
            )
        )


def make_manifold(vertices, faces, return_source: bool = False):
    """Return (vertices, faces, report) of a manifold, consistently oriented version (and with
    ``return_source`` each output vertex's input index, to carry per-vertex data). Inputs are not modified."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    rep = RepairReport()
    degenerate = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    rep.degenerate_faces = int(degenerate.sum())
    f = f[~degenerate]
    _, inv, cnt = np.unique(np.sort(f, 1), axis=0, return_inverse=True, return_counts=True)
    dup = cnt[inv.reshape(-1)] > 1
    rep.duplicate_faces = int(dup.sum())
    f = f[~dup]
    F, V = len(f), len(v)
    if F == 0:
        return (v[:0], f, rep, np.zeros(0, np.int64)) if return_source else (v[:0], f, rep)

    # Half-edge h = 3 f + k runs corner k -> k + 1; corner id = 3 f + k (vertex f[k]).
    a = f.reshape(-1)
    b = np.roll(f, -1, axis=1).reshape(-1)
    key = np.minimum(a, b) * V + np.maximum(a, b)
    order = np.argsort(key, kind="stable")
    sk = key[order]
    start = np.flatnonzero(np.r_[True, sk[1:] != sk[:-1]])
    count = np.diff(np.r_[start, len(sk)])
    two = count == 2
    h0, h1 = order[start[two]], order[start[two] + 1]
    good = a[h0] == b[h1]  # the two faces traverse the edge in opposite directions
    rep.cut_edges = int((count > 2).sum() + (~good).sum())
    h0, h1 = h0[good], h1[good]
    # Across a good edge (s -> t in face 0, t -> s in face 1), join the corners of s and of t.
    fo0, fo1 = h0 // 3, h1 // 3
    k0, k1 = h0 % 3, h1 % 3
    s_c0, t_c0 = 3 * fo0 + k0, 3 * fo0 + (k0 + 1) % 3
    t_c1, s_c1 = 3 * fo1 + k1, 3 * fo1 + (k1 + 1) % 3
    rows = np.concatenate([s_c0, t_c0])
    cols = np.concatenate([s_c1, t_c1])
    g = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(3 * F, 3 * F))
    _, fan = connected_components(g, directed=False)
    # One output vertex per (vertex, fan) pair.
    pairs, new_id = np.unique(np.stack([a, fan], 1), axis=0, return_inverse=True)
    new_id = new_id.reshape(-1)
    rep.split_vertices = int(len(pairs) - len(np.unique(pairs[:, 0])))
    rep.unreferenced_vertices = int(V - len(np.unique(pairs[:, 0])))
    if return_source:
        return v[pairs[:, 0]], new_id.reshape(F, 3), rep, pairs[:, 0]
    return v[pairs[:, 0]], new_id.reshape(F, 3), rep


def untangle(
    vertices, faces, rounds: int = 20, step: float = 0.5, ring: int = 1, movable=None, stall: int = 20
) -> tuple[np.ndarray, int, int]:
    """Smooth self-intersections away: the vertices of crossing faces (and ``ring`` rings around
    them) move ``step`` of the way to their neighbours' mean, until none cross, ``rounds`` ran, or
    ``stall`` rounds in a row found no fewer crossings than the best so far; with ``movable`` (V,)
    bool only those vertices move. Each round re-checks only the faces it moved.

    Local pleats left by an optimisation are a few faces wide; this flattens exactly them and
    leaves the rest of the surface alone. Returns (vertices, crossings before, crossings after).
    """
    from ..mesh.checks import self_intersecting_pairs

    v = np.array(vertices, dtype=np.float64, copy=True)
    f = np.asarray(faces, dtype=np.int64)
    V = len(v)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    adj = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(V, V)).tocsr()
    adj = ((adj + adj.T) > 0).astype(np.float64)
    deg = np.asarray(adj.sum(1)).ravel()
    pairs = self_intersecting_pairs(v, f)
    before = best = len(pairs)
    since_best = 0
    for _ in range(rounds):
        if len(pairs) == 0 or since_best >= stall:
            break
        sel = np.zeros(V, bool)
        sel[f[pairs.reshape(-1)].reshape(-1)] = True
        for _ in range(ring):
            sel |= np.asarray(adj @ sel.astype(np.float64)).ravel() > 0
        if movable is not None:
            sel &= np.asarray(movable, bool)
        mean = (adj @ v) / np.maximum(deg, 1)[:, None]
        v[sel] += step * (mean[sel] - v[sel])
        # only faces with a moved corner can have begun or stopped crossing: re-check those
        moved = sel[f].any(1)
        kept = pairs[~(moved[pairs[:, 0]] | moved[pairs[:, 1]])]
        pairs = np.unique(np.concatenate([kept, np.sort(self_intersecting_pairs(v, f, among=moved), 1)]), axis=0)
        best, since_best = (len(pairs), 0) if len(pairs) < best else (best, since_best + 1)
    return v, before, len(pairs)
