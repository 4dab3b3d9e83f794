"""``meshrefine bench refine``: a mesh that cannot be benchmarked is a failed row with its reason, the
others still run, and --json is always written; --perturb KIND[,KIND...] and --perturb-seed reach the
targets and the rows."""

from __future__ import annotations

import json

import pytest
import trimesh

from meshrefine_core.cli import build_parser
from meshrefine_core.cli import main as cli_main
from meshrefine_core.cli.bench.refine import bench_refine, perturb_kinds
from meshrefine_core.job.errors import InputError
from meshrefine_core.job.params import parse_overrides
from meshrefine_core.refine import PERTURB_KINDS


@pytest.fixture
def meshes(tmp_path):
    trimesh.creation.icosphere(subdivisions=1).export(tmp_path / "tiny.obj")  # 80 faces: nothing to decimate
    (tmp_path / "garbage.obj").write_bytes(b"\x00\x01 this is not a mesh \xff")
    trimesh.creation.icosphere(subdivisions=3).export(tmp_path / "good.obj")  # 1280 faces
    return {n: tmp_path / f"{n}.obj" for n in ("tiny", "garbage", "good")}


def test_bad_meshes_are_failed_rows_and_the_good_one_runs(meshes, tmp_path):
    out, lines = tmp_path / "bench.json", []
    rows = bench_refine(
        list(meshes.values()),
        iters=3,
        json_path=out,
        log=lines.append,
        samples=5000,
        perturb="mask-blob,warp",
        perturb_seed=2,
    )
    assert json.loads(out.read_text()) == json.loads(json.dumps(rows))
    assert [r["mesh"] for r in rows] == ["tiny", "garbage", "good"]
    tiny, garbage, good = rows
    assert "80 faces" in tiny["error"] and "--coarse hull" in tiny["error"] and "refined" not in tiny
    assert garbage["error"] and garbage["path"] == str(meshes["garbage"]) and "refined" not in garbage
    assert good["error"] is None and good["iters"] == 3 and good["faces_in"] == 500
    assert 0 < good["refined"]["chamfer"] < 5 and good["refined"]["faces"] > 0
    # what stage 3's robust options did: the masks' consistency per view, the normals' rotations, untangle
    robust = good["robust"]
    assert len(robust["consistency"]["extra"]) == len(robust["consistency"]["missing"]) == 6
    assert [len(r) for r in robust["normal_rotation_deg"]] == [6, 6]  # at the start and at the switch
    assert robust["self_intersections"] >= robust["after_untangle"] >= 0
    assert any(line.startswith("tiny            FAILED: the mesh has 80 faces") for line in lines)
    # the perturbation: kinds in application order, the seed, each fault's views and areas (no pixel masks)
    assert all(r["perturbed"] and r["perturb"]["kinds"] == ["warp", "mask-blob"] for r in rows)
    assert all(r["perturb"]["seed"] == 2 for r in rows)
    warp, blob = good["perturb"]["faults"]
    assert warp["kind"] == "warp" and warp["views"] == [1, 2, 3, 4, 5] and len(warp["max_px"]) == 5
    assert blob["kind"] == "mask-blob" and 1 <= len(blob["views"]) <= 2
    assert all(0.025 <= a <= 0.085 for a in blob["areas"]) and set(blob) == {"kind", "views", "areas"}
    assert any(line.startswith("good: perturbed targets, warp (views 1,2,3,4,5, area ") for line in lines)


def test_region_rows_say_which_targets_the_region_run_fit(meshes):
    from meshrefine_core.stages.masks import MaskParams

    box = (-1, -1, 0.1, 1, 1, 1)
    rows = {
        t: bench_refine([meshes["good"]], iters=2, samples=2000, region=box, region_targets=t, log=lambda m: None)[0]
        for t in ("composited", "generated")
    }
    comp, gen = rows["composited"]["region"], rows["generated"]["region"]
    assert comp["targets"] == "composited" and comp["blend_width"] == MaskParams().region_falloff
    assert gen["targets"] == "generated" and gen["blend_width"] is None
    assert comp["vertices_inside"] == gen["vertices_inside"] > 0
    assert comp["refined"]["chamfer"] != gen["refined"]["chamfer"]  # the targets differ, so the runs do
    with pytest.raises(InputError, match="unknown region targets"):
        bench_refine([meshes["good"]], iters=2, region=box, region_targets="raw", log=lambda m: None)
    assert build_parser().parse_args(["bench", "refine", "a.obj"]).region_targets == "composited"


def test_cli_reports_failures_without_a_traceback_and_writes_the_json(meshes, tmp_path, capsys):
    out = tmp_path / "bench.json"
    code = cli_main(
        [
            "bench",
            "refine",
            str(meshes["tiny"]),
            str(meshes["garbage"]),
            "--iters",
            "3",
            "--json",
            str(out),
            "--device",
            "cpu",
        ]
    )
    err = capsys.readouterr().err
    assert code == 1 and "2 of 2 meshes failed: tiny, garbage" in err and "Traceback" not in err
    assert [r["mesh"] for r in json.loads(out.read_text())] == ["tiny", "garbage"]


def test_perturb_arguments():
    parse = build_parser().parse_args
    assert parse(["bench", "refine"]).perturb is None
    old = parse(["bench", "refine", "--perturb", "--iters", "5"])
    assert old.perturb == "rotate,noise" and old.perturb_seed == 0 and old.iters == 5  # the old flag, bare
    new = parse(["bench", "refine", "a.obj", "--perturb", "warp,mask-drop", "--perturb-seed", "7"])
    assert new.perturb == "warp,mask-drop" and new.perturb_seed == 7 and new.meshes == ["a.obj"]


def test_cli_refuses_bad_kinds_before_any_mesh_runs(meshes, tmp_path, capsys):
    out = tmp_path / "bench.json"
    code = cli_main(["bench", "refine", str(meshes["good"]), "--perturb", "warp,blur", "--json", str(out)])
    err = capsys.readouterr().err
    assert code == 1 and "unknown perturbation kind(s): blur" in err and "Traceback" not in err
    assert "warp, rotate, noise, mask-drop, mask-blob or all" in err and not out.exists()
    code = cli_main(["bench", "refine", str(meshes["good"]), "--perturb", "--perturb-seed", "-1", "--json", str(out)])
    assert code == 1 and "perturbation seed -1" in capsys.readouterr().err and not out.exists()


def test_perturb_kinds_keep_the_old_boolean():
    assert perturb_kinds(True) == ("rotate", "noise") and perturb_kinds(False) == perturb_kinds(None) == ()
    assert perturb_kinds("all") == PERTURB_KINDS and perturb_kinds(["mask-blob", "warp"]) == ("warp", "mask-blob")
    with pytest.raises(InputError, match="unknown perturbation kind"):
        perturb_kinds("rotate,twist")


def test_cli_records_the_kinds_and_seed(meshes, tmp_path):
    out = tmp_path / "bench.json"
    argv = ["bench", "refine", str(meshes["tiny"]), "--perturb", "all", "--perturb-seed", "5", "--json", str(out)]
    assert cli_main([*argv, "--device", "cpu"]) == 1  # the tiny mesh fails: its row still records the perturbation
    (row,) = json.loads(out.read_text())
    assert row["perturb"] == {
        "kinds": ["warp", "rotate", "noise", "mask-drop", "mask-blob"],
        "seed": 5,
        "faults": [],
    }


def test_bench_robust_grid_runs_resumes_and_judges_the_goals(meshes, tmp_path):
    """The grid (``meshrefine bench robust``): every cell once (clean and a fault, before and after, in
    two worker processes), rows tagged with their cell, a rerun with the same JSON runs nothing, and
    the summary compares each faulty cell with its own variant's clean run of the same seed."""
    from meshrefine_core.cli.bench.robust import bench_robust, format_pivot, summarise

    out, lines = tmp_path / "robust.json", []
    good = [meshes["good"]]
    rows = bench_robust(
        good, targets=("clean", "mask-drop"), seeds=(3,), iters=3, json_path=out, jobs=2, log=lines.append
    )
    assert lines[0].startswith("4 cells to run")
    cells = sorted((r["targets"], r["variant"], r["seed"]) for r in rows)
    assert cells == [
        ("clean", "after", 3),
        ("clean", "before", 3),
        ("mask-drop", "after", 3),
        ("mask-drop", "before", 3),
    ]
    assert all(not r["error"] for r in rows) and len(json.loads(out.read_text())) == 4
    before = next(r for r in rows if r["variant"] == "before")
    assert before["params"]["consistency"] is False and before["params"]["seed"] == 3
    again = []
    assert (
        len(bench_robust(good, targets=("clean", "mask-drop"), seeds=(3,), iters=3, json_path=out, log=again.append))
        == 4
    )
    assert again[0].startswith("0 cells to run")
    summary = summarise(rows, 3)
    by = {(s["targets"], s["variant"]): s for s in summary}
    for variant in ("before", "after"):
        clean = next(r for r in rows if r["variant"] == variant and r["targets"] == "clean")
        faulty = next(r for r in rows if r["variant"] == variant and r["targets"] == "mask-drop")
        ratio = faulty["refined"]["chamfer"] / clean["refined"]["chamfer"]
        assert by[("mask-drop", variant)]["xclean_max"] == pytest.approx(ratio)
        assert by[("clean", variant)]["goals"] is None and isinstance(by[("mask-drop", variant)]["goals"], bool)
    assert "mask-drop" in format_pivot(summary, "xclean_max", "x", ">6.2f")
    with pytest.raises(InputError, match="unknown variant"):
        bench_robust(good, variants=("sideways",), json_path=out, log=lines.append)


def test_band_angles_inner_zone_and_seam_for_a_region():
    import numpy as np

    from meshrefine_core.cli.bench.refine import band_angles
    from meshrefine_core.mesh.region import box_weights

    m = trimesh.creation.icosphere(2)
    v, f = np.asarray(m.vertices * 0.4), np.asarray(m.faces)
    box = (-1, -1, 0.1, 1, 1, 1)
    w = box_weights(v, box)
    fixed = w == 0
    mixed = f[~fixed[f].all(1)]
    e = np.unique(np.sort(np.concatenate([mixed[:, [0, 1]], mixed[:, [1, 2]], mixed[:, [2, 0]]]), 1), axis=0)
    seam = int((fixed[e[:, 0]] & fixed[e[:, 1]]).sum())
    moved = v + np.random.default_rng(0).normal(0, 1e-3, v.shape)  # a "whole" run: no vertex is the input's
    out = band_angles(v, f, w, 0.1, {"region": (v, f), "whole": (moved, f)}, box=box)
    assert out["region"]["seam"]["edges"] == seam > 0  # the border line's edges, fixed at both ends
    assert out["whole"]["seam"]["edges"] == 0
    assert out["region"]["inner"]["edges"] == out["whole"]["inner"]["edges"] > 0  # one zone for both
    # against a truth that is the mesh itself, every angle is the truth's own bend: no excess
    truth = band_angles(v, f, w, 0.1, {"region": (v, f)}, box=box, gt=(v, f))["region"]
    assert truth["inner"]["p95_deg"] > 10 and abs(truth["inner_excess"]["p95_deg"]) < 0.5
    flat = band_angles(v, f, w, 0.1, {"region": (v, f)}, box=box, gt=(v * [1, 1, 0.05], f))["region"]
    assert flat["inner_excess"]["mean_deg"] > 5  # against a flatter truth the same angles are creases


def test_bench_seed_is_stage_3s_seed_and_robust_refuses_it(capsys):
    from meshrefine_core.cli.bench import refine_overrides
    from meshrefine_core.refine import RefineParams

    args = build_parser().parse_args(["bench", "refine", "a.obj", "--seed", "3", "--set", "w_grad=0.5"])
    params = RefineParams.from_params(refine_overrides(args.seed, parse_overrides(args.set)))
    assert params.seed == 3 and params.w_grad == 0.5  # --seed reaches the view sampling
    assert RefineParams.from_params(refine_overrides(3, {"seed": 7})).seed == 7  # --set seed= wins
    assert cli_main(["bench", "robust", "--seed", "2"]) == 1  # its seeds are --seeds
    assert "use --seeds" in capsys.readouterr().err


def test_region_crossings_count_only_pairs_with_a_moved_face_as_new():
    import numpy as np

    from meshrefine_core.cli.bench.refine import region_crossings
    from meshrefine_core.mesh.checks import self_intersecting_pairs

    boxes = [trimesh.creation.box((0.4, 0.4, 0.4)).apply_translation(t) for t in ((0, 0, 0), (0.25, 0.1, 0.05))]
    far = [b.copy().apply_translation((2, 0, 0)) for b in boxes]  # a second crossing pair, far away
    mesh = trimesh.util.concatenate(boxes + far)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    w = np.zeros(len(v))
    w[8:16] = 1.0  # the second box of the first pair is the region; the far pair is the user's own
    all_pairs = len(self_intersecting_pairs(v, f))
    out = region_crossings(v, f, w, v, f)  # the region run left everything where it was
    assert out["coarse"] == out["coarse_repaired"] == out["refined"] == all_pairs > 0
    assert 0 < out["new"] < all_pairs
    assert out["new"] == all_pairs // 2  # the two pairs of boxes cross alike: only the region's counts
    assert region_crossings(v, f, np.zeros(len(v)) + (np.arange(len(v)) >= 16), v, f)["new"] == all_pairs // 2
