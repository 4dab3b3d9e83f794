"""The compiled CPU kernels compute what the plain-torch rasteriser computes (the path CUDA/MPS run)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from meshrefine_core.job.cameras import CameraRig
from meshrefine_core.mesh import backend
from meshrefine_core.mesh.normals import face_normals, mesh_normals, vertex_normals
from meshrefine_core.render import (
    aa,
    mesh_topology,
    perspective_camera,
    rasterize,
    render_camera,
    render_views,
    transform_pos,
)

pytestmark = pytest.mark.skipif(not backend.enabled(), reason="numba kernels unavailable")


def _scene(kind: str):
    gen = np.random.default_rng(3)
    if kind == "bumpy":
        m = trimesh.creation.icosphere(subdivisions=4, radius=0.4)
        v = m.vertices * (1 + 0.08 * gen.standard_normal((len(m.vertices), 1)))
    elif kind == "two":
        a = trimesh.creation.icosphere(subdivisions=3, radius=0.25)
        a.apply_translation((0.12, -0.2, 0.05))
        b = trimesh.creation.box((0.5, 0.3, 0.4))
        b.apply_translation((-0.1, 0.15, 0.0))
        m = trimesh.util.concatenate([a, b])
        v = m.vertices
    else:  # an open, noisy sheet: boundaries, both sides seen, slivers
        m = trimesh.creation.annulus(0.1, 0.45, 0.05, sections=48)
        m = trimesh.Trimesh(m.vertices, m.faces[: len(m.faces) // 2])
        v = m.vertices + 0.01 * gen.standard_normal(m.vertices.shape)
    return torch.tensor(v, dtype=torch.float32), torch.tensor(m.faces, dtype=torch.int64)


def _both(fn, monkeypatch):
    """fn() on the compiled path, then on the torch path."""
    a = fn()
    with monkeypatch.context() as m:
        m.setenv("MESHREFINE_KERNELS", "torch")
        assert not backend.enabled()
        b = fn()
    return a, b


def test_the_switch(monkeypatch):
    assert backend.enabled()
    monkeypatch.setenv("MESHREFINE_KERNELS", "torch")
    assert not backend.enabled()


@pytest.mark.parametrize("kind", ["bumpy", "two", "open"])
@pytest.mark.parametrize("cull", [False, True])
def test_rasterize_matches_the_torch_path(kind, cull, monkeypatch):
    v, f = _scene(kind)
    rig = CameraRig.fit(v.numpy(), resolution=80)
    pos = transform_pos(torch.tensor(rig.mvp(), dtype=torch.float32), v)
    a, b = _both(lambda: rasterize(pos, f, 80, cull_backfaces=cull), monkeypatch)
    same = a[..., 3] == b[..., 3]
    covered = (a[..., 3] > 0) | (b[..., 3] > 0)
    # the paths differ only in rounding: a pixel centre on a shared edge may go to either face
    assert (~same).sum() <= max(3, int(0.002 * covered.sum()))
    assert covered.sum() > 1000
    assert torch.allclose(a[same], b[same], atol=1e-4)  # screen coordinates round differently (float64 inside)
    ca, cb = a._meshrefine_cache, b._meshrefine_cache
    assert torch.equal(ca.backfacing, cb.backfacing)


def test_perspective_with_clipped_vertices_matches(monkeypatch):
    v, f = _scene("bumpy")
    w2c, proj = perspective_camera(0.7, 0.3, distance=0.55, fov_y=1.2)  # the camera sits inside the bumps' reach
    out = _both(lambda: render_camera(v, f, w2c, proj, 64, depth=True), monkeypatch)
    ia, ib = out[0]["ids"], out[1]["ids"]
    assert (ia != ib).sum() <= 3 and (ia > 0).sum() > 500
    ok = ia == ib
    assert torch.allclose(out[0]["depth"][ok], out[1]["depth"][ok], atol=1e-5)


@pytest.mark.parametrize("kind", ["bumpy", "two", "open"])
def test_silhouette_crossings_match_the_torch_path(kind, monkeypatch):
    v, f = _scene(kind)
    rig = CameraRig.fit(v.numpy(), resolution=96)
    pos = transform_pos(torch.tensor(rig.mvp(), dtype=torch.float32), v)
    rast = rasterize(pos, f, 96)
    cache, topo = rast._meshrefine_cache, mesh_topology(f, len(v))
    a, b = _both(lambda: aa._crossings(cache, pos, f, topo, 96, 96), monkeypatch)
    assert len(a[0]) > 200

    def rows(c):  # order-free comparison: one row per crossing
        inner, outer, ea, eb, steep, line, flip = c
        return sorted(
            zip(inner.tolist(), outer.tolist(), ea.tolist(), eb.tolist(), steep.tolist(), line.tolist(), flip.tolist())
        )

    assert rows(a) == rows(b)


@pytest.mark.parametrize("kind", ["bumpy", "two", "open"])
def test_render_and_its_gradients_match_the_torch_path(kind, monkeypatch):
    v0, f = _scene(kind)
    rig = CameraRig.fit(v0.numpy(), resolution=64)
    topo = mesh_topology(f, len(v0))
    weights = torch.randn(6, 64, 64, 4, generator=torch.Generator().manual_seed(0))

    def run():
        v = v0.clone().requires_grad_(True)
        out = render_views(v, f, rig, 64, topology=topo, depth=False)
        img = torch.cat([out["normals"], out["mask"][..., None]], -1)
        (img * weights).sum().backward()
        return img.detach(), v.grad

    (ia, ga), (ib, gb) = _both(run, monkeypatch)
    assert (ia - ib).abs().amax(-1).gt(1e-3).float().mean() < 0.002  # edge-tie pixels only
    assert torch.allclose(ga, gb, rtol=0.05, atol=0.05 * float(gb.abs().max()))
    assert float(torch.nn.functional.cosine_similarity(ga.reshape(1, -1), gb.reshape(1, -1))) > 0.99


def test_mesh_normals_match_the_torch_formulas_and_finite_differences(monkeypatch):
    m = trimesh.creation.icosphere(subdivisions=2)
    v = torch.tensor(m.vertices, dtype=torch.float64) + 0.05 * torch.randn(
        len(m.vertices), 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1)
    )
    f = torch.tensor(m.faces)
    v[f[0, 1]] = v[f[0, 0]]  # a degenerate face: its normal's gradient must stay bounded
    v.requires_grad_(True)
    vn, fn = mesh_normals(v, f)
    assert torch.allclose(vn, vertex_normals(v, f), atol=1e-12)
    ok = face_normals(v.detach(), f, normalize=False).norm(dim=1) > 1e-9
    assert torch.allclose(fn[ok], face_normals(v, f)[ok], atol=1e-10)
    gvn, gfn = torch.randn_like(vn), torch.randn_like(fn)
    (ga,) = torch.autograd.grad((vn * gvn).sum() + (fn * gfn).sum(), v)
    with monkeypatch.context() as mp:
        mp.setenv("MESHREFINE_KERNELS", "torch")
        vt, ft = mesh_normals(v, f)
        (gb,) = torch.autograd.grad((vt * gvn).sum() + (ft * gfn).sum(), v)
    assert torch.allclose(ga, gb, atol=1e-8) and torch.isfinite(ga).all()
    keep = face_normals(v.detach(), f, normalize=False).norm(dim=1) > 1e-9  # the two faces on the collapsed edge go
    assert int((~keep).sum()) == 2
    assert torch.autograd.gradcheck(lambda x: mesh_normals(x, f[keep]), (v.detach().clone().requires_grad_(True),))


def test_stage3_loss_matches_the_torch_path_and_finite_differences(monkeypatch):
    from meshrefine_core.refine.losses import L1Sums, refine_losses

    gen = torch.Generator().manual_seed(0)
    pred = torch.zeros(3, 30, 26, 4, dtype=torch.float64)
    pred[:, 3:-3, 3:-3] = torch.randn(3, 24, 20, 4, generator=gen, dtype=torch.float64)
    full_target = torch.zeros(3, 40, 40, 4, dtype=torch.float64)
    full_target[:, 8:30, 6:28] = torch.randn(3, 22, 22, 4, generator=gen, dtype=torch.float64)
    target = full_target[:, 5:35, 4:30]  # a strided window, as stage 3 passes it
    vw = torch.tensor([1.0, 2.0, 0.5], dtype=torch.float64)

    def run():
        p = pred.clone().requires_grad_(True)
        total, parts = refine_losses(p, target, vw, 1.0, 0.7, 2.0, box=(0, 30, 0, 26), full_size=(40, 40))
        total.backward()
        return float(total.detach()), {k: float(x.detach()) for k, x in parts.items()}, p.grad

    (ta, pa, ga), (tb, pb, gb) = _both(run, monkeypatch)
    assert ta == pytest.approx(tb, rel=1e-12) and pa == pytest.approx(pb, rel=1e-12)
    assert torch.allclose(ga, gb, atol=1e-12)
    small = pred[:2, 2:11, 3:14].clone().requires_grad_(True)
    for compiled in (True, False):  # both backends' backward against finite differences
        with monkeypatch.context() as mp:
            if not compiled:
                mp.setenv("MESHREFINE_KERNELS", "torch")
            assert torch.autograd.gradcheck(lambda x: L1Sums.apply(x, target[:2, 2:11, 3:14], True), (small,))


def test_weighted_stage3_loss_is_the_loss_of_the_weighted_images(monkeypatch):
    """The robust weights folded into the kernel (``pixel_weights``) give what multiplying both images
    by them gives, on both backends, and their gradient against finite differences."""
    from meshrefine_core.refine.losses import L1Sums, refine_losses

    gen = torch.Generator().manual_seed(1)
    pred = torch.zeros(3, 30, 26, 4, dtype=torch.float64)
    pred[:, 3:-3, 3:-3] = torch.randn(3, 24, 20, 4, generator=gen, dtype=torch.float64)
    target = torch.zeros(3, 30, 26, 4, dtype=torch.float64)
    target[:, 5:25, 4:22] = torch.randn(3, 20, 18, 4, generator=gen, dtype=torch.float64)
    w = torch.rand(3, 30, 26, generator=gen, dtype=torch.float64)
    w[w < 0.3] = 0.0  # distrusted pixels
    vw = torch.tensor([1.0, 2.0, 0.5], dtype=torch.float64)

    def run(fold: bool):
        p = pred.clone().requires_grad_(True)
        wt = target * w[..., None]
        if fold:
            total, _ = refine_losses(p, wt, vw, 1.0, 0.7, 2.0, box=(2, 28, 2, 24), pixel_weights=w)
        else:
            total, _ = refine_losses(p * w[..., None], wt, vw, 1.0, 0.7, 2.0, box=(2, 28, 2, 24))
        total.backward()
        return float(total.detach()), p.grad

    for compiled in (True, False):
        with monkeypatch.context() as mp:
            if not compiled:
                mp.setenv("MESHREFINE_KERNELS", "torch")
            (ta, ga), (tb, gb) = run(True), run(False)
            assert ta == pytest.approx(tb, rel=1e-12) and torch.allclose(ga, gb, atol=1e-12)
            assert float(ga[w == 0].abs().max()) == 0.0  # a weight of 0 passes no gradient
            small, ws = pred[:2, 2:11, 3:14].clone().requires_grad_(True), w[:2, 2:11, 3:14]
            assert torch.autograd.gradcheck(lambda x: L1Sums.apply(x, target[:2, 2:11, 3:14], True, ws), (small,))


@pytest.mark.parametrize("kind", ["bumpy", "two", "open"])
def test_remesh_edge_topology_matches_the_torch_path(kind, monkeypatch):
    from meshrefine_core.mesh.topology import build_topology

    _, f = _scene(kind)
    f = torch.cat([f, f[:5, [0, 2, 1]]])  # a few duplicated (non-manifold) edges as well
    a, b = _both(lambda: build_topology(f, int(f.max()) + 1), monkeypatch)
    for name in ("edges", "keys", "face_edges", "edge_faces", "edge_opposite", "edge_count", "edge_halfedges"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name


# -- one backend choice, kernels per feature ----------------------------------------------------
def _relative_imports(path):
    """Every ``from ..x import`` / ``from . import`` target of a module, lazy imports included."""
    import ast

    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level:
            out.add("." * node.level + (node.module or ""))
    return out


def test_each_package_owns_its_kernels_and_mesh_imports_nothing_above_it():
    from pathlib import Path

    import meshrefine_core

    root = Path(meshrefine_core.__file__).parent
    assert sorted(str(p.relative_to(root)) for p in root.rglob("*kernels*.py")) == [
        "mesh/kernels.py",
        "refine/kernels.py",
        "render/kernels.py",
    ]
    for path in sorted((root / "mesh").glob("*.py")):
        above = {m for m in _relative_imports(path) if m.startswith("..") and m.split(".")[2] in ("render", "remesh")}
        assert not above, f"mesh/{path.name} imports {above}"


def test_a_failed_compile_falls_back_to_torch_with_a_warning(monkeypatch):
    def cannot_compile(_x):
        raise RuntimeError("no LLVM here")

    monkeypatch.setitem(backend._STATE, "ok", None)
    monkeypatch.setattr(backend, "_probe_kernel", cannot_compile)
    with pytest.warns(UserWarning, match="compiled CPU kernels unavailable .*no LLVM here.*using the torch code"):
        assert not backend.enabled()
    assert not backend.use_compiled(torch.zeros(1)) and not backend.enabled()  # decided once
    monkeypatch.setattr(backend, "numba", None)
    monkeypatch.setitem(backend._STATE, "ok", None)
    assert not backend.enabled()


def test_the_one_choice_routes_every_primitive(monkeypatch):
    """With the kernels unavailable, every op (forward and backward) runs without touching one;
    with them, every op's kernel runs: the choice is made by use_compiled alone."""
    from meshrefine_core.mesh import kernels as mesh_kernels
    from meshrefine_core.mesh.topology import build_topology
    from meshrefine_core.refine import kernels as refine_kernels
    from meshrefine_core.refine.losses import refine_losses
    from meshrefine_core.render import kernels as render_kernels

    v0, f = _scene("bumpy")
    rig = CameraRig.fit(v0.numpy(), resolution=32)

    def run():
        v = v0.clone().requires_grad_(True)
        out = render_views(v, f, rig, 32, topology=mesh_topology(f, len(v)), depth=True)
        img = torch.cat([out["normals"], out["mask"][..., None]], -1)
        total, _ = refine_losses(img, torch.zeros_like(img), torch.ones(6))
        (total + out["depth"].sum()).backward()
        build_topology(f, len(v0))
        return v.grad

    called = set()

    def spy(real, label):
        def call(*a, **k):
            called.add(label)
            return real(*a, **k)

        return call

    for mod in (mesh_kernels, refine_kernels, render_kernels):
        package = mod.__name__.split(".")[-2]
        for name in [
            n
            for n in vars(mod)
            if not n.startswith("_")
            and callable(getattr(mod, n))
            and getattr(getattr(mod, n), "__module__", "") == mod.__name__
        ]:
            monkeypatch.setattr(mod, name, spy(getattr(mod, name), f"{package}.{name}"))
    run()
    assert called == {
        "mesh.edge_topology",
        "mesh.normals_forward",
        "mesh.normals_backward",
        "refine.l1_sums_forward",
        "refine.l1_sums_backward",
        "render.transform_forward",
        "render.transform_backward",
        "render.screen_forward",
        "render.screen_backward",
        "render.zbuffer",
        "render.covered_full",
        "render.screen_bary_forward",
        "render.screen_bary_backward",
        "render.interp_forward",
        "render.interp_backward",
        "render.to_image_forward",
        "render.to_image_backward",
        "render.crossings",
    }
    called.clear()
    monkeypatch.setitem(backend._STATE, "ok", False)  # as after a failed compile
    assert torch.isfinite(run()).all() and called == set()
