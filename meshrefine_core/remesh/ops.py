"""The three local operations of continuous remeshing: edge collapse, split and flip.

Each works on an independent set chosen in parallel (priority keys compared over
neighbourhoods with ``scatter_reduce``), so a whole pass is a handful of tensor ops.
Vertex data is an (V, D) tensor whose first three columns are positions; the other
columns (optimizer state, reference edge length, …) ride along: a collapse or split
gives the new vertex the mean of the two rows it came from.

Guarantees for a manifold, consistently oriented input: the output stays manifold and
oriented (link condition, valence and boundary rules), no face it creates is flipped
against the faces it replaces or degenerate below ``MIN_QUALITY`` unless its predecessor
already was.
"""

from __future__ import annotations

import torch
import torch.nn.functional as tf

from ..mesh.normals import face_normals, vertex_normals
from ..mesh.topology import Topology, face_quality, neighbor_max

#: Quality (see :func:`face_quality`) below which a created face counts as degenerate.
MIN_QUALITY = 0.05


def priority_keys(priority: torch.Tensor, candidate: torch.Tensor) -> torch.Tensor:
    """int64 keys ordering candidates by priority, ties broken by index; 0 for non-candidates."""
    n = priority.shape[0]
    q = (priority.clamp(0.0, 1000.0) * float(1 << 20)).long()
    key = q * (n + 1) + torch.arange(1, n + 1, device=priority.device)
    return torch.where(candidate, key, torch.zeros_like(key))


def _unit(x: torch.Tensor) -> torch.Tensor:
    return tf.normalize(x, dim=-1, eps=1e-30)


def collapse_edges(
    data: torch.Tensor,
    faces: torch.Tensor,
    topo: Topology,
    priority: torch.Tensor,
    pinned: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Collapse an independent set of the edges with ``priority > 0``.

    Chosen edges have pairwise disjoint closed one-rings of their end points, so every
    check below (link condition, valences, the geometry of the affected faces) holds
    for the simultaneous collapse. An interior edge with one boundary end point
    collapses onto that point (keeps the boundary); otherwise onto the midpoint.
    ``pinned`` (V,) bool: an edge with one pinned end (neither on a boundary) collapses onto it,
    which keeps its index and row bit for bit; edges with two pinned ends must have priority 0.
    Returns (data, faces, number collapsed); unused vertex rows stay (compact later).
    """
    V = data.shape[0]
    edges = topo.edges
    cand = priority > 0
    if not bool(cand.any()):
        return data, faces, 0
    key = priority_keys(priority, cand)
    m = torch.zeros(V, dtype=torch.long, device=faces.device)
    m.scatter_reduce_(0, edges[:, 0], key, reduce="amax")
    m.scatter_reduce_(0, edges[:, 1], key, reduce="amax")
    m = neighbor_max(neighbor_max(m, edges), edges)  # max over edges within distance 2
    win = cand & (key == m[edges[:, 0]]) & (key == m[edges[:, 1]])
    wid = torch.nonzero(win).squeeze(1)
    W = wid.shape[0]
    if W == 0:
        return data, faces, 0
    a, b = edges[wid, 0], edges[wid, 1]
    ar = torch.arange(W, device=faces.device)
    bnd = topo.boundary_vertices()
    val = topo.vertex_valence()
    interior = topo.edge_count[wid] == 2
    pin = None
    if pinned is not None:  # the pinned end first: it survives in place
        swap = pinned[b]
        a, b = torch.where(swap, b, a), torch.where(swap, a, b)
        pin = pinned[a]

    # Topology: no pinching of two boundaries, no valence-2 (fold) vertices, link condition.
    ok = ~(interior & bnd[a] & bnd[b])
    if pin is not None:
        ok &= ~(pin & (bnd[a] | bnd[b]))
    for j in range(2):
        o = topo.edge_opposite[wid, j]
        oc = o.clamp_min(0)
        need = torch.where(bnd[oc], 3, 4)
        ok &= (o < 0) | (val[oc] >= need)
    own_a = torch.full((V,), -1, dtype=torch.long, device=faces.device)
    own_b = own_a.clone()
    own_a[a] = ar
    own_b[b] = ar
    lab_a, lab_b = own_a.clone().fill_(-1), own_a.clone().fill_(-1)
    for p, q in ((edges[:, 0], edges[:, 1]), (edges[:, 1], edges[:, 0])):  # label one-rings
        sel = own_a[p] >= 0
        lab_a[q[sel]] = own_a[p[sel]]
        sel = own_b[p] >= 0
        lab_b[q[sel]] = own_b[p[sel]]
    common = (lab_a >= 0) & (lab_a == lab_b)
    n_common = torch.bincount(lab_a[common], minlength=W)
    ok &= n_common == topo.edge_count[wid]

    # Geometry: where the merged vertex goes, and what that does to the surrounding faces.
    pos = data[:, :3]
    pa, pb = pos[a], pos[b]
    to_a = (interior & bnd[a] & ~bnd[b])[:, None]
    to_b = (interior & bnd[b] & ~bnd[a])[:, None]
    if pin is not None:
        to_a = to_a | pin[:, None]
    target = torch.where(to_a, pa, torch.where(to_b, pb, 0.5 * (pa + pb)))
    new_pos = pos.clone()
    new_pos[a] = target
    new_pos[b] = target
    owner = torch.maximum(own_a, own_b)
    corner_owner = owner[faces]
    face_owner = corner_owner.max(1).values
    touched = (face_owner >= 0) & ((corner_owner >= 0).sum(1) == 1)  # faces that survive and move
    if bool(touched.any()):
        ft = faces[touched]
        fo = face_owner[touched]
        n_old, n_new = face_normals(pos, ft, normalize=False), face_normals(new_pos, ft, normalize=False)
        q_old, q_new = face_quality(pos, ft), face_quality(new_pos, ft)
        # Good faces (not folded over against their corners' vertex normals, not slivers)
        # must keep their orientation and agree with the ring's good faces; folded ones may
        # stay folded (the collapse still removes the two faces on the edge).
        vn = vertex_normals(pos, faces, normalize=False)
        folded = (n_old * vn[ft].sum(1)).sum(-1) < 0
        good = ~folded & (q_old > MIN_QUALITY)
        ref = torch.zeros((W, 3), dtype=pos.dtype, device=pos.device)
        ref.index_add_(0, fo, n_old * good[:, None].to(pos.dtype))
        u_new = _unit(n_new)
        bad = good & ((u_new * _unit(ref[fo])).sum(-1) < 0.1)
        bad |= good & ((u_new * _unit(n_old)).sum(-1) < 0.2)
        bad |= q_new < torch.clamp(q_old, max=MIN_QUALITY)
        bad_w = torch.zeros(W, dtype=torch.long, device=pos.device)
        bad_w.scatter_reduce_(0, fo, bad.long(), reduce="amax")
        ok &= bad_w == 0
    if not bool(ok.any()):
        return data, faces, 0

    a, b, to_a, to_b = a[ok], b[ok], to_a[ok], to_b[ok]
    data = data.clone()
    # The survivor of a collapse onto an end point keeps that point's row; else the mean.
    merged = torch.where(to_a, data[a], torch.where(to_b, data[b], 0.5 * (data[a] + data[b])))
    data[a] = merged
    dest = torch.arange(V, device=faces.device)
    dest[b] = a
    faces = dest[faces]
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 2] != faces[:, 0])
    return data, faces[keep], int(a.shape[0])


def split_edges(
    data: torch.Tensor, faces: torch.Tensor, topo: Topology, priority: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Split at their midpoints the edges with ``priority > 0`` that lead in each of their faces.

    At most one edge per face splits, so each split face becomes two: (v_k, m, o) and
    (m, v_k+1, o). The new vertex row is the mean of the edge's two rows.
    """
    cand = priority > 0
    if not bool(cand.any()):
        return data, faces, 0
    key = priority_keys(priority, cand)
    fmax = key[topo.face_edges].max(1).values
    ef = topo.edge_faces
    win = cand & (key == fmax[ef[:, 0]]) & ((ef[:, 1] < 0) | (key == fmax[ef[:, 1].clamp_min(0)]))
    wid = torch.nonzero(win).squeeze(1)
    S = wid.shape[0]
    if S == 0:
        return data, faces, 0
    V = data.shape[0]
    e = topo.edges[wid]
    data = torch.cat([data, 0.5 * (data[e[:, 0]] + data[e[:, 1]])], 0)
    edge_new = torch.full((topo.edges.shape[0],), -1, dtype=torch.long, device=faces.device)
    edge_new[wid] = torch.arange(V, V + S, device=faces.device)
    fe_new = edge_new[topo.face_edges]
    split = fe_new >= 0
    has = split.any(1)
    f = faces[has]
    k = split[has].long().argmax(1, keepdim=True)
    mid = fe_new[has].gather(1, k)
    v0, v1, v2 = f.gather(1, k), f.gather(1, (k + 1) % 3), f.gather(1, (k + 2) % 3)
    new = torch.cat([torch.cat([v0, mid, v2], 1), torch.cat([mid, v1, v2], 1)], 0)
    return data, torch.cat([faces[~has], new], 0), S


def flip_edges(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    topo: Topology,
    crease_cos: float = 0.5,
    allowed: torch.Tensor | None = None,
) -> tuple[torch.Tensor, int]:
    """Flip an independent set of interior edges toward valence 6 (4 on boundaries); only the
    edges ``allowed`` (E,) marks, when given.

    A flip must lower Σ (valence − target)², or turn a sliver (quality < 0.1) into two
    clearly better faces. It is refused where the two faces meet at a crease (cos of
    the dihedral below ``crease_cos``, before or after), where it would flip or
    degenerate a face, create an existing edge, or leave a vertex with too few edges.
    The chosen flips touch pairwise disjoint vertex quads. Returns (faces, count).
    """
    interior = topo.edge_count == 2
    if allowed is not None:
        interior = interior & allowed
    if not bool(interior.any()):
        return faces, 0
    val = topo.vertex_valence()
    bnd = topo.boundary_vertices()
    dev = val - torch.where(bnd, 4, 6)
    p = vertices
    # Cheap topological screening first: only edges whose flip would lower the valence
    # cost, or that border a sliver, get the geometric checks.
    e = topo.edges
    c_all, d_all = topo.edge_opposite[:, 0], topo.edge_opposite[:, 1].clamp_min(0)
    gain_all = dev[e[:, 0]] + dev[e[:, 1]] - dev[c_all] - dev[d_all] - 2  # > 0 ⇔ Σ dev² drops
    qf = face_quality(p, faces)
    ef = topo.edge_faces
    q_edge = torch.minimum(qf[ef[:, 0]], qf[ef[:, 1].clamp_min(0)])
    screen = interior & ((gain_all > 0) | (q_edge < 0.1))
    if not bool(screen.any()):
        return faces, 0
    eid = torch.nonzero(screen).squeeze(1)
    he0 = topo.edge_halfedges[eid, 0]
    f0, f1 = he0 // 3, topo.edge_halfedges[eid, 1] // 3
    k0 = he0 % 3
    s = faces[f0, k0]
    t = faces[f0, (k0 + 1) % 3]
    c = faces[f0, (k0 + 2) % 3]
    d = topo.edge_opposite[eid, 1]  # the other face's opposite vertex (column 0 is c)
    gain = gain_all[eid]
    ok = (c != d) & ~topo.has_edge(c, d)
    ok &= val[s] >= torch.where(bnd[s], 3, 4)
    ok &= val[t] >= torch.where(bnd[t], 3, 4)

    n0 = torch.linalg.cross(p[t] - p[s], p[c] - p[s])
    n1 = torch.linalg.cross(p[s] - p[t], p[d] - p[t])
    n2 = torch.linalg.cross(p[s] - p[c], p[d] - p[c])  # (c, s, d)
    n3 = torch.linalg.cross(p[t] - p[d], p[c] - p[d])  # (d, t, c)
    u0, u1, u2, u3 = _unit(n0), _unit(n1), _unit(n2), _unit(n3)
    ref = _unit(n0 + n1)
    ok &= ((u0 * u1).sum(-1) >= crease_cos) & ((u2 * u3).sum(-1) >= crease_cos)
    ok &= ((u2 * ref).sum(-1) > 0.2) & ((u3 * ref).sum(-1) > 0.2)
    q = lambda x, y, z: face_quality(p, torch.stack([x, y, z], 1))  # noqa: E731
    q_old = q_edge[eid]
    q_new = torch.minimum(q(c, s, d), q(d, t, c))
    by_valence = (gain > 0) & (q_new >= 0.5 * q_old) & (q_new >= MIN_QUALITY)
    by_quality = (q_old < 0.1) & (q_new > 2.0 * q_old) & (gain >= -2)
    ok &= by_valence | by_quality
    if not bool(ok.any()):
        return faces, 0
    prio = gain.clamp_min(0).to(p.dtype) + by_quality.to(p.dtype) * 4.0 + 0.5
    key = priority_keys(prio, ok)
    quad = torch.stack([s, t, c, d], 1)
    m = torch.zeros(topo.num_vertices, dtype=torch.long, device=faces.device)
    m.scatter_reduce_(0, quad.reshape(-1), key.repeat_interleave(4), reduce="amax")
    win = ok & (m[quad] == key[:, None]).all(1)
    if not bool(win.any()):
        return faces, 0
    faces = faces.clone()
    s, t, c, d, f0, f1 = s[win], t[win], c[win], d[win], f0[win], f1[win]
    faces[f0] = torch.stack([c, s, d], 1)
    faces[f1] = torch.stack([d, t, c], 1)
    return faces, int(win.sum())
