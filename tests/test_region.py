"""Localized refinement (refine/region.py, mesh/region.py, docs/refine.md "Localized refinement"):
fixed vertices stay bit for bit, the remesher leaves the fixed faces alone, the region file's
round trip, checks and hashing, the composited targets."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from mesh_cases import bumpy_sphere
from scipy.spatial import cKDTree

from meshrefine_core.job.cameras import CameraRig
from meshrefine_core.job.errors import InputError
from meshrefine_core.mesh.ply import encode_ply
from meshrefine_core.mesh.region import (
    REGION_FILE,
    box_weights,
    carry_weights,
    check_weights,
    load_weights,
    parse_box,
    read_job_region,
    write_job_region,
)
from meshrefine_core.mesh.topology import build_topology
from meshrefine_core.refine import RefineParams, RefineTargets, refine_mesh, render_targets
from meshrefine_core.refine.region import composite, falloff, region_images, step_scale
from meshrefine_core.remesh import confine
from meshrefine_core.remesh.remesh import remesh

RES = 64
pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see conftest


@pytest.fixture(scope="module")
def case():
    vg, fg = bumpy_sphere()
    rig = CameraRig.fit(vg)
    normals, masks = render_targets(vg, fg, rig, RES)
    coarse = trimesh.creation.icosphere(2)
    vc = (np.asarray(coarse.vertices) * 0.33).astype(np.float32)  # float32: the job's coarse.ply precision
    return {"rig": rig, "targets": RefineTargets(normals, masks), "coarse": (vc, np.asarray(coarse.faces))}


def _fixed_faces(v, f, fixed) -> set:
    """The faces whose corners are all fixed, as sets of corner positions (independent of indexing)."""
    v = np.asarray(v)
    return {frozenset(map(tuple, v[face])) for face in np.asarray(f) if fixed[face].all()}


# -- stage 3 with a region -----------------------------------------------------------------
def test_outside_vertices_stay_exactly_and_the_inside_moves(case):
    vc, fc = case["coarse"]
    w = box_weights(vc, (-1, -1, 0.05, 1, 1, 1))  # the top cap
    p = RefineParams.from_params(dict(iters=40, coarse_resolution=RES, edge_len_lims=(0.02, 0.15), log_every=20))
    v, f, log = refine_mesh(vc, fc, case["targets"], case["rig"], p, region=w)
    d_out, _ = cKDTree(v).query(vc[w == 0])
    assert d_out.max() == 0.0  # every fixed vertex is still there, bit for bit
    d_in, _ = cKDTree(v).query(vc[w > 0])
    assert d_in.max() > 1e-3  # the region did move
    assert log[-1]["region"]["fixed"] == int((w == 0).sum())
    # the faces between fixed vertices are the input's
    assert _fixed_faces(vc, fc, w == 0) <= _fixed_faces(v, f, np.isin(np.arange(len(v)), _positions(v, vc[w == 0])))
    assert len(f) != len(fc)  # and the region was remeshed
    free = refine_mesh(vc, fc, case["targets"], case["rig"], p)[0]
    assert cKDTree(free).query(vc[w == 0])[0].max() > 1e-3  # without the region the same vertices move


def _positions(v, points) -> np.ndarray:
    d, i = cKDTree(v).query(points)
    return i[d == 0]


def test_bad_region_weights_are_clear_errors(case):
    vc, fc = case["coarse"]
    p = RefineParams(iters=1, coarse_resolution=RES)
    for bad, what in [
        (np.ones(len(vc) - 1), "vertices"),
        (np.full(len(vc), 1.5), "outside"),
        (np.zeros(len(vc)), "empty"),
        (np.full(len(vc), np.nan), "NaN"),
    ]:
        with pytest.raises(InputError, match=what):
            refine_mesh(vc, fc, case["targets"], case["rig"], p, region=bad)


def test_step_scale_fades_in_from_the_border():
    d = torch.tensor([0.0, 0.025, 0.05, 0.2])
    s = step_scale(torch.tensor([1.0, 1.0, 1.0, 0.0]), d, 0.05)
    assert s.tolist() == [0.0, 0.5, 1.0, 0.0]  # smoothstep, and 0 where the weight is 0 whatever the distance
    assert falloff(torch.tensor([0.0, 0.01]), 0.0).tolist() == [0.0, 1.0]


# -- the remesher with a movable mask --------------------------------------------------------
@pytest.mark.parametrize("length", [0.01, 0.5])  # splits everywhere; collapses everywhere
def test_remesh_leaves_the_fixed_faces_unchanged(length):
    m = trimesh.creation.icosphere(3)
    v = torch.as_tensor(m.vertices * 0.4, dtype=torch.float32)
    f = torch.as_tensor(m.faces, dtype=torch.int64)
    inside = v[:, 2] > 0.1
    rows = inside.to(torch.float32)[:, None]  # the region as a carried attribute
    v2, f2, _, rows2, stats = remesh(v, f, length, attributes=rows, movable=inside)
    assert stats.split + stats.collapsed > 0
    fixed_in, fixed_out = ~inside.numpy(), (rows2[:, 0] <= 0).numpy()
    before = _fixed_faces(v.numpy(), f.numpy(), fixed_in)
    assert before == _fixed_faces(v2.numpy(), f2.numpy(), fixed_out)  # the same faces, same positions
    assert cKDTree(v2.numpy()).query(v.numpy()[fixed_in])[0].max() == 0.0
    free = remesh(v, f, length)[:2]  # the same pass without the mask changes them
    assert before != _fixed_faces(
        free[0].numpy(), free[1].numpy(), cKDTree(v.numpy()[fixed_in]).query(free[0].numpy())[0] == 0
    )


def test_border_collapses_and_flips_never_touch_the_fixed_faces():
    """Edges from a fixed vertex collapse onto it and flip (remesh/confine.py); the fixed vertices
    keep their bits, the faces of three fixed corners are the same set before and after."""
    m = trimesh.creation.icosphere(3)
    v = np.asarray(m.vertices * 0.4)
    f = np.asarray(m.faces)
    inside = v[:, 2] > 0.1
    e = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1), axis=0)
    cross = e[inside[e[:, 0]] != inside[e[:, 1]]]
    fixed_end = np.where(inside[cross[:, 0]], cross[:, 1], cross[:, 0])
    free_end = np.where(inside[cross[:, 0]], cross[:, 0], cross[:, 1])
    v = v.copy()
    v[free_end] = 0.25 * v[free_end] + 0.75 * v[fixed_end]  # short edges and slivers at the border
    v[inside] += np.random.default_rng(0).normal(0, 0.002, (int(inside.sum()), 3))
    vt = torch.as_tensor(v, dtype=torch.float32)
    rows = torch.as_tensor(inside, dtype=torch.float32)[:, None]
    v2, f2, _, rows2, stats = remesh(vt, torch.as_tensor(f), 0.06, attributes=rows, movable=torch.as_tensor(inside))
    assert stats.collapsed > 0 and stats.flipped > 0
    fixed_out = (rows2[:, 0] <= 0).numpy()
    assert fixed_out.sum() == (~inside).sum()  # no fixed vertex removed, none created
    assert np.array_equal(np.sort(v2.numpy()[fixed_out], 0), np.sort(vt.numpy()[~inside], 0))  # bit for bit
    assert _fixed_faces(vt.numpy(), f, ~inside) == _fixed_faces(v2.numpy(), f2.numpy(), fixed_out)


def test_a_short_border_edge_collapses_onto_its_fixed_end_unless_that_makes_an_all_fixed_face():
    m = trimesh.creation.icosphere(3)  # edges 0.055-0.066 long: a pass at 0.06 leaves them alone
    v = torch.as_tensor(m.vertices * 0.4, dtype=torch.float32)
    f = torch.as_tensor(m.faces)
    inside = v[:, 2] > 0.1
    topo = build_topology(f, len(v))
    cross = inside[topo.edges[:, 0]] ^ inside[topo.edges[:, 1]]
    allowed = confine.collapse_allowed(f, topo, inside)
    assert (cross & allowed).any() and (cross & ~allowed).any()
    for k, collapses in (
        (int(torch.nonzero(cross & allowed)[0]), True),
        (int(torch.nonzero(cross & ~allowed)[0]), False),
    ):
        a, b = topo.edges[k].tolist()
        fx, mv = (b, a) if inside[a] else (a, b)
        v2 = v.clone()
        v2[mv] = 0.9 * v[fx] + 0.1 * v[mv]  # the edge is 10 % of its length: it must go if it may
        out = remesh(v2, f, 0.06, attributes=inside.float()[:, None], movable=inside)
        fixed_out = (out[3][:, 0] <= 0).numpy()
        assert bool((out[0] == v2[mv]).all(1).any()) != collapses  # the movable end went onto the fixed one
        assert np.array_equal(np.sort(out[0].numpy()[fixed_out], 0), np.sort(v2.numpy()[~inside.numpy()], 0))
        assert _fixed_faces(v2.numpy(), f.numpy(), ~inside.numpy()) == _fixed_faces(
            out[0].numpy(), out[1].numpy(), fixed_out
        )


def test_flips_at_the_border_keep_every_face_with_a_movable_corner():
    quad = torch.tensor([[0, 1, 2], [1, 0, 3]])  # edge (0, 1); its opposite corners 2 and 3
    topo = build_topology(quad, 4)
    k = int(torch.nonzero((topo.edges == torch.tensor([0, 1])).all(1))[0])
    for movable, ok in (
        ([0, 0, 1, 0], False),  # (1, 0, 3) has three fixed corners
        ([1, 0, 0, 0], False),  # after the flip, (3, 1, 2) would have three fixed corners
        ([0, 1, 1, 0], True),  # before: (0, 1, 2), (1, 0, 3); after: (2, 0, 3), (3, 1, 2), each with a movable corner
        ([0, 0, 1, 1], True),
    ):
        assert bool(confine.flip_allowed(topo, torch.tensor(movable, dtype=torch.bool))[k]) == ok


# -- the region file -------------------------------------------------------------------------
def test_region_file_round_trip_and_checks(tmp_path):
    w = np.linspace(0, 1, 7).astype(np.float32)
    write_job_region(tmp_path / REGION_FILE, w)
    assert np.array_equal(read_job_region(tmp_path / REGION_FILE, 7), w)
    assert read_job_region(tmp_path / "none.npy", 7) is None
    ply = tmp_path / "w.ply"
    ply.write_bytes(encode_ply(np.random.rand(7, 3), np.array([[0, 1, 2]]), {"region": w}))
    assert np.array_equal(load_weights(ply, 7), w)
    with pytest.raises(InputError, match="has 7 weights"):
        load_weights(tmp_path / REGION_FILE, 8)
    (tmp_path / "plain.ply").write_bytes(encode_ply(np.random.rand(3, 3), np.array([[0, 1, 2]])))
    with pytest.raises(InputError, match="no vertex property 'region'"):
        load_weights(tmp_path / "plain.ply", 3)
    with pytest.raises(InputError, match="outside"):
        check_weights([-0.1, 1], 2)
    with pytest.raises(InputError, match="empty"):
        check_weights([0, 0], 2)
    assert parse_box("box:-1,-1,0,1,1,1") == (-1, -1, 0, 1, 1, 1)
    with pytest.raises(InputError, match="box:X0"):
        parse_box("box:1,1,1,0,0,0")


def test_weights_follow_the_vertices_through_cleaning():
    from meshrefine_core.mesh.clean import clean_arrays

    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [5, 5, 5], [1, 1, 0]], float)  # 3 = copy of 1, 4 unused
    f = np.array([[0, 1, 2], [3, 5, 2]])
    w = np.array([0, 0.25, 0, 1, 1, 0], np.float32)
    c = clean_arrays(v, f)
    out = carry_weights(v, f, w, c.vertices)
    assert len(out) == len(c.vertices) == 4
    assert out[np.flatnonzero((c.vertices == [1, 0, 0]).all(1))[0]] == 1.0  # merged copies: the larger weight


def test_region_travels_in_the_job_and_changes_the_hashes(tmp_path, case):
    from meshrefine_core.job.runner import STAGES, stage_hash
    from meshrefine_core.stages.prepare import prepare_job

    vc, fc = case["coarse"]
    src = tmp_path / "coarse.ply"  # a coarse PLY bringing its own 'region' property
    w = box_weights(vc, (-1, -1, 0.05, 1, 1, 1))
    src.write_bytes(encode_ply(vc, fc, {"region": w}))
    job, _ = prepare_job(tmp_path / "job", src)
    got = np.load(job.path(REGION_FILE))
    coarse = trimesh.load(job.path("coarse.ply"), process=False)
    assert len(got) == len(coarse.vertices) and got.sum() == w.sum()
    hashes = {n: stage_hash(job, STAGES[n]) for n in ("render", "masks", "refine")}
    write_job_region(job.path(REGION_FILE), np.clip(got + 0.5, 0, 1))
    now = {n: stage_hash(job, STAGES[n]) for n in hashes}
    assert now["render"] == hashes["render"]  # the coarse renders do not read it
    assert now["masks"] != hashes["masks"] and now["refine"] != hashes["refine"]
    np.save(tmp_path / "w.npy", np.zeros(len(vc)))
    with pytest.raises(InputError, match="empty"):
        prepare_job(tmp_path / "job", src, region=tmp_path / "w.npy")
    prepare_job(tmp_path / "job", trimesh.Trimesh(vc, fc, process=False))  # no region: the old one goes
    assert not job.path(REGION_FILE).exists()


# -- stages 1-2: the composited targets ---------------------------------------------------------
def test_the_blend_fades_over_its_width_from_the_border_not_over_the_coarse_faces():
    coarse = trimesh.creation.icosphere(1)  # 80 faces: edges of 0.2 at this radius, against a 0.02 band
    v, f = np.asarray(coarse.vertices) * 0.33, np.asarray(coarse.faces)
    rig = CameraRig.fit(v)
    w = box_weights(v, (-1, -1, 0.05, 1, 1, 1))
    narrow, wide = (region_images(v, f, w, rig, RES, width) for width in (0.02, 0.2))
    n, seen = render_targets(v, f, rig, RES)
    n_fixed, fixed_seen = render_targets(v, f[(w[f] == 0).all(1)], rig, RES)
    region_seen = (seen > 0.99) & (fixed_seen < 0.01)  # pixels of faces with a region corner
    fixed_front = (seen > 0.99) & (fixed_seen > 0.99) & ((n - n_fixed).norm(dim=-1) < 1e-4)  # a fixed face in front
    assert (narrow[region_seen] > 0.99).float().mean() > 0.75  # all but a 0.02 strip at the border line
    assert (wide[region_seen] > 0.99).float().mean() < 0.5
    assert bool((narrow >= wide - 1e-6).all())  # a narrower band is the region sooner, nowhere later
    assert fixed_front.sum() > 100 and float(narrow[fixed_front].max()) == 0.0  # the fixed faces are not the region


def test_composite_takes_generated_inside_and_coarse_outside():
    gen_n = torch.tensor([0.0, 0.0, 1.0]).expand(6, 4, 4, 3)
    coarse_n = torch.tensor([1.0, 0.0, 0.0]).expand(6, 4, 4, 3)
    ones = torch.ones(6, 4, 4)
    w = torch.zeros(6, 4, 4)
    w[:, :, 2:] = 1.0
    w[:, :, 1] = 0.5
    n, m = composite(gen_n, ones, coarse_n, torch.zeros(6, 4, 4), w)
    assert torch.equal(n[:, :, 2:], gen_n[:, :, 2:]) and torch.equal(m[:, :, 0], torch.zeros(6, 4))
    n, m = composite(gen_n, ones, coarse_n, ones, w)
    assert torch.equal(n[:, :, 0], coarse_n[:, :, 0]) and torch.allclose(
        n[0, 0, 1], torch.tensor([0.7071, 0, 0.7071]), atol=1e-4
    )


def test_masks_stage_writes_the_region_targets(tmp_path, case):
    from meshrefine_core.job.images import read_normal_png, write_mask_png, write_normal_png
    from meshrefine_core.job.runner import StageContext
    from meshrefine_core.stages.masks import MaskParams, composite_region
    from meshrefine_core.stages.prepare import prepare_job

    vc, fc = case["coarse"]
    job, _ = prepare_job(tmp_path / "job", trimesh.Trimesh(vc, fc, process=False))
    rig = CameraRig.load(job.path("cameras.json"))
    coarse = trimesh.load(job.path("coarse.ply"), process=False)
    n, m = render_targets(coarse.vertices, coarse.faces, rig, RES)
    for d in ("render", "multiview"):
        job.path(d).mkdir()
    for i in range(6):  # "generated" normals: all facing +x; the coarse renders: the mesh's own
        write_normal_png(job.path(f"render/normal_{i:02d}.png"), n[i].numpy(), m[i].numpy())
        write_mask_png(job.path(f"render/mask_{i:02d}.png"), m[i].numpy())
        write_normal_png(job.path(f"multiview/normal_{i:02d}.png"), np.broadcast_to([1.0, 0, 0], (RES, RES, 3)))
        write_mask_png(job.path(f"multiview/mask_{i:02d}.png"), m[i].numpy())
    ctx = StageContext(job=job, stage="masks", params={}, globals=job.params)
    assert composite_region(ctx, MaskParams()) == {"region": None}
    w = box_weights(coarse.vertices, (-1, -1, 0.1, 1, 1, 1))
    write_job_region(job.path(REGION_FILE), w)
    info = composite_region(ctx, MaskParams())["region"]
    assert info["vertices"] == int(w.sum())
    blend = region_images(coarse.vertices, coarse.faces, w, rig, RES, 0.05)
    tn, _ = read_normal_png(job.path("multiview/target_normal_00.png"))
    on = (m[0] > 0.99).numpy()
    top, bottom = on & (blend[0] > 0.99).numpy(), on & (blend[0] < 0.01).numpy()
    assert top.any() and bottom.any()
    assert np.allclose(tn[top], [1, 0, 0], atol=0.02)  # generated where the region is seen
    assert np.allclose(tn[bottom], n[0].numpy()[bottom], atol=0.02)  # the coarse render elsewhere
    # the benchmark's region runs fit the same targets (cli/bench/refine.py composited_targets)
    from meshrefine_core.cli.bench.refine import composited_targets

    generated = torch.as_tensor(np.broadcast_to([1.0, 0, 0], (6, RES, RES, 3)).copy(), dtype=torch.float32)
    bench, width = composited_targets(RefineTargets(generated, m), coarse.vertices, coarse.faces, w, rig)
    assert width == MaskParams().region_falloff
    for i in range(6):
        tn, _ = read_normal_png(job.path(f"multiview/target_normal_{i:02d}.png"))
        seen = (m[i] > 0.5).numpy()
        diff = np.abs(tn[seen] - bench.normals[i].numpy()[seen])  # the stage blends 8-bit PNGs, the bench floats
        assert diff.max() < 0.04 and diff.mean() < 0.005
    job.path(REGION_FILE).unlink()
    composite_region(ctx, MaskParams())
    assert not job.path("multiview/target_normal_00.png").exists()
