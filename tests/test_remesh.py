"""Continuous remeshing: topology, invariants of collapse/split/flip, the optimizer."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from meshrefine_core.job.errors import InputError
from meshrefine_core.mesh.checks import candidate_pairs, mesh_report, self_intersections
from meshrefine_core.remesh import MeshOptimizer, build_topology, face_quality, remesh

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see conftest


def _t(mesh: trimesh.Trimesh) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.tensor(mesh.vertices, dtype=torch.float32), torch.tensor(mesh.faces, dtype=torch.long)


def _cat(*meshes: trimesh.Trimesh) -> tuple[torch.Tensor, torch.Tensor]:
    vs, fs, off = [], [], 0
    for m in meshes:
        vs.append(torch.tensor(m.vertices, dtype=torch.float32))
        fs.append(torch.tensor(m.faces, dtype=torch.long) + off)
        off += len(m.vertices)
    return torch.cat(vs), torch.cat(fs)


def _open_cylinder() -> trimesh.Trimesh:
    """A cylinder without caps: two boundary loops, Euler characteristic 0."""
    n, rings = 24, 8
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    v = np.array([[0.3 * np.cos(a), 0.3 * np.sin(a), z] for z in np.linspace(-0.4, 0.4, rings) for a in ang])
    f = []
    for r in range(rings - 1):
        for i in range(n):
            a, b = r * n + i, r * n + (i + 1) % n
            c, d = a + n, b + n
            f += [[a, b, d], [a, d, c]]
    return trimesh.Trimesh(v, np.array(f), process=False)


def _grid(n: int = 12) -> trimesh.Trimesh:
    x, y = np.meshgrid(np.linspace(-0.5, 0.5, n), np.linspace(-0.5, 0.5, n))
    v = np.stack([x.ravel(), y.ravel(), 0.05 * np.sin(4 * x.ravel())], 1)
    f = []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            f += [[a, a + 1, a + n + 1], [a, a + n + 1, a + n]]
    return trimesh.Trimesh(v, np.array(f), process=False)


def _boundary_loops(faces: torch.Tensor, V: int) -> int:
    topo = build_topology(faces, V)
    be = topo.edges[topo.is_boundary_edge].numpy()
    if len(be) == 0:
        return 0
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    g = coo_matrix((np.ones(len(be)), (be[:, 0], be[:, 1])), shape=(V, V))
    _, lab = connected_components(g, directed=False)
    return len(np.unique(lab[np.unique(be)]))


def _churn(v, f, seed, passes=12, jitter=0.01):
    """Remesh repeatedly with random per-vertex targets and random vertex motion; positions
    ride along as attributes so we can check rows follow their vertices."""
    g = torch.Generator().manual_seed(seed)
    for i in range(passes):
        lo, hi = (0.03, 0.25) if i % 3 else (0.2, 0.5)
        target = lo + (hi - lo) * torch.rand(v.shape[0], generator=g)
        v = v + jitter * torch.randn(v.shape, generator=g)
        v_out, f, target, attrs, _ = remesh(v, f, target, attributes=v.clone())
        assert torch.equal(attrs, v_out), "attribute rows must follow their vertices"
        v = v_out
    return v, f


# -- topology ----------------------------------------------------------------------------
def test_topology_matches_trimesh():
    m = trimesh.creation.icosphere(2)
    v, f = _t(m)
    topo = build_topology(f, len(v), check=True)
    assert np.array_equal(np.sort(topo.edges.numpy(), 0), np.sort(np.sort(m.edges_unique, 1), 0))
    assert bool((topo.edge_count == 2).all())
    # Each edge's two faces really contain it, and the opposite vertices are the third corners.
    for e in range(0, len(topo.edges), 37):
        a, b = topo.edges[e].tolist()
        for j in range(2):
            face = f[topo.edge_faces[e, j]].tolist()
            assert a in face and b in face
            assert set(face) - {a, b} == {int(topo.edge_opposite[e, j])}
    assert topo.has_edge(torch.tensor([int(topo.edges[5, 1])]), torch.tensor([int(topo.edges[5, 0])])).item()


def test_topology_rejects_bad_meshes():
    v, f = _t(trimesh.creation.icosphere(1))
    fin = torch.cat([f, torch.tensor([[f[0, 0], f[0, 1], 0]])])  # a third face on an edge
    fin[-1, 2] = int(f[5, 2]) if int(f[5, 2]) not in f[0, :2].tolist() else int(f[6, 2])
    with pytest.raises(InputError, match="manifold"):
        build_topology(fin, len(v), check=True)
    flipped = f.clone()
    flipped[0] = flipped[0].flip(0)
    with pytest.raises(InputError, match="oriented"):
        build_topology(flipped, len(v), check=True)


def test_report_detects_bowtie_vertex():
    box = trimesh.creation.box()
    v = np.concatenate([box.vertices, box.vertices + 1.0])
    f = np.concatenate([box.faces, box.faces + 8])
    f[f == 8] = 7  # second box's (0.5, 0.5, 0.5) corner welded to the first's
    rep = mesh_report(v, f)
    assert rep.nonmanifold_vertices == 1 and rep.nonmanifold_edges == 0 and not rep.manifold


# -- remeshing invariants -----------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_remesh_keeps_closed_sphere_manifold(seed):
    v, f = _t(trimesh.creation.icosphere(2))
    v, f = _churn(v, f, seed)
    rep = mesh_report(v, f)
    assert rep.watertight and rep.euler == 2 and rep.components == 1, rep
    assert rep.unreferenced_vertices == 0 and rep.degenerate_faces == 0, rep


def test_remesh_keeps_torus_genus():
    v, f = _t(trimesh.creation.torus(0.35, 0.12, major_sections=24, minor_sections=12))
    v, f = _churn(v, f, 3, jitter=0.003)
    rep = mesh_report(v, f)
    assert rep.watertight and rep.euler == 0 and rep.degenerate_faces == 0, rep


def test_remesh_open_boundaries_and_components():
    sphere = trimesh.creation.icosphere(2)
    sphere.vertices += [1.5, 0, 0]
    cyl, grid = _open_cylinder(), _grid()
    grid.vertices += [0, 1.5, 0]
    v, f = _cat(sphere, cyl, grid)
    before = mesh_report(v, f)
    assert before.components == 3 and before.euler == 2 + 0 + 1
    v, f = _churn(v, f, 4, jitter=0.002)
    rep = mesh_report(v, f)
    assert rep.manifold and rep.components == 3 and rep.euler == before.euler, rep
    assert rep.degenerate_faces == 0 and rep.unreferenced_vertices == 0, rep
    assert _boundary_loops(f, len(v)) == 3  # the cylinder's two loops and the grid's one


def test_remesh_reaches_target_length():
    v, f = _t(trimesh.creation.icosphere(3))
    v = v * 0.5  # edges ≈ 0.05
    for target in (0.03, 0.12):
        vv, ff = v, f
        for _ in range(25):
            vv, ff, _, _, _ = remesh(vv, ff, target)
        topo = build_topology(ff, len(vv))
        length = (vv[topo.edges[:, 0]] - vv[topo.edges[:, 1]]).norm(dim=-1)
        med = float(length.median())
        assert 0.5 * target < med < 1.5 * target, (target, med)
        assert mesh_report(vv, ff).watertight


def test_remesh_repairs_flipped_faces():
    v, f = _t(trimesh.creation.icosphere(3))
    g = torch.Generator().manual_seed(5)
    idx = torch.randperm(len(f), generator=g)[:12]
    v = v.clone()
    a, b = f[idx, 0], f[idx, 1]
    v[a] = v[a] + 1.25 * (v[b] - v[a])  # drag a corner past its neighbour: its faces fold over

    def n_flipped(v, f):
        p = v[f]
        n = torch.linalg.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        return int(((n * p.mean(1)).sum(-1) < 0).sum())

    assert n_flipped(v, f) > 0
    for _ in range(6):
        v, f, _, _, _ = remesh(v, f, 0.1)
    assert n_flipped(v, f) == 0
    assert mesh_report(v, f).watertight


def test_remesh_does_not_modify_inputs_and_is_deterministic():
    v, f = _t(trimesh.creation.icosphere(2))
    v0, f0 = v.clone(), f.clone()
    out1 = _churn(v, f, 7)
    out2 = _churn(v, f, 7)
    assert torch.equal(v, v0) and torch.equal(f, f0)
    assert torch.equal(out1[0], out2[0]) and torch.equal(out1[1], out2[1])


# -- optimizer ----------------------------------------------------------------------------
def _bumpy_radius(d: torch.Tensor) -> torch.Tensor:
    return 0.4 + 0.05 * torch.sin(5 * d[:, 0]) * torch.sin(5 * d[:, 1] + 1) * torch.sin(5 * d[:, 2])


def test_optimizer_fits_shape_and_adapts():
    v, f = _t(trimesh.creation.icosphere(2))
    v = v * 0.3
    opt = MeshOptimizer(v, f, edge_len_lims=(0.04, 0.15))

    def residual(x):
        return x.norm(dim=-1) - _bumpy_radius(torch.nn.functional.normalize(x, dim=-1))

    r0 = float(residual(opt.vertices.detach()).abs().mean())
    for _ in range(80):
        opt.zero_grad()
        (residual(opt.vertices) ** 2).sum().backward()
        opt.step()
        opt.remesh()
    r1 = float(residual(opt.vertices.detach()).abs().mean())
    assert r1 < 0.05 * r0, (r0, r1)
    rep = mesh_report(opt.vertices, opt.faces)
    assert rep.watertight and rep.euler == 2 and rep.degenerate_faces == 0
    assert opt.state().shape == (len(opt.vertices), 6)
    assert float(face_quality(opt.vertices.detach(), opt.faces).median()) > 0.7


def test_optimizer_state_rows_follow_vertices():
    v, f = _t(trimesh.creation.icosphere(2))
    opt = MeshOptimizer(v, f)
    opt.ref_len.fill_(0.05)  # forces splits
    opt.m1 = opt.vertices.detach().clone()  # tag: m1 row == position
    opt.m2 = opt.vertices.detach()[:, 0].clone()
    opt.remesh()
    assert len(opt.vertices) > len(v)
    assert torch.equal(opt.m1, opt.vertices.detach())
    assert torch.equal(opt.m2, opt.vertices.detach()[:, 0])
    opt.ref_len.fill_(0.8)  # forces collapses
    n = len(opt.vertices)
    opt.m1 = opt.vertices.detach().clone()
    for _ in range(3):
        opt.remesh()
    assert len(opt.vertices) < n
    assert torch.equal(opt.m1, opt.vertices.detach())


def test_optimizer_rejects_bad_input():
    v, f = _t(trimesh.creation.icosphere(1))
    with pytest.raises(InputError):
        MeshOptimizer(v, f + len(v))
    with pytest.raises(InputError):
        MeshOptimizer(v[:, :2], f)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_remesh_cuda_matches_cpu():
    v, f = _t(trimesh.creation.icosphere(2))
    v = v + 0.01 * torch.randn(v.shape, generator=torch.Generator().manual_seed(0))
    cpu = remesh(v, f, 0.08)
    gpu = remesh(v.cuda(), f.cuda(), 0.08)
    assert torch.equal(cpu[1], gpu[1].cpu())
    assert torch.allclose(cpu[0], gpu[0].cpu(), atol=1e-6)


# -- repair -------------------------------------------------------------------------------
def test_make_manifold_repairs_soups():
    from meshrefine_core.remesh.repair import make_manifold

    box = trimesh.creation.box()
    v = np.concatenate([box.vertices, box.vertices + 1.0])
    f = np.concatenate([box.faces, box.faces + 8])
    f[f == 8] = 7  # bowtie vertex
    sphere = trimesh.creation.icosphere(1)
    sv, sf = np.asarray(sphere.vertices) + 3.0, np.asarray(sphere.faces) + len(v)
    fin = [[sf[0, 0], sf[0, 1], sf[5, 2]]]  # a third face on a sphere edge
    dup = [sf[3], sf[3][::-1]]  # a folded duplicate pair
    flipped = sf.copy()
    flipped[7] = flipped[7][::-1]  # one face wound the wrong way
    v_all = np.concatenate([v, sv])
    f_all = np.concatenate([f, flipped, fin, dup, [[0, 0, 1]]])
    assert not mesh_report(v_all, f_all).manifold
    v2, f2, rep = make_manifold(v_all, f_all)
    after = mesh_report(v2, f2)
    assert after.manifold and after.unreferenced_vertices == 0, after
    assert rep.degenerate_faces == 1 and rep.duplicate_faces == 3 and rep.split_vertices >= 1 and rep.cut_edges >= 3
    assert len(f2) == len(f_all) - 1 - 3  # the degenerate face and every copy of the duplicated one
    kept = np.sort(v2[f2].reshape(-1, 9), axis=0)  # same face geometry, only vertex ids changed
    src = f_all[[i for i in range(len(f_all)) if i not in (len(f_all) - 1,)]]
    assert kept.shape[1] == 9 and len(src) - len(f2) == 3
    # a clean mesh passes unchanged
    v3, f3, rep3 = make_manifold(sphere.vertices, sphere.faces)
    assert not rep3.changed and np.array_equal(f3, sphere.faces) and np.array_equal(v3, sphere.vertices)


@pytest.mark.parametrize("spread", [1.5, 50.0])  # sizes alike (one query); a few large among small (by size)
def test_candidate_pairs_hold_every_touching_pair(spread):
    rng = np.random.default_rng(0)
    c = rng.random((600, 3))
    rad = 0.01 * np.where(rng.random(600) < 0.03, spread, 1.0) * (0.5 + rng.random(600))
    d = np.linalg.norm(c[:, None] - c[None], axis=2)
    i, j = np.nonzero(np.triu(d <= rad[:, None] + rad[None], 1))
    got = {tuple(p) for p in np.sort(candidate_pairs(c, rad), 1)}
    assert {(a, b) for a, b in zip(i, j)} <= got
    assert len(got) < 600 * 599 / 2 / 4  # not all pairs


def test_self_intersections_counts_crossing_faces():
    s = trimesh.creation.icosphere(2)
    assert self_intersections(s.vertices, s.faces) == 0
    v = np.concatenate([s.vertices, s.vertices + [0.53, 0.01, 0.02]])
    f = np.concatenate([s.faces, s.faces + len(s.vertices)])
    assert self_intersections(v, f) > 20  # the two spheres cross along a circle
    far = np.concatenate([s.vertices, s.vertices + [3.0, 0.0, 0.0]])
    assert self_intersections(far, f) == 0


def test_untangle_removes_a_pleat_locally():
    from meshrefine_core.remesh.repair import untangle

    s = trimesh.creation.icosphere(3)
    v = np.array(s.vertices)
    v[10] = -1.2 * v[10]  # pushed through the far side: its faces cross the surface there
    assert self_intersections(v, s.faces) > 0
    v2, before, after = untangle(v, s.faces)
    assert before > 0 and after == 0 and self_intersections(v2, s.faces) == 0
    moved = np.abs(v2 - v).max(1) > 0
    assert moved[10] and moved.sum() < 0.1 * len(v)  # only around the pleat


def test_intersections_among_some_faces_are_those_of_the_full_search():
    """untangle re-checks only the faces it moved: the pairs ``among`` finds are exactly the full
    search's pairs that hold one of those faces."""
    from meshrefine_core.mesh.checks import self_intersecting_pairs

    s = trimesh.creation.icosphere(3)
    v = np.concatenate([s.vertices, s.vertices * 0.7 + [0.45, 0.05, 0.0]])
    f = np.concatenate([s.faces, s.faces + len(s.vertices)])
    full = self_intersecting_pairs(v, f)
    assert len(full) > 20
    among = np.zeros(len(f), bool)
    among[np.random.default_rng(0).choice(len(f), 300, replace=False)] = True
    want = {tuple(sorted(p)) for p in full.tolist() if among[p[0]] or among[p[1]]}
    got = {tuple(sorted(p)) for p in self_intersecting_pairs(v, f, among=among).tolist()}
    assert got == want and len(want) > 0


def test_untangle_stops_when_it_stalls(monkeypatch):
    """Two spheres crossing along a circle cannot be smoothed apart locally: untangle gives up after
    ``stall`` rounds without progress instead of running all of ``rounds``."""
    import meshrefine_core.mesh.checks as checks
    from meshrefine_core.remesh.repair import untangle

    s = trimesh.creation.icosphere(2)
    v = np.concatenate([s.vertices, s.vertices + [0.53, 0.01, 0.02]])
    f = np.concatenate([s.faces, s.faces + len(s.vertices)])
    calls, search = [], checks.self_intersecting_pairs
    monkeypatch.setattr(checks, "self_intersecting_pairs", lambda *a, **k: calls.append(1) or search(*a, **k))
    _, before, after = untangle(v, f, rounds=500, stall=5)
    assert before > 20 and after > 0 and len(calls) < 200
