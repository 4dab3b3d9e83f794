"""Mesh validity report: manifoldness, orientation, Euler characteristic, degeneracy.

Used by tests and the refine benchmark to check what remeshing promises; numpy/scipy (face
quality: ``topology.face_quality``), not on the hot path.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .topology import face_quality


@dataclass
class MeshReport:
    vertices: int
    faces: int
    edges: int
    euler: int  # V - E + F over referenced vertices
    components: int
    boundary_edges: int
    nonmanifold_edges: int  # edges with more than two faces
    misoriented_edges: int  # interior edges both faces traverse the same way
    nonmanifold_vertices: int  # vertices whose faces form more than one fan
    unreferenced_vertices: int
    degenerate_faces: int  # quality below the threshold given to mesh_report

    @property
    def manifold(self) -> bool:
        return self.nonmanifold_edges == 0 and self.misoriented_edges == 0 and self.nonmanifold_vertices == 0

    @property
    def closed(self) -> bool:
        return self.boundary_edges == 0

    @property
    def watertight(self) -> bool:
        return self.manifold and self.closed

    def to_dict(self) -> dict:
        d = asdict(self)
        d.update(manifold=self.manifold, closed=self.closed, watertight=self.watertight)
        return d


def mesh_report(vertices, faces, degenerate_quality: float = 1e-3) -> MeshReport:
    """Check a triangle mesh; ``vertices`` (V, 3), ``faces`` (F, 3), numpy or torch."""
    v = np.asarray(vertices.detach().cpu() if hasattr(vertices, "detach") else vertices, dtype=np.float64)
    f = np.asarray(faces.detach().cpu() if hasattr(faces, "detach") else faces, dtype=np.int64)
    V, F = len(v), len(f)
    a = f.reshape(-1)
    b = np.roll(f, -1, axis=1).reshape(-1)
    key = np.minimum(a, b) * V + np.maximum(a, b)
    ukey, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    E = len(ukey)
    directed = np.unique(a * V + b, return_counts=True)[1]
    misoriented = int((directed > 1).sum())

    # Fans: corners of one vertex are joined when their faces share an edge at that vertex.
    he_face = np.arange(3 * F) // 3
    order = np.argsort(inv, kind="stable")
    starts = np.cumsum(cnt) - cnt
    pair = cnt == 2
    h0 = order[starts[pair]]
    h1 = order[starts[pair] + 1]
    # half-edge h = 3f + k runs corner k -> k+1; corner id = 3f + k for vertex f[k].

    def corner(h, vert):
        fi = he_face[h]
        k = np.argmax(f[fi] == vert[:, None], axis=1)
        return 3 * fi + k

    ea, eb = a[h0], b[h0]
    rows = np.concatenate([corner(h0, ea), corner(h0, eb)])
    cols = np.concatenate([corner(h1, ea), corner(h1, eb)])
    g = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(3 * F, 3 * F))
    _, comp = connected_components(g, directed=False)
    fans = np.unique(np.stack([a, comp], 1), axis=0)[:, 0] if F else np.zeros(0, np.int64)
    fan_count = np.bincount(fans, minlength=V)
    nonmanifold_vertices = int((fan_count > 1).sum())

    used = np.zeros(V, bool)
    used[a] = True
    if F:
        adj = coo_matrix((np.ones(3 * F), (f.reshape(-1), np.repeat(np.arange(F), 3))), shape=(V, F))
        _, labels = connected_components((adj @ adj.T).tocsr(), directed=False)
        components = int(len(np.unique(labels[used])))
        q = face_quality(torch.from_numpy(v), torch.from_numpy(f)).numpy()
        degenerate = int((q < degenerate_quality).sum())
    else:
        components, degenerate = 0, 0
    Vu = int(used.sum())
    return MeshReport(
        vertices=V,
        faces=F,
        edges=E,
        euler=Vu - E + F,
        components=components,
        boundary_edges=int((cnt == 1).sum()),
        nonmanifold_edges=int((cnt > 2).sum()),
        misoriented_edges=misoriented,
        nonmanifold_vertices=nonmanifold_vertices,
        unreferenced_vertices=V - Vu,
        degenerate_faces=degenerate,
    )


def self_intersections(vertices, faces) -> int:
    """Number of pairs of faces sharing no vertex whose interiors cross (an edge of one pierces
    the other; coplanar overlaps are not counted)."""
    return int(len(self_intersecting_pairs(vertices, faces)))


def candidate_pairs(c: np.ndarray, rad: np.ndarray) -> np.ndarray:
    """(N, 2) index pairs i < j that include every pair of spheres (centres ``c``, radii ``rad``)
    that touch. Where the largest radius is over 4 times the 90th percentile, the spheres are
    grouped by size (powers of 2) and each pair of groups is queried with its own reach, so a few large faces (a localized refinement's coarse ones beside
    its fine ones) do not widen the query of all the others."""
    from scipy.spatial import cKDTree

    top = float(rad.max())
    if top <= 4.0 * float(np.percentile(rad, 90)):  # sizes alike: one pair query
        return cKDTree(c).query_pairs(2.0 * top, output_type="ndarray")
    level = np.floor(np.log2(np.maximum(rad, 1e-30) / max(float(rad.max()), 1e-30))).astype(np.int64)
    level = np.maximum(level, -8)  # below 1/256 of the largest: one group
    groups = [np.flatnonzero(level == k) for k in np.unique(level)]
    trees = [cKDTree(c[g]) for g in groups]
    reach = [float(rad[g].max()) for g in groups]
    out = []
    for x, (gx, tx) in enumerate(zip(groups, trees)):
        if len(gx) > 1:
            out.append(gx[tx.query_pairs(2.0 * reach[x], output_type="ndarray")])
        for y in range(x + 1, len(groups)):
            hits = tx.query_ball_tree(trees[y], reach[x] + reach[y])
            n = np.fromiter((len(h) for h in hits), np.int64, len(hits))
            if n.sum():
                j = groups[y][np.concatenate([np.asarray(h, np.int64) for h in hits if h])]
                out.append(np.stack([np.repeat(gx, n), j], 1))
    if not out:
        return np.zeros((0, 2), np.int64)
    pairs = np.sort(np.concatenate(out).astype(np.int64).reshape(-1, 2), 1)
    return np.unique(pairs, axis=0)


def _pairs_with(c: np.ndarray, rad: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(N, 2) index pairs i < j, one of them in ``idx``, that include every touching pair of spheres
    with one in ``idx`` (one ball query per sphere of ``idx``, reach its radius + the largest)."""
    from scipy.spatial import cKDTree

    if len(idx) == 0:
        return np.zeros((0, 2), np.int64)
    hits = cKDTree(c).query_ball_point(c[idx], rad[idx] + float(rad.max()))
    n = np.fromiter((len(h) for h in hits), np.int64, len(hits))
    j = np.concatenate([np.asarray(h, np.int64) for h in hits]) if n.sum() else np.zeros(0, np.int64)
    i = np.repeat(idx, n)
    pairs = np.sort(np.stack([i, j], 1)[i != j], 1)
    return np.unique(pairs, axis=0)


def self_intersecting_pairs(vertices, faces, chunk: int = 200_000, among=None) -> np.ndarray:
    """(N, 2) face index pairs of :func:`self_intersections`. Candidates: faces whose centroids
    are closer than the sum of their circumradii (:func:`candidate_pairs`). ``among`` (F,) bool:
    only the pairs with at least one of these faces (a repair that moved a few faces re-checks
    just those)."""
    v = np.asarray(vertices.detach().cpu() if hasattr(vertices, "detach") else vertices, dtype=np.float64)
    f = np.asarray(faces.detach().cpu() if hasattr(faces, "detach") else faces, dtype=np.int64)
    none = np.zeros((0, 2), np.int64)
    if len(f) < 2:
        return none
    p = v[f]  # (F, 3, 3)
    c = p.mean(1)
    rad = np.linalg.norm(p - c[:, None], axis=2).max(1)
    pairs = candidate_pairs(c, rad) if among is None else _pairs_with(c, rad, np.flatnonzero(among))
    if len(pairs) == 0:
        return none
    a, b = pairs[:, 0], pairs[:, 1]
    near = np.linalg.norm(c[a] - c[b], axis=1) <= rad[a] + rad[b]
    a, b = a[near], b[near]
    shared = (f[a][:, :, None] == f[b][:, None, :]).any((1, 2))
    a, b = a[~shared], b[~shared]
    hits = np.zeros(len(a), bool)
    for s in range(0, len(a), chunk):
        ia, ib = a[s : s + chunk], b[s : s + chunk]
        hit = np.zeros(len(ia), bool)
        for x, y in ((ia, ib), (ib, ia)):
            for k in range(3):
                hit |= _segment_hits_triangle(p[x, k], p[x, (k + 1) % 3], p[y])
        hits[s : s + chunk] = hit
    return np.stack([a[hits], b[hits]], 1)


def _segment_hits_triangle(s0: np.ndarray, s1: np.ndarray, tri: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Möller–Trumbore: does segment s0→s1 cross triangle ``tri`` (N, 3, 3) strictly inside both?"""
    d = s1 - s0
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    h = np.cross(d, e2)
    det = (e1 * h).sum(1)
    ok = np.abs(det) > eps
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    sv = s0 - tri[:, 0]
    u = (sv * h).sum(1) * inv
    q = np.cross(sv, e1)
    w = (d * q).sum(1) * inv
    t = (e2 * q).sum(1) * inv
    tol = 1e-9
    return ok & (u > tol) & (w > tol) & (u + w < 1 - tol) & (t > tol) & (t < 1 - tol)
